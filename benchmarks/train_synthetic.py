"""Train OmniUnet briefly on synthetic scenes: the nearest thing to a trained checkpoint this
machine can make, for measuring what lowering does to weights that have learnt something.

    .venv/bin/python benchmarks/train_synthetic.py OUT.pt [--steps 400] [--crop 256x320] [--scenes 48]
        [--lr 3e-4] [--seed 0] [--small] [--family synthetic|voronoi] [--threads N]

No trained OmniUnet weights are published and nothing here downloads any. This starts from
timm's Swin init (:func:`omniunet_export.weights.timm_state_dict`, the published architecture;
``--small``: the reduced test one at the small rig) and trains it with AdamW (a tenth of the
steps warming up, then cosine decay) and cross-entropy at the network's output stride on
``--scenes`` synthetic scenes whose layout varies with the seed
(:func:`omniunet_edge.sample.synthetic_scene` with ``vary=True``: compact soil, warm loose
sand, cool rocks standing out of the plane, a bush), registered and normalised as the runtime
does (:class:`~omniunet_edge.registration.Registrar`,
:func:`~omniunet_edge.normalise.normalise`), a random crop a step, with the decoder's
BatchNorm statistics frozen at the init's (one frame a step has no batch statistics worth
keeping). It writes a plain ``state_dict``, as the published training code does, and prints
the loss and the pixel accuracy against the scenes' class maps on held-out scenes (seeds from
1000) at full size. ``--family voronoi`` trains on another terrain instead
(:func:`omniunet_bench.voronoi.voronoi_scene`: textured Voronoi patches of the seven BASEPROD
classes with their own looks, temperatures and relief, sky as void), for checkpoints that owe
nothing to the runtime's own scenes.

It is not a terrain model: the scenes are a few ellipses on a plane. What it gives is weights
past initialisation, with the confident logits training leaves, where the random weight sets
of :mod:`omniunet_export.weights` have near-tied ones.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HELD_OUT_SEEDS = range(1000, 1002)
#: the scene families a run can train on (``--family``)
FAMILIES = ("synthetic", "voronoi")


def make_scene(cal, seed: int, family: str = "synthetic"):
    """Raw frames (:class:`~omniunet_edge.sample.SampleFrames`) of one scene of ``family``."""
    if family == "voronoi":
        from omniunet_bench.voronoi import voronoi_scene

        return voronoi_scene(cal, seed)
    from omniunet_edge.sample import synthetic_scene

    return synthetic_scene(cal, seed=seed, vary=True)


def scene_sample(cal, seed: int, family: str = "synthetic"):
    """(image (1, 5, H, W), modalities (3,), labels (H, W)) of a varied scene of ``family``,
    registered, cropped and normalised as the runtime does."""
    from omniunet_edge.normalise import normalise
    from omniunet_edge.registration import Registrar

    s = make_scene(cal, seed, family)
    reg = Registrar(cal)
    thermal = reg.register(s.thermal, s.depth.astype(np.float64))
    norm = normalise(reg.crop(s.rgb), reg.crop(s.depth), thermal)
    return norm.image, norm.modalities, reg.crop(s.labels).astype(np.int64)


def train(out: Path, *, steps: int, crop: tuple[int, int], scenes: int, lr: float, seed: int, small: bool,
          family: str = "synthetic") -> dict:
    import torch
    from omniunet_export import weights
    from omniunet_export.model import OmniUnet, OmniUnetConfig

    from omniunet_edge.contract import OUTPUT_STRIDE
    from omniunet_edge.sample import MARTA, SMALL_ARCHITECTURE, SMALL_RIG

    cfg = OmniUnetConfig(**SMALL_ARCHITECTURE) if small else OmniUnetConfig()
    cal = SMALL_RIG if small else MARTA
    h, w = cal.output_size
    ch, cw = min(crop[0], h), min(crop[1], w)
    rng = np.random.default_rng(seed)
    model = OmniUnet(cfg)
    model.load_state_dict(weights.timm_state_dict(cfg, seed))
    model.train()
    # BatchNorm frozen at the init's measured statistics (its scale and shift still learn):
    # with one frame a step, batch statistics are one frame's, which inference never has.
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
    t0 = time.perf_counter()
    pool = [scene_sample(cal, seed * 100_000 + i, family) for i in range(scenes)]
    print(f"{scenes} scenes of {h}x{w} in {time.perf_counter() - t0:.0f} s", flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.05)
    warmup = max(1, steps // 10)  # linear warm-up, then cosine decay to 0
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: (i + 1) / warmup if i < warmup else 0.5 * (1 + np.cos(np.pi * (i - warmup) / max(1, steps - warmup))))
    losses = []
    t0 = time.perf_counter()
    with torch.enable_grad():  # whatever grad mode the caller left on
        for step in range(steps):
            image, mods, labels = pool[int(rng.integers(len(pool)))]
            y0, x0 = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
            x = torch.from_numpy(image[:, :, y0:y0 + ch, x0:x0 + cw].copy())
            target = torch.from_numpy(labels[y0 + OUTPUT_STRIDE // 2:y0 + ch:OUTPUT_STRIDE,
                                             x0 + OUTPUT_STRIDE // 2:x0 + cw:OUTPUT_STRIDE][None].copy())
            logits = model(x, torch.from_numpy(mods))
            loss = torch.nn.functional.cross_entropy(logits, target)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=True)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if (step + 1) % 25 == 0 or step + 1 == steps:
                print(f"step {step + 1}/{steps} loss {np.mean(losses[-25:]):.4f}"
                      f" ({(time.perf_counter() - t0) / (step + 1):.2f} s/step)", flush=True)
    model.eval()
    accuracy = []
    with torch.no_grad():
        for s in HELD_OUT_SEEDS:
            image, mods, labels = scene_sample(cal, s, family)
            logits = model(torch.from_numpy(image), torch.from_numpy(mods))
            pred = logits.argmax(1)[0].numpy()
            accuracy.append(float(np.mean(pred == labels[OUTPUT_STRIDE // 2::OUTPUT_STRIDE,
                                                         OUTPUT_STRIDE // 2::OUTPUT_STRIDE])))
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out)
    summary = {"family": family, "steps": steps, "final_loss": float(np.mean(losses[-25:])), "held_out_accuracy": accuracy,
               "seconds": time.perf_counter() - t0}
    print(f"held-out pixel accuracy (stride {OUTPUT_STRIDE}) {', '.join(f'{100 * a:.2f} %' for a in accuracy)};"
          f" wrote {out}")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="where to write the state_dict")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--crop", default="256x320", help="training crop HxW (default %(default)s)")
    p.add_argument("--scenes", type=int, default=48, help="distinct scenes to crop from (default %(default)s)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="the reduced test architecture at the small rig")
    p.add_argument("--family", choices=FAMILIES, default="synthetic",
                   help="scenes to train on: the runtime's own (default) or the Voronoi terrain")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    args = p.parse_args(argv)
    try:
        crop = tuple(int(v) for v in args.crop.lower().split("x"))
        if len(crop) != 2 or min(crop) <= 0:
            raise ValueError
    except ValueError:
        p.error(f"--crop: HxW, not {args.crop!r}")
    if args.steps < 1 or args.scenes < 1:
        p.error("--steps and --scenes must be at least 1")
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    train(args.out, steps=args.steps, crop=crop, scenes=args.scenes, lr=args.lr, seed=args.seed, small=args.small,
          family=args.family)
    return 0


if __name__ == "__main__":
    sys.exit(main())
