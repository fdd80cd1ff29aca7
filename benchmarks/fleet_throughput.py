"""Frames a second of ``omniunet-fleet relabel`` with 1 and 2 workers on this machine against
the single-process replay of the same inputs (what ``omniunet-segment --frames`` runs), for
the small test model (72x104) and a 720x900 model; with Ray's import and start times and the
fleet extra's installed size. One JSON record under benchmarks/results/fleet/.

    python benchmarks/fleet_throughput.py --small small.onnx --large tiny720.onnx

Inputs: raw frame folders of the synthetic scene (rgb/ PNG, depth/ 16-bit PNG, thermal/ NPY),
``--inputs`` folders of ``--frames`` frames each per model. Every run uses ``device=cpu``;
the baseline's Segmenter has every core's threads, each worker ``cores // workers``.
Throughput excludes model loads and the Ray start (reported apart): the campaign's wall time
from its first task to its last commit. ``s_per_frame`` is the worker time per frame, the
figure that projects a campaign: frames x s_per_frame / N workers (+ start and loads).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from omniunet_edge.sample import rig_for_model, synthetic_scene  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "fleet"


def make_folders(root: Path, model: Path, inputs: int, frames: int) -> list[Path]:
    rig = rig_for_model(model)
    out = []
    for k in range(inputs):
        d = root / f"traverse{k:02d}"
        for sub in ("rgb", "depth", "thermal"):
            (d / sub).mkdir(parents=True)
        for i in range(frames):
            s = synthetic_scene(rig, seed=k * 1000 + i)
            cv2.imwrite(str(d / "rgb" / f"{i:04d}.png"), s.rgb[..., ::-1])
            cv2.imwrite(str(d / "depth" / f"{i:04d}.png"), np.round(s.depth * 1000).astype(np.uint16))
            np.save(d / "thermal" / f"{i:04d}.npy", s.thermal)
        out.append(d)
    return out


def baseline(model: Path, folders: list[Path], work: Path) -> dict:
    from omniunet_edge.fleet.worker import make_segmenter
    from omniunet_edge.replay.folder import replay_folder

    t = time.perf_counter()
    seg = make_segmenter(model, {"device": "cpu", "threads": os.cpu_count()})
    load = time.perf_counter() - t
    t = time.perf_counter()
    n = sum(replay_folder(seg, f, work / f"base-{f.name}", stamp=seg.info.untrained)["segmented"] for f in folders)
    wall = time.perf_counter() - t
    return {"frames": n, "wall_s": round(wall, 3), "frames_per_s": round(n / wall, 3),
            "s_per_frame": round(wall / n, 5), "load_s": round(load, 3)}


def fleet(model: Path, folders: list[Path], work: Path, workers: int) -> dict:
    from omniunet_edge.fleet.campaign import relabel
    from omniunet_edge.fleet.inputs import expand
    from omniunet_edge.fleet.pool import Pool

    cpw = max(1, (os.cpu_count() or 1) // workers)
    t = time.perf_counter()
    pool = Pool(model, {"device": "cpu", "threads": cpw}, workers, cpus_per_worker=cpw)
    load = time.perf_counter() - t
    try:
        inputs, _ = expand(folders)
        s = relabel(inputs, work / f"fleet-{workers}", model, pool,
                    options={"modalities": ["rgb", "depth", "thermal"], "figures": False, "salvage": False,
                             "max_damaged": None})
    finally:
        pool.close()
    t = s["totals"]
    return {"workers": workers, "cpus_per_worker": cpw, "frames": t["segmented"], "wall_s": s["wall_s"],
            "frames_per_s": t["frames_per_s"], "s_per_frame": t["s_per_frame"], "pool_start_s": round(load, 3),
            "worker_load_s": [w["load_s"] for w in s["ray"]["workers"]], "exit_status": s["exit_status"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", type=Path, required=True, help="the 72x104 model")
    p.add_argument("--large", type=Path, required=True, help="a 720x900 model")
    p.add_argument("--inputs", type=int, default=4)
    p.add_argument("--frames", type=int, default=12, help="frames per input, small model")
    p.add_argument("--large-frames", type=int, default=4, help="frames per input, 720x900 model")
    a = p.parse_args()
    rec = {"when": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "host": platform.node(),
           "cpu_count": os.cpu_count(), "python": platform.python_version(), "device": "cpu", "models": {}}
    site = Path(next(p for p in sys.path if p.endswith("site-packages")))
    rec["ray_install"] = {"du_ray": subprocess.run(["du", "-sh", str(site / "ray")], capture_output=True,
                                                   text=True).stdout.split()[0]}
    probe = "import time; t = time.perf_counter(); import ray; print(ray.__version__, time.perf_counter() - t)"
    version, import_s = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True).stdout.split()
    rec["ray_install"].update(version=version, import_s=round(float(import_s), 3))  # in a child: Ray unimported here
    from omniunet_edge.fleet.cluster import connect

    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        work = Path(tmp)
        cluster = connect(None, num_cpus=os.cpu_count())
        rec["ray_init_s"] = round(cluster.start_s, 3)
        try:
            for label, model, frames in (("72x104", a.small, a.frames), ("720x900", a.large, a.large_frames)):
                folders = make_folders(work / label, model, a.inputs, frames)
                m = {"model": str(model), "inputs": a.inputs, "frames_per_input": frames,
                     "single_process": baseline(model, folders, work / label)}
                for n in (1, 2):
                    m[f"fleet_{n}"] = fleet(model, folders, work / label, n)
                base = m["single_process"]["frames_per_s"]
                m["speedup_vs_single"] = {f"fleet_{n}": round(m[f"fleet_{n}"]["frames_per_s"] / base, 3) for n in (1, 2)}
                rec["models"][label] = m
                print(label, json.dumps(m, indent=1), flush=True)
                shutil.rmtree(work / label, ignore_errors=True)
        finally:
            cluster.shutdown()
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{rec['when'][:10]}-{rec['host']}.json"
    path.write_text(json.dumps(rec, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
