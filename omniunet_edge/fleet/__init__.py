"""The fleet wing: a campaign's traverses relabelled, or its labelled sets scored, on a Ray
cluster (``omniunet-fleet``; the ``fleet`` extra, Ray Core). By default a local Ray instance
is started on this machine, listening on loopback only; ``address`` joins a running cluster.

Each worker is a Ray actor that loads its :class:`~omniunet_edge.Segmenter` once and keeps it
warm across inputs; one input (a bag, a frame folder, a labelled set) is one task, so a bag's
frames stay in order. Each input's outputs are exactly those of the one-machine replay
(``omniunet-segment --frames``/``--bag``: the same library functions write them), made under a
temporary name and renamed into place when complete (:mod:`.campaign`).

Optional: nothing outside this package and :mod:`omniunet_edge.cli.fleet` imports it or Ray
(tests/test_layout.py), and Ray is imported only inside the functions that use it, so this
package imports without starting anything; without Ray installed, importing it raises
:class:`~omniunet_edge.errors.FleetUnavailable` in one line.
"""

from __future__ import annotations

import importlib.util

from ..errors import FleetUnavailable

#: What to install for this wing (the extra of pyproject.toml).
INSTALL_HINT = "pip install '.[fleet]' in the omniunet-edge checkout"

if importlib.util.find_spec("ray") is None:
    raise FleetUnavailable(f"the fleet wing (omniunet-fleet) needs Ray: {INSTALL_HINT}")
