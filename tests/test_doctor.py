"""`vtam doctor`: a useful report on a machine with no hardware, and the checks behind it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from collect.config import RigConfig
from collect.doctor import Report, System, check_system, run_doctor
from tests.fakes import pyrealsense2 as fake_rs


def _system(tmp_path: Path, *, libs: set[str], rules: dict[str, str], groups: set[str]) -> System:
    folder = tmp_path / "rules.d"
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in rules.items():
        (folder / name).write_text(text)
    return System(
        udev_dirs=(folder,),
        find_library=lambda name: f"/usr/lib/lib{name}.so" if name in libs else None,
        groups=lambda: groups,
        is_root=lambda: False,
    )


def test_vtam_doctor_on_a_machine_without_hardware_exits_cleanly(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "vtam", "doctor", "--data", str(tmp_path), "--seconds", "0.5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr + out.stdout
    text = out.stdout
    assert "nothing found" in text
    for section in ("system", "cameras", "tactile", "spacemouse", "arm", "disk"):
        assert f"\n{section}\n" in f"\n{text}", section
    assert "no RealSense camera found" in text and "no GelSight Mini found" in text
    assert "pass --rig rig.toml naming the xArm's IP" in text
    assert "GB free under" in text
    assert "Traceback" not in out.stderr


def test_missing_libraries_and_udev_rules_say_how_to_fix_them(tmp_path: Path) -> None:
    report = Report()
    check_system(report, _system(tmp_path, libs={"udev"}, rules={}, groups={"users"}))
    warned = {c.text.split(" ")[0]: c.fix for c in report.checks if c.status == "warn"}
    assert "apt-get install libusb-1.0-0" in warned["libusb-1.0"]
    assert "libhidapi-hidraw0" in warned["hidapi"]
    assert "libudev" not in warned
    fixes = " ".join(c.fix for c in report.checks if c.status == "warn")
    assert "99-realsense-libusb.rules" in fixes and "hidraw" in fixes and "usermod -aG video" in fixes


def test_installed_udev_rules_and_groups_are_recognised(tmp_path: Path) -> None:
    rules = {
        "99-realsense-libusb.rules": 'SUBSYSTEMS=="usb", ATTRS{idVendor}=="8086", MODE:="0666"\n',
        "99-spacemouse.rules": 'KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0666"\n',
    }
    report = Report()
    check_system(
        report, _system(tmp_path, libs={"usb-1.0", "udev", "hidapi-hidraw"}, rules=rules, groups={"video"})
    )
    assert [c for c in report.checks if c.status != "ok"] == []
    texts = " ".join(c.text for c in report.checks)
    assert "99-realsense-libusb.rules" in texts and "99-spacemouse.rules" in texts


def test_a_udev_rule_counts_only_when_it_opens_the_rigs_own_devices(tmp_path: Path) -> None:
    """Desktop rules files name Intel's and Logitech's vendor ids for other products all the time."""
    elsewhere = {
        # a camera library's list: the vendors, other products (a Logitech webcam, an Intel one)
        "60-libgphoto2-6.rules": 'ATTRS{idVendor}=="046d", ATTRS{idProduct}=="0900", MODE="0664", GROUP="plugdev"\n'
        'ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0110", MODE="0664", GROUP="plugdev"\n',
        # systemd's: hidraw nodes, but only those of security tokens
        "70-uaccess.rules": 'SUBSYSTEM=="hidraw", ENV{ID_SECURITY_TOKEN}=="1", TAG+="uaccess"\n',
        # an old librealsense file, from before the D455, plus its iio lines (another node)
        "99-realsense-libusb.rules": '# RealSense\nSUBSYSTEMS=="usb", ATTRS{idVendor}=="8086", '
        'ATTRS{idProduct}=="0b07", MODE:="0666", GROUP:="plugdev"\n'
        'KERNEL=="iio*", ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0ad5|0b5c", MODE:="0777"\n',
        "99-spacemouse.rules": 'SUBSYSTEM=="usb", ATTRS{idVendor}=="256f", MODE="0666"\n',  # not hidraw
    }
    report = Report()
    check_system(report, _system(tmp_path / "a", libs=set(), rules=elsewhere, groups={"video"}))
    warned = [c.text for c in report.checks if c.status == "warn" and "udev rule" in c.text]
    assert warned == [
        "no udev rule gives this user the RealSense D455 (8086:0b5c)",
        "no udev rule gives this user the SpaceMouse (hidraw)",
    ]
    fixes = " ".join(c.fix for c in report.checks)
    assert "current 99-realsense-libusb.rules" in fixes and 'KERNEL=="hidraw*"' in fixes

    working = {
        # librealsense's current file (a line of it), and pyspacemouse's README rule for every hidraw node
        "99-realsense-libusb.rules": 'SUBSYSTEMS=="usb", ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0b5c", \\\n'
        '    MODE:="0666", GROUP:="plugdev"\n',
        "99-hidraw-permissions.rules": 'KERNEL=="hidraw*", SUBSYSTEM=="hidraw", MODE="0664", GROUP="plugdev"\n',
    }
    report = Report()
    check_system(report, _system(tmp_path / "b", libs=set(), rules=working, groups={"video"}))
    ok = [c.text for c in report.checks if c.status == "ok" and "udev rule" in c.text]
    assert ok == [
        "udev rule for RealSense D455 (8086:0b5c): 99-realsense-libusb.rules",
        "udev rule for SpaceMouse (hidraw): 99-hidraw-permissions.rules",
    ]
    # a Logitech-made SpaceNavigator's own rule counts too
    report = Report()
    navigator = {
        "s.rules": 'KERNEL=="hidraw*", ATTRS{idVendor}=="046D", ATTRS{idProduct}=="C626", MODE="0660"\n'
    }
    check_system(report, _system(tmp_path / "c", libs=set(), rules=navigator, groups=set()))
    assert any(c.status == "ok" and "SpaceMouse" in c.text for c in report.checks)


def test_every_warning_and_failure_counts_as_a_thing_to_fix() -> None:
    report = Report()
    report.add("rates", "fail", "front: the camera is not connected; check its USB cable")  # its fix in words
    report.add("disk", "warn", "2 GB free", "free space")
    report.add("disk", "ok", "fine")
    assert report.format().endswith("2 thing(s) to fix, listed above.")
    clean = Report()
    clean.add("disk", "ok", "fine")
    assert clean.format().endswith("nothing to fix.")


def test_the_simulated_rig_is_measured_at_its_real_rates(tmp_path: Path) -> None:
    system = _system(tmp_path, libs=set(), rules={}, groups=set())
    report = run_doctor(RigConfig(), tmp_path, seconds=1.5, system=system)
    rates = {r.stream: r for r in report.rates}
    assert set(rates) >= {"front", "wrist", "tactile", "arm", "gripper"}
    for stream, nominal in (("front", 30.0), ("tactile", 25.0), ("arm", 100.0)):
        measured = rates[stream].measured_hz
        # a loaded 2-core machine slows the simulator: the bound is loose, the point is a measured rate
        assert measured is not None and 0.4 * nominal < measured < 1.3 * nominal, (stream, measured)
    assert not report.failed


def test_a_named_device_that_cannot_open_fails_the_doctor(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(
        """
name = "lab"
[devices.front]
type = "realsense"
serial = "123456789012"
[devices.wrist]
type = "sim-camera"
[devices.tactile]
type = "sim-gelsight"
[devices.arm]
type = "sim-xarm6"
"""
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "vtam",
            "doctor",
            "--rig",
            str(rig),
            "--data",
            str(tmp_path),
            "--seconds",
            "0.5",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stdout + out.stderr
    fail = [line for line in out.stdout.splitlines() if "FAIL" in line]
    assert any("123456789012" in line and "front" in line for line in fail), out.stdout


def test_detected_cameras_are_listed_with_their_problems_and_measured(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake_rs.reset()
    monkeypatch.setattr(fake_rs.context, "backend_error", None)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_rs)
    try:
        fake_rs.plug(fake_rs.FakeCamera("111122223333"))
        fake_rs.plug(fake_rs.FakeCamera("444455556666", usb="2.1"))
        system = _system(tmp_path, libs=set(), rules={}, groups=set())
        report = run_doctor(None, tmp_path, seconds=1.0, system=system)
    finally:
        fake_rs.reset()
    cameras = [c for c in report.checks if c.section == "cameras"]
    assert [c.status for c in cameras if "111122223333" in c.text] == ["ok"]
    usb2 = [c for c in cameras if "444455556666" in c.text]
    assert usb2 and usb2[0].status == "warn" and "USB" in usb2[0].text
    assert not any("nothing found" in c.text for c in report.checks)
    (rate,) = report.rates  # only the camera without problems is opened and measured
    assert rate.measured_hz is not None and 24.0 < rate.measured_hz < 36.0
    assert "camera 111122223333" in report.format()


def test_what_a_driver_noticed_while_measured_is_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A camera whose frames fall back to system time streams at full rate, but its timestamps are the host's
    receive times: the doctor says so, with the driver's fix, instead of only "30 Hz, ok"."""
    fake_rs.reset()
    monkeypatch.setattr(fake_rs.context, "backend_error", None)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_rs)
    try:
        fake_rs.plug(fake_rs.FakeCamera("111122223333")).metadata = False  # no kernel UVC metadata
        system = _system(tmp_path, libs=set(), rules={}, groups=set())
        report = run_doctor(None, tmp_path, seconds=1.0, system=system)
    finally:
        fake_rs.reset()
    (note,) = [c for c in report.checks if c.section == "rates" and "system_time" in c.text]
    assert note.status == "warn" and note.text.startswith("camera 111122223333: ")
    assert "kernel UVC metadata missing" in note.text and "udev rules" in note.text
    assert note.text in report.format()


def test_a_spacemouse_the_rig_names_must_open(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The teleop input streams nothing to measure, but the doctor still opens it: an absent or unreadable
    SpaceMouse is a failure that says what to check, before anyone tries to record with it."""
    from tests.fakes import pyspacemouse as fake_sm

    fake_sm.reset()
    monkeypatch.setitem(sys.modules, "pyspacemouse", fake_sm)
    rig = RigConfig.from_toml(_sim_rig(tmp_path, teleop='type = "spacemouse"'))
    system = _system(tmp_path, libs=set(), rules={}, groups=set())
    try:
        absent = run_doctor(rig, tmp_path, seconds=0.3, system=system)
        fake_sm.plug("SpaceMouseCompact", "/dev/hidraw3")
        present = run_doctor(rig, tmp_path, seconds=0.3, system=system)
    finally:
        fake_sm.reset()
    (fail,) = [c for c in absent.checks if c.section == "inputs"]
    assert fail.status == "fail" and fail.text.startswith("teleop: SpaceMouse not found")
    assert "udev" in fail.text and absent.failed
    (ok,) = [c for c in present.checks if c.section == "inputs"]
    assert (ok.status, ok.text) == ("ok", "teleop: SpaceMouse SpaceMouseCompact at /dev/hidraw3 opens")
    assert not present.failed


def _sim_rig(tmp_path: Path, *, teleop: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(
        '[devices.front]\ntype = "sim-camera"\nwidth = 160\nheight = 120\n'
        '[devices.wrist]\ntype = "sim-camera"\nwidth = 160\nheight = 120\n'
        '[devices.tactile]\ntype = "sim-gelsight"\n[devices.arm]\ntype = "sim-xarm6"\n'
        f'[devices.gripper]\ntype = "sim-gripper"\n[devices.teleop]\n{teleop}\n'
    )
    return path


@pytest.mark.parametrize("command", ["record", "app"])
def test_record_and_app_on_a_rig_whose_camera_is_absent_say_which_and_what_to_check(
    tmp_path: Path, command: str
) -> None:
    """The real pyrealsense2 on this machine finds no camera: both commands stop before recording anything."""
    rig = tmp_path / "rig.toml"
    rig.write_text(
        '[devices.front]\ntype = "realsense"\nserial = "123456789012"\n'
        '[devices.wrist]\ntype = "sim-camera"\n[devices.tactile]\ntype = "sim-gelsight"\n'
        '[devices.arm]\ntype = "sim-xarm6"\n'
    )
    out_dir = tmp_path / "out"
    args = {
        "record": ["--out", str(out_dir), "--seconds", "1"],
        "app": ["--data", str(out_dir), "--port", "0"],
    }
    out = subprocess.run(
        [sys.executable, "-m", "vtam", command, "--rig", str(rig), *args[command]],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stdout + out.stderr
    assert "123456789012" in out.stderr and "vtam doctor" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
    assert not list(out_dir.rglob("*.mcap"))
