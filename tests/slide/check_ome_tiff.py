"""Opens a bloodscan OME-TIFF as pathology tools do and reports what they saw, as JSON.

tifffile: the OME-XML parsed, every pyramid level (each a halving), the physical pixel size;
OpenSlide: the slide opened, its size and a region read. Usage: check_ome_tiff.py FILE
"""
import json
import sys

import numpy as np
import openslide
import tifffile

path = sys.argv[1]
report = {}
with tifffile.TiffFile(path) as tif:
    report["is_ome"] = tif.is_ome
    report["is_bigtiff"] = tif.is_bigtiff
    series = tif.series[0]
    report["levels"] = [list(level.shape) for level in series.levels]
    full = series.levels[0].asarray()
    report["full_mean"] = float(np.mean(full))
    report["full_nonzero"] = float(np.count_nonzero(full.any(axis=-1)) / (full.shape[0] * full.shape[1]))
    smallest = series.levels[-1].asarray()
    report["smallest_mean"] = float(np.mean(smallest))
    ome = tifffile.xml2dict(tif.ome_metadata)["OME"]
    pixels = ome["Image"]["Pixels"]
    report["ome_size"] = [pixels["SizeX"], pixels["SizeY"], pixels["SizeC"]]
    report["physical_size_um"] = [pixels.get("PhysicalSizeX"), pixels.get("PhysicalSizeY")]
    report["physical_unit"] = pixels.get("PhysicalSizeXUnit")
    report["tiled"] = tif.pages[0].is_tiled
slide = openslide.OpenSlide(path)
report["openslide_vendor"] = slide.properties.get(openslide.PROPERTY_NAME_VENDOR)
report["openslide_dimensions"] = list(slide.dimensions)
report["openslide_levels"] = slide.level_count
report["openslide_mpp"] = [slide.properties.get(openslide.PROPERTY_NAME_MPP_X), slide.properties.get(openslide.PROPERTY_NAME_MPP_Y)]
w, h = slide.dimensions
region = np.asarray(slide.read_region((w // 4, h // 4), 0, (min(256, w // 2), min(256, h // 2))).convert("RGB"))
report["openslide_region_mean"] = float(region.mean())
report["tifffile_region_mean"] = float(full[h // 4:h // 4 + region.shape[0], w // 4:w // 4 + region.shape[1]].mean())
slide.close()
print(json.dumps(report))
