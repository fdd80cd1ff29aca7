"""Calibrated confidence and out-of-distribution frames, measured on checkpoints of our own
(issue 27): ECE before and after ``omniunet-eval --fit-confidence``, and the OOD score's
AUROC between held-out in-distribution frames and shifted ones, per shift.

    .venv/bin/python benchmarks/confidence_eval.py --model NAME=M.onnx [--model NAME2=M2.onnx]
        [--calibration-frames 40] [--eval-frames 40] [--shift-frames 30] [--work DIR] [--out FILE]

Each model is an export (``omniunet-export``) at the small rig's 72x104 of a checkpoint of
``benchmarks/train_synthetic.py --family voronoi --small``: the in-distribution data are
Voronoi scenes (:func:`omniunet_bench.voronoi.voronoi_scene`). Three disjoint seed ranges:
training (``seed * 100000 + i``), calibration (from 5000) and evaluation (from 7000). The
calibration set is written in the BASEPROD layout and the fit made with the CLI itself
(``omniunet-eval --fit-confidence -o``); the calibrated copy is then scored by
``omniunet-eval`` on the evaluation set (its JSON's ``calibration``: ECE, 15 bins, void
skipped, of the calibrated confidence and of the graph's raw max-softmax).

OOD: the calibrated copy segments raw frames (``Segmenter.segment``, the runtime's path,
``stream=False``): the evaluation frames, and per shift as many shifted frames:

- ``other_generator``: :func:`omniunet_edge.sample.synthetic_scene` with ``vary=True`` (the
  ellipse scenes ``train_synthetic.py``'s default family trains on);
- ``runtime_scene``: the runtime's built-in sample, ``synthetic_scene(rig, seed)`` (same
  code as the previous one without the variation: both are the runtime's own generator);
- ``thermal_plus_30k``, ``overexposed_rgb`` (x2.2 + 40, clipped), ``blurred_rgb`` (Gaussian,
  sigma 2.5 px at the rig's 160x72), ``depth_holes`` (six 24x32 px rectangles of zero depth):
  evaluation-range Voronoi frames (seeds from 9000) with the shift applied.

AUROC: the probability that a shifted frame scores above an in-distribution one (ties
half). Also the fraction of each set flagged ``out_of_distribution`` at the fitted threshold.
The record goes to ``benchmarks/results/confidence/<UTC time>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

CAL_SEED, EVAL_SEED, SHIFT_SEED = 5000, 7000, 9000


def write_set(root: Path, seeds) -> Path:
    """Voronoi scenes of ``seeds`` registered and cropped, in the BASEPROD layout."""
    from omniunet_bench.voronoi import voronoi_scene

    from omniunet_edge.registration import Registrar
    from omniunet_edge.sample import SMALL_RIG

    for d in ("imgs", "depths", "thermals", "masks"):
        (root / d).mkdir(parents=True, exist_ok=True)
    reg = Registrar(SMALL_RIG)
    for k in seeds:
        s = voronoi_scene(SMALL_RIG, k)
        d = s.depth.astype(np.float64)
        i = f"{k:05d}"
        cv2.imwrite(str(root / "imgs" / f"{i}.png"), np.ascontiguousarray(reg.crop(s.rgb))[..., ::-1])
        np.savetxt(root / "depths" / f"{i}d.csv", reg.crop(d), delimiter=",", fmt="%.4f")
        np.savetxt(root / "thermals" / f"{i}t.csv", reg.register(s.thermal.astype(np.float64), d), delimiter=",",
                   fmt="%.3f")
        cv2.imwrite(str(root / "masks" / f"{i}_mask.png"), reg.crop(s.labels).astype(np.uint8))
    return root


def _holes(s, k: int):
    rng = np.random.default_rng(k)
    d = s.depth.copy()
    h, w = d.shape
    for _ in range(6):
        y, x = int(rng.integers(h)), int(rng.integers(w))
        d[max(0, y - 12):y + 12, max(0, x - 16):x + 16] = 0
    return replace(s, depth=d)


def shifts():
    from omniunet_bench.voronoi import voronoi_scene

    from omniunet_edge.sample import SMALL_RIG, synthetic_scene

    def vor(k):
        return voronoi_scene(SMALL_RIG, SHIFT_SEED + k)

    return {
        "other_generator": lambda k: synthetic_scene(SMALL_RIG, seed=k, vary=True),
        "runtime_scene": lambda k: synthetic_scene(SMALL_RIG, seed=k),
        "thermal_plus_30k": lambda k: (lambda s: replace(s, thermal=s.thermal + 30))(vor(k)),
        "overexposed_rgb": lambda k: (lambda s: replace(
            s, rgb=np.clip(s.rgb.astype(np.float32) * 2.2 + 40, 0, 255).astype(np.uint8)))(vor(k)),
        "blurred_rgb": lambda k: (lambda s: replace(s, rgb=cv2.GaussianBlur(s.rgb, (0, 0), 2.5)))(vor(k)),
        "depth_holes": lambda k: _holes(vor(k), k),
    }


def auroc(inside, outside) -> float:
    a, b = np.asarray(inside, np.float64), np.asarray(outside, np.float64)
    return float((b[:, None] > a[None]).mean() + 0.5 * (b[:, None] == a[None]).mean())


def measure(name: str, model: Path, work: Path, n_cal: int, n_eval: int, n_shift: int) -> dict:
    from omniunet_bench.voronoi import voronoi_scene

    from omniunet_edge.cli import eval as eval_cli
    from omniunet_edge.sample import SMALL_RIG
    from omniunet_edge.segmenter import Segmenter

    t0 = time.perf_counter()
    cal = write_set(work / "calibration", range(CAL_SEED, CAL_SEED + n_cal))
    ev = write_set(work / "evaluation", range(EVAL_SEED, EVAL_SEED + n_eval))
    calibrated = work / f"{name}_calibrated.onnx"
    fit_cmd = ["--model", str(model), "--data", str(cal), "--device", "cpu", "--fit-confidence", "-o", str(calibrated),
               "--json", str(work / "fit.json"), "--confusion", str(work / "fit_confusion.png"), "--no-progress"]
    eval_cmd = ["--model", str(calibrated), "--data", str(ev), "--device", "cpu", "--json", str(work / "eval.json"),
                "--confusion", str(work / "eval_confusion.png"), "--reliability",
                str(work / "eval_reliability.png"), "--no-progress"]
    for argv in (fit_cmd, eval_cmd):
        if eval_cli.main(argv) != 0:
            raise SystemExit(f"omniunet-eval {' '.join(argv)} failed")
    fit = json.loads((work / "fit.json").read_text())["calibration"]["fit"]
    scored = json.loads((work / "eval.json").read_text())
    seg = Segmenter(calibrated, device="cpu", calibration=SMALL_RIG, stream=False)

    def run(frames):
        out = [seg.segment(s.rgb, s.depth, s.thermal) for s in frames]
        return [r.ood_score for r in out], [r.out_of_distribution for r in out]

    inside, inside_flags = run(voronoi_scene(SMALL_RIG, EVAL_SEED + k) for k in range(n_eval))
    per_shift = {}
    for shift, make in shifts().items():
        scores, flags = run(make(k) for k in range(n_shift))
        per_shift[shift] = {"auroc": auroc(inside, scores), "flagged": float(np.mean(flags)),
                            "score_median": float(np.median(scores))}
    return {
        "model": str(model), "calibrated": str(calibrated),
        "fit": fit, "fit_command": "omniunet-eval " + " ".join(fit_cmd), "eval_command": "omniunet-eval " + " ".join(eval_cmd),
        "eval_pixel_accuracy": scored["readings"]["void_excluded"]["total_pa_pooled"],
        "ece": scored["calibration"]["ece"], "ece_uncalibrated": scored["calibration"]["ece_uncalibrated"],
        "in_distribution": {"frames": n_eval, "flagged": float(np.mean(inside_flags)),
                            "score_median": float(np.median(inside))},
        "shifts": per_shift, "seconds": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", required=True, metavar="NAME=ONNX",
                   help="an export at 72x104 of a train_synthetic.py --family voronoi --small checkpoint")
    p.add_argument("--calibration-frames", type=int, default=40)
    p.add_argument("--eval-frames", type=int, default=40)
    p.add_argument("--shift-frames", type=int, default=30)
    p.add_argument("--work", type=Path, help="folder for the sets and calibrated copies (default: a temporary one)")
    p.add_argument("--out", type=Path, help="record (default benchmarks/results/confidence/<UTC time>.json)")
    args = p.parse_args(argv)
    models = {}
    for item in args.model:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_file():
            p.error(f"--model must be NAME=an existing .onnx, got {item!r}")
        models[name] = Path(path)
    work = args.work or Path(tempfile.mkdtemp(prefix="confidence_eval."))
    record = {"what": "issue 27: ECE before/after the confidence fit, OOD AUROC per shift (small rig, 72x104)",
              "command": " ".join(["benchmarks/confidence_eval.py", *(argv if argv is not None else sys.argv[1:])]),
              "seeds": {"calibration": CAL_SEED, "evaluation": EVAL_SEED, "shifted": SHIFT_SEED},
              "models": {}}
    for name, path in models.items():
        (work / name).mkdir(parents=True, exist_ok=True)
        record["models"][name] = m = measure(name, path, work / name, args.calibration_frames, args.eval_frames,
                                             args.shift_frames)
        print(f"{name}: ECE {m['ece_uncalibrated']:.4f} -> {m['ece']:.4f} (T {m['fit']['temperature']:.3f});"
              f" in-distribution flagged {100 * m['in_distribution']['flagged']:.0f} %", flush=True)
        for shift, r in m["shifts"].items():
            print(f"  {shift:18s} AUROC {r['auroc']:.3f}  flagged {100 * r['flagged']:.0f} %", flush=True)
    out = args.out or HERE / "results" / "confidence" / time.strftime("%Y%m%dT%H%M%S.json", time.gmtime())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
