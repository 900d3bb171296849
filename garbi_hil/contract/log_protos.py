"""The dive log's protobuf records (Foxglove schemas), for the log and the live view alike.

Foxglove's image panel wants ``foxglove.CompressedImage`` with a ``frame_id`` and, to
project into 3D, a ``foxglove.CameraCalibration`` on the same frame; its 3D panel wants
``foxglove.FrameTransforms`` linking the frames. The frames are:

* ``ned``: the world (north, east, down), where the pose topics live;
* ``base_link``: the vehicle, at its pose in ``ned``;
* ``camera``: the forward camera, ``CameraParams.forward_offset_m`` ahead of ``base_link``,
  rotated into the optical convention (z forward, x right, y down) that
  CameraCalibration assumes.
"""

from __future__ import annotations

import math

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from garbi_hil.core.params import CameraParams

WORLD_FRAME, VEHICLE_FRAME, CAMERA_FRAME = "ned", "base_link", "camera"
OPTICAL_FROM_BODY = (0.5, 0.5, 0.5, 0.5)
"""Quaternion (x, y, z, w) taking the body frame (x forward, y right, z down) to the optical
frame (z forward, x right, y down)."""


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """(x, y, z, w) of the rotation roll about x, then pitch about y, then yaw about z."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def pose_message(frame_id: str, stamp_ns: int, x: float, y: float, z: float,
                 roll: float, pitch: float, yaw: float) -> PoseInFrame:
    msg = PoseInFrame(frame_id=frame_id)
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = quaternion_from_euler(roll, pitch, yaw)
    return msg


def compressed_image(jpeg: bytes, stamp_ns: int) -> CompressedImage:
    msg = CompressedImage(frame_id=CAMERA_FRAME, data=jpeg, format="jpeg")
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return msg


def compressed_video(data: bytes, stamp_ns: int, fmt: str = "h264") -> CompressedVideo:
    """One access unit (Annex B, one frame, SPS/PPS on key frames): Foxglove plays them."""
    msg = CompressedVideo(frame_id=CAMERA_FRAME, data=data, format=fmt)
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return msg


def camera_calibration(stamp_ns: int, width: int, height: int, fx: float, fy: float,
                       cx: float, cy: float) -> CameraCalibration:
    """Pinhole intrinsics without distortion (what ``camera/info`` gives)."""
    msg = CameraCalibration(frame_id=CAMERA_FRAME, width=width, height=height,
                            distortion_model="plumb_bob")
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    msg.D.extend([0.0] * 5)
    msg.K.extend([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    msg.R.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    msg.P.extend([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    return msg


def calibration_of(camera: CameraParams, stamp_ns: int) -> CameraCalibration:
    """The emulated camera's intrinsics, as docs/interfaces.md gives them: square pixels,
    f = (W/2) / tan(hfov/2), principal point at the image centre."""
    f = camera.focal_length_px
    w, h = camera.image_width_px, camera.image_height_px
    return camera_calibration(stamp_ns, w, h, f, f, w / 2.0, h / 2.0)


def frame_transforms(stamp_ns: int, x: float, y: float, heading_rad: float,
                     camera: CameraParams) -> FrameTransforms:
    """``ned`` -> ``base_link`` at the vehicle's pose, and ``base_link`` -> ``camera``."""
    msg = FrameTransforms()
    body = msg.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=VEHICLE_FRAME)
    body.timestamp.FromNanoseconds(int(stamp_ns))
    body.translation.x, body.translation.y, body.translation.z = x, y, 0.0
    q = quaternion_from_euler(0.0, 0.0, heading_rad)
    body.rotation.x, body.rotation.y, body.rotation.z, body.rotation.w = q
    cam = msg.transforms.add(parent_frame_id=VEHICLE_FRAME, child_frame_id=CAMERA_FRAME)
    cam.timestamp.FromNanoseconds(int(stamp_ns))
    cam.translation.x = camera.forward_offset_m
    cam.rotation.x, cam.rotation.y, cam.rotation.z, cam.rotation.w = OPTICAL_FROM_BODY
    return msg


def target_scene(stamp_ns: int, x: float, y: float, diameter_m: float) -> SceneUpdate:
    """The target as a sphere of its true size in ``ned`` (entity ``target``, replaced by
    each update), for the 3D panel."""
    msg = SceneUpdate()
    entity = msg.entities.add(frame_id=WORLD_FRAME, id="target")
    entity.timestamp.FromNanoseconds(int(stamp_ns))
    sphere = entity.spheres.add()
    sphere.pose.position.x, sphere.pose.position.y = x, y
    sphere.pose.orientation.w = 1.0
    sphere.size.x = sphere.size.y = sphere.size.z = diameter_m
    sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = 1.0, 0.45, 0.0, 1.0
    return msg
