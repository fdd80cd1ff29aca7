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

import json
import logging
import math
import statistics
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

from ..cache import openvino_dir
from ..contract import sha256_file
from ..errors import ModelError, ProviderError, one_line, quoted
from ..files import FileRefused, read_regular, write_atomic
from ..providers import CPU, OPENVINO_PRECISIONS, OpenVINOConfig, physical_cores
from .base import Backend, seeded_feeds
from .hostkey import host_key
from .hostkey import host_identity as _host_identity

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
#: What a record's figures may be of: ONNX Runtime, and OpenVINO at each precision.
CANDIDATE_NAMES = ("onnxruntime", "openvino", "openvino-bf16", "openvino-f16")
#: A record is a few KB (its host, figures and reason); a larger file is no record.
RECORD_MAX_BYTES = 64 * 1024
#: The longest reason a record may give (a one-line refusal, with room to spare).
REASON_MAX_CHARS = 2000


def host_identity(threads: int, precision: str, root: Path = Path("/"), reduced: bool = True) -> dict:
    """:func:`.hostkey.host_identity` with the installed OpenVINO's version, and whether the
    choice may take a reduced precision (``OpenVINOConfig.reduced``: a record made with it
    on is never reused by a caller who turned it off)."""
    from .openvino import openvino_version

    return {**_host_identity(threads, precision, root, openvino=openvino_version()), "openvino_reduced": reduced}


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
    if (not isinstance(figures, dict) or "onnxruntime" not in figures or len(figures) < 2
            or not all(n in CANDIDATE_NAMES for n in figures)):
        return f"has figures {quoted(figures)}, not one entry per engine"
    if rec.get("precision", "f32") not in (None, *OPENVINO_PRECISIONS):
        return f"has precision {quoted(rec.get('precision'))}, not one of {', '.join(OPENVINO_PRECISIONS)}"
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


def candidates(recorded, why: str, cfg: OpenVINOConfig, qdq: bool) -> tuple[list[str], str]:
    """The OpenVINO precisions ``device="auto"`` tries on a model, and what it says of the
    reduced ones: f32 always (the hint asked for where not f32); bf16 and f16 as well where
    the export recorded frames to judge them on (``recorded``), the device offers them and
    ``cfg.reduced`` allows it. An INT8 graph runs OpenVINO's integer kernels at f32's hint."""
    if cfg.precision != "f32":
        return [cfg.precision], "the precision asked for"
    if qdq:
        return ["f32"], "an INT8 graph: OpenVINO's integer kernels (judged on the recorded frames)" if recorded else why
    if not cfg.reduced:
        return ["f32"], "reduced precisions not tried (OpenVINOConfig.reduced=False)"
    if recorded is None:
        return ["f32"], f"staying at f32: {why}"
    offered = [p for p in OPENVINO_PRECISIONS if p != "f32" and offers(cfg.device_type, p)]
    return ["f32", *offered], (f"{'/'.join(offered)} judged on {recorded.describe()}" if offered
                               else f"the {cfg.device_type} device here offers no reduced precision")


def offers(device: str, precision: str) -> bool:
    """Whether OpenVINO's ``device`` here offers ``precision`` (its OPTIMIZATION_CAPABILITIES)."""
    from .openvino import _CAPABILITY, core

    try:
        return _CAPABILITY[precision] in [str(c) for c in core().get_property(device, "OPTIMIZATION_CAPABILITIES")]
    except Exception:  # OpenVINO's own exception types: no such device
        return False


def _name(precision: str) -> str:
    return "openvino" if precision == "f32" else f"openvino-{precision}"


def choose(model_path: Path, make_ort, *, threads: int | None, openvino: OpenVINOConfig,
           flush_denormals: bool) -> Backend:
    """ONNX Runtime's backend (``make_ort()``) or an OpenVINO backend of the same file at the
    precision the record (or a measurement) says is fastest here among those that pass
    their gates; the others are dropped. A record that chose OpenVINO loads OpenVINO alone
    (its verified compile: no ONNX Runtime session, no gate run again)."""
    from .. import recorded as recorded_frames
    from .openvino import OpenVINOBackend

    threads = threads or physical_cores()
    model_path = Path(model_path)
    sha = sha256_file(model_path)
    host = host_identity(threads, openvino.precision, reduced=openvino.reduced)
    path = record_path(sha, host, openvino)
    rec = _read(path, sha, host)
    if rec is not None and rec["chosen"] == "onnxruntime":
        return _chosen(make_ort(), rec, "record", path)
    if rec is not None:
        try:
            ov = OpenVINOBackend(model_path, "auto", threads=threads, flush_denormals=flush_denormals,
                                 openvino=replace(openvino, precision=rec.get("precision", "f32")))
        except (ProviderError, ModelError) as exc:
            log.warning("device auto: the recorded choice %s of %s no longer loads (%s); measuring again",
                        _name(rec.get("precision", "f32")), model_path.name, exc)
        else:
            return _chosen(ov, rec, "record", path)
    log.warning("device auto: measuring ONNX Runtime and OpenVINO on %s once for this host (compiles it for"
                " OpenVINO, checks OpenVINO's outputs, then times %d runs on each: seconds for a small graph, %s);"
                " the choice is recorded under %s for later loads",
                model_path.name, 1 + CHOICE_RUNS, MEASURE_TIME_EXAMPLE, path.parent)
    ort = make_ort()
    reference = ort if ort.providers[0] == CPU else None
    recorded, why = recorded_frames.load(model_path, ort.info)
    if recorded is None:  # said once, with the measurement: later loads reuse the record
        log.warning("device auto: %s; bf16 and f16 are not tried, %s stays at f32", why, model_path.name)
    precisions, reduced_note = candidates(recorded, why, openvino, getattr(ort, "qdq", False))
    tried: dict[str, Backend] = {}
    refused: dict[str, str] = {}
    for p in precisions:
        try:
            tried[_name(p)] = OpenVINOBackend(model_path, "auto", threads=threads, flush_denormals=flush_denormals,
                                              openvino=replace(openvino, precision=p), reference=reference,
                                              **({"recorded": recorded} if recorded is not None else {}))
        except (ProviderError, ModelError) as exc:
            refused[_name(p)] = one_line(str(exc))
            log.warning("device auto: %s refused for %s: %s", _name(p), model_path.name, exc)
    base = {"sha256": sha, "host": host, "reduced": reduced_note, "refused": refused,
            "recorded_frames": None if recorded is None else recorded.describe(), "created": _now()}
    if not tried:
        rec = {**base, "chosen": "onnxruntime", "precision": None, "figures": None,
               "reason": f"OpenVINO refused: {next(iter(refused.values()))}"}
        _write(path, rec)
        return _chosen(ort, rec, "measured", path)
    times = measure({"onnxruntime": ort, **tried})
    figures = {name: {"min_ms": min(t), "median_ms": statistics.median(t), "runs_ms": t} for name, t in times.items()}
    ort_ms = figures["onnxruntime"]["min_ms"]
    best = min(tried, key=lambda n: figures[n]["min_ms"])
    best_ms = figures[best]["min_ms"]
    runs = len(times["onnxruntime"])
    if best_ms < OPENVINO_MARGIN * ort_ms:
        chosen = best
        reason = f"{best} was faster: fastest run {best_ms:.1f} ms against {ort_ms:.1f} ms of {runs}"
        if tried[best].precision != "f32" or tried[best].parity.gate == "recorded":
            reason += f" ({tried[best].precision}: {tried[best].parity.figures()})"
    elif best_ms < ort_ms:
        chosen = "onnxruntime"
        reason = (f"onnxruntime kept: {best}'s fastest run {best_ms:.1f} ms is within {100 * (1 - OPENVINO_MARGIN):g} %"
                  f" of {ort_ms:.1f} ms")
    else:
        chosen = "onnxruntime"
        reason = f"onnxruntime was faster: fastest run {ort_ms:.1f} ms against {best_ms:.1f} ms of {runs}"
    winner = ort if chosen == "onnxruntime" else tried[chosen]
    for name, b in tried.items():
        if b is not winner:
            b.free()
    gates = {n: b.parity.to_dict() for n, b in tried.items()}
    rec = {**base, "chosen": winner.name, "candidate": chosen,
           "precision": None if chosen == "onnxruntime" else winner.precision, "figures": figures,
           "providers": {"onnxruntime": ort.providers, **{n: b.providers for n, b in tried.items()}},
           "openvino_parity": gates.get(_name(precisions[0])), "gates": gates,
           "openvino_precision": None if chosen == "onnxruntime" else winner.precision, "reason": reason}
    _write(path, rec)
    return _chosen(winner, rec, "measured", path)


def _chosen(backend: Backend, rec: dict, source: str, path: Path) -> Backend:
    backend.selection = {**rec, "source": source, "record": str(path)}
    log.info("device auto: %s for %s (%s, %s)", backend.name, backend.path.name, rec["reason"],
             "from the record" if source == "record" else "measured now")
    return backend


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
