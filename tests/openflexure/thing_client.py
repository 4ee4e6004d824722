"""Drive an OpenFlexure-v3-shaped server with LabThings-FastAPI's own ThingClient.

    python thing_client.py http://127.0.0.1:PORT

Builds clients for /stage/ and /camera/ from the server's Thing Descriptions, reads properties,
runs actions (the client polls each invocation by its links), fetches blobs and reads the MJPEG
stream, and prints one JSON object of what it saw. The same script is run against the framework
server (tests/openflexure/server.py) and the Rust v3 double; the test compares the two.
"""

from __future__ import annotations

import json
import sys

import httpx
from labthings_fastapi.client import ThingClient


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's first SOF marker."""
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker, length = data[i + 1], int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2):
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
        i += 2 + length
    return None


def stream_frames(base: str, n: int) -> dict:
    """The first `n` frames of the lores stream: their count, whether each is a whole JPEG, and
    whether any part declared a Content-Length."""
    frames, lengths_declared = [], False
    with httpx.stream("GET", f"{base}/camera/lores_mjpeg_stream", timeout=20) as r:
        boundary = r.headers["content-type"].split("boundary=")[1].strip('"')
        buf = b""
        for chunk in r.iter_bytes():
            buf += chunk
            parts = buf.split(b"--" + boundary.encode())
            for part in parts[1:-1]:
                head, _, body = part.partition(b"\r\n\r\n")
                lengths_declared |= b"content-length" in head.lower()
                frames.append(body.rstrip(b"\r\n"))
            buf = b"--" + boundary.encode() + parts[-1]
            if len(frames) >= n:
                break
    return {
        "frames": len(frames[:n]),
        "all_jpeg": all(f.startswith(b"\xff\xd8") and f.endswith(b"\xff\xd9") for f in frames[:n]),
        "content_length": lengths_declared,
    }


def stream_rate(base: str, seconds: float = 3.0) -> float:
    """Frames per second the lores stream delivers over `seconds` (after its first frame)."""
    import time

    frames, t0 = 0, None
    with httpx.stream("GET", f"{base}/camera/lores_mjpeg_stream", timeout=20) as r:
        for chunk in r.iter_bytes():
            n = chunk.count(b"\xff\xd8")
            if n and t0 is None:
                t0, n = time.time(), n - 1
            frames += n
            if t0 is not None and time.time() - t0 >= seconds:
                break
    return frames / max(time.time() - (t0 or time.time()), 1e-9)


def main() -> None:
    base = sys.argv[1].rstrip("/")
    stage = ThingClient.from_url(f"{base}/stage/")
    camera = ThingClient.from_url(f"{base}/camera/")
    seen: dict = {
        "stage_properties": sorted(stage.thing_description["properties"]),
        "stage_actions": sorted(stage.thing_description["actions"]),
        "camera_actions": sorted(camera.thing_description["actions"]),
        "axis_names": stage.axis_names,
    }
    start = stage.position
    stage.move_relative(x=100, z=-200)
    after = stage.position
    seen["relative_move"] = {k: after[k] - start[k] for k in ("x", "y", "z")}
    stage.move_absolute(z=start["z"])
    back = stage.position
    seen["absolute_z_only"] = {k: back[k] - start[k] for k in ("x", "y", "z")}
    seen["moving_after"] = stage.moving
    stage.set_zero_position()
    seen["zeroed"] = stage.position
    blob = camera.capture_jpeg(resolution="main")
    seen["capture_main"] = jpeg_size(blob.content)
    seen["capture_media_type"] = blob.media_type
    # What OpenFlexure's simulated camera refuses: the lores stream as a still, and `wait`.
    seen["capture_resolutions"] = camera.thing_description["actions"]["capture_jpeg"]["input"][
        "properties"
    ]["resolution"]["enum"]
    for refused in ({"resolution": "lores"}, {"resolution": "main", "wait": True}):
        r = httpx.post(f"{base}/camera/capture_jpeg", json=refused)
        seen.setdefault("capture_refused", []).append([r.status_code, r.json()["detail"][0]["type"]])
    grabbed = camera.grab_jpeg(stream_name="lores")
    seen["grab_lores"] = jpeg_size(grabbed.content)
    seen["grab_size_positive"] = camera.grab_jpeg_size(stream_name="lores") > 0
    # A refused argument, as the framework refuses it.
    r = httpx.post(f"{base}/camera/capture_jpeg", json={"resize": {"width": 1, "height": 1}})
    seen["extra_argument"] = [r.status_code, r.json()["detail"][0]["type"]]
    seen["stream"] = stream_frames(base, 5)
    # The stream's rate where the stage is and 1,500 steps (75 um) further out: the real camera
    # slows down with defocus. Rates differ between servers, so they are reported apart.
    rates = {"here": stream_rate(base)}
    stage.move_relative(z=1500)
    rates["far"] = stream_rate(base)
    stage.move_relative(z=-1500)
    seen["rates"] = rates
    # The stubs that make OpenFlexure Connect take a v3 server for a v2 one.
    seen["connect_routes"] = httpx.get(f"{base}/routes").json()
    snapshot = httpx.get(f"{base}/api/v2/streams/snapshot")
    seen["connect_snapshot"] = [snapshot.status_code, jpeg_size(snapshot.content)]
    seen["connect_name_is_text"] = isinstance(
        httpx.get(f"{base}/api/v2/instrument/settings/name").json(), str
    )
    print(json.dumps(seen, sort_keys=True))


if __name__ == "__main__":
    main()
