"""Free-drive (kinesthetic) teleoperation: the operator moves the arm by hand, the gripper from its own control.

The arm is put in free drive (the xArm's joint teaching mode 2) while this input is bound to it; every control
tick the measured joints become the command, the arm driver sends nothing and returns them as the action. The
gripper target comes from `set_gripper` (the app's slider and keys, or a script). Any arm implementing
`FreeDrivable` works: the real xArm6 and the simulated one (which, having no hand to move it, holds its pose).
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Protocol, runtime_checkable

import numpy as np

from collect.devices import Arm, ArmState, DeviceError, GripperState, Role, Stamp, StreamInfo, TeleopCommand

if TYPE_CHECKING:
    from collect.config import BuildContext

GRIPPER_RANGE = (0.0, 850.0)  # xArm gripper units: 0 closed, 850 open


@runtime_checkable
class FreeDrivable(Protocol):
    """Arms that can be moved by hand: in free drive they send nothing and return the joints they are given."""

    def free_drive(self, on: bool, *, teach_sensitivity: int = 3) -> None: ...


@dataclass(frozen=True)
class FreeDriveTeleopConfig:
    """Kinesthetic demonstrations: the operator guides the arm by hand (xArm free drive, mode 2)."""

    type: ClassVar[str] = "free-drive"
    teach_sensitivity: int = 3  # how easily the arm gives way to the hand, 1 (stiff) .. 5 (light)
    rate_hz: float = 30.0  # nominal rate of the recorded commands (the rig's control loop sets the real one)

    def __post_init__(self) -> None:
        from collect.config import ConfigError

        if not 1 <= self.teach_sensitivity <= 5:
            raise ConfigError(f"free-drive: teach_sensitivity = {self.teach_sensitivity}: use 1..5")
        if self.rate_hz <= 0:
            raise ConfigError(f"free-drive: rate_hz = {self.rate_hz}: use a positive rate")

    def build(self, role: Role, ctx: BuildContext) -> FreeDriveTeleop:
        return FreeDriveTeleop(role, self)


class FreeDriveTeleop:
    """The free-drive input: bound to the rig's arm (`collect.rig.ArmBound`), released on `close()`."""

    def __init__(self, role: Role, config: FreeDriveTeleopConfig) -> None:
        self.name = "free-drive"
        self.role = role
        self.config = config
        self._arm: FreeDrivable | None = None
        self._lock = threading.Lock()
        self._gripper = GRIPPER_RANGE[1]
        self._tick = 0

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(self.role, "teleop", self.config.rate_hz)]

    def open(self) -> None:
        pass

    def bind(self, arm: Arm) -> None:
        """Switch `arm` to free drive (the rig calls this once every device is open)."""
        if not isinstance(arm, FreeDrivable):
            raise DeviceError(
                f"{self.name}: the arm {arm.name} has no free drive; use an xarm6 (or sim-xarm6) arm with it"
            )
        arm.free_drive(True, teach_sensitivity=self.config.teach_sensitivity)
        self._arm = arm

    def close(self) -> None:
        arm, self._arm = self._arm, None
        if arm is not None:
            # a lost or faulted arm cannot switch now; it re-enters its streaming mode when resumed
            with contextlib.suppress(DeviceError):
                arm.free_drive(False)

    def set_gripper(self, value: float) -> None:
        """The gripper target, 0 (closed) .. 850 (open), from a control of its own."""
        with self._lock:
            self._gripper = float(np.clip(value, *GRIPPER_RANGE))

    def gripper_target(self) -> float:
        with self._lock:
            return self._gripper

    def next_command(self, arm: ArmState, gripper: GripperState | None, now_ns: int) -> TeleopCommand | None:
        """The measured pose is the command: the arm driver sends nothing in free drive."""
        self._tick += 1
        return TeleopCommand(
            stamp=Stamp(capture_ns=now_ns, receive_ns=now_ns, seq=self._tick),
            tcp_position=arm.tcp_position.copy(),
            tcp_rotation=arm.tcp_rotation.copy(),
            gripper=self.gripper_target(),
            joints=arm.joints.copy(),
            source="free-drive",
        )
