#!/usr/bin/env python3
"""Independent NumPy/SciPy reference values for bloodscan-focus's metrics.

Generates the test images in this folder (deterministic, seeded) and writes reference.json with
every metric computed here from the definitions, using SciPy where OpenFlexure does
(scipy.ndimage.laplace / sobel with their default 'reflect' borders, scipy.fft.dctn).

    pip install numpy scipy pillow
    python3 focus/tests/data/reference.py     # rewrites the PNG/JPEG files and reference.json
"""
import json
import pathlib

import numpy as np
from PIL import Image
from scipy import fft, ndimage

HERE = pathlib.Path(__file__).resolve().parent


def grey(rgb):
    """Mean of R, G, B in float64, as OpenFlexure's sharpness code."""
    return rgb.astype(np.float64).mean(axis=2)


def binned(g, k):
    h, w = g.shape[0] // k * k, g.shape[1] // k * k
    return g[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3))


def dct_energy(g):
    ratios = []
    for by in range(g.shape[0] // 8):
        for bx in range(g.shape[1] // 8):
            c = fft.dctn(g[by * 8:(by + 1) * 8, bx * 8:(bx + 1) * 8], norm="ortho")
            dc2 = c[0, 0] ** 2
            ratios.append(0.0 if c[0, 0] <= 0 else ((c ** 2).sum() - dc2) / dc2)
    return float(np.mean(ratios))


def metrics(g):
    lap = ndimage.laplace(g)
    sx, sy = ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)
    mean = g.mean()
    return {
        "laplacian": float(np.mean(lap ** 2)),
        "laplacian-ofm": float(np.mean(lap ** 4)),
        "laplacian-variance": float(np.var(lap[1:-1, 1:-1])),
        "normalized-variance": float(np.var(g) / mean) if mean > 0 else 0.0,
        "brenner": float(np.mean((g[:, 2:] - g[:, :-2]) ** 2)),
        "tenengrad": float(np.mean(sx ** 2 + sy ** 2)),
        "vollath-f4": float(np.mean(0.5 * (g[:, :-2] * g[:, 1:-1] + g[:, 1:-1] * g[:, 2:]) - g[:, :-2] * g[:, 2:])),
        "dct-energy": dct_energy(g),
    }


def smear(rng, w, h):
    """Soft pink discs with pale centres on a light background, plus shot-like noise."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.full((h, w, 3), (240.0, 236.0, 238.0))
    for _ in range(14):
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(6, 11)
        d = np.hypot(xx - cx, yy - cy)
        body = np.clip((r - d) / 1.5, 0, 1) * (1 - 0.5 * np.clip((r / 3 - d) / 1.5, 0, 1))
        img -= body[..., None] * np.array([30.0, 90.0, 70.0])
    img += rng.normal(0, 4, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def main():
    rng = np.random.default_rng(20261212)
    images = {
        "cells.png": smear(rng, 96, 72),
        "noise.png": rng.integers(0, 256, (29, 37, 3), dtype=np.uint8),
        "ramp.png": np.dstack([np.tile(np.linspace(10, 240, 40), (24, 1)).round()] * 3).astype(np.uint8),
    }
    dark = rng.integers(20, 256, (16, 24, 3), dtype=np.uint8)
    dark[0:8, 8:16] = 0  # one all-black 8x8 block: dct-energy counts it as 0
    images["dark.png"] = dark
    out = {"images": {}, "binned": {}}
    for name, rgb in images.items():
        Image.fromarray(rgb).save(HERE / name)
        out["images"][name] = metrics(grey(rgb))
    for k in (2, 3):
        out["binned"][f"cells.png@{k}"] = metrics(binned(grey(images["cells.png"]), k))
    # A JPEG whose decode may differ from ours by IDCT rounding: compared loosely.
    Image.fromarray(images["cells.png"]).save(HERE / "cells.jpg", quality=90)
    decoded = np.asarray(Image.open(HERE / "cells.jpg").convert("RGB"))
    out["jpeg"] = {"cells.jpg": {**metrics(grey(decoded)), "jpeg-size": (HERE / "cells.jpg").stat().st_size}}
    (HERE / "reference.json").write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
