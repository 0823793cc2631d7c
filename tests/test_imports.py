"""collect/ and web/ stay free of the ML stack: the rig PC stays light and the app starts fast."""

import subprocess
import sys

LIGHT = [
    "collect",
    "collect.rig",
    "collect.session",
    "collect.sim.devices",
    "collect.sim.render",
    "collect.sim.tactile",
    "collect.recorder.recorder",
    "collect.recorder.recover",
    "web",
    "vtam.cli",
]


def test_collect_and_web_import_without_torch() -> None:
    code = (
        "import importlib, sys\n"
        f"for name in {LIGHT!r}: importlib.import_module(name)\n"
        "heavy = sorted(m for m in ('torch', 'lerobot', 'transformers', 'diffusers') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported: {out.stdout.strip()}"


def test_vtam_help_lists_record() -> None:
    out = subprocess.run([sys.executable, "-m", "vtam", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "record" in out.stdout
    out = subprocess.run([sys.executable, "-m", "vtam", "record", "--help"], capture_output=True, text=True)
    for option in ("--out", "--episodes", "--seconds", "--task", "--recover", "--rig"):
        assert option in out.stdout
