"""Drive a v2 OpenFlexure server with the official Python client, openflexure-microscope-client.

    python v2_client.py HOST PORT

Connects (the client reads the API root and the extension list), reads the position, moves
absolutely and relatively (waiting on each action as the client does, by its links), captures
from the video port, captures from the still port to the card, downloads and deletes it, and
reads the MJPEG stream; prints one JSON object of what it saw.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time

from PIL import Image

from openflexure_microscope_client import MicroscopeClient


def main() -> None:
    host, port = sys.argv[1], int(sys.argv[2])
    m = MicroscopeClient(host, port)
    seen: dict = {"extensions": sorted(m.extensions)}
    start = m.position
    m.move({"x": start["x"] + 150, "y": start["y"], "z": start["z"] - 300})
    seen["after_absolute"] = {k: m.position[k] - start[k] for k in "xyz"}
    m.move_rel({"x": -150, "y": 0, "z": 300})
    seen["after_relative"] = {k: m.position[k] - start[k] for k in "xyz"}
    t0 = time.time()
    image = m.capture_image()
    seen["video_port_capture"] = {"size": list(image.size), "under_1_s": time.time() - t0 < 1.0}
    # The still port, as the client says to take it: a capture on the card, then a download.
    capture = m.capture_image_to_disk({"use_video_port": False, "temporary": True})
    folder = tempfile.mkdtemp()
    path = m.download_from_id(capture["id"], folder)
    with Image.open(path) as still:
        seen["still_port_capture"] = {"size": list(still.size)}
    m.delete_image(capture["id"])
    seen["captures_left"] = len(m.list_capture_ids())
    stream = m.grab_mjpeg(timeout=1.0)
    seen["stream_has_jpeg"] = b"\xff\xd8" in stream and b"\xff\xd9" in stream
    print(json.dumps(seen, sort_keys=True))


if __name__ == "__main__":
    main()
