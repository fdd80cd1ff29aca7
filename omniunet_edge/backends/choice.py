"""``device="auto"`` picks the backend by measurement on the host.

Where OpenVINO is installed and ONNX Runtime would run the model on its CPU (or OpenVINO)
provider, the OpenVINO backend is compiled and checked against ONNX Runtime's CPU provider
(:func:`.parity.parity`); if it passes, both run the same seeded frame, one warm-up run and
then :data:`CHOICE_RUNS` timed runs each, interleaved; OpenVINO wins only where its fastest run
is below :data:`OPENVINO_MARGIN` of ONNX Runtime's (the fastest run is what other work on the
host disturbs least; the margin keeps the reference engine on a near tie, which three runs of
a 5 ms model on a busy machine flipped either way from one measurement to the next). The choice
and its figures are logged, kept on the chosen backend (``Backend.selection``, which
``omniunet-check`` writes to its JSON) and recorded in the cache
(:func:`record_path`: beside OpenVINO's compiled models, named by the model's sha256 and a
key of the host), so a later load on the same host re-uses it without measuring. A record
is keyed by everything the figures depend on (CPU model and its AVX-512/AMX flags, threads,
ONNX Runtime's and OpenVINO's versions, the precision); anything else is a new measurement.
A record is read as every untrusted file is (:func:`..files.read_regular`: a regular file of at
most :data:`RECORD_MAX_BYTES`, never blocking on a FIFO) and its fields checked; one that
fails is ignored with a warning naming it and measured again, the new record replacing it. A
measurement (the slow first load of a model on a host) is announced at WARNING before it starts.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import platform
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path

from ..cache import openvino_dir
from ..contract import sha256_file
from ..errors import ModelError, ProviderError, one_line, quoted
from ..files import FileRefused, read_regular, write_atomic
from ..providers import CPU, OpenVINOConfig, physical_cores
from .base import Backend, seeded_feeds

log = logging.getLogger(__name__)

#: Timed runs per backend after one warm-up run each (their fastest is compared).
CHOICE_RUNS = 5
#: OpenVINO is chosen only where its fastest run takes less than this fraction of ONNX Runtime's.
OPENVINO_MARGIN = 0.95
#: How long a first measurement takes, for the warning that says one is starting.
MEASURE_TIME_EXAMPLE = ("about a minute and a half for the published network at 720x900 on 2 idle cores,"
                        " several minutes on a busy host")
#: The engines a record may have chosen.
BACKEND_NAMES = ("onnxruntime", "openvino")
#: A record is a few KB (its host, figures and reason); a larger file is no record.
RECORD_MAX_BYTES = 64 * 1024
#: The longest reason a record may give (a one-line refusal, with room to spare).
REASON_MAX_CHARS = 2000
#: CPU flags the engines' kernels depend on (/proc/cpuinfo names).
HOST_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def host_identity(threads: int, precision: str, root: Path = Path("/")) -> dict:
    """What a measured choice depends on, beside the model: CPU, flags, threads, versions."""
    import onnxruntime as ort

    from .openvino import openvino_version

    try:
        cpuinfo = (root / "proc/cpuinfo").read_text(errors="replace")
    except OSError:
        cpuinfo = ""
    lines = cpuinfo.splitlines()
    names = [ln.split(":", 1)[1].strip() for ln in lines if ln.lower().startswith("model name")]
    flags = next((set(ln.split(":", 1)[1].split()) for ln in lines if ln.startswith("flags")), set())
    return {"cpu": names[0] if names else platform.processor() or platform.machine(),
            "machine": platform.machine(), "flags": [f for f in HOST_FLAGS if f in flags],
            "threads": threads, "onnxruntime": ort.__version__, "openvino": openvino_version(),
            "openvino_precision": precision}


def host_key(host: dict) -> str:
    return hashlib.sha256(json.dumps(host, sort_keys=True).encode()).hexdigest()[:12]


def record_path(model_sha256: str, host: dict, cfg: OpenVINOConfig) -> Path:
    """Where the choice for this model on this host is recorded."""
    return (cfg.cache_dir or openvino_dir()) / "choices" / f"{model_sha256[:16]}-{host_key(host)}.json"


def measure(backends: dict[str, Backend], runs: int = CHOICE_RUNS) -> dict[str, list[float]]:
    """ms of ``runs`` timed runs of each backend on the same seeded frame, interleaved,
    after one warm-up run each (the seam the tests replace: no timed unit tests)."""
    first = next(iter(backends.values()))
    image, modalities = seeded_feeds(first.size, seed=1)
    for b in backends.values():
        b.run(image, modalities)
    times: dict[str, list[float]] = {name: [] for name in backends}
    for _ in range(runs):
        for name, b in backends.items():
            t0 = time.perf_counter()
            b.run(image, modalities)
            times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def _read(path: Path, sha: str, host: dict) -> dict | None:
    """The record at ``path`` for this model and host, or None: none there (the first load),
    or one that cannot be used, which is ignored with a warning naming it (and measured
    again, the new record replacing it). Read as every untrusted file is (:mod:`..files`: a
    regular file of at most :data:`RECORD_MAX_BYTES`, never blocking on a FIFO)."""
    try:
        rec = json.loads(read_regular(path, RECORD_MAX_BYTES))
    except FileRefused as exc:
        if exc.reason == "does not exist":
            return None
        why = exc.reason
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        why = one_line(f"is not JSON ({type(exc).__name__}: {exc})")
    else:
        why = _record_problem(rec, sha, host)
        if why is None:
            return rec
    log.warning("device auto: ignoring the choice record %s: it %s; measuring again", path, why)
    return None


def _record_problem(rec: object, sha: str, host: dict) -> str | None:
    """Why ``rec`` is no record of this model on this host (a phrase after "it"), or None."""
    if not isinstance(rec, dict):
        return f"holds {type(rec).__name__}, not an object"
    if rec.get("sha256") != sha:
        return f"is not this model's (sha256 {quoted(rec.get('sha256'))})"
    if rec.get("host") != host:
        return "was measured on another host or versions"
    if rec.get("chosen") not in BACKEND_NAMES:
        return f"has chosen {quoted(rec.get('chosen'))}, not one of {', '.join(BACKEND_NAMES)}"
    reason = rec.get("reason")
    if "reason" not in rec:
        return "lacks its reason"
    if not isinstance(reason, str) or not reason or len(reason) > REASON_MAX_CHARS or "\n" in reason:
        return f"has reason {quoted(reason)}, not one line of text"
    if not isinstance(rec.get("created"), str):
        return f"has created {quoted(rec.get('created'))}, not a time"
    figures = rec.get("figures")
    if figures is None:
        return None if rec["chosen"] == "onnxruntime" else "has no figures for its choice of openvino"
    if not isinstance(figures, dict) or sorted(figures) != sorted(BACKEND_NAMES):
        return f"has figures {quoted(figures)}, not one entry per engine"
    for name, f in figures.items():
        runs = f.get("runs_ms") if isinstance(f, dict) else None
        if (not isinstance(runs, list) or not runs
                or not all(_is_ms(v) for v in [*runs, f.get("min_ms"), f.get("median_ms")])):
            return f"has figures for {name} {quoted(f)}, not times in ms"
    return None


def _is_ms(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


def _write(path: Path, rec: dict) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(rec, indent=2) + "\n")  # replaces a link or FIFO there, never writes through it
    except (OSError, FileRefused) as exc:  # a read-only cache costs a measurement next time, nothing else
        log.warning("cannot record the backend choice in %s: %s", path, getattr(exc, "reason", exc))


def choose(ort: Backend, *, threads: int | None, openvino: OpenVINOConfig, flush_denormals: bool) -> Backend:
    """ONNX Runtime's backend ``ort`` or an OpenVINO backend of the same file, whichever
    the record (or a measurement) says is faster here; the other is dropped."""
    from .openvino import OpenVINOBackend

    threads = threads or physical_cores()
    sha = sha256_file(ort.path)
    host = host_identity(threads, openvino.precision)
    path = record_path(sha, host, openvino)
    rec = _read(path, sha, host)
    reference = ort if ort.providers[0] == CPU else None
    if rec is not None and rec["chosen"] == "onnxruntime":
        return _chosen(ort, rec, "record", path)
    if rec is None:
        log.warning("device auto: measuring ONNX Runtime and OpenVINO on %s once for this host (compiles it for"
                    " OpenVINO, checks OpenVINO's outputs against ONNX Runtime's, then times %d runs on each:"
                    " seconds for a small graph, %s); the choice is recorded under %s for later loads",
                    ort.path.name, 1 + CHOICE_RUNS, MEASURE_TIME_EXAMPLE, path.parent)
    try:
        ov = OpenVINOBackend(ort.path, "auto", threads=threads, openvino=openvino,
                             flush_denormals=flush_denormals, reference=reference)
    except (ProviderError, ModelError) as exc:
        log.warning("device auto: keeping ONNX Runtime for %s: %s", ort.path.name, exc)
        rec = {"sha256": sha, "host": host, "chosen": "onnxruntime", "figures": None,
               "reason": f"OpenVINO refused: {exc}", "created": _now()}
        _write(path, rec)
        return _chosen(ort, rec, "measured", path)
    if rec is not None:
        return _chosen(ov, rec, "record", path)
    times = measure({"onnxruntime": ort, "openvino": ov})
    figures = {name: {"min_ms": min(t), "median_ms": statistics.median(t), "runs_ms": t} for name, t in times.items()}
    ov_ms, ort_ms = figures["openvino"]["min_ms"], figures["onnxruntime"]["min_ms"]
    chosen = "openvino" if ov_ms < OPENVINO_MARGIN * ort_ms else "onnxruntime"
    if chosen == "openvino":
        reason = f"openvino was faster: fastest run {ov_ms:.1f} ms against {ort_ms:.1f} ms of {len(times['openvino'])}"
    elif ov_ms < ort_ms:
        reason = (f"onnxruntime kept: openvino's fastest run {ov_ms:.1f} ms is within {100 * (1 - OPENVINO_MARGIN):g} %"
                  f" of {ort_ms:.1f} ms")
    else:
        reason = f"onnxruntime was faster: fastest run {ort_ms:.1f} ms against {ov_ms:.1f} ms of {len(times['openvino'])}"
    rec = {"sha256": sha, "host": host, "chosen": chosen, "figures": figures,
           "providers": {"onnxruntime": ort.providers, "openvino": ov.providers},
           "openvino_parity": ov.parity.to_dict(), "openvino_precision": ov.precision,
           "reason": reason,
           "created": _now()}
    _write(path, rec)
    return _chosen(ov if chosen == "openvino" else ort, rec, "measured", path)


def _chosen(backend: Backend, rec: dict, source: str, path: Path) -> Backend:
    backend.selection = {**rec, "source": source, "record": str(path)}
    log.info("device auto: %s for %s (%s, %s)", backend.name, backend.path.name, rec["reason"],
             "from the record" if source == "record" else "measured now")
    return backend


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
