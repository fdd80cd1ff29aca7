"""x86 against aarch64: the same files and frames, the same labels (scripts/test-aarch64).

Two halves, one on each side of the emulator:

``write OUT.npz FP32.onnx INT8.onnx --cpuinfo FILE`` (on x86, in the host venv): writes
INT8.onnx, FP32.onnx's INT8 (QDQ) graph as the export's gate makes it for the CPU whose
``/proc/cpuinfo`` FILE is (:func:`int8_for`), then each model's labels and confidence on :data:`FRAMES` synthetic scenes of the small rig (seeds 0..,
``vary=True``: a different scene each), through the whole :class:`Segmenter` pipeline on
the CPU provider (checks, registration, normalisation, the network), with each file's
sha256, this host's INT8 kernels, and the weight range the INT8 graph was made with.

``compare OUT.npz FP32.onnx INT8.onnx`` (on aarch64, emulated): the same files (sha256
checked) and frames; prints, per graph, the share of pixels whose label equals x86's and
the largest confidence difference, then the INT8 graph's agreement with the FP32 graph on
each side. Exit 1 where

* FP32 labels agree with x86's on under :data:`MIN_FP32` of the pixels;
* the gate's host rule (:func:`omniunet_export.int8.weight_range` of this CPU's
  :func:`~omniunet_edge.check.host.cpu_features`) asks for other weights than the graph was
  made with: the rule says ARM keeps full 8-bit weights (dot product or not), so an INT8
  graph made for ARM has them;
* the INT8 graph's agreement with FP32 on ARM's integer kernels falls more than
  :data:`MAX_INT8_DROP` below x86's (saturating kernels, the reason x86 without VNNI takes
  7-bit weights, would cost far more), or its labels agree with x86's INT8 labels on under
  :data:`MIN_INT8_CROSS`.

Not a pytest module (nothing here is collected): the script runs it as ``python -m``.
"""

from __future__ import annotations

import argparse
import hashlib
import platform
import sys
from pathlib import Path

import numpy as np

#: Frames compared: enough pixels for a 0.1 % figure (8 x 72 x 104 = 59,904), few enough for
#: the emulator (about a second a frame at 72x104).
FRAMES = 8
#: FP32 labels equal to x86's on at least this share of pixels (the issue's figure).
MIN_FP32 = 0.999
#: INT8 labels equal to x86's INT8 labels (other integer kernels, the same graph) on at least
#: this share of pixels.
MIN_INT8_CROSS = 0.98
#: The INT8 graph's agreement with FP32 on ARM at most this far below x86's, as a fraction.
MAX_INT8_DROP = 0.005


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def run(model: Path) -> tuple[np.ndarray, np.ndarray]:
    """(labels, confidence) of ``model`` on the :data:`FRAMES` scenes, stacked."""
    from omniunet_edge.sample import SMALL_RIG, synthetic_scene
    from omniunet_edge.segmenter import Segmenter

    seg = Segmenter(model, device="cpu", calibration=SMALL_RIG)
    labels, conf = [], []
    for seed in range(FRAMES):
        scene = synthetic_scene(SMALL_RIG, seed=seed, vary=True)
        r = seg.segment(scene.rgb, scene.depth, scene.thermal)
        labels.append(r.labels)
        conf.append(r.confidence)
    return np.stack(labels), np.stack(conf)


def kernels() -> str:
    from omniunet_edge.check.host import cpu_features

    return cpu_features()["int8_kernels"]


def int8_for(cpuinfo: Path, fp32: Path, out: Path, machine: str = "aarch64") -> str:
    """Write ``fp32``'s INT8 (QDQ) graph as the export's gate makes it for a ``machine`` CPU whose
    ``/proc/cpuinfo`` is ``cpuinfo`` (the weight range follows its kernels: the gate's host
    rule), on the gate's synthetic frames, fully quantised (no search: any agreement is
    written; the comparison is the test); returns the rule's (overflow fix, why)."""
    import tempfile

    from omniunet_edge.check.host import cpu_features
    from omniunet_edge.contract import ModelInfo
    from omniunet_edge.engines import read_metadata
    from omniunet_export.exporter import stamp_lowered
    from omniunet_export.int8 import Int8Options, search_int8, weight_range
    from omniunet_export.precision import gate_frames

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "proc").mkdir()
        (Path(tmp) / "proc" / "cpuinfo").write_bytes(Path(cpuinfo).read_bytes())
        features = cpu_features(Path(tmp), machine=machine)
        info = ModelInfo.from_metadata(read_metadata(fp32))
        calib, held = gate_frames(fp32, info.height, info.width)
        low = Path(tmp) / "low.onnx"
        report = search_int8(fp32, low, calib, held, 1e-9, Int8Options(search=False, measure_latency=False),
                             features=features)
        stamp_lowered(low, out, info, "int8")
    fix, why = weight_range(features)
    assert why == report.weight_range
    return fix, why


def write(out: Path, fp32: Path, int8: Path, int8_weights: tuple[str, str]) -> None:
    data: dict[str, np.ndarray] = {}
    for key, path in (("fp32", fp32), ("int8", int8)):
        data[f"{key}_labels"], data[f"{key}_confidence"] = run(path)
        data[f"{key}_sha256"] = np.array(sha256(path))
    data["machine"] = np.array(platform.machine())
    data["kernels"] = np.array(kernels())
    data["int8_fix"], data["int8_weights"] = np.array(int8_weights[0]), np.array(int8_weights[1])
    np.savez(out, **data)


def share_equal(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(a == b))


def compare(ref: Path, fp32: Path, int8: Path, keys: tuple[str, ...] = ("fp32", "int8")) -> list[str]:
    """Print the figures of the graphs ``keys``; return the failures (empty: all hold)."""
    from omniunet_edge.check.host import cpu_features
    from omniunet_export.int8 import weight_range

    x86 = np.load(ref)
    failures = []
    here = {}
    print(f"x86: {x86['machine']} ({x86['kernels']}); here: {platform.machine()} ({kernels()});"
          f" {FRAMES} frames of {x86['fp32_labels'].shape[1]}x{x86['fp32_labels'].shape[2]}")
    for key, path in (("fp32", fp32), ("int8", int8)):
        if key not in keys:
            continue
        if sha256(path) != str(x86[f"{key}_sha256"]):
            failures.append(f"{key}: {path} is not the file x86 labelled (sha256 differs)")
            continue
        here[key] = run(path)
        eq = share_equal(here[key][0], x86[f"{key}_labels"])
        dconf = float(np.max(np.abs(here[key][1] - x86[f"{key}_confidence"])))
        print(f"{key.upper()} labels equal to x86's: {eq:.4%} of {here[key][0].size} pixels;"
              f" confidence max |d| {dconf:.2g}")
        need = MIN_FP32 if key == "fp32" else MIN_INT8_CROSS
        if eq < need:
            failures.append(f"{key}: labels equal to x86's on {eq:.4%}, under {need:.1%}")
    fix, why = weight_range(cpu_features())
    made = f"{x86['int8_weights']} (overflow fix {x86['int8_fix']})"
    print(f"the gate's host rule here: {why} (NNCF overflow fix {fix}); the INT8 graph was made with {made}")
    if fix != str(x86["int8_fix"]) or fix != "disable":
        failures.append(f"the host rule here asks for {why} (overflow fix {fix}), the graph has {made}")
    if "int8" in here:
        # Against this side's FP32 labels (x86's where FP32 was not run here: the first pass
        # measured them equal).
        fp32_here = here["fp32"][0] if "fp32" in here else x86["fp32_labels"]
        arm = share_equal(here["int8"][0], fp32_here)
        ref_x86 = share_equal(x86["int8_labels"], x86["fp32_labels"])
        print(f"INT8 against FP32{'' if 'fp32' in here else ' (x86 FP32 labels)'}: {arm:.4%} on aarch64,"
              f" {ref_x86:.4%} on x86")
        if arm < ref_x86 - MAX_INT8_DROP:
            failures.append(f"int8: agreement with FP32 {arm:.4%} on aarch64, more than {MAX_INT8_DROP:.1%}"
                            f" below x86's {ref_x86:.4%}")
    return failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.aarch64.agreement")
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="x86: make the INT8 graph for the ARM CPU, label both graphs")
    w.add_argument("out", type=Path)
    w.add_argument("fp32", type=Path)
    w.add_argument("int8", type=Path, help="written: the INT8 graph the gate makes for --cpuinfo's CPU")
    w.add_argument("--cpuinfo", type=Path, required=True, help="the emulated CPU's /proc/cpuinfo")
    c = sub.add_parser("compare")
    c.add_argument("ref", type=Path)
    c.add_argument("fp32", type=Path)
    c.add_argument("int8", type=Path)
    c.add_argument("--int8-only", action="store_true", help="the INT8 graph and the host rule only")
    args = ap.parse_args(argv)
    if args.cmd == "write":
        write(args.out, args.fp32, args.int8, int8_for(args.cpuinfo, args.fp32, args.int8))
        return 0
    failures = compare(args.ref, args.fp32, args.int8, ("int8",) if args.int8_only else ("fp32", "int8"))
    for f in failures:
        print(f"agreement: FAILED: {f}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
