"""Typed benchmark records: the JSON record of one ``omniunet-bench`` run (schema
``omniunet-bench/1``, table in ``benchmarks/README.md``) as frozen dataclasses.

One class per JSON object, one field per key, fields in the JSON's key order::

    BenchRecord
      schema                 SCHEMA (a class constant, checked on reading)
      created, command       UTC time (ISO text), the command line
      versions               {package: version or None}
      host                   host.Host
      on_profile_hardware    bool
      profile                ProfileRecord    the device profile and its mode's peaks
      model                  ModelRecord
      providers              ONNX Runtime providers of the session
      node_assignment        {provider: nodes}
      protocol               Protocol
      setup                  Setup
      ours                   Summary          timing statistics (``stats.summarize``)
      baseline               Baseline | None  kind, device and a Summary (flat in the JSON)
      control                Summary | None
      pipeline               Pipeline | None  total Summary and a Summary per stage
      ratios                 Ratios           {Ratio: value} of what was measured
      memory                 Memory           ours, and BaselineMemory | None
      projection             Roofline | ProjectionUnavailable | None

``Ratio`` names every ratio once: its JSON key and its line in the table.

``to_dict()`` gives the JSON object exactly (same keys, nesting, order and value types),
``to_json()`` the text as written to a file, and ``from_dict()``/``from_json()`` read it back:
``BenchRecord.from_json(text).to_json() == text`` for every record under
``benchmarks/results/``. Values are kept as they come (no conversion), so a round trip keeps
ints as ints and floats as floats; lists are held as tuples and written back as lists.
``from_dict`` refuses an unknown or missing key and another schema.

Long because it is the schema: one small class per JSON object, in the record's key order,
read whole beside the schema table of ``benchmarks/README.md``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any, ClassVar

from .host import Host
from .stats import summarize

SCHEMA = "omniunet-bench/1"


def _plain(obj: Any) -> dict[str, Any]:
    """The fields of a flat dataclass as a dict, in field order; tuples become lists, dicts copies."""
    out: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else dict(v) if isinstance(v, dict) else v
    return out


def _tuples(d: Mapping[str, Any]) -> dict[str, Any]:
    """``d`` with its lists as tuples (the fields of the frozen records)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


@dataclass(frozen=True)
class ProfileRecord:
    """The device profile measured against: the paper's figure and the mode's peaks."""

    name: str
    title: str
    mode: str
    paper_ms: float | None
    paper_note: str
    fp32_tflops: float | None
    peak_tflops: float | None  # of the matrix units at the model's precision
    memory_gbs: float | None
    sources: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProfileRecord:
        return cls(**_tuples(d))


@dataclass(frozen=True)
class ModelRecord:
    path: str
    sha256: str
    precision: str
    height: int
    width: int
    untrained: bool
    modalities: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelRecord:
        return cls(**_tuples(d))


@dataclass(frozen=True)
class Protocol:
    iterations: int
    warmup_excluded: int
    interleaved: tuple[str, ...]  # the sides, in the order they ran each round
    settle_s: float
    synchronised: bool = True
    worker_processes: bool = True

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Protocol:
        return cls(**_tuples(d))


@dataclass(frozen=True)
class Setup:
    ours_worker_start_s: float
    ours_session_s: float
    ours_first_run_ms: float  # includes a TensorRT engine build where TensorRT runs

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Setup:
        return cls(**d)


@dataclass(frozen=True)
class Summary:
    """Statistics of one timing series (:func:`stats.summarize`)."""

    #: The timing columns of the table, in its order.
    COLUMNS: ClassVar[tuple[str, ...]] = ("mean_ms", "p50_ms", "p90_ms", "p99_ms", "min_ms", "max_ms", "std_ms", "fps")

    n: int
    mean_ms: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    min_ms: float
    max_ms: float
    std_ms: float
    fps: float

    @classmethod
    def of(cls, ms: Sequence[float]) -> Summary:
        """The statistics of a timing series (ms)."""
        return cls(**summarize(ms))

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Summary:
        return cls(**d)


@dataclass(frozen=True)
class Baseline:
    """The torch eager worker: written as one flat object, ``kind`` and ``device`` first."""

    kind: str
    device: str
    stats: Summary

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "device": self.device, **self.stats.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Baseline:
        rest = {k: v for k, v in d.items() if k not in ("kind", "device")}
        return cls(kind=d["kind"], device=d["device"], stats=Summary.from_dict(rest))


@dataclass(frozen=True)
class Pipeline:
    """The whole ``Segmenter`` on raw frames: its total and each stage (in the order timed)."""

    total: Summary
    stages: dict[str, Summary]

    def to_dict(self) -> dict[str, Any]:
        return {"total": self.total.to_dict(), "stages": {k: v.to_dict() for k, v in self.stages.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Pipeline:
        if set(d) != {"total", "stages"}:
            raise ValueError(f"pipeline keys {sorted(d)}, expected ['stages', 'total']")
        return cls(total=Summary.from_dict(d["total"]),
                   stages={k: Summary.from_dict(v) for k, v in d["stages"].items()})


class Ratio(Enum):
    """Every ratio a record may hold, defined here only: its JSON key and its line in the
    table. The table lists them in this order; the JSON in the order they were measured."""

    OURS_OVER_BASELINE = ("ours_over_baseline_median_pair", "ours / baseline (median of per-pair ratios)")
    CONTROL_OVER_BASELINE = ("control_over_baseline_median_pair", "control / baseline (fairness check, ideal 1.0)")
    PIPELINE_OVER_BARE = ("pipeline_over_bare_median_pair", "pipeline / bare session (median of per-pair ratios)")
    OURS_MEAN_OVER_PAPER = ("ours_mean_over_paper", "ours mean / paper")
    BASELINE_MEAN_OVER_PAPER = ("baseline_mean_over_paper", "baseline mean / paper")

    def __init__(self, key: str, text: str) -> None:
        self.key = key
        self.text = text

    @classmethod
    def from_key(cls, key: str) -> Ratio:
        for r in cls:
            if r.key == key:
                return r
        raise ValueError(f"unknown ratio {key!r}; known: {[r.key for r in cls]}")


@dataclass(frozen=True)
class Ratios:
    """The ratios measured, in the order measured (the JSON keeps that order)."""

    values: dict[Ratio, float] = field(default_factory=dict)

    def __contains__(self, ratio: object) -> bool:
        return ratio in self.values

    def __getitem__(self, ratio: Ratio) -> float:
        return self.values[ratio]

    def __iter__(self) -> Iterator[Ratio]:
        return iter(self.values)

    def __len__(self) -> int:
        return len(self.values)

    def get(self, ratio: Ratio) -> float | None:
        return self.values.get(ratio)

    def to_dict(self) -> dict[str, float]:
        return {r.key: v for r, v in self.values.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, float]) -> Ratios:
        return cls({Ratio.from_key(k): v for k, v in d.items()})


@dataclass(frozen=True)
class BaselineMemory:
    peak_rss_mb: float
    gpu_peak_mb: float | None  # None where the baseline ran on the CPU


@dataclass(frozen=True)
class Memory:
    """Peak RSS (VmHWM) per worker; the baseline's keys only where a baseline ran."""

    ours_peak_rss_mb: float
    baseline: BaselineMemory | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"ours_peak_rss_mb": self.ours_peak_rss_mb}
        if self.baseline is not None:
            d["baseline_peak_rss_mb"] = self.baseline.peak_rss_mb
            d["baseline_gpu_peak_mb"] = self.baseline.gpu_peak_mb
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Memory:
        extra = set(d) - {"ours_peak_rss_mb", "baseline_peak_rss_mb", "baseline_gpu_peak_mb"}
        if extra:
            raise ValueError(f"unknown memory keys {sorted(extra)}")
        base = (BaselineMemory(d["baseline_peak_rss_mb"], d["baseline_gpu_peak_mb"])
                if "baseline_peak_rss_mb" in d else None)
        return cls(ours_peak_rss_mb=d["ours_peak_rss_mb"], baseline=base)


#: ``Roofline.kind``: what the figure is. At a profile's published peaks, a lower bound on
#: that hardware...
ROOFLINE_KIND = "projection (roofline lower bound), not a measurement"
#: ... at peaks measured on the host as it ran (the cpu profile), a projection only: the peak
#: measured (numpy's matmul, on a machine that may be busy) can be below what the engine timed
#: reaches, and one such figure was 7470.7 ms against a measured 4892.5 ms.
ROOFLINE_MEASURED_KIND = "projection from a peak measured on this host (not a bound), not a measurement"


@dataclass(frozen=True)
class Roofline:
    """The roofline PROJECTION (made by ``flops.roofline``), never a measurement."""

    kind: str
    precision: str
    gflop: float
    matrix_gflop: float
    megabytes: float
    #: The projected time (the schema's name: a lower bound only where :attr:`is_bound`).
    lower_bound_ms: float
    by_op_ms: dict[str, float]

    @property
    def is_bound(self) -> bool:
        """Whether the figure is a roofline lower bound (published peaks), not a projection
        from a measured peak. A record's table also checks it against the latency measured."""
        return self.kind == ROOFLINE_KIND

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Roofline:
        return cls(**d)


@dataclass(frozen=True)
class ProjectionUnavailable:
    """Why no projection: the profile lacks a peak for the precision, say."""

    kind: str
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProjectionUnavailable:
        return cls(**d)


#: What ``BenchRecord.projection`` holds where not None.
ProjectionRecord = Roofline | ProjectionUnavailable


def _projection_from_dict(d: Mapping[str, Any] | None) -> ProjectionRecord | None:
    if d is None:
        return None
    return (ProjectionUnavailable if "reason" in d else Roofline).from_dict(d)


def _optional(cls: Any, d: Mapping[str, Any] | None) -> Any:
    return None if d is None else cls.from_dict(d)


@dataclass(frozen=True)
class PeerRecord:
    """One peer engine run beside ours on the same file and input (``--peer``); ``skipped``
    holds the reason where it could not run, and then nothing else is filled."""

    name: str
    title: str
    skipped: str | None = None
    version: str | None = None
    precision: str | None = None  # the engine's inference precision, as it reports it
    compile_s: float | None = None
    label_agreement: float | None = None  # fraction of pixels whose label equals the ONNX Runtime CPU row's (else ours')
    stats: Summary | None = None
    ours_over_peer_median_pair: float | None = None
    peak_rss_mb: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = _plain(self)
        d["stats"] = None if self.stats is None else self.stats.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PeerRecord:
        d = dict(d)
        d["stats"] = _optional(Summary, d.get("stats"))
        return cls(**d)


@dataclass(frozen=True)
class OursEngine:
    """What ours ran on: ``device="auto"``'s choice (engine, precision, the reason it gave and
    the frames that justified a reduced precision) and its label agreement with the
    ``reference`` row (ONNX Runtime CPU, FP32 as exported; None where that row did not run)."""

    engine: str
    precision: str
    reason: str | None = None
    recorded_frames: str | None = None
    label_agreement: float | None = None
    reference: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> OursEngine:
        return cls(**d)


@dataclass(frozen=True)
class BenchRecord:
    """One benchmark run (see the module docstring for the structure)."""

    schema: ClassVar[str] = SCHEMA

    created: str
    command: tuple[str, ...]
    versions: dict[str, str | None]
    host: Host
    on_profile_hardware: bool
    profile: ProfileRecord
    model: ModelRecord
    providers: tuple[str, ...]
    node_assignment: dict[str, int]
    protocol: Protocol
    setup: Setup
    ours: Summary
    baseline: Baseline | None
    control: Summary | None
    pipeline: Pipeline | None
    ratios: Ratios
    memory: Memory
    projection: ProjectionRecord | None
    #: Peer engines (``--peer``); the key is written only when there are some, so records
    #: made before peers existed read and write back unchanged.
    peers: tuple[PeerRecord, ...] = ()
    #: What ours ran on (``device="auto"``'s choice); written only when known, so records
    #: made before it read and write back unchanged.
    ours_engine: OursEngine | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of schema ``omniunet-bench/1``, keys in the schema's order."""
        d = self._to_dict()
        if self.peers:
            d["peers"] = [p.to_dict() for p in self.peers]
        if self.ours_engine is not None:
            d["ours_engine"] = self.ours_engine.to_dict()
        return d

    def _to_dict(self) -> dict[str, Any]:
        return {
            "schema": self.schema,
            "created": self.created,
            "command": list(self.command),
            "versions": dict(self.versions),
            "host": self.host.to_dict(),
            "on_profile_hardware": self.on_profile_hardware,
            "profile": self.profile.to_dict(),
            "model": self.model.to_dict(),
            "providers": list(self.providers),
            "node_assignment": dict(self.node_assignment),
            "protocol": self.protocol.to_dict(),
            "setup": self.setup.to_dict(),
            "ours": self.ours.to_dict(),
            "baseline": None if self.baseline is None else self.baseline.to_dict(),
            "control": None if self.control is None else self.control.to_dict(),
            "pipeline": None if self.pipeline is None else self.pipeline.to_dict(),
            "ratios": self.ratios.to_dict(),
            "memory": self.memory.to_dict(),
            "projection": None if self.projection is None else self.projection.to_dict(),
        }

    def to_json(self) -> str:
        """The record's file text: ``json.dumps(self.to_dict(), indent=2)`` and a newline."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BenchRecord:
        if d.get("schema") != SCHEMA:
            raise ValueError(f"record schema {d.get('schema')!r}, expected {SCHEMA!r}")
        optional = ("peers", "ours_engine")
        expected = ["schema", *(f.name for f in fields(cls) if f.name not in optional)]
        if sorted(k for k in d if k not in optional) != sorted(expected):
            raise ValueError(f"record keys {sorted(d)}, expected {sorted(expected)}")
        return cls(
            created=d["created"],
            command=tuple(d["command"]),
            versions=dict(d["versions"]),
            host=Host(**d["host"]),
            on_profile_hardware=d["on_profile_hardware"],
            profile=ProfileRecord.from_dict(d["profile"]),
            model=ModelRecord.from_dict(d["model"]),
            providers=tuple(d["providers"]),
            node_assignment=dict(d["node_assignment"]),
            protocol=Protocol.from_dict(d["protocol"]),
            setup=Setup.from_dict(d["setup"]),
            ours=Summary.from_dict(d["ours"]),
            baseline=_optional(Baseline, d["baseline"]),
            control=_optional(Summary, d["control"]),
            pipeline=_optional(Pipeline, d["pipeline"]),
            ratios=Ratios.from_dict(d["ratios"]),
            memory=Memory.from_dict(d["memory"]),
            projection=_projection_from_dict(d["projection"]),
            peers=tuple(PeerRecord.from_dict(p) for p in d.get("peers", ())),
            ours_engine=_optional(OursEngine, d.get("ours_engine")),
        )

    @classmethod
    def from_json(cls, text: str) -> BenchRecord:
        return cls.from_dict(json.loads(text))
