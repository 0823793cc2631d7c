"""Evaluation scoring: Wilson intervals, the table per checkpoint and task, its CSV and Markdown, and the trials
read back from episode sidecars."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from collect.eval.results import Trial, results, to_csv, to_markdown, trials_from_folders, wilson_interval
from collect.recorder.episode import EpisodeInfo, Outcome, episode_sidecar, sidecar_path


def test_wilson_interval_matches_the_closed_form_and_stays_inside_0_1() -> None:
    lo, hi = wilson_interval(17, 20)
    assert (lo, hi) == pytest.approx((0.6396, 0.9476), abs=1e-4)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert wilson_interval(20, 20) == pytest.approx((0.8389, 1.0), abs=1e-4)
    assert wilson_interval(5, 10)[0] < 0.5 < wilson_interval(5, 10)[1]
    wide, narrow = wilson_interval(10, 20), wilson_interval(100, 200)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]  # more trials, a tighter interval
    for bad in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def _trials() -> list[Trial]:
    good = [Trial("s2-step2000", "chip", i < 17) for i in range(20)]
    blind = [Trial("s2-no-tactile", "chip", i < 6) for i in range(20)]
    return [*good, *blind, Trial("s2-step2000", "wipe", True), Trial("s2-step2000", "wipe", None)]


def test_the_table_counts_per_checkpoint_and_task_with_pending_trials_apart() -> None:
    rows = {(r.checkpoint, r.task): r for r in results(_trials())}
    assert (rows["s2-step2000", "chip"].successes, rows["s2-step2000", "chip"].trials) == (17, 20)
    assert rows["s2-no-tactile", "chip"].rate == pytest.approx(0.3)
    wipe = rows["s2-step2000", "wipe"]
    assert (wipe.successes, wipe.trials, wipe.pending) == (1, 1, 1)


def test_markdown_puts_checkpoints_side_by_side_and_csv_round_trips() -> None:
    rows = results(_trials())
    text = to_markdown(rows)
    assert text.splitlines()[0] == "| task | s2-step2000 | s2-no-tactile |"
    chip = next(line for line in text.splitlines() if line.startswith("| chip"))
    assert "17/20 (85%, 95% CI 64-95%)" in chip and "6/20 (30%" in chip
    wipe = next(line for line in text.splitlines() if line.startswith("| wipe"))
    assert "1 pending" in wipe and wipe.rstrip().endswith("| - |")  # the ablation never ran this task
    table = list(csv.DictReader(io.StringIO(to_csv(rows))))
    assert len(table) == 3
    first = table[0]
    assert (first["checkpoint"], first["successes"], first["trials"], first["rate"]) == (
        "s2-step2000",
        "17",
        "20",
        "0.8500",
    )
    assert float(first["ci95_low"]) == pytest.approx(0.6396, abs=1e-4)


def _episode(folder: Path, name: str, task: str, success: bool | None, **extra: str) -> None:
    info = EpisodeInfo(episode_id=name, task=task, instruction="", operator="ada", extra=dict(extra))
    mcap = folder / f"{name}.mcap"
    mcap.write_bytes(b"")
    sidecar_path(mcap).write_text(
        json.dumps(episode_sidecar(info, status="complete", outcome=Outcome(success)))
    )


def test_trials_are_read_from_the_sidecars_of_evaluation_episodes_only(tmp_path: Path) -> None:
    _episode(tmp_path, "a", "chip", True, kind="eval", checkpoint="run1@2000")
    _episode(tmp_path, "b", "chip", False, kind="eval", checkpoint="run1@2000")
    _episode(tmp_path, "c", "chip", None, kind="eval", checkpoint="run1@2000", label="no tactile")
    _episode(tmp_path, "d", "chip", True, kind="demo")  # a demonstration: not a trial
    (tmp_path / "e.mcap").write_bytes(b"")  # no sidecar: skipped
    trials = trials_from_folders([tmp_path])
    assert [(t.checkpoint, t.success, t.episode) for t in trials] == [
        ("run1@2000", True, "a.mcap"),
        ("run1@2000", False, "b.mcap"),
        ("run1@2000 (no tactile)", None, "c.mcap"),
    ]
