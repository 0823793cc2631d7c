"""`vtam doctor`: what the rig PC can see and what to fix before recording.

It looks for every device the rig can use (RealSense cameras, GelSight Minis, SpaceMice, and the xArm at each
IP a rig file names), checks the system libraries the SDKs load, the udev rules and groups that give a normal
user access, and the free disk; then it opens the devices and measures each stream's real rate for a few
seconds. On a machine with no hardware it says "nothing found" and exits 0: only a device that a `--rig` file
names and that cannot be opened or read is a failure (exit 1).
"""

from __future__ import annotations

import contextlib
import ctypes.util
import fnmatch
import grp
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from collect.config import RigConfig
from collect.devices import Device, DeviceError, Noted, StreamInfo
from collect.drivers import Found

Status = Literal["ok", "warn", "fail", "info"]
UDEV_DIRS = (Path("/etc/udev/rules.d"), Path("/lib/udev/rules.d"), Path("/usr/lib/udev/rules.d"))
MIN_FREE_GB = 20.0  # below this, a day of recording does not fit


@dataclass
class Check:
    section: str  # "system", "cameras", "tactile", "arm", "spacemouse", "disk", "inputs", "rates"
    status: Status
    text: str
    fix: str = ""  # what to do, when status is warn or fail


@dataclass
class Rate:
    stream: str
    nominal_hz: float
    measured_hz: float | None  # None: not a single sample arrived
    samples: int
    dropped: int  # counter gaps
    error: str = ""


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)
    found: list[Found] = field(default_factory=list)
    rates: list[Rate] = field(default_factory=list)

    def add(self, section: str, status: Status, text: str, fix: str = "") -> None:
        self.checks.append(Check(section, status, text, fix))

    @property
    def failed(self) -> bool:
        return any(c.status == "fail" for c in self.checks)

    def format(self) -> str:
        marks = {"ok": "ok  ", "warn": "WARN", "fail": "FAIL", "info": "    "}
        lines: list[str] = []
        section = ""
        for c in self.checks:
            if c.section != section:
                section = c.section
                lines.append(f"\n{section}")
            lines.append(f"  {marks[c.status]} {c.text}")
            if c.fix and c.status in ("warn", "fail"):
                lines.append(f"       fix: {c.fix}")
        # every warning and failure is something to fix: those without a `fix` say what to do in their text
        fixes = [c for c in self.checks if c.status in ("warn", "fail")]
        lines.append("")
        if fixes:
            lines.append(f"{len(fixes)} thing(s) to fix, listed above.")
        else:
            lines.append("nothing to fix.")
        return "\n".join(lines).lstrip("\n")


@dataclass(frozen=True)
class System:
    """Where the doctor looks; tests point it at a temporary tree."""

    udev_dirs: tuple[Path, ...] = UDEV_DIRS
    find_library: Callable[[str], str | None] = ctypes.util.find_library
    groups: Callable[[], set[str]] = field(default=lambda: _user_groups())
    is_root: Callable[[], bool] = field(default=lambda: os.geteuid() == 0)


def _user_groups() -> set[str]:
    names = set()
    for gid in os.getgroups():
        with contextlib.suppress(KeyError):
            names.add(grp.getgrgid(gid).gr_name)
    return names


# ---- system ------------------------------------------------------------------------------------------------
LIBRARIES = (
    ("usb-1.0", "libusb-1.0", "pyrealsense2 (RealSense cameras)", "apt-get install libusb-1.0-0"),
    ("udev", "libudev", "pyrealsense2 (RealSense cameras)", "apt-get install libudev1"),
    ("hidapi-hidraw", "hidapi (hidraw)", "pyspacemouse (SpaceMouse)", "apt-get install libhidapi-hidraw0"),
)


@dataclass(frozen=True)
class UdevTarget:
    """A device node a rule must give this user, described by what udev matches it on."""

    what: str
    ids: tuple[
        tuple[str, str], ...
    ]  # (idVendor, idProduct) it may have: one rule covering any of them is enough
    subsystem: str  # the node's SUBSYSTEM ("usb": libusb's /dev/bus/usb node; "hidraw": hidapi's node)
    kernel: str  # a KERNEL name of such a node
    fix: str


UDEV_TARGETS = (
    UdevTarget(
        "RealSense D455 (8086:0b5c)",
        (("8086", "0b5c"),),
        "usb",
        "1-1",
        "install librealsense's current 99-realsense-libusb.rules (it lists the D455, 0b5c) into "
        "/etc/udev/rules.d, then `udevadm control --reload && udevadm trigger` and replug the cameras",
    ),
    UdevTarget(
        "SpaceMouse (hidraw)",
        # the models pyspacemouse 2.1.0 supports (its devices.toml): 3Dconnexion's vendor id, and Logitech's
        # for the older ones (SpaceNavigator, SpaceExplorer, SpacePilot, SpaceMouse Pro)
        tuple(("256f", p) for p in ("c633", "c641", "c635", "c632", "c638", "c62e", "c63a", "c652"))
        + tuple(("046d", p) for p in ("c627", "c626", "c62b", "c625", "c629")),
        "hidraw",
        "hidraw0",
        'add /etc/udev/rules.d/99-spacemouse.rules with KERNEL=="hidraw*", ATTRS{idVendor}=="256f", '
        'MODE="0660", GROUP="plugdev" (and the same for 046d), then reload udev and replug',
    ),
)
# what a rule may match on and still apply to the target's node; any other match key (ENV{ID_SECURITY_TOKEN},
# DRIVER, ...) makes the rule conditional on something this check cannot see, so it is not counted
_MATCH_KEYS = {"ACTION", "SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "DEVTYPE", "ENV{DEVTYPE}"}
_VENDOR_KEYS = {"ATTRS{idVendor}", "ATTR{idVendor}", "ENV{ID_VENDOR_ID}"}
_PRODUCT_KEYS = {"ATTRS{idProduct}", "ATTR{idProduct}", "ENV{ID_MODEL_ID}"}
_RULE_PAIR = re.compile(r'([A-Za-z_]+(?:\{[^}]*\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"')


def check_system(report: Report, system: System) -> None:
    for name, label, user, fix in LIBRARIES:
        path = system.find_library(name)
        if path:
            report.add("system", "ok", f"{label} found ({path}), needed by {user}")
        else:
            report.add("system", "warn", f"{label} not found: {user} cannot load", fix)
    rules = _udev_rules(system.udev_dirs)
    for target in UDEV_TARGETS:
        hits = [p.name for p, text in rules if any(rule_grants(line, target) for line in _rule_lines(text))]
        if hits:
            report.add("system", "ok", f"udev rule for {target.what}: {', '.join(sorted(set(hits)))}")
        else:
            report.add("system", "warn", f"no udev rule gives this user the {target.what}", target.fix)
    groups = system.groups()
    if "video" in groups or system.is_root():
        report.add("system", "ok", "this user may open video devices (GelSight Mini)")
    else:
        report.add(
            "system",
            "warn",
            "this user is not in the 'video' group: the GelSight Mini's /dev/video node may be unreadable",
            "sudo usermod -aG video $USER, then log out and in again",
        )


def rule_grants(line: str, target: UdevTarget) -> bool:
    """Whether one udev rule line gives users access (MODE, GROUP, OWNER or the uaccess tag) to `target`'s node.

    A rule naming the vendor alone counts, one naming other products of that vendor (a camera library's list)
    does not, and neither does a rule for another subsystem or one that also matches on what is not checked."""
    pairs = _RULE_PAIR.findall(line)
    grants = any(
        (key in ("MODE", "GROUP", "OWNER") and op in ("=", ":="))
        or (key == "TAG" and op == "+=" and value == "uaccess")
        for key, op, value in pairs
    )
    if not grants:
        return False
    node = {"SUBSYSTEM": target.subsystem, "KERNEL": target.kernel}
    vendor_globs: list[str] = []
    product_globs: list[str] = []
    for key, op, value in pairs:
        if op != "==":
            continue
        if key in _VENDOR_KEYS:
            vendor_globs.append(value)
        elif key in _PRODUCT_KEYS:
            product_globs.append(value)
        elif key in node:
            if not _glob(node[key], value):
                return False
        elif key not in _MATCH_KEYS:
            return False
    return any(
        all(_glob(vendor, g) for g in vendor_globs) and all(_glob(product, g) for g in product_globs)
        for vendor, product in target.ids
    )


def _glob(text: str, pattern: str) -> bool:
    """udev's match: shell glob patterns, alternatives separated by |, case-insensitive for hex ids."""
    return any(fnmatch.fnmatchcase(text.lower(), alt.lower()) for alt in pattern.split("|"))


def _rule_lines(text: str) -> list[str]:
    """A rules file's rules, one per entry: comments dropped, backslash-continued lines joined."""
    joined = re.sub(r"\\\n", " ", text)
    return [line for line in joined.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def _udev_rules(dirs: Iterable[Path]) -> list[tuple[Path, str]]:
    out = []
    for folder in dirs:
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.rules")):
            with contextlib.suppress(OSError):
                out.append((path, path.read_text(errors="replace")))
    return out


# ---- devices -----------------------------------------------------------------------------------------------
def check_devices(report: Report, rig: RigConfig | None, *, arm_timeout_s: float = 1.0) -> None:
    from collect.drivers import gelsight, realsense, spacemouse, xarm

    found_any = False
    sections: list[tuple[str, str, Callable[[], list[Found]], str]] = [
        ("cameras", "RealSense camera", realsense.discover, "plug the D455s into USB3 ports (blue)"),
        (
            "tactile",
            "GelSight Mini",
            gelsight.discover,
            "plug the GelSight Mini in; check `ls /dev/v4l/by-id`",
        ),
        ("spacemouse", "SpaceMouse", spacemouse.discover, "plug the SpaceMouse in (optional)"),
    ]
    for section, what, discover, hint in sections:
        try:
            found = discover()
        except DeviceError as e:
            report.add(section, "warn", f"cannot look for a {what}: {e}")
            continue
        found_any |= bool(found)
        _report_found(report, section, found)
        if not found:
            report.add(section, "info", f"no {what} found ({hint})")
    ips = sorted(_arm_ips(rig))
    for ip in ips:
        try:
            arm = xarm.probe(ip, timeout_s=arm_timeout_s)
        except DeviceError as e:
            report.add("arm", "fail", f"xArm at {ip}: {e}")
            continue
        found_any |= not arm.problems
        _report_found(report, "arm", [arm], fail=True)
    if not ips:
        report.add("arm", "info", "no arm to look for: pass --rig rig.toml naming the xArm's IP")
    if not found_any:
        report.add("devices", "info", "nothing found: this machine has no rig hardware connected")


def _report_found(report: Report, section: str, found: list[Found], *, fail: bool = False) -> None:
    for f in found:
        report.found.append(f)
        details = ", ".join(f"{k} {v}" for k, v in f.details.items())
        text = f"{f.name} {f.ident}" + (f" ({details})" if details else "")
        if not f.problems:
            report.add(section, "ok", text)
        for problem in f.problems:
            report.add(section, "fail" if fail else "warn", f"{text}: {problem}")


def _arm_ips(rig: RigConfig | None) -> set[str]:
    if rig is None:
        return set()
    return {str(ip) for cfg in rig.devices.values() if (ip := getattr(cfg, "ip", ""))}


def check_disk(report: Report, data: Path, streams: list[StreamInfo]) -> None:
    from collect.recorder.recorder import estimate_bytes_per_second

    folder = data
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    usage = shutil.disk_usage(folder)
    free_gb = usage.free / 1e9
    hours = usage.free / max(1.0, estimate_bytes_per_second(streams)) / 3600
    text = f"{free_gb:.1f} GB free under {data} (about {hours:.0f} h of recording with this rig)"
    if free_gb < MIN_FREE_GB:
        report.add(
            "disk", "warn", text, f"free space, or record to a bigger disk with --data (< {MIN_FREE_GB:g} GB)"
        )
    else:
        report.add("disk", "ok", text)


# ---- rates -------------------------------------------------------------------------------------------------
def measure(device: Any, seconds: float) -> Rate:
    """Read an opened device for `seconds`; rate and drops as the recorder's diagnostics measure them."""
    from collect.recorder.diagnostics import StreamAccumulator

    info = device.streams()[0]
    acc = StreamAccumulator.from_info(info)
    deadline = time.monotonic() + seconds
    error = ""
    while time.monotonic() < deadline:
        try:
            sample = device.read(timeout_s=min(1.0, max(0.05, deadline - time.monotonic())))
        except DeviceError as e:
            error = str(e)
            if not len(acc):
                break
            continue
        acc.add(sample.stamp.capture_ns, sample.stamp.receive_ns, sample.stamp.seq)
    stats = acc.stats()
    return Rate(info.name, info.rate_hz, stats.achieved_hz, stats.count, stats.dropped, error)


def measure_rates(report: Report, devices: dict[str, Device], seconds: float, *, named: bool) -> None:
    """Open every device that streams, read them all at once for `seconds`, report rate and drops."""
    streaming = {role: d for role, d in devices.items() if hasattr(d, "read")}
    results: dict[str, Rate] = {}
    with contextlib.ExitStack() as stack:
        opened = {}
        for role, device in streaming.items():
            if not _opens(device, role, report, "rates", named=named):
                continue
            stack.callback(device.close)
            opened[role] = device

        def run(role: str, device: Any) -> None:
            results[role] = measure(device, seconds)

        threads = [threading.Thread(target=run, args=item, daemon=True) for item in opened.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=seconds + 5.0)
        # what the drivers found while streaming (timestamps fell back to system time, exposure not locked, ...)
        notes = [(role, note) for role, d in opened.items() if isinstance(d, Noted) for note in d.notes()]
    for role, rate in results.items():
        report.rates.append(rate)
        if rate.measured_hz is None:
            report.add("rates", "fail" if named else "warn", f"{role} ({rate.stream}): no data. {rate.error}")
            continue
        text = (
            f"{role} ({rate.stream}): {rate.measured_hz:.1f} Hz measured, {rate.nominal_hz:g} Hz nominal, "
            f"{rate.dropped} dropped of {rate.samples + rate.dropped}"
        )
        slow = rate.measured_hz < 0.9 * rate.nominal_hz
        if slow or rate.error:
            fix = "check the USB3 port and cable, and that no other program reads the device"
            report.add("rates", "warn", text + (f"; {rate.error}" if rate.error else ""), fix)
        else:
            report.add("rates", "ok", text)
    for role, note in notes:
        report.add("rates", "warn", f"{role}: {note}")


def check_inputs(report: Report, devices: dict[str, Device], *, named: bool) -> None:
    """Open and close every device that does not stream (the teleop input: a SpaceMouse must be found and
    readable); those that stream are opened by `measure_rates`."""
    for role, device in devices.items():
        if hasattr(device, "read") or not _opens(device, role, report, "inputs", named=named):
            continue
        with contextlib.suppress(Exception):
            device.close()
        report.add("inputs", "ok", f"{role}: {device.name} opens")


def discovered_devices(found: list[Found]) -> dict[str, Device]:
    """Devices to measure when no rig file names them: every camera and GelSight that was found."""
    from collect.config import BuildContext
    from collect.drivers.gelsight import GelSightMiniConfig
    from collect.drivers.realsense import RealSenseConfig

    ctx = BuildContext(seed=0)
    devices: dict[str, Device] = {}
    for i, f in enumerate(found):
        if f.kind == "camera" and not f.problems:
            devices[f"camera {f.ident}"] = RealSenseConfig(serial=f.ident).build("front", ctx)
        elif f.kind == "tactile" and not f.problems:
            devices[f"tactile {i}"] = GelSightMiniConfig(device=f.ident).build("tactile", ctx)
    return devices


def run_doctor(
    rig: RigConfig | None, data: Path, *, seconds: float = 3.0, system: System | None = None
) -> Report:
    report = Report()
    check_system(report, system or System())
    check_devices(report, rig)
    streams = [s for d in (rig or RigConfig()).build().values() for s in d.streams()]
    check_disk(report, data, streams)
    if seconds > 0:
        devices: dict[str, Device] = (
            {str(role): d for role, d in rig.build().items()}
            if rig is not None
            else discovered_devices(report.found)
        )
        if devices:
            check_inputs(report, devices, named=rig is not None)
            measure_rates(report, devices, seconds, named=rig is not None)
        else:
            report.add("rates", "info", "no device to measure")
    return report


def _opens(device: Any, role: str, report: Report, section: str, *, named: bool) -> bool:
    """Open `device`; if it fails, say why under `section` (a FAIL when the rig file named the device)."""
    try:
        device.open()
    except Exception as e:
        message = str(e) if isinstance(e, DeviceError) else f"{device.name} failed to open: {e!r}"
        report.add(section, "fail" if named else "warn", f"{role}: {message}")
        return False
    return True
