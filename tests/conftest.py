"""Fixtures shared by several test files."""

from __future__ import annotations

from collections.abc import Generator
from pathlib import Path

import pytest

FAILED = pytest.StashKey[bool]()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """Marks an item whose test body failed (`item.stash[FAILED]`), for fixtures that clean up after a failure."""
    report = yield
    if call.when == "call" and report.failed:
        item.stash[FAILED] = True
    return report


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
        [r.path for r in results],
        root / "ds",
        ConvertOptions(workers=1, on_gap="drop-span", min_span_s=1.0, tolerance_ms=250.0),
    )
    return root / "ds"


@pytest.fixture(scope="session")
def tiny_checkpoints(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A `tiny` stage-I run and the stage-II run initialised from it, two steps each on the sim demos."""
    import dataclasses

    from train.config import preset
    from train.loop import train

    out = tmp_path_factory.mktemp("policy")
    base = dataclasses.replace(preset("tiny"), dataset=tiny_dataset, steps=2, checkpoint_every=2)
    s1 = train(dataclasses.replace(base, out=out / "s1"), log=lambda line: None)
    s2 = train(dataclasses.replace(base, out=out / "s2", stage=2, init=out / "s1"), log=lambda line: None)
    return s1, s2
