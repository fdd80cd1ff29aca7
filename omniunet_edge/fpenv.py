"""The calling thread's floating-point environment, kept as it was across a call that changes it.

ONNX Runtime's ``session.set_denormal_as_zero`` (``flush_denormals``) sets flush-to-zero and
denormals-are-zero (x86 MXCSR bits FTZ and DAZ) on its own threads and, for the first such
session of a process, on the thread that creates it (measured with onnxruntime 1.32: after
that load, the creating thread read 1e-320 as 0, and a rig file's 1e308 translation passed
``Calibration``'s checks). The ONNX Runtime backend therefore creates its session inside
:func:`kept`, which puts the caller's environment back, and runs it inside :func:`flushing`,
which turns FTZ/DAZ on for the length of the call only (the calling thread computes its share
of the graph too), so the flag speeds up inference without changing the embedding process.

Linux with glibc (``fegetenv``/``fesetenv`` from libm); :func:`flushing` sets the bits on
x86-64 only (the layout of glibc's ``fenv_t`` there: the 28-byte x87 environment, then the
32-bit MXCSR). Elsewhere both are no-ops, and :data:`AVAILABLE` says so.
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
_X86_64 = platform.machine().lower() in ("x86_64", "amd64")


def _get() -> ctypes.Array | None:
    if _LIBM is None:
        return None
    env = ctypes.create_string_buffer(_FENV_BYTES)
    return env if _LIBM[0](env) == 0 else None


def _put(env: ctypes.Array | None) -> None:
    if env is not None and _LIBM is not None:
        _LIBM[1](env)


def _with_ftz_daz(env: ctypes.Array) -> ctypes.Array:
    """A copy of the x86-64 environment ``env`` with MXCSR's FTZ and DAZ bits set."""
    flushed = ctypes.create_string_buffer(env.raw, _FENV_BYTES)
    mxcsr = int.from_bytes(flushed.raw[_MXCSR_OFFSET:_MXCSR_OFFSET + 4], "little") | _FTZ_DAZ
    ctypes.memmove(ctypes.addressof(flushed) + _MXCSR_OFFSET, mxcsr.to_bytes(4, "little"), 4)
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
    """FTZ/DAZ on the calling thread for the block (x86-64; ``on=False`` or elsewhere: nothing),
    then the environment it had."""
    env = _get() if on and _X86_64 else None
    if env is None:
        yield
        return
    _put(_with_ftz_daz(env))
    try:
        yield
    finally:
        _put(env)
