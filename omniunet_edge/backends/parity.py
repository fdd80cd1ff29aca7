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
    logits were within the contract's tolerance, and the gate applied."""

    max_abs_logit_diff: float
    label_agreement: float
    logits_within: bool
    gate: str  # "parity" (f32) or "agreement" (reduced precision, INT8 graph)

    @property
    def passed(self) -> bool:
        if self.gate == "agreement":
            return self.label_agreement >= REDUCED_MIN_AGREEMENT
        return self.logits_within and self.label_agreement >= contract.PARITY_MIN_AGREEMENT

    def rule(self) -> str:
        """The gate, in words, for a refusal."""
        if self.gate == "agreement":
            return (f">= {100 * REDUCED_MIN_AGREEMENT:g} % of labels equal (the gate of a reduced precision"
                    " or of an INT8 graph)")
        return (f"|dlogit| <= {contract.PARITY_ATOL:g} + {contract.PARITY_RTOL:g}*|logit| and"
                f" >= {100 * contract.PARITY_MIN_AGREEMENT:g} %")

    def figures(self) -> str:
        return f"max |dlogit| {self.max_abs_logit_diff:.3g}, {100 * self.label_agreement:.2f} % of labels equal"

    def to_dict(self) -> dict:
        return {**asdict(self), "passed": self.passed}


def parity(candidate: Backend, reference: Backend, *, reduced: bool = False,
           seeds: tuple[int, ...] = PARITY_SEEDS) -> Parity:
    """``candidate`` against ``reference`` on the seeded frames of ``seeds``.

    Raises:
        OmniUnetError: either backend failed to run (its reason, on one line).
    """
    names = [contract.OUTPUT_LOGITS, contract.OUTPUT_LABELS]
    worst, agreements, within = 0.0, [], True
    for seed in seeds:
        image, modalities = seeded_feeds(candidate.size, seed)
        got = candidate.run(image, modalities, outputs=names)
        ref = reference.run(image, modalities, outputs=names)
        g, r = np.asarray(got[names[0]], np.float64), np.asarray(ref[names[0]], np.float64)
        diff = np.abs(g - r)
        d = float(diff.max()) if diff.size else 0.0
        worst = float(np.maximum(worst, d))  # NaN stays NaN
        within = within and bool(np.all(diff <= contract.PARITY_ATOL + contract.PARITY_RTOL * np.abs(r)))
        agreements.append(float(np.mean(got[names[1]] == ref[names[1]])))
    return Parity(worst, min(agreements), within, "agreement" if reduced else "parity")
