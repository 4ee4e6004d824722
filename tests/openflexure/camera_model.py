"""The simulated camera both framework servers share (server.py on LabThings-FastAPI, server_v2.py
on LabThings 1.x), as OpenFlexure's own simulated camera behaves: a seeded field of dark cells
blurred by a Gaussian whose width grows with the distance of the stage's z from a focus height
(sigma = |dz|/50 px, half the real one's rate: see BLUR_PX_PER_STEP), so JPEG size peaks at
focus; and a frame that costs time growing with the real camera's blur (3 ms in focus, ~0.13 s
at 300 steps, ~0.8 s at 1,900), so a stream slows with defocus as that camera's does.

No framework here: the stage is anything with an `instantaneous_position` dict.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, ImageFilter

# Blur sigma in pixels per step of defocus (lores 320x240), and the defocus within which the blur
# is under half a pixel: the simulation's depth of field, in steps. Half OpenFlexure's simulated
# camera's rate (sigma = |z|/25 px): at that rate a still's JPEG size is a one-image cusp (51 kB
# in focus, 37 kB 10 steps out, flat from 20), which no stack can be centred on by its sizes.
BLUR_PX_PER_STEP = 0.02
DOF_STEPS = 25
# What a frame costs to make, s: in focus, and per pixel of the real simulated camera's blur
# (sigma = |z|/25 px; it was measured at 3 ms in focus, 98 ms at 300 steps, 400 ms at 1,000,
# 800 ms at 1,900), so the stream slows with defocus as that camera's does.
FRAME_COST_S = 0.003
FRAME_COST_S_PER_PX = 0.0103
COST_SIGMA_PX_PER_STEP = 0.04


class FocusCamera:
    """A field of cells seen through a stage whose z blurs it away from `focus_z`."""

    def __init__(self, stage, focus_z: int, seed: int = 1):
        self.stage = stage
        self.focus_z = focus_z
        rng = np.random.default_rng(seed)
        # Dark, cell-sized discs on a bright field, larger than the stage's x/y travel needs.
        self.field = np.full((1200, 1600), 230, dtype=np.uint8)
        for _ in range(900):
            cx, cy, r = rng.uniform(12, 1588), rng.uniform(12, 1188), rng.uniform(4, 12)
            x0, y0 = int(cx - r), int(cy - r)
            yy, xx = np.mgrid[y0 : int(cy + r) + 1, x0 : int(cx + r) + 1]
            disc = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
            self.field[yy[disc], xx[disc]] = rng.integers(40, 120)

    def cost_s(self) -> float:
        """What the next frame costs to make, s: more the more blurred the field."""
        dz = abs(self.stage.instantaneous_position["z"] - self.focus_z)
        return FRAME_COST_S + FRAME_COST_S_PER_PX * dz * COST_SIGMA_PX_PER_STEP

    def frame(self, size: tuple[int, int]) -> bytes:
        """The field where the stage is now, at `size`, as a JPEG."""
        pos = self.stage.instantaneous_position
        # 1 step of x/y is a tenth of a field pixel here; wrap around the field.
        x0 = int(pos["x"] / 10) % (1600 - 640)
        y0 = int(pos["y"] / 10) % (1200 - 480)
        crop = Image.fromarray(self.field[y0 : y0 + 480, x0 : x0 + 640]).resize(size)
        # Beyond ~12 px (lores) the field is featureless anyway; the cap keeps frames cheap (the
        # cost is charged by `cost_s`).
        sigma = min(abs(pos["z"] - self.focus_z) * BLUR_PX_PER_STEP, 12.0) * size[0] / 320
        if sigma > 0.3:
            crop = crop.filter(ImageFilter.GaussianBlur(sigma))
        out = io.BytesIO()
        crop.convert("RGB").save(out, format="JPEG", quality=90)
        return out.getvalue()
