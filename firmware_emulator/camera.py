"""The camera pipeline: captures rendered to JPEG, held back by the mismatch's camera
latency, published on Zenoh with their attachment (``contract.messages.FrameAttachment``).

A capture (from :meth:`firmware_emulator.vehicle_sim.VehicleSim.captures_until`) is
rendered when it is taken; with ``camera_latency_s`` its JPEG waits in a queue until the
simulated time of its release. Dropped captures (``frame_drop_prob``) are counted and leave
a gap in ``seq``. The frame of a reset (the new episode's t = 0) bypasses latency and drops.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import replace

from firmware_emulator.host import SimView
from firmware_emulator.renderer import Renderer, RenderOptions
from firmware_emulator.vehicle_sim import US, Capture, VehicleSim
from garbi_hil.contract.messages import FrameAttachment
from garbi_hil.contract.zenoh_keys import VehicleKeys


class CameraPipeline:
    def __init__(self, sim: VehicleSim, options: RenderOptions, seed: int, publish):
        """``publish(jpeg, attachment_bytes)`` puts one frame on Zenoh."""
        self.sim = sim
        self.options = options
        self._seed = seed
        self._publish = publish
        self.renderer = Renderer(sim.nominal.camera, sim.nominal.task,
                                 self._effective(options), seed)
        self.pending: deque[tuple[int, bytes, FrameAttachment, object]] = deque()
        self.video = None
        """``video(bgr, attachment)`` gets each published frame's image as well (the H.264
        outputs, ``firmware_emulator.video``), at the moment its JPEG goes out."""
        self.frames_published = 0
        self.frames_dropped = 0
        self.last_frame_seq = -1

    def _effective(self, options: RenderOptions) -> RenderOptions:
        """The options with the mismatch's extra sensor noise added in quadrature."""
        extra = self.sim.mismatch.camera_noise_std
        return replace(options, noise_std=math.hypot(options.noise_std, extra)) if extra \
            else options

    def set_options(self, options: RenderOptions) -> None:
        """New rendering options from the next frame on (cheap: see the renderer)."""
        self.options = options
        self.renderer = self.renderer.with_options(self._effective(options))

    def publish(self, cap: Capture, immediate: bool = False) -> None:
        if cap.dropped and not immediate:
            self.frames_dropped += 1
            return
        image = self.renderer.render(cap.vehicle, cap.target_xy)
        jpeg = self.renderer.encode(image)
        cam = self.sim.nominal.camera
        attachment = FrameAttachment(seq=cap.seq, sim_time_s=cap.time_us / US,
                                     wall_time_ns=time.time_ns(),
                                     reset_count=cap.reset_count,
                                     width=cam.image_width_px, height=cam.image_height_px)
        latency_us = int(round(self.sim.mismatch.camera_latency_s * US))
        if latency_us > 0 and not immediate:
            self.pending.append((cap.time_us + latency_us, jpeg, attachment, image))
        else:
            self._put(jpeg, attachment, image)

    def next_release_us(self) -> int | None:
        return self.pending[0][0] if self.pending else None

    def release(self, up_to_us: int) -> None:
        while self.pending and self.pending[0][0] <= up_to_us:
            _, jpeg, attachment, image = self.pending.popleft()
            self._put(jpeg, attachment, image)

    def clear(self) -> None:
        """Forget frames still in the latency queue (they belong to the old episode)."""
        self.pending.clear()

    def _put(self, jpeg: bytes, attachment: FrameAttachment, image) -> None:
        self._publish(jpeg, attachment.to_bytes())
        if self.video is not None:
            self.video(image, attachment)
        self.frames_published += 1
        self.last_frame_seq = attachment.seq


def camera_info(sim: SimView, keys: VehicleKeys) -> dict:
    """The ``camera/info`` payload (see docs/interfaces.md)."""
    cam, task = sim.nominal.camera, sim.nominal.task
    f = cam.focal_length_px
    return {"width": cam.image_width_px, "height": cam.image_height_px, "fx": f, "fy": f,
            "cx": cam.image_width_px / 2.0, "cy": cam.image_height_px / 2.0,
            "hfov_deg": cam.horizontal_fov_deg,
            "vfov_deg": math.degrees(2.0 * math.atan(cam.image_height_px / 2.0 / f)),
            "rate_hz": cam.frame_rate_hz, "format": "jpeg", "key": keys.image,
            "target_diameter_m": task.target_diameter_m}
