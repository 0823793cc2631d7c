"""Rig configuration: which device plays each role, at what resolution and rate.

A rig is a frozen `RigConfig` holding one device config per role. Each device config is a frozen dataclass
with a `build()` (the hardware choice is a union of configs, not an if/elif factory). The default is the
simulated rig; `RigConfig.from_toml(path)` loads another one:

    name = "lab-rig-1"
    [devices.front]
    type = "sim-camera"      # one of DEVICE_TYPES
    width = 640
    height = 480
    rate_hz = 30.0
    [devices.tactile]
    type = "sim-gelsight"

Errors name the offending key (`devices.front.widht`) and list what is allowed.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from collect.devices import ROLES, Device, Role
from collect.drivers.gelsight import GelSightMiniConfig
from collect.drivers.realsense import RealSenseConfig
from collect.drivers.spacemouse import SpaceMouseConfig
from collect.drivers.xarm import XArm6Config, XArmGripperConfig
from collect.free_drive import FreeDriveTeleopConfig

if TYPE_CHECKING:
    from collect.sim.world import SimWorld


class ConfigError(ValueError):
    """A rig configuration is malformed; the message names the key and how to fix it."""


class BuildContext:
    """Resources shared by the devices of one rig while it is being built (e.g. the simulated world)."""

    def __init__(self, *, seed: int) -> None:
        self.seed = seed
        self._world: SimWorld | None = None
        self._shared: dict[str, Any] = {}

    def shared(self, key: str, factory: Callable[[], Any]) -> Any:
        """One object per key for every device of this rig that asks (e.g. the arm and the gripper share
        one controller connection, keyed by its IP)."""
        if key not in self._shared:
            self._shared[key] = factory()
        return self._shared[key]

    def sim_world(self) -> SimWorld:
        if self._world is None:
            from collect.sim.world import SimWorld

            self._world = SimWorld(seed=self.seed)
        return self._world


@dataclass(frozen=True)
class SimCameraConfig:
    """A simulated RealSense D455 colour camera rendering the tabletop scene."""

    type: ClassVar[str] = "sim-camera"
    width: int = 640  # pixels
    height: int = 480
    rate_hz: float = 30.0
    latency_ms: float = 25.0  # mean USB transfer latency added between capture and receive
    jitter_ms: float = 1.0  # std of the capture-time jitter
    drop_probability: float = 0.002  # chance that a frame never arrives (a counter gap)
    clock_offset_ms: float = 3.0  # device clock minus host clock before mapping

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.devices import SimCamera

        return SimCamera(role, self, ctx.sim_world(), seed=ctx.seed + _role_seed(role))


@dataclass(frozen=True)
class SimTactileConfig:
    """A simulated GelSight Mini: 7x9 markers on a lit gel, pressed when the gripper closes on the object."""

    type: ClassVar[str] = "sim-gelsight"
    width: int = 320
    height: int = 240
    rate_hz: float = 25.0  # the GelSight Mini's native rate; it is not 30 Hz
    latency_ms: float = 40.0
    jitter_ms: float = 2.0
    drop_probability: float = 0.005
    clock_offset_ms: float = -7.0

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.devices import SimTactile

        return SimTactile(role, self, ctx.sim_world(), seed=ctx.seed + _role_seed(role))


@dataclass(frozen=True)
class SimArmConfig:
    """A simulated xArm6 with its real kinematics and joint limits, reporting state at 100 Hz."""

    type: ClassVar[str] = "sim-xarm6"
    rate_hz: float = 100.0
    max_joint_speed: float = 1.5  # rad/s per joint
    max_step_m: float = 0.01  # per-command Cartesian clamp (the xArm servo mode's 10 mm limit)
    latency_ms: float = 2.0

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.devices import SimArm

        return SimArm(role, self, ctx.sim_world())


@dataclass(frozen=True)
class SimGripperConfig:
    """The simulated xArm gripper, polled like the real one (slow Modbus reads)."""

    type: ClassVar[str] = "sim-gripper"
    rate_hz: float = 30.0
    speed: float = 1500.0  # units per second
    latency_ms: float = 8.0

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.devices import SimGripper

        return SimGripper(role, self, ctx.sim_world())


@dataclass(frozen=True)
class ScriptedTeleopConfig:
    """A scripted operator: approach, grasp, lift, move, place, release, with randomised object positions."""

    type: ClassVar[str] = "scripted"
    speed_m_s: float = 0.12  # TCP cruise speed
    grasp_squeeze: float = 40.0  # gripper units closed past the chip's visible width (presses the gel ~1 mm)
    # a fixed gripper target to close to on any chip, touch unused (the fragile variant's vision-only bound);
    # None: the task's own grasp (the squeeze above on the easy chip, by feel on the fragile one)
    closure: float | None = None

    def __post_init__(self) -> None:
        if self.closure is not None and not 0.0 <= self.closure <= 850.0:
            raise ConfigError(
                f"scripted closure {self.closure:g} is outside the gripper's range: 0 (closed) .. 850 (open)"
            )

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.teleop import ScriptedTeleop

        return ScriptedTeleop(role, self, ctx.sim_world())


@dataclass(frozen=True)
class TargetTeleopConfig:
    """The app's target-pose input (its gizmo and keys); on the sim rig the scripted operator can take over."""

    type: ClassVar[str] = "target"
    max_speed_m_s: float = 0.25  # the commanded TCP never moves faster than this toward the target
    max_rot_speed_rad_s: float = 1.5  # ... nor turns faster than this
    autopilot: bool = True  # offer the simulated rig's scripted operator (set false on a real rig)

    def build(self, role: Role, ctx: BuildContext) -> Device:
        from collect.sim.teleop import ScriptedTeleop
        from collect.teleop import TargetTeleop

        scripted = ScriptedTeleop(role, ScriptedTeleopConfig(), ctx.sim_world()) if self.autopilot else None
        return TargetTeleop(role, self, scripted)


DeviceConfig = (
    SimCameraConfig
    | SimTactileConfig
    | SimArmConfig
    | SimGripperConfig
    | ScriptedTeleopConfig
    | TargetTeleopConfig
    # real devices, each beside its driver in collect/drivers/ (one line each)
    | XArm6Config
    | XArmGripperConfig
    | FreeDriveTeleopConfig
    | RealSenseConfig
    | SpaceMouseConfig
    | GelSightMiniConfig
)

DEVICE_TYPES: dict[str, type[DeviceConfig]] = {
    c.type: c
    for c in (
        SimCameraConfig,
        SimTactileConfig,
        SimArmConfig,
        SimGripperConfig,
        ScriptedTeleopConfig,
        TargetTeleopConfig,
        # real devices, each beside its driver in collect/drivers/ (one line each)
        XArm6Config,
        XArmGripperConfig,
        FreeDriveTeleopConfig,
        RealSenseConfig,
        SpaceMouseConfig,
        GelSightMiniConfig,
    )
}


def _role_seed(role: Role) -> int:
    return ROLES.index(role) * 1009


def _default_devices() -> dict[Role, DeviceConfig]:
    return {
        "front": SimCameraConfig(),
        "wrist": SimCameraConfig(),
        "tactile": SimTactileConfig(),
        "arm": SimArmConfig(),
        "gripper": SimGripperConfig(),
        "teleop": ScriptedTeleopConfig(),
    }


@dataclass(frozen=True)
class RigConfig:
    """The whole rig. The default is the simulated xArm6 + 2x D455 + GelSight Mini rig."""

    name: str = "sim"  # recorded into every episode
    devices: dict[Role, DeviceConfig] = field(default_factory=_default_devices)
    seed: int = 0  # seeds the simulator (object placement, noise); ignored by real devices

    def __post_init__(self) -> None:
        for role in self.devices:
            if role not in ROLES:
                raise ConfigError(f"devices.{role}: unknown device role; the roles are {', '.join(ROLES)}")
        for role in ("front", "wrist", "tactile", "arm"):
            if role not in self.devices:
                raise ConfigError(
                    f"devices.{role}: missing; a rig needs front, wrist, tactile and arm devices"
                )

    @property
    def simulated(self) -> bool:
        """The simulated rig with its scripted operator: the sim lays each episode's scene from its seed and
        judges it (a TOML of sim devices without the autopilot stands in for a real rig, judged by a person)."""
        teleop = self.devices.get("teleop")
        scripted = isinstance(teleop, ScriptedTeleopConfig) or (
            isinstance(teleop, TargetTeleopConfig) and teleop.autopilot
        )
        return isinstance(self.devices["arm"], SimArmConfig) and scripted

    def build(self) -> dict[Role, Device]:
        """Instantiate every device (unopened)."""
        ctx = BuildContext(seed=self.seed)
        return {role: cfg.build(role, ctx) for role, cfg in self.devices.items()}

    def to_dict(self) -> dict[str, Any]:
        """A plain, TOML-shaped description (recorded as episode metadata)."""
        return {
            "name": self.name,
            "seed": self.seed,
            "devices": {
                role: {"type": cfg.type, **dataclasses.asdict(cfg)} for role, cfg in self.devices.items()
            },
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "rig config") -> RigConfig:
        allowed_top = {"name", "seed", "devices"}
        for key in data:
            if key not in allowed_top:
                raise ConfigError(f"{source}: unknown key '{key}'; allowed: {', '.join(sorted(allowed_top))}")
        devices_raw = data.get("devices")
        if devices_raw is None:
            return cls(name=str(data.get("name", "sim")), seed=_int(data, "seed", source))
        if not isinstance(devices_raw, dict):
            raise ConfigError(f"{source}: 'devices' must be a table of roles, e.g. [devices.front]")
        devices: dict[Role, DeviceConfig] = {}
        for role, table in devices_raw.items():
            key = f"devices.{role}"
            if role not in ROLES:
                raise ConfigError(f"{source}: {key}: unknown device role; the roles are {', '.join(ROLES)}")
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: {key} must be a table with a 'type' key")
            devices[role] = _device_from_table(table, key=key, source=source)
        name = data.get("name", "sim")
        if not isinstance(name, str):
            raise ConfigError(f"{source}: 'name' must be a string")
        return cls(name=name, devices=devices, seed=_int(data, "seed", source))

    @classmethod
    def from_toml(cls, path: Path) -> RigConfig:
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ConfigError(f"cannot read rig config {path}: {e.strerror}") from e
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e}); fix the syntax at that line") from e
        return cls.from_dict(data, source=str(path))


def _int(data: dict[str, Any], key: str, source: str) -> int:
    value = data.get(key, 0)
    if not isinstance(value, int) or isinstance(value, bool):
        raise ConfigError(f"{source}: '{key}' must be an integer, got {value!r}")
    return value


def _device_from_table(table: dict[str, Any], *, key: str, source: str) -> DeviceConfig:
    type_name = table.get("type")
    if type_name not in DEVICE_TYPES:
        raise ConfigError(
            f"{source}: {key}.type = {type_name!r} is not a device type; choose one of {', '.join(DEVICE_TYPES)}"
        )
    cls = DEVICE_TYPES[type_name]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        if name == "type":
            continue
        if name not in fields:
            raise ConfigError(
                f"{source}: {key}.{name}: unknown option for a {type_name}; allowed: {', '.join(fields)}"
            )
        # the field's declared default, not an instance's: a config may refuse its defaults (an empty xArm ip)
        default: Any = fields[name].default
        if isinstance(default, bool) != isinstance(value, bool) or not isinstance(value, type(default) | int):
            raise ConfigError(
                f"{source}: {key}.{name} = {value!r}: expected a {type(default).__name__} like {default!r}"
            )
        kwargs[name] = type(default)(value)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{source}: {key}: {e}") from e


def interactive_sim_rig(seed: int = 0, base: RigConfig | None = None) -> RigConfig:
    """The simulated rig (`base`'s devices, e.g. cameras at another size, else the default ones) driven by the
    target input (the app's gizmo and keys), which holds the arm until told otherwise; its scripted operator is
    the autopilot, and the judge of every episode."""
    rig = RigConfig(seed=seed) if base is None else dataclasses.replace(base, seed=seed)
    return dataclasses.replace(rig, devices={**rig.devices, "teleop": TargetTeleopConfig()})
