"""bench.closed_loop end to end at a tiny scale: every phase makes what the next one reads, the table is built,
and a second run finds everything done. It asserts no success rate: those come from the benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.closed_loop import Args, complete_episodes, main, stage_record, trial_sidecars
from collect.recorder.episode import read_sidecar

pytestmark = pytest.mark.slow


def test_the_bench_runs_every_phase_and_resumes_without_redoing_any(tmp_path: Path) -> None:
    work = tmp_path / "cl"
    args = Args(
        work=work,
        tasks=("pick_place_chip_fragile",),
        only=("vtam",),
        demos=2,
        demo_seconds=3.0,
        trials=1,
        trial_seconds=2.0,
        preset="tiny",
        steps=2,
        minutes_per_stage=30.0,
        # as the trainer's fixture: a loaded machine's stalls are bridged, never a reason to lose the demo
        convert_args=("--on-gap", "drop-span", "--min-span-s", "1.0", "--tolerance-ms", "250"),
    )
    assert main(args) == 0

    demos = complete_episodes(work / "demos" / "pick_place_chip_fragile")
    assert len(demos) == 2
    sidecar = read_sidecar(demos[0])
    assert sidecar is not None and sidecar["episode"]["task"] == "pick_place_chip_fragile"
    info = json.loads((work / "datasets" / "demos" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2
    stage1, stage2 = (stage_record(work / "runs" / "vtam" / f"stage{k}") for k in (1, 2))
    assert stage1 is not None and stage2 is not None
    assert stage1.steps == stage2.steps == 2 and stage1.stopped_by == "steps"
    assert stage1.prep_s > 0 and stage1.wall_s >= 0  # the latent cache's time is kept apart from training's
    stage2_config = json.loads((Path(stage2.checkpoint) / "config.json").read_text())
    assert json.dumps(stage2_config).count("stage1") >= 1  # stage II started from this bench's stage I
    trials = trial_sidecars(work / "eval" / "pick_place_chip_fragile" / "vtam")
    assert len(trials) == 1 and trials[0]["episode"]["extra"]["label"] == "vtam"

    table = (work / "results.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| pick_place_chip_fragile | vtam |"))
    assert "/1 (" in row and "2 steps" in row
    csv_rows = (work / "results.csv").read_text().splitlines()
    assert csv_rows[0].startswith("task,model,successes,trials") and len(csv_rows) == 2
    params = json.loads((work / "params.json").read_text())
    assert params["fragile_task"]["grip_width_mm"] == [28.0, 42.0]

    logs = {p.name: p.read_text() for p in (work / "logs").iterdir()}
    assert main(args) == 0  # everything is done and valid: nothing runs again
    assert {p.name: p.read_text() for p in (work / "logs").iterdir()} == logs
    assert (work / "results.md").read_text() == table
