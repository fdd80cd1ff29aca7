"""The fleet wing without Ray: one line naming the extra (Ray hidden from a child interpreter)."""

from __future__ import annotations

import subprocess
import sys

HIDE_RAY = "import sys; sys.modules['ray'] = None; "
#: A bound on a hang only (a child normally ends in seconds).
GENEROUS_S = 600


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", HIDE_RAY + code], capture_output=True, text=True,
                          timeout=GENEROUS_S, stdin=subprocess.DEVNULL)


def test_import_without_ray_is_one_typed_line():
    p = run("from omniunet_edge.errors import FleetUnavailable\n"
            "try:\n    import omniunet_edge.fleet\nexcept FleetUnavailable as e:\n    print(e); sys.exit(3)")
    assert p.returncode == 3, p.stderr
    assert p.stdout.strip().count("\n") == 0 and "pip install '.[fleet]'" in p.stdout


def test_the_cli_without_ray_says_so_in_one_line(tmp_path):
    p = run("from omniunet_edge.cli.fleet import main; "
            f"sys.exit(main(['relabel', {str(tmp_path)!r}, '-o', {str(tmp_path / 'out')!r}, '--model', 'm.onnx']))")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 1 and len(err) == 1 and "pip install '.[fleet]'" in err[0], p.stderr
    assert not (tmp_path / "out").exists()
