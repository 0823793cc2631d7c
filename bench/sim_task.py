"""What each sim task asks of touch: the scripted operators' success rates over the same scene seeds.

    .venv/bin/python -m bench.sim_task                 # 100 seeds: about 10 minutes on 2 cores
    .venv/bin/python -m bench.sim_task --seeds 20      # a quick look

Rows (each over seeds 0 .. N-1, the scenes `vtam record --seed 0` would not reuse as they stand: demos get
`seed * 100003 + index`, evaluation trials 1000000 + k):

- easy, scripted: today's operator on `pick_place_chip` (a squeeze past the chip's visible width);
- fragile, touch: the touch-aware operator on `pick_place_chip_fragile` (closes to a press felt on the gel,
  checks it after a short lift, grasps again on air or a slip; collect.sim.touch), never reading the chip's
  hidden physics;
- fragile, best fixed closure: the same scenes with one gripper value for every chip and no touch, the value
  chosen as the best of a sweep over the first `--sweep-seeds` seeds: the bound on what vision alone can do.

A run ends at the sim's verdict (success, crushed, dropped) or after `--seconds`; a run without a verdict failed
because it never grasped the chip or lost it slipping back onto the table and timed out. The task's parameters
are printed first, so a table always says which task it measured.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
import tyro

from collect.config import ScriptedTeleopConfig
from collect.eval.results import wilson_interval
from collect.sim.tasks import EASY, FRAGILE, task_parameters
from collect.sim.teleop import simulate


@dataclass
class Args:
    seeds: int = 100  # scenes per row
    seconds: float = 40.0  # a run without a verdict by then failed (the evaluation protocol's trial limit)
    sweep_seeds: int = 30  # scenes the fixed closure is chosen on
    closures: tuple[float, ...] = tuple(float(c) for c in range(280, 441, 20))  # gripper units to sweep


@dataclass(frozen=True)
class Run:
    outcome: str  # success, crushed, dropped, never grasped, timed out
    seconds: float
    attempts: int  # grasps tried (closings of the gripper)


def run(task: str, seed: int, seconds: float, config: ScriptedTeleopConfig) -> Run:
    grasped = False
    closings = 0
    closing = False
    k = 0
    for k, (snap, _command) in enumerate(simulate(seconds, seed=seed, task=task, config=config)):
        grasped |= snap.chip_grasped
        now_closing = snap.gripper_target < 800.0
        closings += int(now_closing and not closing)
        closing = now_closing
        if snap.outcome is not None:
            return Run(snap.outcome, (k + 1) / 30.0, closings)
    return Run("timed out" if grasped else "never grasped", (k + 1) / 30.0, closings)


def row(name: str, runs: list[Run]) -> str:
    n = len(runs)
    wins = sum(r.outcome == "success" for r in runs)
    low, high = wilson_interval(wins, n)
    causes = Counter(r.outcome for r in runs if r.outcome != "success")
    failures = ", ".join(f"{c} {k}" for k, c in causes.most_common()) or "none"
    lengths = [r.seconds for r in runs if r.outcome == "success"]
    median = f"{np.median(lengths):.1f} s" if lengths else "-"
    retried = sum(r.attempts > 1 for r in runs)
    return (
        f"| {name} | {wins}/{n} ({100 * wins / n:.0f}%, 95% CI {100 * low:.0f}-{100 * high:.0f}%) | {failures} "
        f"| {median} | {retried} |"
    )


def main(args: Args) -> None:
    print("fragile variant's hidden chip physics per scene:", json.dumps(task_parameters()))
    seeds = range(args.seeds)
    table: list[str] = []
    t0 = time.perf_counter()

    easy = [run(EASY.name, s, args.seconds, ScriptedTeleopConfig()) for s in seeds]
    table.append(row("easy, scripted (4 mm squeeze past the visible width)", easy))
    print(f"easy done in {time.perf_counter() - t0:.0f} s", flush=True)

    sweep: dict[float, int] = {}
    for closure in args.closures:
        config = ScriptedTeleopConfig(closure=closure)
        runs = [run(FRAGILE.name, s, args.seconds, config) for s in range(args.sweep_seeds)]
        sweep[closure] = sum(r.outcome == "success" for r in runs)
        print(
            f"fixed closure {closure:g}: {sweep[closure]}/{args.sweep_seeds} on the sweep seeds", flush=True
        )
    best = max(sweep, key=lambda c: sweep[c])
    fixed = [run(FRAGILE.name, s, args.seconds, ScriptedTeleopConfig(closure=best)) for s in seeds]
    table.append(row(f"fragile, best fixed closure ({best:g} units), no touch", fixed))
    print(f"fixed closure done in {time.perf_counter() - t0:.0f} s", flush=True)

    touch = [run(FRAGILE.name, s, args.seconds, ScriptedTeleopConfig()) for s in seeds]
    table.append(row("fragile, touch-aware", touch))
    print(f"touch done in {time.perf_counter() - t0:.0f} s\n", flush=True)

    print("| operator | success | failures | median length of a success | runs with a second grasp |")
    print("|---|---|---|---|---|")
    print("\n".join(table))


if __name__ == "__main__":
    main(tyro.cli(Args))
