"""``omniunet-serve`` whose inference hangs on demand: a stand-in for a hung TensorRT or
CUDA call. While the file named by $OMNIUNET_TEST_HANG exists, every ``Backend.run``
(frames, heartbeats) blocks; once it is removed they go on. Same arguments as
``omniunet-serve``. Run as a script by tests/serve; not a test module."""

from __future__ import annotations

import os
import sys
import time

from omniunet_edge.backends.base import Backend
from omniunet_edge.cli import serve

_real_run = Backend.run  # every backend's (device="auto" may pick OpenVINO's)


def _run(self, *args, **kwargs):
    gate = os.environ["OMNIUNET_TEST_HANG"]
    while os.path.exists(gate):
        time.sleep(0.01)
    return _real_run(self, *args, **kwargs)


Backend.run = _run

if __name__ == "__main__":
    sys.exit(serve.main())
