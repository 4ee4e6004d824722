"""A small OpenFlexure-v2-shaped server on the real LabThings 1.x framework (Flask).

bloodscan's own code, written against the framework the OpenFlexure Microscope server v2 runs on
(labthings 1.3.2 from PyPI, pinned in requirements-v2.txt): the v2 routes' names and arguments
under /api/v2 (stage position and `actions/stage/move`, `actions/stage/zero`, camera
`actions/camera/ram-capture` answering the JPEG itself and `actions/camera/capture` to a capture
store with `captures/<id>`, its download and DELETE, the MJPEG stream and a snapshot,
`instrument/settings`). What the framework does is its own, not ours: an action's POST blocks up
to 1 s and answers 201 with the action (still running, or finished), action ids are UUIDs, no
`timeStarted`, the move's return value (the position) is its `output`, DELETE stops an action.
The stream's parts carry no Content-Length, as OpenFlexure's do not.

The camera is the v3 framework server's (camera_model.py): a seeded field of dark cells blurred with
the distance from a focus height, frames that cost more the more blurred
they are, `--max-fps` to starve the stream.

    python server_v2.py --port 5123 --focus-z 600 [--step-time 0.001] [--fps 10] [--max-fps 2]

prints `listening on http://127.0.0.1:PORT` once it serves.
"""

from __future__ import annotations

import argparse
import io
import logging
import threading
import time
import uuid

from flask import Response, abort, send_file
from labthings import create_app, current_action, fields
from labthings.views import ActionView, PropertyView, View

from camera_model import FocusCamera

Z_TRAVEL_STEPS = 30_000


class Stage:
    """A stage that takes `step_time` per step of its longest axis, as OpenFlexure's dummy; its
    position is updated while it moves (v2 reads the controller's)."""

    def __init__(self, step_time: float):
        self.step_time = step_time
        self.instantaneous_position = {"x": 0, "y": 0, "z": 0}
        self.lock = threading.Lock()

    @property
    def position(self) -> dict:
        return dict(self.instantaneous_position)

    def move_to(self, target: dict) -> dict:
        with self.lock:
            start = dict(self.instantaneous_position)
            displacement = {k: int(target.get(k, start[k])) - start[k] for k in "xyz"}
            if abs(start["z"] + displacement["z"]) > Z_TRAVEL_STEPS:
                raise ValueError(f"z is beyond the stage's travel of +-{Z_TRAVEL_STEPS}")
            longest = max(abs(v) for v in displacement.values())
            duration = self.step_time * longest
            t0 = time.time()
            fraction = 0.0
            action = current_action()
            while fraction < 1.0:
                if action is not None and action.stopping.is_set():
                    break
                time.sleep(0.005)
                fraction = min((time.time() - t0) / duration, 1.0) if duration > 0 else 1.0
                self.instantaneous_position = {
                    k: start[k] + int(fraction * v) for k, v in displacement.items()
                }
            return dict(self.instantaneous_position)


class Captures:
    """The capture store: JPEGs by id until deleted."""

    def __init__(self):
        self.items: dict[str, dict] = {}
        self.lock = threading.Lock()

    def add(self, jpeg: bytes, temporary: bool, base: str) -> dict:
        cid = str(uuid.uuid4())
        name = f"{cid}.jpeg"
        record = {
            "id": cid,
            "name": name,
            "temporary": temporary,
            "format": "jpeg",
            "tags": [],
            "annotations": {},
            "metadata": {"image": {"id": cid, "name": name, "format": "jpeg"}},
            "links": {
                "self": {"href": f"{base}/api/v2/captures/{cid}"},
                "download": {"href": f"{base}/api/v2/captures/{cid}/download/{name}"},
            },
        }
        with self.lock:
            self.items[cid] = {"record": record, "jpeg": jpeg}
        return record


STAGE: Stage
CAMERA: FocusCamera
CAPTURES = Captures()
BASE = ""


class PositionProperty(PropertyView):
    def get(self):
        return STAGE.position


class MoveStageAPI(ActionView):
    args = {
        "absolute": fields.Boolean(load_default=False),
        "x": fields.Int(load_default=None, allow_none=True),
        "y": fields.Int(load_default=None, allow_none=True),
        "z": fields.Int(load_default=None, allow_none=True),
    }

    def post(self, args):
        here = STAGE.position
        target = {}
        for k in "xyz":
            v = args.get(k)
            if v is None:
                target[k] = here[k]
            else:
                target[k] = v if args.get("absolute") else here[k] + v
        return STAGE.move_to(target)


class ZeroStageAPI(ActionView):
    def post(self):
        STAGE.instantaneous_position = {"x": 0, "y": 0, "z": 0}
        return STAGE.position


def _still(resize: dict | None, use_video_port: bool) -> bytes:
    size = (832, 624) if use_video_port else (3280, 2464)
    if resize:
        size = (int(resize["width"]), int(resize["height"]))
    # The video port hands over a frame at once; the still port is slow, as on a Pi (it
    # outlasts LabThings' 1 s wait), and pays the blur's cost as the stream's frames do.
    time.sleep(0.05 if use_video_port else 1.2 + CAMERA.cost_s())
    return CAMERA.frame(size)


class RamCaptureAPI(ActionView):
    args = {
        "use_video_port": fields.Boolean(load_default=True),
        "bayer": fields.Boolean(load_default=False),
        "resize": fields.Dict(load_default=None, allow_none=True),
    }

    def post(self, args):
        jpeg = _still(args.get("resize"), args.get("use_video_port", True))
        # A Response the framework hands back as it is, when the action ends within its wait.
        return Response(jpeg, mimetype="image/jpeg")


class CaptureAPI(ActionView):
    args = {
        "filename": fields.String(load_default=None, allow_none=True),
        "temporary": fields.Boolean(load_default=False),
        "use_video_port": fields.Boolean(load_default=False),
        "bayer": fields.Boolean(load_default=False),
        "resize": fields.Dict(load_default=None, allow_none=True),
        "annotations": fields.Dict(load_default=None, allow_none=True),
        "tags": fields.List(fields.String(), load_default=None, allow_none=True),
    }

    def post(self, args):
        jpeg = _still(args.get("resize"), args.get("use_video_port", False))
        return CAPTURES.add(jpeg, args.get("temporary", False), BASE)


class CaptureList(View):
    def get(self):
        with CAPTURES.lock:
            return [c["record"] for c in CAPTURES.items.values()]


class CaptureView(View):
    def get(self, id):
        with CAPTURES.lock:
            c = CAPTURES.items.get(id)
        if c is None:
            abort(404)
        return c["record"]

    def delete(self, id):
        with CAPTURES.lock:
            c = CAPTURES.items.pop(id, None)
        if c is None:
            abort(404)
        return c["record"]


class CaptureDownload(View):
    def get(self, id, filename):
        with CAPTURES.lock:
            c = CAPTURES.items.get(id)
        if c is None:
            abort(404)
        return send_file(io.BytesIO(c["jpeg"]), mimetype="image/jpeg")


class Stream:
    """The camera's frames for every stream reader, each the newest one."""

    def __init__(self):
        self.cond = threading.Condition()
        self.frame: bytes | None = None
        self.k = 0

    def add(self, jpeg: bytes):
        with self.cond:
            self.frame, self.k = jpeg, self.k + 1
            self.cond.notify_all()

    def frames(self):
        seen = self.k
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.k != seen, timeout=10)
                if self.k == seen:
                    return
                seen, jpeg = self.k, self.frame
            # No Content-Length, as OpenFlexure's stream writes its parts.
            yield b"--frame\r\nContent-Type: image/jpeg\r\n\r\n" + jpeg + b"\r\n"


STREAM = Stream()


def run_camera(fps: float):
    """Frames of the stream: each costs more the more blurred the field (see server.py)."""
    while True:
        t0 = time.time()
        cost = CAMERA.cost_s()
        jpeg = CAMERA.frame((832, 624))
        time.sleep(max(0.0, cost - (time.time() - t0)))
        STREAM.add(jpeg)
        time.sleep(max(0.0, 1.0 / fps - (time.time() - t0)))


def main() -> None:
    global STAGE, CAMERA, BASE
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=5000)
    parser.add_argument("--focus-z", type=int, default=0)
    parser.add_argument("--step-time", type=float, default=0.001)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--max-fps", type=float, default=None)
    parser.add_argument("--settings", default=None, help="accepted as server.py's; unused")
    args = parser.parse_args()
    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    STAGE = Stage(args.step_time)
    CAMERA = FocusCamera(STAGE, focus_z=args.focus_z)
    BASE = f"http://127.0.0.1:{args.port}"
    fps = min(args.fps, args.max_fps) if args.max_fps else args.fps
    threading.Thread(target=run_camera, args=(fps,), daemon=True).start()

    app, labthing = create_app(
        __name__, prefix="/api/v2", title="bloodscan v2 framework server", version="2.10.0"
    )
    labthing.add_view(PositionProperty, "/instrument/state/stage/position")
    labthing.add_view(MoveStageAPI, "/actions/stage/move")
    labthing.add_view(ZeroStageAPI, "/actions/stage/zero")
    labthing.add_view(RamCaptureAPI, "/actions/camera/ram-capture")
    labthing.add_view(CaptureAPI, "/actions/camera/capture")
    labthing.add_view(CaptureList, "/captures")
    labthing.add_view(CaptureView, "/captures/<id>")
    labthing.add_view(CaptureDownload, "/captures/<id>/download/<filename>")

    @app.route("/api/v2/streams/mjpeg")
    def mjpeg():
        return Response(STREAM.frames(), mimetype="multipart/x-mixed-replace; boundary=frame")

    @app.route("/api/v2/streams/snapshot")
    def snapshot():
        return Response(CAMERA.frame((832, 624)), mimetype="image/jpeg")

    @app.route("/api/v2/instrument/settings")
    def settings():
        return {"name": "bloodscan-v2-framework", "stage": {"type": "dummy"}}

    @app.route("/api/v2/extensions/")
    def extensions():
        # The official client lists extensions at the trailing-slash path; there are none.
        return Response("[]", mimetype="application/json")

    from werkzeug.serving import make_server

    srv = make_server("127.0.0.1", args.port, app, threaded=True)
    print(f"listening on {BASE}", flush=True)
    srv.serve_forever()


if __name__ == "__main__":
    main()
