#!/usr/bin/env python3
"""OpenFlexure's Laplacian sharpness path, timed on raw RGB8 frames written by vs_openflexure.

Usage: openflexure_laplacian.py FRAMES.raw WIDTH HEIGHT COUNT REPEATS
Prints one JSON object: the per-frame values and the best-of-REPEATS pixel rate.
The function is OpenFlexure v2's `sharpness_sum_lap2` as its code has it (grey = mean of R, G, B;
scipy.ndimage.laplace with reflect borders; mean of the 4th power), plus the paper's squared form.
"""
import json
import sys
import time

import numpy as np
from scipy import ndimage


def sharpness_sum_lap2(rgb_image):
    image_bw = np.mean(rgb_image, 2)
    image_lap = ndimage.laplace(image_bw)
    return np.mean(image_lap.astype(np.float64) ** 4)


def laplacian_squared(rgb_image):
    image_lap = ndimage.laplace(np.mean(rgb_image, 2))
    return np.mean(image_lap ** 2)


def main():
    path, w, h, n, repeats = sys.argv[1], *map(int, sys.argv[2:6])
    frames = np.fromfile(path, dtype=np.uint8).reshape(n, h, w, 3)
    out = {}
    for name, fn in (("laplacian-ofm", sharpness_sum_lap2), ("laplacian", laplacian_squared)):
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            values = [float(fn(f)) for f in frames]
            best = min(best, time.perf_counter() - t0)
        out[name] = {"values": values, "mpix_per_s": n * w * h / best / 1e6}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
