"""End-to-end Segmenter time against the bare ``session.run``, and registration speed.

    .venv/bin/python benchmarks/pipeline_overhead.py [--model M.onnx] [--pairs 5]

Runs on the synthetic 1280x720 + 640x480 sample with the MaRTA calibration. The two sides
are interleaved (bare, pipeline, bare, ...) in one process so neither is favoured by
warm-up or load; the ratio is median(pipeline) / median(bare). Registration is timed on its
own, against the per-pixel loop of the published code on a 40-row band (scaled to a frame).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from omniunet_edge.calibration import MARTA
from omniunet_edge.cli.common import default_model
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter


def per_pixel_loop(cal, thermal, depth, rows):
    """The published registration: every pixel of the first ``rows`` rows of the full depth
    frame (the crop comes afterwards)."""
    d_, t_ = cal.depth, cal.thermal
    tx, ty, tz = cal.translation
    out = np.zeros((rows, d_.width), dtype=thermal.dtype)
    for r in range(rows):
        for c in range(d_.width):
            d = float(depth[r, c])
            x = (c - d_.cx) * d / d_.fx + tx
            y = (r - d_.cy) * d / d_.fy + ty
            z = d + tz
            u = x * t_.fx / z + t_.cx
            v = y * t_.fy / z + t_.cy
            if 1 <= u <= t_.width and 1 <= v <= t_.height:
                out[r, c] = thermal[math.floor(v), math.floor(u)]
    return out[:, cal.crop[0]:cal.crop[1]]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--model", help="exported .onnx at 720x900 (default: the cached untrained export)")
    p.add_argument("--pairs", type=int, default=5)
    args = p.parse_args()
    model = args.model or str(default_model())
    scene = synthetic_scene(MARTA)

    reg = Registrar(MARTA)
    # Interleaved: one 24-row band of the per-pixel loop (scaled to a frame), then one
    # vectorised frame, so load on the machine hits both sides alike.
    band = 24
    reg_ms, loop_ms = [], []
    for i in range(15):
        t0 = time.perf_counter()
        reg.register(scene.thermal, scene.depth.astype(np.float64))
        reg_ms.append((time.perf_counter() - t0) * 1e3)
        if i % 3 == 0:
            t0 = time.perf_counter()
            per_pixel_loop(MARTA, scene.thermal, scene.depth, band)
            loop_ms.append((time.perf_counter() - t0) * 1e3 * MARTA.depth.height / band)
    r_med, l_med = statistics.median(reg_ms), statistics.median(loop_ms)
    print(f"registration 1280x720 -> 720x900 (incl. depth to float64): median {r_med:.1f} ms over {len(reg_ms)} frames;"
          f" per-pixel loop {l_med:.0f} ms/frame (median of {len(loop_ms)} {band}-row bands of the full frame, as published):"
          f" {l_med / r_med:.0f}x")

    seg = Segmenter(model, device="cpu")
    sess = seg.session  # the same session, run bare
    norm = seg.prepare(scene.rgb, scene.depth, scene.thermal)
    sess.run(norm.image, norm.modalities)
    seg.segment(scene.rgb, scene.depth, scene.thermal)
    bare, full = [], []
    for _ in range(args.pairs):
        t0 = time.perf_counter()
        sess.run(norm.image, norm.modalities)
        bare.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        seg.segment(scene.rgb, scene.depth, scene.thermal)
        full.append((time.perf_counter() - t0) * 1e3)
    mb, mf = statistics.median(bare), statistics.median(full)
    print(f"bare session.run: median {mb:.0f} ms; Segmenter.segment on raw frames: median {mf:.0f} ms;"
          f" ratio {mf / mb:.3f} ({args.pairs} interleaved pairs, {seg.providers[0]}, {seg.info.height}x{seg.info.width})")
    st = seg.stats()
    print("stages (ms, median over pipeline runs): " + ", ".join(f"{k} {v['p50']:.1f}" for k, v in st.items()))


if __name__ == "__main__":
    main()
