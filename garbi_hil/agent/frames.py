"""Frames: each camera sample validated, decoded, measured and fed to the feature tracker.

A sample is checked against the contract before anything is decoded: the attachment with
``FrameAttachment.parse``, the JPEG's size from its header with ``check_jpeg`` (so an
8000 x 8000 frame is refused without being decoded). A refused frame is counted by kind in
the tally and described on ``/agent/link``; it never reaches the tracker and never ends the
dive. Any peer on the vehicle network can publish on the image key.

With ``--camera`` other than ``zenoh`` the frames come from a source of
``garbi_hil.agent.camera_source`` instead (H.264 on BlueOS's Zenoh key, RTP, RTSP):
:meth:`Frames.poll_source` logs every access unit as ``foxglove.CompressedVideo`` and feeds
each decoded frame to the same detector and tracker. Such a stream has no ``seq`` and no
episode count: frames are numbered as they decode, belong to the episode current when they
arrive, and the stream's own clock times the derivatives.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from garbi_hil.agent import perception
from garbi_hil.agent.clock import Clock
from garbi_hil.agent.records import Records, Tally
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import MAX_FRAME_SEQ_GAP, FrameAttachment, check_jpeg
from garbi_hil.core.camera import view_from_image
from garbi_hil.core.params import CameraParams, GarbiParams
from garbi_hil.validation import as_bytes

CAMERA_CACHE = 8
"""Camera geometries kept for frame sizes seen (a peer could send many sizes)."""


@dataclass(frozen=True)
class Frame:
    seq: int
    sim_time_s: float
    capture_ns: int
    arrival_ns: int
    reset_count: int
    detection: perception.Detection


class Frames:
    """The newest usable frame and the observation the tracker builds from all of them."""

    def __init__(self, params: GarbiParams, records: Records, tally: Tally, clock: Clock,
                 perception_config: perception.PerceptionConfig | None = None,
                 source: Any = None, intrinsics: Any = None):
        self.params = params
        self.source = source
        """A ``camera_source`` frame source, or None for the JPEG contract."""
        self.intrinsics = intrinsics
        """``intrinsics.Intrinsics`` of a real camera, or None for GARBI's model."""
        self._video_seq = -1
        self._dropped_seen = 0
        self._resyncs_seen = 0
        self.records = records
        self.tally = tally
        self.clock = clock
        self.config = perception_config or perception.PerceptionConfig()
        self.tracker = perception.FeatureTracker(params.camera, params.task)
        self.last_frame: Frame | None = None
        """The newest frame of the current episode (None until one arrives)."""
        self.last_seq: int | None = None
        """``seq`` of the newest frame of the current episode (or an earlier one)."""
        self.episode_reset_count: int | None = None
        """Frames of an older episode than this are logged but not used."""
        self._cameras: dict[tuple[int, int], CameraParams] = {}

    def forget(self) -> None:
        """A new vehicle: its frames start a new sequence and a new clock."""
        self.last_frame = None
        self.last_seq = None
        self.episode_reset_count = None

    @property
    def camera_text(self) -> str:
        """Where frames come from, for messages."""
        return self.source.spec_text if self.source is not None else ""

    def camera_for(self, width: int, height: int) -> CameraParams:
        key = (width, height)
        cam = self._cameras.get(key)
        if cam is None:
            if len(self._cameras) >= CAMERA_CACHE:
                self._cameras.clear()
            if self.intrinsics is not None:
                cam = self.intrinsics.camera(self.params.camera, width, height)
            else:
                cam = dataclasses.replace(self.params.camera, image_width_px=width,
                                          image_height_px=height)
            self._cameras[key] = cam
        return cam

    # ------------------------------------------------------------ H.264 sources
    def poll_source(self) -> None:
        """Everything the frame source has decoded since the last call."""
        source = self.source
        if source is None:
            return
        units, errors = source.take()
        for exc in errors:
            self.records.bad_input(exc, topics.CAMERA_VIDEO)
        for unit in units:
            if unit.image is not None:
                self._on_image(unit)
            else:  # logged all the same: the log plays back as the camera sent it
                self.records.video(unit.data, unit.stamp_ns, unit.arrival_ns)
        counts = source.stream.counts
        dropped = counts.dropped
        if dropped != self._dropped_seen:
            self.tally.frames_dropped += dropped - self._dropped_seen
            self._dropped_seen = dropped
        if counts.resyncs != self._resyncs_seen:
            self._resyncs_seen = counts.resyncs
            self.records.link("video_resync", resyncs=counts.resyncs, lost=counts.lost,
                              damaged=counts.damaged, waited=counts.waiting)

    def _on_image(self, unit: Any) -> None:
        t0 = self.clock.perf_ns()
        image = unit.image
        height, width = image.shape[:2]
        if self.last_frame is None and self._video_seq < 0:
            self._calibration(width, height, unit.arrival_ns)
        camera = self.camera_for(width, height)
        detection = perception.detect(image, camera, self.params.task, self.config)
        shift = self.intrinsics.centre_shift(width) if self.intrinsics is not None else 0.0
        if shift and detection.found:  # the core's model has the principal point centred
            fx, fy = view_from_image(detection.u_px - shift, detection.radius_px, camera,
                                     self.params.task)
            detection = dataclasses.replace(detection, fx=fx, fy=fy, visible=abs(fy) <= 1.0)
        self._video_seq += 1
        reset_count = self.episode_reset_count or 0
        frame = Frame(self._video_seq, unit.stream_time_s, unit.age_from_ns, unit.arrival_ns,
                      reset_count, detection)
        self.tally.frames_received += 1
        self.last_seq = frame.seq
        self._track(frame)
        took_us = (self.clock.perf_ns() - t0) / 1000.0
        sim_ns = int(frame.sim_time_s * 1e9)
        self.records.video(unit.data, unit.stamp_ns, unit.arrival_ns, sim_ns)
        self.records.log.write_json(topics.DETECTION, topics.detection_record(
            frame.seq, frame.sim_time_s, reset_count, frame.capture_ns, unit.arrival_ns,
            took_us, True, detection.to_dict()), unit.arrival_ns, sim_ns)

    def _calibration(self, width: int, height: int, time_ns: int) -> None:
        """The intrinsics the agent uses, as Foxglove's camera model, once the stream has
        told the frame size (a real camera answers no camera/info)."""
        intr = self.intrinsics
        if intr is None:
            f = self.camera_for(width, height).focal_length_px
            fx = fy = f
            cx, cy = width / 2.0, height / 2.0
        else:
            fx, fy = intr.fx, intr.fy
            cx = width / 2.0 if intr.cx is None else intr.cx
            cy = height / 2.0 if intr.cy is None else intr.cy
        self.records.calibration({"width": width, "height": height, "fx": fx, "fy": fy,
                                  "cx": cx, "cy": cy}, time_ns)

    def on_sample(self, arrival_ns: int, sample: Any) -> Frame | None:
        """Handle one ``camera/image`` sample; the frame, or None if it was refused."""
        t0 = self.clock.perf_ns()
        jpeg = as_bytes(sample.payload)
        try:
            meta = FrameAttachment.parse(sample.attachment)
            check_jpeg(jpeg, meta)
            image = perception.decode_jpeg(jpeg)
            if image is None or image.shape[:2] != (meta.height, meta.width):
                raise ContractError("camera frame", "the JPEG does not decode to the size "
                                    "its header gives")
        except ContractError as exc:
            self.records.bad_input(exc, topics.CAMERA_IMAGE)
            return None
        detection = perception.detect(image, self.camera_for(meta.width, meta.height),
                                      self.params.task, self.config)
        frame = Frame(meta.seq, meta.sim_time_s, meta.wall_time_ns, arrival_ns,
                      meta.reset_count, detection)
        self.tally.frames_received += 1
        current = self.episode_reset_count is None or \
            meta.reset_count >= self.episode_reset_count
        if current:  # a frame of an older episode says nothing about drops now
            self._count_sequence(meta.seq)
            self._track(frame)
        took_us = (self.clock.perf_ns() - t0) / 1000.0
        # logged after the work that matters for control
        self.records.frame(jpeg, frame.capture_ns, arrival_ns, int(frame.sim_time_s * 1e9),
                           topics.detection_record(
                               frame.seq, frame.sim_time_s, frame.reset_count,
                               frame.capture_ns, arrival_ns, took_us, current,
                               detection.to_dict()))
        return frame

    def _count_sequence(self, seq: int) -> None:
        last = self.last_seq
        self.last_seq = seq
        if last is None or seq == last + 1:
            return
        gap = seq - last - 1
        if 0 < gap <= MAX_FRAME_SEQ_GAP:
            self.tally.frames_dropped += gap
        elif gap != 0 and gap != -1:  # -1: the same frame again
            # A jump too large to be drops, or a step back: a new vehicle, or a forged
            # frame; counting it as drops would bury the real ones.
            self.tally.seq_discontinuities += 1
            self.records.link("frame_seq_jump", previous=last, seq=seq)

    def _track(self, frame: Frame) -> None:
        last = self.last_frame
        tracker = self.tracker
        if (last is None or frame.reset_count != last.reset_count
                or tracker.last_time_s is None or frame.sim_time_s < tracker.last_time_s):
            tracker.start(frame.sim_time_s, frame.detection)  # new episode or vehicle clock
        else:
            tracker.update(frame.sim_time_s, frame.detection)
        self.last_frame = frame
