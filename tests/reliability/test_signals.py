"""A CLI stopped by SIGTERM (``kill``, systemd) or Ctrl-C cleans up like any other failure:
one line on stderr, exit 143 or 130, no partial output left (the service has its own drain,
tests/serve)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from omniunet_edge.cli.common import Terminated, entry


def test_entry_turns_interruptions_into_one_line_and_restores_the_handler(capsys):
    before = signal.getsignal(signal.SIGTERM)
    seen = {}

    @entry("omniunet-demo")
    def main(argv=None) -> int:
        seen["handler"] = signal.getsignal(signal.SIGTERM)
        if argv == ["term"]:
            os.kill(os.getpid(), signal.SIGTERM)  # delivered to this (main) thread at once
            time.sleep(5)
            pytest.fail("SIGTERM did not interrupt")
        if argv == ["int"]:
            raise KeyboardInterrupt
        return 7

    assert main(["term"]) == 143
    assert capsys.readouterr().err.startswith("omniunet-demo: terminated (SIGTERM); unfinished outputs removed")
    assert main(["int"]) == 130 and capsys.readouterr().err == "omniunet-demo: interrupted; unfinished outputs removed\n"

    @entry("omniunet-demo", kept="its maps")
    def keeps(argv=None) -> int:
        raise KeyboardInterrupt

    assert keeps([]) == 130 and capsys.readouterr().err.endswith("unfinished outputs removed (its maps)\n")
    assert main([]) == 7 and seen["handler"] is not before
    assert signal.getsignal(signal.SIGTERM) is before
    assert issubclass(Terminated, KeyboardInterrupt)


def test_sigterm_during_an_export_leaves_no_partial_file(tmp_path):
    """The export writes ``.NAME.PID.partial`` beside its output; SIGTERM once that file
    exists must remove it and leave nothing there."""
    pytest.importorskip("torch")
    out = tmp_path / "m.onnx"
    proc = subprocess.Popen([sys.executable, "-m", "omniunet_export.cli", "--untrained", "--height", "64",
                             "--width", "96", "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        while not list(tmp_path.glob(".m.onnx.*.partial")):  # waits on the file, not on a clock
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.005)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("omniunet-export: terminated (SIGTERM); unfinished outputs removed")
    assert list(tmp_path.iterdir()) == []
