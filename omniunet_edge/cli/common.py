"""What every command-line tool of the project shares: the ``--device`` and ``--calibration``
arguments, argument types (:func:`positive_int`, :func:`positive_float`), the output-path
check every writer runs before the slow work (:func:`check_output`), atomic writes
(:func:`write_atomic`), the untrained default model (:func:`default_model`), the logging
set-up (one format, on stderr) and how a tool stops on Ctrl-C or SIGTERM (:func:`entry`).
The CLIs of the exporter and the benchmarks use it too."""

from __future__ import annotations

import argparse
import importlib.util
import functools
import logging
import math
import os
import signal
import stat
import subprocess
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from .. import files
from ..cache import untrained_model_path, warn_if_large
from ..contract import DEFAULT_HEIGHT, DEFAULT_WIDTH
from ..errors import InputError, ModelError, one_line
from ..providers import DEVICE_CHOICES

log = logging.getLogger(__name__)

#: Image files the CLIs write (OpenCV encoders that are always present).
IMAGE_OUTPUTS = (".png", ".jpg", ".jpeg", ".bmp")


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, systemd stopping a unit), raised in the main thread like Ctrl-C's
    KeyboardInterrupt so that every ``finally`` and cleanup runs: a half-written bag, video
    or ``.partial`` export is removed, as for any other failure."""


def entry(prog: str, kept: str = "") -> Callable[[Callable[..., int]], Callable[..., int]]:
    """Wrap a CLI's ``main(argv) -> int``: SIGINT raises KeyboardInterrupt and SIGTERM
    :class:`Terminated` while it runs, and an interruption ends in one line on stderr, exit
    130 (Ctrl-C) or 143 (SIGTERM), after the cleanup, instead of a traceback.

    The interruption path is immune to a second signal: from the first one on, SIGINT and
    SIGTERM are ignored while the cleanup runs (the summary written, unfinished outputs
    removed), so a second Ctrl-C 20 ms later cannot cut it short or print a traceback. The
    handler defers to :func:`omniunet_edge.files.signals_deferred` blocks (a map and the
    summary record naming it, any atomic write), so a signal never lands inside one. Run as
    the process's entry point (``argv`` None: the console script, ``python -m``), SIGINT and
    SIGTERM are then ignored (``SIG_IGN``, which the interpreter's shutdown keeps) until the
    process exits, its status decided; called with ``argv`` (in-process, tests), the
    previous handlers are restored after. A SIGINT ignored
    when the run starts (``nohup``, a background job) stays ignored. ``omniunet-serve`` has
    its own drain and does not use this. ``kept``: what an interrupted run of this CLI keeps,
    said in its line (``omniunet-segment``: a folder replay's maps)."""

    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            import threading

            stopping = [False]

            def interrupt(signum, _frame) -> None:
                if stopping[0]:
                    return  # a second signal, during the first one's cleanup or after the run
                stopping[0] = True
                raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

            previous = {}
            try:
                if threading.current_thread() is threading.main_thread():
                    handler = files.deferring(interrupt)
                    for sig in files.DEFERRED_SIGNALS:
                        if sig == signal.SIGTERM or signal.getsignal(sig) is not signal.SIG_IGN:
                            previous[sig] = signal.signal(sig, handler)
                return main(argv)
            except KeyboardInterrupt as exc:
                stopping[0] = True
                term = isinstance(exc, Terminated)
                print(f"{prog}: {'terminated (SIGTERM)' if term else 'interrupted'}; unfinished outputs removed"
                      + (f" ({kept})" if kept else ""), file=sys.stderr)
                return 128 + (signal.SIGTERM if term else signal.SIGINT)
            finally:
                stopping[0] = True
                for sig, old in previous.items():
                    # As the entry point: ignored to the end; shutdown would reset a Python
                    # handler to SIG_DFL, and a late second Ctrl-C would kill it (status -2).
                    signal.signal(sig, old if argv is not None else signal.SIG_IGN)

        return run

    return wrap


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (``--limit 0`` is an error, not "no images")."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite positive number, got {text!r}")
    return value


def check_output(path: Path, extensions: Iterable[str], what: str) -> Path:
    """Refuse an output path that cannot be written, before any slow work: an extension not
    in ``extensions``, a folder that does not exist or is not writable, or a path that exists
    as something other than a regular file (a folder, a FIFO, a device).

    Raises:
        InputError: one line naming ``what`` (e.g. "--json") and the reason.
    """
    exts = tuple(extensions)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in exts:
        raise InputError(f"{what} {path}: unknown extension {suffix or '(none)'}; use {', '.join(exts)}")
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{what} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{what} {path}: folder {folder} is not writable")
    try:
        st = path.stat()
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise InputError(f"{what} {path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{what} {path} is a folder")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} {path} exists and is not a regular file")
    return path


def check_distinct(outputs: dict[str, Path | None]) -> None:
    """Refuse two outputs that name the same file (``-o m.png --figure m.png``)."""
    seen: dict[str, str] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        key = os.path.realpath(path)
        if key in seen:
            raise InputError(f"{seen[key]} and {what} both write {path}")
        seen[key] = what


def check_not_into(outputs: dict[str, Path | None], inputs: dict[str, Path | None]) -> None:
    """Refuse an output that resolves onto an input file or into an input folder (``-o
    rgb.png --rgb rgb.png``, ``--confusion set/masks/0_mask.png --data set``), before anything
    is read. Links are followed as far as they exist.

    Raises:
        InputError: one line naming both.
    """
    for flag, out in outputs.items():
        for name, path in inputs.items():
            if out is not None and path is not None and files.within(out, path):
                raise InputError(f"{flag} {out} is inside the input {name} {path}: the run would overwrite what it"
                                 " reads; choose a path outside it")


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Write ``data`` atomically (:func:`omniunet_edge.files.write_atomic`).

    Raises:
        InputError: the write failed (one line).
    """
    try:
        return files.write_atomic(path, data)
    except files.FileRefused as exc:
        raise InputError(one_line(f"{path} {exc.reason}")) from None


def default_model(height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH) -> Path:
    """The cached untrained export of the published architecture (the model a CLI runs with
    no ``--model``), made on first use by the ``omniunet-export --untrained`` command.

    The command runs in a child process of this interpreter: the runtime imports nothing of
    the exporter (imports run one way, ``omniunet_export`` -> ``omniunet_edge``), and only the
    export extra, which the child imports, needs torch. Its log lines and its one-line refusal
    go to this process's stderr.

    Raises:
        ModelError: not cached and the export extra (torch) is not installed, or the export failed.
    """
    path = untrained_model_path(height, width)
    if path.is_file():
        return path
    hint = "making one needs the export extra: pip install '.[export]' in the omniunet-edge checkout"
    if importlib.util.find_spec("torch") is None or importlib.util.find_spec("omniunet_export") is None:
        raise ModelError(f"no --model given and no cached untrained model at {path}; {hint}")
    log.warning("no --model: exporting the UNTRAINED published architecture to %s (once; about two minutes on"
                " 2 cores, with its verification)", path)
    warn_if_large()
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_partials(path)  # an earlier export that was killed
    cmd = [sys.executable, "-m", "omniunet_export.cli", "--untrained",
           "--height", str(height), "--width", str(width), "-o", str(path)]
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    try:
        code = child.wait()
    except BaseException:
        # Interrupted (Ctrl-C, SIGTERM): the child is asked to stop, so that it removes its
        # .partial file itself; whatever it left is removed here.
        child.terminate()
        try:
            child.wait(timeout=30)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        _remove_partials(path, child.pid)
        raise
    if code != 0 or not path.is_file():
        raise ModelError(f"no --model given and making the untrained model at {path} failed"
                         f" (omniunet-export --untrained exited {code}; its line above says why)")
    return path


def _remove_partials(path: Path, pid: int | None = None) -> None:
    """Remove the exporter's ``.NAME.PID.partial`` files beside ``path``: process ``pid``'s,
    or (no ``pid``) those of processes that no longer run. Another process exporting the
    same model at the same moment keeps its file."""
    for f in path.parent.glob(f".{path.name}.*.partial"):
        owner = f.name[len(path.name) + 2: -len(".partial")]
        if not owner.isdigit():
            continue
        if pid is not None:
            stale = int(owner) == pid
        else:
            try:
                os.kill(int(owner), 0)
                stale = False
            except ProcessLookupError:
                stale = True
            except OSError:  # it runs, under another user
                stale = False
        if stale:
            f.unlink(missing_ok=True)


#: The loggers of the three packages.
LOGGERS = ("omniunet_edge", "omniunet_export", "omniunet_bench")


def add_device(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """``--device`` and ``--backend`` (the choices of :data:`backends.BACKENDS`)."""
    from ..backends import BACKEND_CHOICES, BACKENDS

    p.add_argument("--device", default=default, choices=DEVICE_CHOICES,
                   help="execution provider: auto = TensorRT, then CUDA, else the faster CPU engine (measured where"
                        " OpenVINO is installed), then the OpenVINO provider, then CPU (default %(default)s)")
    p.add_argument("--backend", default="auto", choices=BACKEND_CHOICES,
                   help="engine: " + "; ".join(f"{n} = {k.title} ({k.install})" for n, k in BACKENDS.items())
                        + "; auto = by --device (default %(default)s)")


def add_calibration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="camera rig calibration JSON (default: the MaRTA rig where the model has its size)")


def setup_logging(level: int = logging.INFO) -> None:
    """``LEVEL: message`` on stderr for the project's loggers, at ``level``; other
    libraries' at WARNING. A CLI is a process entry point, so this configures the root
    logger: one handler (it follows ``sys.stderr`` as it is at each record), and a plain
    stderr handler a library installed at import (onnxruntime's quantiser calls
    ``logging.basicConfig``) is taken out, so no line prints twice. Safe to call again."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if type(h) is logging.StreamHandler and h.stream in (sys.stderr, sys.__stderr__):
            root.removeHandler(h)
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
        root.addHandler(handler)
    root.setLevel(logging.WARNING)
    for name in LOGGERS:
        logging.getLogger(name).setLevel(level)


class _StderrHandler(logging.StreamHandler):
    """A stream handler on ``sys.stderr`` as it is at each record, not as it was when the
    handler was made."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass
