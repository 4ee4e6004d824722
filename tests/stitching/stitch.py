"""OpenFlexure's own tools on what bloodscan wrote: `openflexure_metadata` on one JPEG, then the
`openflexure-stitch` command line on the whole folder, as a user runs them.

Usage: stitch.py SCAN (a folder of x_y_z.jpeg, or a .zip holding one) WORK_DIR

Prints one JSON object: what openflexure_metadata read from the first image, where the
stitcher placed every image (OFMTileConfiguration.txt, pixels) beside where the metadata says
the stage was (pixels, through the metadata's own camera-stage mapping), the stitched image's
size, and the stitcher's output. The Rust test judges it.
"""

import json
import os
import re
import subprocess
import sys
import zipfile

import numpy as np
import openflexure_metadata
from PIL import Image

Image.MAX_IMAGE_PIXELS = None


def folder_of(scan: str, work: str) -> str:
    """The folder of images: SCAN itself, or the one folder its zip unpacks to."""
    if not scan.endswith(".zip"):
        return scan
    with zipfile.ZipFile(scan) as z:
        bad = z.testzip()
        if bad is not None:
            raise SystemExit(f"{scan}: entry {bad} fails its CRC")
        z.extractall(work)
    dirs = [d for d in os.listdir(work) if os.path.isdir(os.path.join(work, d))]
    if len(dirs) != 1:
        raise SystemExit(f"{scan}: expected one folder, found {dirs}")
    return os.path.join(work, dirs[0])


def main() -> None:
    scan, work = sys.argv[1], sys.argv[2]
    os.makedirs(work, exist_ok=True)
    folder = folder_of(scan, work)
    images = sorted(f for f in os.listdir(folder) if f.endswith(".jpeg"))
    if not images:
        raise SystemExit(f"{folder}: no .jpeg images")

    # The metadata reader, on one image, as the stitcher calls it.
    first = os.path.join(folder, images[0])
    comment = openflexure_metadata.load_user_metadata_from_file(first)
    stem = os.path.splitext(images[0])[0]
    csm = openflexure_metadata.get_csm(comment)
    metadata = {
        "file": images[0],
        "stage_position": openflexure_metadata.get_stage_position(stem, comment),
        "csm": None if csm is None else csm.tolist(),
        "csm_width": openflexure_metadata.get_csm_width(comment, from_openflexure=True),
        "size": openflexure_metadata.get_img_size(first),
    }

    # Where the metadata puts each image, in pixels: stage position through the inverse of the
    # image-to-stage matrix, at the calibration width (the stitcher's own reading of it).
    expected = {}
    for name in images:
        c = openflexure_metadata.load_user_metadata_from_file(os.path.join(folder, name))
        pos = openflexure_metadata.get_stage_position(os.path.splitext(name)[0], c)
        m = openflexure_metadata.get_csm(c)
        scale = openflexure_metadata.get_img_size(os.path.join(folder, name))[0] / (
            openflexure_metadata.get_csm_width(c, from_openflexure=True)
        )
        # A row vector times the inverse, as the stitcher computes it (image order: y, x).
        yx = np.array(pos, dtype=float) @ np.linalg.inv(m) * scale
        expected[name] = [float(yx[1]), float(yx[0])]

    scan_json = os.path.join(folder, "scan.json")
    sites = None
    if os.path.exists(scan_json):
        with open(scan_json, encoding="utf-8") as fp:
            sites = len(json.load(fp)["sites"])

    out = os.path.join(work, "stitched")
    run = subprocess.run(
        [
            os.path.join(os.path.dirname(sys.executable), "openflexure-stitch"),
            folder,
            "--output_dir",
            out,
            "--stitching_mode",
            "all",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    placed = {}
    config = os.path.join(out, "OFMTileConfiguration.txt")
    if os.path.exists(config):
        with open(config, encoding="utf-8") as fp:
            for line in fp:
                m = re.match(r"^(\S+); ; \(([-\d.e]+), ([-\d.e]+)\)", line)
                if m:
                    placed[m.group(1)] = [float(m.group(2)), float(m.group(3))]
    stitched = [f for f in os.listdir(out) if f.endswith("_stitched.jpg")] if os.path.isdir(out) else []
    size = None
    if stitched:
        with Image.open(os.path.join(out, stitched[0])) as img:
            size = list(img.size)
    print(
        json.dumps(
            {
                "images": images,
                "scan_json_sites": sites,
                "metadata": metadata,
                "expected_px": expected,
                "placed_px": placed,
                "stitched": stitched,
                "stitched_size": size,
                "returncode": run.returncode,
                "output": run.stdout[-4000:] + run.stderr[-4000:],
            }
        )
    )


if __name__ == "__main__":
    main()
