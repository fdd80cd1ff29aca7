"""``omniunet-serve``: keep one Segmenter warm behind a Unix socket (see :mod:`omniunet_edge.serve`).
``--prebuild`` only loads the model and runs it, so a TensorRT engine is built (and dumped as
an EP-context model, :mod:`omniunet_edge.engines`) into
the cache ($OMNIUNET_CACHE) before the rover needs its first frame.

Exit status: 0 after a clean stop (SIGTERM or SIGINT: requests in flight are answered
first); 1 when the service cannot start (another instance owns the socket, a missing
socket directory, a model that does not load; one line on stderr), or when a request was
still inside the Segmenter after ``--drain-timeout`` (logged; the process then ends with
``os._exit`` rather than tear down ONNX Runtime under a running thread)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from ..errors import OmniUnetError
from .common import add_calibration, add_device, setup_logging

log = logging.getLogger("omniunet_edge.serve")
_MiB = 2**20


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be positive, not {text}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    from ..serve.server import Limits

    d = Limits()
    p = argparse.ArgumentParser(prog="omniunet-serve", description="Keep one Segmenter warm behind a Unix socket, for systemd (Type=notify, watchdog);"
                                " --prebuild builds the TensorRT engine and exits.")
    p.add_argument("--model", type=Path, required=True, help="exported .onnx")
    p.add_argument("--socket", type=Path, default=Path("/run/omniunet/omniunet.sock"),
                   help="Unix socket (its lock is SOCKET.lock); default %(default)s")
    add_device(p)
    add_calibration(p)
    p.add_argument("--deadline-ms", type=float, help="default per-frame deadline")
    p.add_argument("--prebuild", action="store_true", help="build/load the engine, run once, exit")
    g = p.add_argument_group("limits")
    g.add_argument("--workers", type=_positive(int), default=d.workers, help="worker threads (default %(default)s)")
    g.add_argument("--max-connections", type=_positive(int), default=d.max_connections,
                   help="open connections at most (default %(default)s)")
    g.add_argument("--backlog", type=_positive(int), default=d.backlog, help="listen backlog (default %(default)s)")
    g.add_argument("--max-request-mb", type=_positive(float), default=d.max_request / _MiB,
                   help="MiB a request may have on the wire (default %(default)g)")
    g.add_argument("--max-decoded-mb", type=_positive(float), default=d.max_decoded / _MiB,
                   help="MiB of arrays a request may declare (default %(default)g)")
    g.add_argument("--budget-mb", type=_positive(float), default=d.budget / _MiB,
                   help="MiB held for requests in flight, all connections together (default %(default)g)")
    g.add_argument("--read-timeout", type=_positive(float), default=d.read_timeout,
                   help="seconds a request may take once its first byte arrived (default %(default)g)")
    g.add_argument("--idle-timeout", type=_positive(float), default=d.idle_timeout,
                   help="seconds a connection may stay idle (default %(default)g)")
    g.add_argument("--busy-wait", type=_positive(float), default=d.busy_wait,
                   help="seconds a request waits for room before a busy reply (default %(default)g)")
    g.add_argument("--drain-timeout", type=_positive(float), default=10.0,
                   help="seconds requests in flight get to finish after SIGTERM/SIGINT (default %(default)g)")
    g.add_argument("--watchdog-window", type=_positive(float),
                   help="seconds within which an inference must have completed for WATCHDOG=1"
                        " (default half of systemd's WatchdogSec)")
    return p


def _limits(p: argparse.ArgumentParser, args: argparse.Namespace):
    from ..serve.server import Limits

    try:
        return Limits(workers=args.workers, max_connections=args.max_connections, backlog=args.backlog,
                      max_request=int(args.max_request_mb * _MiB), max_decoded=int(args.max_decoded_mb * _MiB),
                      budget=int(args.budget_mb * _MiB), read_timeout=args.read_timeout,
                      idle_timeout=args.idle_timeout, busy_wait=args.busy_wait)
    except ValueError as exc:
        p.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(logging.INFO)
    if args.prebuild:
        return _prebuild(args)
    limits = _limits(p, args)
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda signum, _frame: _on_signal(signum, stop))
    try:
        return _serve(args, limits, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _on_signal(signum: int, stop: threading.Event) -> None:
    if not stop.is_set():
        log.info("%s: stopping", signal.Signals(signum).name)
    stop.set()


def _prebuild(args: argparse.Namespace) -> int:
    """Build the engine, dumped as an EP-context model where TensorRT runs (see
    :mod:`omniunet_edge.engines`), so the service boots warm; then run twice."""
    from ..calibration import Calibration
    from ..providers import TensorRTConfig
    from ..segmenter import Segmenter
    from ..session import OWN_PROCESS_FLUSH_DENORMALS

    try:
        cal = Calibration.load(args.calibration) if args.calibration else None
        seg = Segmenter(args.model, device=args.device, backend=args.backend, calibration=cal,
                        deadline_ms=args.deadline_ms, tensorrt=TensorRTConfig(dump_ep_context=True),
                        flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        first = seg.warmup()
        again = seg.warmup()
    except (OmniUnetError, OSError) as exc:
        print(f"omniunet-serve: {exc}", file=sys.stderr)
        return 1
    print(f"omniunet-serve: {args.model.name} ready on {seg.providers[0]}: first run {first:.0f} ms,"
          f" second {again:.0f} ms")
    return 0


def _serve(args: argparse.Namespace, limits, stop: threading.Event) -> int:
    from ..calibration import Calibration
    from ..segmenter import Segmenter
    from ..session import OWN_PROCESS_FLUSH_DENORMALS
    from ..serve.server import DrainTimeout, SocketClaim, serve

    claim = None
    try:
        claim = SocketClaim(args.socket)  # before the model loads: a second instance is refused at once
        cal = Calibration.load(args.calibration) if args.calibration else None
        seg = Segmenter(args.model, device=args.device, backend=args.backend, calibration=cal,
                        deadline_ms=args.deadline_ms, flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        if stop.is_set():
            return 0
        serve(seg, args.socket, stop, limits=limits, drain_timeout=args.drain_timeout, claim=claim,
              watchdog_window=args.watchdog_window)
    except DrainTimeout as exc:
        # A worker is still inside ONNX Runtime: tearing the interpreter down under it aborts.
        log.error("%s; exiting now without waiting for it", exc)
        sys.stderr.flush()
        os._exit(1)
    except (OmniUnetError, OSError) as exc:
        print(f"omniunet-serve: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    finally:
        if claim is not None:
            claim.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
