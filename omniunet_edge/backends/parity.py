"""Parity of one backend against another on the same inputs: the one owner of the check that
an engine other than ONNX Runtime's CPU provider computes this model as it does.

OpenVINO's CPU plugin, even at f32, does not compute every graph as ONNX Runtime does: on the
reduced architecture with the fixture's rule weights it moved logits by 0.4 and 2 % of labels
(from one compile to the next, too), where it matched the 720x900 exports to 100 %. So such a
backend must agree with the CPU provider on a seeded frame before it is used: at f32 by the
contract's parity rule (logits within ``PARITY_ATOL + PARITY_RTOL * |logit|``, labels
``PARITY_MIN_AGREEMENT``); at a reduced precision (bf16, f16), and on an INT8 (QDQ) graph at
any precision, by label agreement alone, :data:`REDUCED_MIN_AGREEMENT`, the FP16 export's
gate. An INT8 graph is the reduced case because each engine runs its own integer kernels
(OpenVINO's rounding of the requantisation is not ONNX Runtime's): on the 720x900 NNCF graph
of a trained checkpoint OpenVINO's logits moved by 0.05 and 99.87 % of labels were equal on
the seeded frame, while on four held-out terrain frames it agreed with the FP32 graph as
often as ONNX Runtime's INT8 run did (99.94 %). Used by ONNX Runtime's OpenVINO
provider (:mod:`.onnxrt`), the OpenVINO backend (:mod:`.openvino`) and ``device="auto"``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .. import contract
from .base import Backend, seeded_feeds

#: Label agreement a reduced-precision backend (OpenVINO bf16/f16, or any engine on an INT8
#: graph) needs with ONNX Runtime's CPU provider: the FP16 export's gate (99.5 %).
REDUCED_MIN_AGREEMENT = contract.MIN_AGREEMENT["fp16"]
#: The seeds of the frames the parity run feeds both backends (:func:`base.seeded_feeds`).
PARITY_SEEDS = (0,)


@dataclass(frozen=True)
class Parity:
    """The comparison: worst |dlogit| and label agreement over the frames, whether the
    logits were within the contract's tolerance, and the gate applied. ``gate="recorded"``:
    labels against the FP32 labels on the frames the export recorded
    (:func:`omniunet_edge.recorded.judge`), at ``need`` (no logits: NaN, not within)."""

    max_abs_logit_diff: float
    label_agreement: float
    logits_within: bool
    gate: str  # "parity" (f32), "agreement" (reduced precision, INT8 graph) or "recorded"
    need: float | None = None  # the label share a "recorded" gate needs
    frames: int = 1

    @property
    def passed(self) -> bool:
        if self.gate == "recorded":
            return self.need is not None and self.label_agreement >= self.need
        if self.gate == "agreement":
            return self.label_agreement >= REDUCED_MIN_AGREEMENT
        return self.logits_within and self.label_agreement >= contract.PARITY_MIN_AGREEMENT

    @classmethod
    def recorded(cls, judged) -> Parity:
        """The :class:`Parity` of a :class:`omniunet_edge.recorded.Judged`."""
        return cls(float("nan"), judged.mean, False, "recorded", judged.need, len(judged.per_frame))

    def rule(self) -> str:
        """The gate, in words, for a refusal."""
        if self.gate == "recorded":
            return f">= {100 * (self.need or 0):g} % of labels equal to the FP32 graph's on the frames the export recorded"
        if self.gate == "agreement":
            return (f">= {100 * REDUCED_MIN_AGREEMENT:g} % of labels equal (the gate of a reduced precision"
                    " or of an INT8 graph)")
        return (f"|dlogit| <= {contract.PARITY_ATOL:g} + {contract.PARITY_RTOL:g}*|logit| and"
                f" >= {100 * contract.PARITY_MIN_AGREEMENT:g} %")

    def figures(self) -> str:
        if self.gate == "recorded":
            return f"{100 * self.label_agreement:.2f} % of labels equal to FP32's on {self.frames} recorded frames"
        return f"max |dlogit| {self.max_abs_logit_diff:.3g}, {100 * self.label_agreement:.2f} % of labels equal"

    def to_dict(self) -> dict:
        d = {**asdict(self), "passed": self.passed}
        if self.gate == "recorded":
            d["max_abs_logit_diff"] = None  # not measured: JSON has no NaN
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Parity:
        """A :meth:`to_dict` read back (a verified compile's record).

        Raises:
            ValueError, TypeError, KeyError: not such a dict.
        """
        diff = d["max_abs_logit_diff"]
        out = cls(float("nan") if diff is None else float(diff), float(d["label_agreement"]), bool(d["logits_within"]),
                  str(d["gate"]), None if d.get("need") is None else float(d["need"]), int(d.get("frames", 1)))
        if out.gate not in ("parity", "agreement", "recorded") or not out.passed or d.get("passed") is not True:
            raise ValueError(f"not a passed gate: {d!r}")
        return out


_NAMES = (contract.OUTPUT_LOGITS, contract.OUTPUT_LABELS)


def answered(reference: Backend, seeds: tuple[int, ...] = PARITY_SEEDS) -> list[dict]:
    """``reference``'s logits and labels on the seeded frames of ``seeds``: what
    :func:`parity` compares with, computed first so that the reference can be freed before
    the candidate is compiled (the two are never in memory together)."""
    return [reference.run(*seeded_feeds(reference.size, seed), outputs=list(_NAMES)) for seed in seeds]


def parity(candidate: Backend, reference: Backend | list[dict], *, reduced: bool = False,
           seeds: tuple[int, ...] = PARITY_SEEDS) -> Parity:
    """``candidate`` against ``reference`` (a backend, or its :func:`answered` outputs) on the
    seeded frames of ``seeds``.

    Raises:
        OmniUnetError: either backend failed to run (its reason, on one line).
    """
    names = list(_NAMES)
    refs = reference if isinstance(reference, list) else answered(reference, seeds)
    worst, agreements, within = 0.0, [], True
    for seed, ref in zip(seeds, refs, strict=True):
        image, modalities = seeded_feeds(candidate.size, seed)
        got = candidate.run(image, modalities, outputs=names)
        g, r = np.asarray(got[names[0]], np.float64), np.asarray(ref[names[0]], np.float64)
        diff = np.abs(g - r)
        d = float(diff.max()) if diff.size else 0.0
        worst = float(np.maximum(worst, d))  # NaN stays NaN
        within = within and bool(np.all(diff <= contract.PARITY_ATOL + contract.PARITY_RTOL * np.abs(r)))
        agreements.append(float(np.mean(got[names[1]] == ref[names[1]])))
    return Parity(worst, min(agreements), within, "agreement" if reduced else "parity")
