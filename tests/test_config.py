"""Rig configuration: defaults, TOML loading, and errors that name the offending key."""

from pathlib import Path

import pytest

from collect.config import DEVICE_TYPES, ConfigError, RigConfig, SimCameraConfig, SimTactileConfig


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_default_rig_is_the_simulated_rig() -> None:
    rig = RigConfig()
    assert set(rig.devices) == {"front", "wrist", "tactile", "arm", "gripper", "teleop"}
    assert isinstance(rig.devices["front"], SimCameraConfig)
    assert (rig.devices["front"].width, rig.devices["front"].height, rig.devices["front"].rate_hz) == (
        640,
        480,
        30.0,
    )
    tactile = rig.devices["tactile"]
    assert isinstance(tactile, SimTactileConfig)
    assert (tactile.width, tactile.height, tactile.rate_hz) == (320, 240, 25.0)


def test_toml_round_trip(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
name = "bench-rig"
seed = 7
[devices.front]
type = "sim-camera"
width = 320
height = 240
rate_hz = 15
[devices.wrist]
type = "sim-camera"
[devices.tactile]
type = "sim-gelsight"
[devices.arm]
type = "sim-xarm6"
""",
    )
    rig = RigConfig.from_toml(path)
    assert rig.name == "bench-rig" and rig.seed == 7
    front = rig.devices["front"]
    assert isinstance(front, SimCameraConfig)
    assert (front.width, front.height, front.rate_hz) == (320, 240, 15.0)
    assert isinstance(front.rate_hz, float)
    assert "teleop" not in rig.devices
    again = RigConfig.from_dict(rig.to_dict())
    assert again == rig


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[devices.elbow]\ntype = "sim-camera"\n', "devices.elbow"),
        ('[devices.front]\ntype = "sim-camera"\nwidht = 3\n', "devices.front.widht"),
        ('[devices.front]\ntype = "kinect"\n', "devices.front.type"),
        ('[devices.front]\ntype = "sim-camera"\nwidth = "wide"\n', "devices.front.width"),
        ('[devices.front]\ntype = "sim-camera"\nwidth = true\n', "devices.front.width"),
        ('colour = "blue"\n', "colour"),
        ('seed = "x"\n', "seed"),
        ("devices = 3\n", "devices"),
        ('[devices.front]\ntype = "sim-camera"\n', "devices.wrist"),  # a required role is missing
    ],
)
def test_bad_config_names_the_key(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        RigConfig.from_toml(write(tmp_path, text))
    assert needle in str(err.value)


def test_malformed_toml_says_where(tmp_path: Path) -> None:
    path = write(tmp_path, '[devices.front\ntype = "sim-camera"\n')
    with pytest.raises(ConfigError) as err:
        RigConfig.from_toml(path)
    assert str(path) in str(err.value) and "line 1" in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read rig config"):
        RigConfig.from_toml(tmp_path / "nope.toml")


def test_unknown_role_in_code() -> None:
    with pytest.raises(ConfigError, match=r"devices\.elbow"):
        RigConfig(devices={"elbow": SimCameraConfig()})  # type: ignore[dict-item]


def test_the_example_real_rig_parses_and_builds_without_its_sdks() -> None:
    """rigs/lab.toml, the file a lab copies: every device type real, built unopened (no SDK is imported)."""
    rig = RigConfig.from_toml(Path(__file__).parent.parent / "rigs" / "lab.toml")
    types = {role: cfg.type for role, cfg in rig.devices.items()}
    assert types == {
        "front": "realsense",
        "wrist": "realsense",
        "tactile": "gelsight-mini",
        "arm": "xarm6",
        "gripper": "xarm-gripper",
        "teleop": "target",
    }
    devices = rig.build()
    assert {s.name for d in devices.values() for s in d.streams()} >= {"front", "wrist", "tactile", "arm"}
    for swap in ("spacemouse", "free-drive"):  # the alternatives the file's comments name
        assert swap in DEVICE_TYPES
