"""Drivers of the real rig, one module per backend, each beside its config dataclass:

- `realsense`: Intel RealSense D455 colour (+ aligned depth) cameras through `pyrealsense2`.
- `gelsight`: the GelSight Mini tactile sensor, a UVC camera read through OpenCV, found by its /dev/v4l/by-id name.
- `xarm`: the UFACTORY xArm6 and its gripper through `xarm-python-sdk`, sharing one controller connection.
- `spacemouse`: a 3Dconnexion SpaceMouse teleoperation input through `pyspacemouse`.

Every driver imports its vendor SDK only when it opens (the simulated rig needs none of them) and turns the
SDK's failures into `collect.devices.DeviceError` messages that name the device, the cause and what to check.
Each module also has a `discover()` (or, for the arm, `probe(ip)`) used by `vtam doctor`, returning `Found`.
Tests drive them against fakes of the vendor SDKs (tests/fakes/), never against stubs of the drivers.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Found:
    """One device `vtam doctor` found (or looked for and could not reach)."""

    kind: str  # "camera", "tactile", "arm", "gripper", "spacemouse"
    name: str  # what the operator calls it, e.g. "Intel RealSense D455"
    ident: str  # how a rig.toml names it: serial number, /dev/v4l/by-id name, IP address, HID path
    details: dict[str, str] = field(default_factory=dict)  # firmware, USB type, mode, ...
    problems: list[str] = field(default_factory=list)  # each one says what is wrong and what to do
