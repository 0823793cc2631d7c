"""Episode files open in Rerun: its own MCAP importer decodes our Foxglove images and transforms."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes

RERUN = Path(sys.executable).with_name("rerun")


def test_rerun_imports_the_images_and_the_arm_transforms(tmp_path: Path) -> None:
    (result,) = record_episodes(
        SessionPlan(out=tmp_path, seconds=1.5),
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda s: None,
    )
    rrd = tmp_path / "episode.rrd"
    subprocess.run(
        [str(RERUN), "mcap", "convert", str(result.path), "-o", str(rrd)], check=True, capture_output=True
    )
    printed = subprocess.run(
        [str(RERUN), "rrd", "print", str(rrd)], check=True, capture_output=True, text=True
    )
    rows: dict[tuple[str, str], int] = {}
    for count, entity, columns in re.findall(
        r"with (\d+) rows .*? - (\S+) - data columns: \[(.*?)\]", printed.stdout
    ):
        archetype = (
            "EncodedImage"
            if "EncodedImage:blob" in columns
            else "Transform3D"
            if "Transform3D" in columns
            else ""
        )
        if archetype:
            rows[(entity, archetype)] = rows.get((entity, archetype), 0) + int(count)
    for topic, stream in [
        ("/front/image", "front"),
        ("/wrist/image", "wrist"),
        ("/tactile/image", "tactile"),
    ]:
        assert rows.get((topic, "EncodedImage"), 0) == result.counts[stream], topic
    assert rows.get(("/tf", "Transform3D"), 0) >= result.counts["arm"]
