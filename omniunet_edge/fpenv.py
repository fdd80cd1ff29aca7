"""The calling thread's floating-point environment, kept as it was across a call that changes it.

ONNX Runtime's ``session.set_denormal_as_zero`` (``flush_denormals``) sets flush-to-zero and
denormals-are-zero (x86 MXCSR bits FTZ and DAZ) on its own threads and, for the first such
session of a process, on the thread that creates it (measured with onnxruntime 1.32: after
that load, the creating thread read 1e-320 as 0, and a rig file's 1e308 translation passed
``Calibration``'s checks). The ONNX Runtime backend therefore creates its session inside
:func:`kept`, which puts the caller's environment back, and runs it inside :func:`flushing`,
which turns FTZ/DAZ on for the length of the call only (the calling thread computes its share
of the graph too), so the flag speeds up inference without changing the embedding process.

On aarch64 flush-to-zero is one bit, FPCR.FZ (bit 24), which flushes denormal inputs and
results of single and double precision alike (FTZ and DAZ in one). ONNX Runtime's
``set_denormal_as_zero`` sets nothing there (its denormal code is x86-only; measured with
onnxruntime 1.32's aarch64 wheel under emulation by tests/runtime/test_fpenv_aarch64.py:
the creating thread's FPCR is the same after the load and after a run), so there the
backend's :func:`flushing` is what flushes the calling thread, and only for the call.

Linux with glibc (``fegetenv``/``fesetenv`` from libm): :func:`kept` saves and restores the
whole ``fenv_t`` on any architecture (:data:`AVAILABLE`); :func:`flushing` sets the bits on
x86-64 (the layout of glibc's ``fenv_t`` there: the 28-byte x87 environment, then the
32-bit MXCSR) and aarch64 (glibc's ``fenv_t`` there is ``{unsigned int __fpcr, __fpsr}``:
FPCR first), and is a no-op elsewhere (:data:`FLUSHES` says whether it flushes).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import sys
from collections.abc import Iterator
from contextlib import contextmanager

#: Bytes reserved for a ``fenv_t`` (glibc: 32 on x86-64, 8 on aarch64).
_FENV_BYTES = 64
#: Offset of MXCSR in glibc's x86-64 ``fenv_t``, and its FTZ (bit 15) and DAZ (bit 6) bits.
_MXCSR_OFFSET, _FTZ_DAZ = 28, 0x8040
#: Offset of FPCR in glibc's aarch64 ``fenv_t``, and its FZ bit (24; not in glibc's
#: ``_FPU_RESERVED`` mask, so ``fesetenv`` writes it).
_FPCR_OFFSET, _FPCR_FZ = 0, 1 << 24


def _libm():
    if not sys.platform.startswith("linux"):
        return None
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        get, put = lib.fegetenv, lib.fesetenv
    except (OSError, AttributeError):
        return None
    get.argtypes = put.argtypes = [ctypes.c_void_p]
    get.restype = put.restype = ctypes.c_int
    return get, put


_LIBM = _libm()
#: Whether this platform's environment can be read and set here.
AVAILABLE = _LIBM is not None
_MACHINE = platform.machine().lower()
#: (offset of the 32-bit control register in ``fenv_t``, the bits that flush) on this machine.
_FLUSH = {"x86_64": (_MXCSR_OFFSET, _FTZ_DAZ), "amd64": (_MXCSR_OFFSET, _FTZ_DAZ),
          "aarch64": (_FPCR_OFFSET, _FPCR_FZ), "arm64": (_FPCR_OFFSET, _FPCR_FZ)}.get(_MACHINE)
#: Whether :func:`flushing` flushes denormals here (x86-64 or aarch64, with glibc).
FLUSHES = AVAILABLE and _FLUSH is not None


def _get() -> ctypes.Array | None:
    if _LIBM is None:
        return None
    env = ctypes.create_string_buffer(_FENV_BYTES)
    return env if _LIBM[0](env) == 0 else None


def _put(env: ctypes.Array | None) -> None:
    if env is not None and _LIBM is not None:
        _LIBM[1](env)


def _flushed(env: ctypes.Array) -> ctypes.Array:
    """A copy of the environment ``env`` with this machine's flush bits set (x86-64: MXCSR's
    FTZ and DAZ; aarch64: FPCR's FZ)."""
    assert _FLUSH is not None
    offset, bits = _FLUSH
    flushed = ctypes.create_string_buffer(env.raw, _FENV_BYTES)
    word = int.from_bytes(flushed.raw[offset:offset + 4], sys.byteorder) | bits
    ctypes.memmove(ctypes.addressof(flushed) + offset, word.to_bytes(4, sys.byteorder), 4)
    return flushed


@contextmanager
def kept() -> Iterator[None]:
    """The calling thread's floating-point environment after the block is what it was before."""
    env = _get()
    try:
        yield
    finally:
        _put(env)


@contextmanager
def flushing(on: bool = True) -> Iterator[None]:
    """Denormals flushed to zero on the calling thread for the block (x86-64: FTZ/DAZ;
    aarch64: FPCR.FZ; ``on=False`` or elsewhere: nothing), then the environment it had."""
    env = _get() if on and FLUSHES else None
    if env is None:
        yield
        return
    _put(_flushed(env))
    try:
        yield
    finally:
        _put(env)
