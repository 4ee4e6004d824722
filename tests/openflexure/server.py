"""A small OpenFlexure-v3-shaped server on the real LabThings-FastAPI framework.

bloodscan's own code, written against the framework the OpenFlexure Microscope server v3 runs on
(labthings-fastapi 0.0.10): a stage Thing at /stage/ and a camera Thing at /camera/ with the
OpenFlexure Things' names, signatures, properties and streams (`move_relative`, `move_absolute`,
`set_zero_position`, `position` and `moving` updated when a move ends; `capture_jpeg(resolution)`,
`grab_jpeg(stream_name)`, `grab_jpeg_size`, `mjpeg_stream` and `lores_mjpeg_stream`). What the
framework does (invocations, their timestamps and logs, absolute links, blobs, 422s, MJPEG parts
without a length) is the framework's own, not ours.

The camera (camera_model.py, shared with server_v2.py) is simulated as OpenFlexure's own
simulated camera behaves: a seeded field of dark
cells, blurred by a Gaussian whose width grows with the distance of the stage's z from a focus
height, so JPEG size peaks at focus; and, as there, a frame costs time
growing with that blur (3 ms in focus, ~0.13 s at 300 steps, ~0.8 s at 1,900), so the stream
slows down with defocus: at most --fps in focus, about 1 fps far out. `--max-fps` holds the
stream lower still, as a busy Pi or a slow network does. Its depth of field (the blur is
invisible within about +-DOF_STEPS) is stated for the tests that use it. `capture_jpeg` takes
"main" or "full" only, as the real simulated camera does (it refuses "lores").

    python server.py --port 5123 --focus-z 600 [--step-time 0.001] [--fps 10] [--max-fps 2]
                     [--fault KIND --fault-after N]

`--fault` makes the server misbehave as broken hardware does, after N good moves (or stills):
`hang` (a move stops halfway and never ends until cancelled), `short` (a move completes
LOST_STEPS short of its z target and says so in `position`), `garbage` (a still is not a JPEG),
`exit` (the process dies halfway through a move, as a server that loses power).

prints `listening on http://127.0.0.1:PORT` once it serves.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from collections.abc import Mapping
from typing import Literal

import labthings_fastapi as lt
import uvicorn
from labthings_fastapi.dependencies.blocking_portal import BlockingPortal
from labthings_fastapi.outputs.blob import Blob
from labthings_fastapi.outputs.mjpeg_stream import MJPEGStreamDescriptor

from camera_model import BLUR_PX_PER_STEP, FocusCamera

# The z travel this stage allows either side of zero, steps (less than the agent's default).
Z_TRAVEL_STEPS = 30_000
# Steps a `short` move loses in z.
LOST_STEPS = 40
FAULTS = ("none", "hang", "short", "garbage", "exit")


class JPEGBlob(Blob):
    media_type: str = "image/jpeg"


class Stage(lt.Thing):
    """A stage that takes `step_time` per step of its longest axis, as OpenFlexure's dummy."""

    _axis_names = ("x", "y", "z")

    def __init__(self, step_time: float, fault: str = "none", fault_after: int = 0, **kwargs):
        super().__init__(**kwargs)
        self.step_time = step_time
        self.instantaneous_position = {"x": 0, "y": 0, "z": 0}
        self.fault = fault
        self.fault_after = fault_after
        self.moves = 0

    def _faulty(self) -> str:
        """The fault this move suffers ("none" for the first `fault_after`)."""
        self.moves += 1
        return self.fault if self.moves > self.fault_after else "none"

    @lt.thing_property
    def axis_names(self) -> list[str]:
        """The names of the stage's axes, in order."""
        return list(self._axis_names)

    position = lt.ThingProperty(
        Mapping[str, int],
        {"x": 0, "y": 0, "z": 0},
        description="Current position of the stage",
        readonly=True,
        observable=True,
    )

    moving = lt.ThingProperty(
        bool, False, description="Whether the stage is in motion", readonly=True, observable=True
    )

    @lt.thing_action
    def move_relative(
        self,
        cancel: lt.deps.CancelHook,
        block_cancellation: bool = False,
        **kwargs: Mapping[str, int],
    ):
        """Make a relative move. Keyword arguments should be axis names."""
        start = dict(self.position)
        displacement = {k: int(kwargs.get(k, 0)) for k in self._axis_names}
        target_z = start["z"] + displacement["z"]
        if abs(target_z) > Z_TRAVEL_STEPS:
            # Raised inside the action: the framework ends the invocation in error and puts
            # the message in its log, as a real stage driver's refusal would be.
            raise ValueError(f"z {target_z} is beyond the stage's travel of +-{Z_TRAVEL_STEPS}")
        longest = max(abs(v) for v in displacement.values())
        fault = self._faulty() if longest > 0 else "none"
        if fault == "short" and abs(displacement["z"]) > LOST_STEPS:
            displacement["z"] -= int(math.copysign(LOST_STEPS, displacement["z"]))
        duration = self.step_time * longest
        self.moving = True
        fraction = 0.0
        try:
            t0 = time.time()
            stalls = fault in ("hang", "exit")
            while stalls or time.time() - t0 < duration:
                if stalls and fraction >= 0.5:
                    if fault == "exit":
                        os._exit(3)
                    # Stalled: only a cancellation ends it (the framework raises from sleep).
                    cancel.sleep(0.05)
                    continue
                if block_cancellation:
                    time.sleep(0.005)
                else:
                    cancel.sleep(0.005)
                fraction = min((time.time() - t0) / duration, 1.0)
                self.instantaneous_position = {
                    k: start[k] + int(fraction * v) for k, v in displacement.items()
                }
            fraction = 1.0
        finally:
            self.moving = False
            self.position = {k: start[k] + int(fraction * v) for k, v in displacement.items()}
            self.instantaneous_position = dict(self.position)

    @lt.thing_action
    def move_absolute(
        self,
        cancel: lt.deps.CancelHook,
        block_cancellation: bool = False,
        **kwargs: Mapping[str, int],
    ):
        """Make an absolute move. Keyword arguments should be axis names."""
        displacement = {
            axis: int(pos) - self.position[axis]
            for axis, pos in kwargs.items()
            if axis in self._axis_names
        }
        self.move_relative(cancel, block_cancellation=block_cancellation, **displacement)

    @lt.thing_action
    def set_zero_position(self):
        """Make the current position zero in all axes (the stage does not move)."""
        self.position = {"x": 0, "y": 0, "z": 0}
        self.instantaneous_position = dict(self.position)


class Camera(lt.Thing):
    """A simulated camera whose field blurs with distance from `focus_z`."""

    mjpeg_stream = MJPEGStreamDescriptor()
    lores_mjpeg_stream = MJPEGStreamDescriptor()

    def __init__(
        self,
        stage: Stage,
        focus_z: int,
        seed: int = 1,
        fps: float = 10.0,
        max_fps: float | None = None,
        garbage_after: int | None = None,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.stage = stage
        self.garbage_after = garbage_after
        self.stills = 0
        self.focus_z = focus_z
        self.fps = min(fps, max_fps) if max_fps else fps
        self.model = FocusCamera(stage, focus_z, seed)
        self._stop = threading.Event()

    def __enter__(self):
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def __exit__(self, _exc_type, _exc_value, _traceback):
        self._stop.set()

    def _cost_s(self) -> float:
        return self.model.cost_s()

    def _frame(self, size: tuple[int, int]) -> bytes:
        return self.model.frame(size)

    def _run(self):
        k = 0
        while not self._stop.is_set():
            t0 = time.time()
            portal = self._labthings_blocking_portal
            # The field is taken now; the frame is ready only once its cost has passed.
            cost = self._cost_s()
            lores = self._frame((320, 240))
            # The main stream is for people; a quarter of the rate spares the CPU.
            main = self._frame((832, 624)) if k % 4 == 0 else None
            time.sleep(max(0.0, cost - (time.time() - t0)))
            if portal is not None:
                self.lores_mjpeg_stream.add_frame(lores, portal)
                if main is not None:
                    self.mjpeg_stream.add_frame(main, portal)
            k += 1
            time.sleep(max(0.0, 1.0 / self.fps - (time.time() - t0)))

    @lt.thing_action
    def capture_jpeg(self, resolution: Literal["main", "full"] = "main") -> JPEGBlob:
        """Acquire one image from the camera and return as a JPEG blob"""
        size = {"main": (832, 624), "full": (3280, 2464)}[resolution]
        time.sleep(0.05 + self._cost_s())
        self.stills += 1
        if self.garbage_after is not None and self.stills > self.garbage_after:
            return JPEGBlob.from_bytes(b"<html>camera fault</html>")
        return JPEGBlob.from_bytes(self._frame(size))

    @lt.thing_action
    def grab_jpeg(
        self, portal: BlockingPortal, stream_name: Literal["main", "lores"] = "main"
    ) -> JPEGBlob:
        """The next frame of the preview stream, as a blob (the stream is not paused)."""
        stream = self.lores_mjpeg_stream if stream_name == "lores" else self.mjpeg_stream
        return JPEGBlob.from_bytes(portal.call(stream.grab_frame))

    @lt.thing_action
    def grab_jpeg_size(
        self, portal: BlockingPortal, stream_name: Literal["main", "lores"] = "main"
    ) -> int:
        """The size of the next frame of the preview stream."""
        stream = self.lores_mjpeg_stream if stream_name == "lores" else self.mjpeg_stream
        return portal.call(stream.next_frame_size)


def add_connect_stubs(app, camera: Camera) -> None:
    """The v3 server's GET stubs that make OpenFlexure Connect take it for a v2 microscope
    (a route list, a snapshot, a name): a client that probes /api/v2 first is fooled by them."""
    from fastapi import Response

    stubs = ["/api/v2/", "/api/v2/streams/snapshot", "/api/v2/instrument/settings/name"]

    @app.get("/routes")
    def routes() -> dict[str, dict]:
        return {url: {"url": url, "methods": ["GET"]} for url in stubs}

    @app.get("/api/v2/streams/snapshot")
    def snapshot() -> Response:
        return Response(camera._frame((320, 240)), media_type="image/jpeg")

    @app.get("/api/v2/instrument/settings/name")
    def name() -> str:
        return "bloodscan-framework"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=5000)
    parser.add_argument("--focus-z", type=int, default=0)
    parser.add_argument("--step-time", type=float, default=0.001)
    parser.add_argument("--fps", type=float, default=10.0, help="the stream's rate in focus")
    parser.add_argument("--max-fps", type=float, default=None, help="hold the stream below this")
    parser.add_argument("--settings", default=None)
    parser.add_argument("--fault", choices=FAULTS, default="none")
    parser.add_argument("--fault-after", type=int, default=0)
    args = parser.parse_args()
    server = lt.ThingServer(settings_folder=args.settings)
    stage_fault = args.fault if args.fault != "garbage" else "none"
    stage = Stage(step_time=args.step_time, fault=stage_fault, fault_after=args.fault_after)
    server.add_thing(stage, "/stage/")
    garbage_after = args.fault_after if args.fault == "garbage" else None
    camera = Camera(
        stage,
        focus_z=args.focus_z,
        fps=args.fps,
        max_fps=args.max_fps,
        garbage_after=garbage_after,
    )
    server.add_thing(camera, "/camera/")
    add_connect_stubs(server.app, camera)
    config = uvicorn.Config(server.app, host="127.0.0.1", port=args.port, log_level="warning")
    srv = uvicorn.Server(config)

    def announce():
        while not srv.started:
            time.sleep(0.05)
        print(f"listening on http://127.0.0.1:{args.port}", flush=True)

    threading.Thread(target=announce, daemon=True).start()
    srv.run()


if __name__ == "__main__":
    assert math.isfinite(BLUR_PX_PER_STEP)
    main()
