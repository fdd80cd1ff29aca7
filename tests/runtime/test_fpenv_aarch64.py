"""fpenv on aarch64: glibc's ``fenv_t`` there is ``{fpcr, fpsr}``, flush-to-zero is FPCR.FZ
(bit 24). Runs on aarch64 only: scripts/test-aarch64 runs it under emulation (qemu-user,
which implements FZ for single and double precision); skipped elsewhere (x86-64's FTZ/DAZ
are test_providers.py's)."""

from __future__ import annotations

import platform
import subprocess
import sys

import numpy as np
import pytest

from omniunet_edge import fpenv

from ..conftest import SMALL_SIZE

pytestmark = pytest.mark.skipif(platform.machine().lower() not in ("aarch64", "arm64") or not fpenv.AVAILABLE,
                                reason="aarch64 Linux with glibc only (scripts/test-aarch64 runs it emulated)")

FZ = 1 << 24
TINY = float("1e-320")  # a float64 denormal
TINY32 = np.float32(1e-40)  # a float32 denormal


def fpcr() -> int:
    """The calling thread's FPCR: the first 32-bit word of glibc's aarch64 ``fenv_t``."""
    env = fpenv._get()
    assert env is not None
    return int.from_bytes(env.raw[:4], sys.byteorder)


def test_flushing_sets_fpcr_fz_for_the_block_only():
    assert fpenv.FLUSHES
    before = fpcr()
    assert not before & FZ  # Linux starts a process with FZ off: IEEE denormals
    assert TINY * 1.0 == TINY and TINY32 * np.float32(2) != 0
    with fpenv.flushing():
        assert fpcr() == before | FZ  # FZ and nothing else
        assert TINY * 1.0 == 0.0  # a denormal input, flushed (double)
        assert TINY32 * np.float32(2) == 0  # and single precision (numpy)
        assert float(np.float32(1e-30) * np.float32(1e-10)) == 0.0  # a denormal result
    assert fpcr() == before and TINY * 1.0 == TINY
    with pytest.raises(ZeroDivisionError), fpenv.flushing():
        1 / 0
    assert fpcr() == before
    with fpenv.flushing(False):
        assert fpcr() == before


def test_kept_restores_an_fpcr_changed_inside():
    before = fpcr()
    with fpenv.kept():
        fpenv._put(fpenv._flushed(fpenv._get()))  # what a library could leave behind
        assert fpcr() & FZ and TINY * 1.0 == 0.0
    assert fpcr() == before and TINY * 1.0 == TINY


_ORT_PROBE = """
import sys, numpy as np, onnxruntime as ort
from omniunet_edge import contract, fpenv
from omniunet_edge.backends.base import seeded_feeds
from omniunet_edge.segmenter import Segmenter
def fpcr():
    return int.from_bytes(fpenv._get().raw[:4], sys.byteorder)
so = ort.SessionOptions()
so.add_session_config_entry("session.set_denormal_as_zero", "1")
before = fpcr()
s = ort.InferenceSession(sys.argv[1], so, providers=["CPUExecutionProvider"])
loaded = fpcr()
image, modalities = seeded_feeds((int(sys.argv[2]), int(sys.argv[3])))
s.run([contract.OUTPUT_LABELS], {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: modalities})
ran = fpcr()
seg = Segmenter(sys.argv[1], device="cpu", flush_denormals=True)
seg.session.run(image, modalities)
print(before, loaded, ran, fpcr(), float(np.float32(1e-40) * np.float32(2)) != 0.0)
"""


def test_onnxruntimes_denormal_flag_leaves_the_fpcr_alone(small_onnx):
    """Measured, in a process of its own (its first session, the one that flushed the creating
    thread on x86): a raw ONNX Runtime session with ``session.set_denormal_as_zero`` leaves
    the creating thread's FPCR as it was after the load and after a run (its denormal code is
    x86-only); through the Segmenter (``flush_denormals=True``: fpenv.kept, fpenv.flushing)
    too, and the caller's denormals survive."""
    out = subprocess.run([sys.executable, "-c", _ORT_PROBE, str(small_onnx), *map(str, SMALL_SIZE)],
                         capture_output=True, text=True, timeout=600, check=True).stdout.split()
    before, loaded, ran, after = map(int, out[:4])
    assert not before & FZ
    assert (loaded, ran, after) == (before, before, before)
    assert out[4] == "True"
