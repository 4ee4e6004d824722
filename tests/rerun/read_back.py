"""A Rerun recording read back with the Rerun SDK's own reader (rerun-sdk 0.36.3, the wheel whose
CLI verifies recordings): what each entity holds, for the Rust test to judge.

Usage: read_back.py FILE.rrd

Prints one JSON object: for each entity with encoded images, the SHA-256 and media type of every
image in it; for each entity, its rows and timelines, and how many rows have a `z_steps` time.
"""

import hashlib
import json
import sys

from rerun.experimental import RrdReader


def main() -> None:
    reader = RrdReader(sys.argv[1])
    images: dict[str, list[str]] = {}
    media: set[str] = set()
    entities: dict[str, dict] = {}
    for chunk in reader.stream():
        path = chunk.entity_path
        batch = chunk.to_record_batch()
        names = batch.schema.names
        e = entities.setdefault(path, {"rows": 0, "rows_with_z": 0, "timelines": set()})
        e["rows"] += batch.num_rows
        e["timelines"].update(chunk.timeline_names)
        if "z_steps" in names:
            e["rows_with_z"] += batch.num_rows - batch.column("z_steps").null_count
        if "EncodedImage:blob" in names:
            for cell in batch.column("EncodedImage:blob").to_pylist():
                for blob in cell or []:
                    images.setdefault(path, []).append(hashlib.sha256(bytes(blob)).hexdigest())
        if "EncodedImage:media_type" in names:
            for cell in batch.column("EncodedImage:media_type").to_pylist():
                media.update(cell or [])
    for e in entities.values():
        e["timelines"] = sorted(e["timelines"])
    print(json.dumps({"images": images, "media_types": sorted(media), "entities": entities}))


if __name__ == "__main__":
    main()
