"""Protobuf messages of an episode file: Foxglove's schemas where one fits, typed `vtam.*` messages otherwise.

Images are `foxglove.CompressedImage`, camera intrinsics `foxglove.CameraCalibration` and the arm's link poses
`foxglove.FrameTransforms`, so Foxglove and Rerun show them as they are. Arm, gripper and teleop samples are
typed `vtam.*` messages built here from a descriptor (no generated code to keep in sync); their full schema is
embedded in every file, so any protobuf reader decodes them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration as CameraCalibrationMsg
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap_protobuf.schema import build_file_descriptor_set

from collect.devices import ArmState, CameraCalibration, Frame, GripperState, TeleopCommand
from collect.geometry import matrix_to_quat_xyzw

_F = descriptor_pb2.FieldDescriptorProto
_FIELDS: dict[str, list[tuple[str, int, str]]] = {
    # name: [(field, number, type)]; "repeated double" fields carry fixed-length vectors
    "ArmState": [
        ("timestamp", 1, "timestamp"),
        ("joints", 2, "repeated double"),  # rad, J1..J6
        ("joint_velocities", 3, "repeated double"),  # rad/s
        ("tcp_position", 4, "repeated double"),  # m, base frame
        ("tcp_orientation", 5, "repeated double"),  # quaternion x, y, z, w
        ("mode", 6, "int32"),
        ("state", 7, "int32"),
        ("error_code", 8, "int32"),
        ("frame_counter", 9, "uint64"),
    ],
    "GripperState": [
        ("timestamp", 1, "timestamp"),
        ("position", 2, "double"),  # 0 closed .. 850 open
        ("target", 3, "double"),
        ("frame_counter", 4, "uint64"),
    ],
    "TeleopCommand": [
        ("timestamp", 1, "timestamp"),
        ("tcp_position", 2, "repeated double"),  # m, target in the base frame
        ("tcp_orientation", 3, "repeated double"),  # quaternion x, y, z, w
        ("gripper", 4, "double"),  # target, 0 closed .. 850 open
        ("joints", 5, "repeated double"),  # rad; empty when the input gave a Cartesian target only
        ("source", 6, "string"),
        ("phase", 7, "string"),  # the scripted operator's phase, empty otherwise
        ("tick", 8, "uint64"),  # control-loop tick; gaps are missed ticks
        ("sent_joints", 9, "repeated double"),  # rad: the joint target the driver sent; empty if rejected
    ],
}
_TYPES = {
    "double": (_F.TYPE_DOUBLE, _F.LABEL_OPTIONAL),
    "repeated double": (_F.TYPE_DOUBLE, _F.LABEL_REPEATED),
    "int32": (_F.TYPE_INT32, _F.LABEL_OPTIONAL),
    "uint64": (_F.TYPE_UINT64, _F.LABEL_OPTIONAL),
    "string": (_F.TYPE_STRING, _F.LABEL_OPTIONAL),
}


def _build_classes() -> dict[str, Any]:
    pool = descriptor_pool.Default()
    name = "vtam/rig.proto"
    try:
        pool.FindFileByName(name)
    except KeyError:
        file = descriptor_pb2.FileDescriptorProto(
            name=name, package="vtam", syntax="proto3", dependency=[timestamp_pb2.DESCRIPTOR.name]
        )
        for message, fields in _FIELDS.items():
            proto = file.message_type.add(name=message)
            for field, number, kind in fields:
                if kind == "timestamp":
                    proto.field.add(
                        name=field,
                        number=number,
                        type=_F.TYPE_MESSAGE,
                        label=_F.LABEL_OPTIONAL,
                        type_name=".google.protobuf.Timestamp",
                    )
                else:
                    type_, label = _TYPES[kind]
                    proto.field.add(name=field, number=number, type=type_, label=label)
        pool.Add(file)
    return {m: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"vtam.{m}")) for m in _FIELDS}


_CLASSES = _build_classes()
ArmStateMsg = _CLASSES["ArmState"]
GripperStateMsg = _CLASSES["GripperState"]
TeleopCommandMsg = _CLASSES["TeleopCommand"]

LINK_FRAMES = ("link_base", "link1", "link2", "link3", "link4", "link5", "link6")


def schema_bytes(message_class: Any) -> bytes:
    """The serialized FileDescriptorSet MCAP stores as a protobuf channel's schema."""
    return bytes(build_file_descriptor_set(message_class).SerializeToString())


def decode_image(data: bytes) -> np.ndarray:
    """The (H, W, 3) uint8 RGB image of a CompressedImage's JPEG/PNG payload; ValueError if undecodable."""
    import cv2

    rgb = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    if rgb is None:
        raise ValueError(f"cannot decode a {len(data)}-byte image payload (corrupt or not JPEG/PNG)")
    return np.asarray(rgb)


def _timestamp(ns: int) -> timestamp_pb2.Timestamp:
    return timestamp_pb2.Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def compressed_image(frame: Frame, *, frame_id: str, data: bytes, fmt: str) -> bytes:
    msg = CompressedImage(
        timestamp=_timestamp(frame.stamp.capture_ns), frame_id=frame_id, data=data, format=fmt
    )
    return bytes(msg.SerializeToString())


def arm_state(sample: ArmState) -> bytes:
    msg = ArmStateMsg(
        timestamp=_timestamp(sample.stamp.capture_ns),
        joints=sample.joints.tolist(),
        joint_velocities=sample.joint_velocities.tolist(),
        tcp_position=sample.tcp_position.tolist(),
        tcp_orientation=matrix_to_quat_xyzw(sample.tcp_rotation).tolist(),
        mode=sample.mode,
        state=sample.state,
        error_code=sample.error_code,
        frame_counter=sample.stamp.seq,
    )
    return bytes(msg.SerializeToString())


def gripper_state(sample: GripperState) -> bytes:
    msg = GripperStateMsg(
        timestamp=_timestamp(sample.stamp.capture_ns),
        position=sample.position,
        target=sample.target,
        frame_counter=sample.stamp.seq,
    )
    return bytes(msg.SerializeToString())


def teleop_command(sample: TeleopCommand) -> bytes:
    msg = TeleopCommandMsg(
        timestamp=_timestamp(sample.stamp.capture_ns),
        tcp_position=sample.tcp_position.tolist(),
        tcp_orientation=matrix_to_quat_xyzw(sample.tcp_rotation).tolist(),
        gripper=sample.gripper,
        joints=[] if sample.joints is None else sample.joints.tolist(),
        source=sample.source,
        phase=sample.meta.get("phase", ""),
        tick=sample.stamp.seq,
        sent_joints=[] if sample.sent_joints is None else sample.sent_joints.tolist(),
    )
    return bytes(msg.SerializeToString())


def camera_calibration(calibration: CameraCalibration, *, frame_id: str, stamp_ns: int) -> bytes:
    """`foxglove.CameraCalibration` of an image stream: its intrinsics for the raw (distorted) image, with P the
    monocular projection [K | 0] and R the identity (no rectification)."""
    k = calibration.K
    msg = CameraCalibrationMsg(
        timestamp=_timestamp(stamp_ns),
        frame_id=frame_id,
        width=calibration.width,
        height=calibration.height,
        distortion_model=calibration.distortion_model,
        D=list(calibration.D),
        K=list(k),
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0],
    )
    return bytes(msg.SerializeToString())


def camera_extrinsics(calibration: CameraCalibration, *, frame_id: str, stamp_ns: int) -> bytes:
    """The camera's measured pose as a `foxglove.FrameTransform` from its parent frame to `frame_id`."""
    pose = calibration.extrinsics
    if pose is None:
        raise ValueError(f"{frame_id}: the camera has no extrinsics to write")
    t = FrameTransform(parent_frame_id=pose.parent_frame, child_frame_id=frame_id)
    t.timestamp.CopyFrom(_timestamp(stamp_ns))
    t.translation.x, t.translation.y, t.translation.z = pose.translation
    t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = pose.rotation_xyzw
    return bytes(t.SerializeToString())


def frame_transforms(capture_ns: int, poses: tuple[np.ndarray, ...], tcp: np.ndarray) -> bytes:
    """Each link's pose relative to its parent (link_base in `world`), plus the TCP in link6."""
    msg = FrameTransforms()
    stamp = _timestamp(capture_ns)
    parents = ("world", *LINK_FRAMES[:-1])
    relative = [poses[0]] + [np.linalg.inv(poses[i - 1]) @ poses[i] for i in range(1, len(poses))]
    relative.append(np.linalg.inv(poses[-1]) @ tcp)
    for parent, child, pose in zip((*parents, "link6"), (*LINK_FRAMES, "tcp"), relative, strict=True):
        t: FrameTransform = msg.transforms.add()
        t.timestamp.CopyFrom(stamp)
        t.parent_frame_id = parent
        t.child_frame_id = child
        t.translation.x, t.translation.y, t.translation.z = (float(v) for v in pose[:3, 3])
        q = matrix_to_quat_xyzw(pose[:3, :3])
        t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = (float(v) for v in q)
    return bytes(msg.SerializeToString())


__all__ = [
    "LINK_FRAMES",
    "ArmStateMsg",
    "CameraCalibrationMsg",
    "CompressedImage",
    "FrameTransform",
    "FrameTransforms",
    "GripperStateMsg",
    "TeleopCommandMsg",
    "arm_state",
    "camera_calibration",
    "camera_extrinsics",
    "compressed_image",
    "decode_image",
    "frame_transforms",
    "gripper_state",
    "schema_bytes",
    "teleop_command",
]
