"""Fixtures shared by several test files."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real LeRobot dataset from two 3 s episodes recorded on the sim rig (for the trainer's tests)."""
    from collect.recorder.recorder import RecorderSettings
    from collect.session import SessionPlan, record_episodes
    from dataset.convert import ConvertOptions, convert

    root = tmp_path_factory.mktemp("train-data")
    results = record_episodes(
        SessionPlan(out=root / "rec", episodes=2, seconds=3.0, seed=5),
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda line: None,
    )
    convert(
        [r.path for r in results], root / "ds", ConvertOptions(workers=1, on_gap="drop-span", min_span_s=0.5)
    )
    return root / "ds"
