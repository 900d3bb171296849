"""``--foxglove``: the emulator's ground truth, live in Foxglove.

The agent's live view shows what the agent saw; this one shows what was true: the vehicle's
real pose and the target's position (``foxglove.PoseInFrame`` in ``ned``, and the target
as a sphere of its size, ``foxglove.SceneUpdate``), ``sim/state`` as JSON, every camera
frame as it is put on Zenoh (``foxglove.CompressedImage`` with its
``foxglove.CameraCalibration``), and ``foxglove.FrameTransforms`` ``ned`` -> ``base_link``
-> ``camera``, so Foxglove's image and 3D panels work. Topics are under ``/truth/``
(``garbi_hil.contract.log_topics``); frames and schemas are the dive log's
(``garbi_hil.contract.log_protos``), served by the agent's own :class:`LiveView`, so
behind the same bounded front (both protocol names, at most ``MAX_VIEWERS`` connections,
no unknown channel id reaching the SDK).

The sim loop only appends to a bounded queue (:meth:`TruthView.state`,
:meth:`TruthView.frame`); a thread of ours builds the messages and hands them to the SDK,
whose server threads send them. A viewer that lags loses the oldest records (``dropped``),
never the sim loop's time; a message nobody subscribes to is not built. While nobody
subscribes to anything, the loop does not even queue, and our thread looks for a viewer
ten times a second: every wake-up takes the GIL from the loop, which costs far more than
the check on a loaded machine. Without ``--foxglove`` this module is not even imported.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from typing import Any

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.log_protos import (
    WORLD_FRAME,
    calibration_of,
    compressed_image,
    frame_transforms,
    pose_message,
    target_scene,
)
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.live_view import LiveView, LiveViewError, parse_address

__all__ = ["LiveViewError", "TruthView", "start"]

BACKLOG = 256
"""Records waiting for the view thread before the oldest go (about 2 s of lockstep)."""
POLL_S = 0.01
"""How long the view thread sleeps on an empty queue: the most a record waits."""
IDLE_POLL_S = 0.1
"""How often it looks for a viewer while nobody watches."""
TOPICS = (topics.TRUTH_STATE, topics.TRUTH_POSE, topics.TRUTH_TARGET, topics.TRUTH_SCENE,
          topics.TRUTH_TRANSFORMS, topics.TRUTH_IMAGE, topics.TRUTH_CALIBRATION)

_STATE, _FRAME = 0, 1


def start(address: str, camera: CameraParams, task: TaskParams) -> TruthView:
    """Serve on ``HOST:PORT`` (port 0: any free port); :class:`LiveViewError` if it cannot."""
    host, port = parse_address(address)
    return TruthView(LiveView(host, port, name="garbi-emulator"), camera, task)


class TruthView:
    def __init__(self, live: LiveView, camera: CameraParams, task: TaskParams | None = None,
                 backlog: int = BACKLOG):
        self.live = live
        self._camera = camera
        self._diameter_m = (task or TaskParams()).target_diameter_m
        self._queue: deque[tuple[int, Any, Any]] = deque(maxlen=backlog)
        self.dropped = 0
        """Records the view thread never got to (a lagging view)."""
        self.errors = 0
        """Records that could not be turned into messages (never expected)."""
        self.watched = True
        """Someone subscribes to a channel, or a channel is not advertised yet (its first
        record does that). Set by the view thread; the loop only reads it."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="garbi-truth-view",
                                        daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return self.live.url

    # -- the sim loop's side: one append each -------------------------------------------
    def state(self, state: dict[str, Any]) -> None:
        """A ``sim/state`` as published (the dict is not touched after this call)."""
        self._put((_STATE, state, None))

    def frame(self, jpeg: bytes, attachment: bytes) -> None:
        """A camera frame as put on Zenoh, with its attachment's bytes."""
        self._put((_FRAME, jpeg, attachment))

    def _put(self, item: tuple[int, Any, Any]) -> None:
        if not self.watched:
            return
        queue = self._queue
        if len(queue) == queue.maxlen:  # the append below pushes the oldest out
            self.dropped += 1
        queue.append(item)

    # -- the view thread's side ---------------------------------------------------------
    def _serve(self) -> None:
        queue = self._queue
        while True:
            try:
                kind, a, b = queue.popleft()
            except IndexError:
                if self._stop.is_set():
                    return
                self.watched = any(self.live.wants(t) for t in TOPICS)
                self._stop.wait(POLL_S if self.watched else IDLE_POLL_S)
                continue
            try:
                if kind == _STATE:
                    self._show_state(a)
                else:
                    self._show_frame(a, b)
            except Exception:  # noqa: BLE001 - the view must never take the emulator down
                self.errors += 1

    def _show_state(self, state: dict[str, Any]) -> None:
        live, t = self.live, int(state["wall_time_ns"])
        robot, target = state["robot"], state["target"]
        x, y, heading = robot["x_m"], robot["y_m"], robot["heading_rad"]
        if live.wants(topics.TRUTH_STATE):
            live.write_json(topics.TRUTH_STATE, state, t)
        if live.wants(topics.TRUTH_POSE):
            live.write_proto(topics.TRUTH_POSE,
                             pose_message(WORLD_FRAME, t, x, y, 0.0, 0.0, 0.0, heading), t)
        if live.wants(topics.TRUTH_TARGET):
            live.write_proto(topics.TRUTH_TARGET,
                             pose_message(WORLD_FRAME, t, target["x_m"], target["y_m"], 0.0,
                                          0.0, 0.0, 0.0), t)
        if live.wants(topics.TRUTH_SCENE):
            live.write_proto(topics.TRUTH_SCENE, target_scene(t, target["x_m"], target["y_m"],
                                                              self._diameter_m), t)
        if live.wants(topics.TRUTH_TRANSFORMS):
            live.write_proto(topics.TRUTH_TRANSFORMS,
                             frame_transforms(t, x, y, heading, self._camera), t)

    def _show_frame(self, jpeg: bytes, attachment: bytes) -> None:
        live = self.live
        image, calibration = (live.wants(topics.TRUTH_IMAGE),
                              live.wants(topics.TRUTH_CALIBRATION))
        if not (image or calibration):
            return
        t = int(json.loads(attachment)["wall_time_ns"])  # our own attachment: no checks
        if image:
            live.write_proto(topics.TRUTH_IMAGE, compressed_image(jpeg, t), t)
        if calibration:  # with every frame, so a late viewer can project at once
            live.write_proto(topics.TRUTH_CALIBRATION, calibration_of(self._camera, t), t)

    # -- the end ------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        return {"url": self.url, "sent": self.live.sent,
                "dropped": self.dropped + self.live.dropped, "errors": self.errors,
                "viewers_refused": self.live.front.refusals()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.live.close()
