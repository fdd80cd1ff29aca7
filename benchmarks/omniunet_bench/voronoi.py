"""A second SYNTHETIC terrain, unlike the runtime's own scene family: textured Voronoi patches.

:func:`omniunet_edge.sample.synthetic_scene` draws a few flat-coloured ellipses (soil, sand,
rocks, a bush) on a plane. Weights trained only on it say little about what lowering does to
a checkpoint someone else trained, so this generator is built to differ in every way the
network sees:

- **layout**: the ground is tiled by Voronoi cells laid out on the ground plane in metres (so
  they shrink with distance, as real patches do), each cell one of the seven BASEPROD terrain
  classes (Compact .. Vegetation); the sky is Void;
- **looks**: each class has its own colour and texture (value-noise blobs at its own scale,
  stripes for wind-rippled sand, speckle for pebbles), jittered per scene, under a lighting
  gradient;
- **temperatures**: a mid-afternoon ordering of its own (dark rock the warmest, vegetation the
  coolest), plus per-scene ambient offset;
- **relief**: bedrock slabs and boulders stand out of the plane, sand ripples, pebbles rough;
- **camera**: height 0.9-1.6 m, pitch 12-35 degrees and a roll of up to +-6 degrees.

Frames come out raw as :class:`~omniunet_edge.sample.SampleFrames`, like the runtime's sample,
so the same registration and normalisation make the network's input.
"""

from __future__ import annotations

import cv2
import numpy as np

from omniunet_edge.calibration import MARTA, Calibration
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import SampleFrames

VORONOI_NOTE = "synthetic Voronoi terrain (generated in code, not sensor data)"

#: class index (contract.BASEPROD_CLASSES) -> (RGB, Celsius, relief as a fraction of depth,
#: texture (kind, scale in metres, contrast)).
LOOKS = {
    1: ((128, 98, 84), 24.0, 0.0, ("blobs", 0.6, 18)),  # Compact: reddish, faint mottling
    2: ((150, 152, 72), 16.0, 0.01, ("blobs", 0.12, 30)),  # Grass: dry, yellow-green, fine
    3: ((96, 86, 104), 29.0, 0.05, ("stripes", 0.35, 22)),  # Bedrock: layered purple-grey slabs
    4: ((222, 196, 150), 37.0, 0.0, ("stripes", 0.15, 14)),  # Sandy: pale, wind ripples
    5: ((168, 166, 156), 22.0, 0.015, ("speckle", 0.03, 45)),  # Pebble: speckled light grey
    6: ((62, 56, 52), 34.0, 0.09, ("blobs", 0.25, 12)),  # Rock: dark boulders, sun-warmed
    7: ((38, 92, 58), 11.0, 0.06, ("blobs", 0.08, 35)),  # Vegetation: dark green, cool
}
#: how often each class gets a cell (Compact and Sandy most common).
CLASS_WEIGHTS = np.array([0.22, 0.1, 0.12, 0.2, 0.12, 0.12, 0.12])


def _noise(rng: np.random.Generator, gx, gz, scale: float) -> np.ndarray:
    """Value noise in [-1, 1] on ground coordinates (metres): a random lattice at ``scale``
    sampled with bilinear interpolation (Perlin-like blobs without the gradients)."""
    n = 96
    lattice = rng.uniform(-1, 1, (n, n)).astype(np.float32)
    u = ((gx / scale) % (n - 1)).astype(np.float32)
    v = ((gz / scale) % (n - 1)).astype(np.float32)
    return cv2.remap(lattice, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def voronoi_scene(calibration: Calibration = MARTA, seed: int = 0) -> SampleFrames:
    """Raw RGB, depth and thermal frames of a Voronoi terrain for ``calibration``, drawn from
    ``seed``, and its class map (BASEPROD indices; 0 = sky)."""
    rng = np.random.default_rng([seed, 20])
    d = calibration.depth
    h, w = d.height, d.width
    rows = np.arange(h, dtype=np.float64)[:, None]
    cols = np.arange(w, dtype=np.float64)[None, :]
    cam_h, pitch, roll = rng.uniform(0.9, 1.6), np.deg2rad(rng.uniform(12, 35)), np.deg2rad(rng.uniform(-6, 6))
    # Rolled image coordinates, then the ray's downward component per unit of optical depth.
    ry = ((rows - d.cy) * np.cos(roll) + (cols - d.cx) * np.sin(roll)) / d.fy
    rx = ((cols - d.cx) * np.cos(roll) - (rows - d.cy) * np.sin(roll)) / d.fx
    down = np.sin(pitch) + np.cos(pitch) * ry
    ground = down > 0.015
    z = np.where(ground, cam_h / np.maximum(down, 1e-6) * np.cos(pitch), 0.0)
    z = np.clip(z, 0.0, 15.0)
    sky = ~ground | (z >= 15.0)
    gx, gz = rx * z, z / np.cos(pitch)  # ground-plane coordinates, metres

    # Voronoi cells on the ground: seeds over the visible patch, one class each.
    n_cells = int(rng.integers(30, 70))
    sz = rng.uniform(0.5, 15, n_cells) ** 1.5 / 15 ** 0.5  # denser near the rover
    sx = rng.uniform(-0.8, 0.8, n_cells) * (sz + 1.0)  # within the view's widening footprint
    cls = rng.choice(np.arange(1, 8), size=n_cells, p=CLASS_WEIGHTS / CLASS_WEIGHTS.sum())
    dist = (gx[..., None] - sx) ** 2 + (gz[..., None] - sz) ** 2
    # Cell boundaries wobble: add a little noise to the distance so edges are not straight.
    wobble = _noise(rng, gx + 100, gz + 100, 0.3)[..., None] * 0.5
    cell = np.argmin(dist + wobble, axis=-1)
    labels = np.where(sky, 0, cls[cell]).astype(np.uint8)

    rgb = np.empty((h, w, 3), np.float64)
    temp = np.empty((h, w), np.float64)
    relief = np.zeros((h, w), np.float64)
    ambient = rng.uniform(-4, 4)
    for c, (colour, celsius, bump, (kind, scale, contrast)) in LOOKS.items():
        m = labels == c
        if not m.any():
            continue
        jitter = rng.normal(0, 10, 3)
        if kind == "blobs":
            tex = _noise(rng, gx, gz, scale)
        elif kind == "stripes":
            a = rng.uniform(0, np.pi)
            tex = np.sin((gx * np.cos(a) + gz * np.sin(a)) * 2 * np.pi / scale + _noise(rng, gx, gz, 0.5) * 2)
        else:
            tex = _noise(rng, gx, gz, scale) * np.sign(_noise(rng, gx + 7, gz + 7, scale * 0.7))
        shade = tex[m] * contrast
        rgb[m] = np.asarray(colour, np.float64) + jitter + shade[:, None]
        temp[m] = celsius + ambient + tex[m] * 1.5 + rng.normal(0, 0.8)
        relief[m] = bump * (0.6 + 0.4 * tex[m])
    light = 0.85 + 0.3 * (cols / w) * rng.uniform(0.3, 1.0)  # the sun from one side
    rgb *= light[..., None]
    depth = np.where(sky, 0.0, z * (1.0 - relief))
    sky_rgb = np.array((150, 175, 205)) + rng.normal(0, 8, 3) - 30 * (rows / h)[..., None]  # (h, 1, 3)
    rgb[sky] = np.broadcast_to(sky_rgb, rgb.shape)[sky]
    temp[sky] = 0.0
    rgb += rng.normal(0, 5, rgb.shape)
    temp += rng.normal(0, 0.3, temp.shape)
    depth = np.where(sky, 0.0, depth + rng.normal(0, 0.006, depth.shape))

    # Thermal frame: the scene's temperature splatted into the thermal camera, holes filled.
    th = calibration.thermal
    thermal = np.zeros((th.height, th.width), np.float32)
    hit = np.zeros((th.height, th.width), np.uint8)
    full = Calibration(calibration.depth, calibration.thermal, calibration.rotation, calibration.translation, (0, w))
    u, v, valid = Registrar(full).project(depth)
    iu, iv = u[valid].astype(np.intp), v[valid].astype(np.intp)
    thermal[iv, iu] = temp[valid]
    hit[iv, iu] = 1
    thermal = np.where(hit > 0, thermal, cv2.dilate(thermal, np.ones((5, 5), np.uint8)))
    thermal = np.where(thermal == 0, np.float32(3.0), thermal)
    return SampleFrames(rgb=np.clip(rgb, 0, 255).astype(np.uint8), depth=depth.astype(np.float32),
                        thermal=thermal.astype(np.float32), labels=labels, note=VORONOI_NOTE)
