"""Evaluation results: success rates per checkpoint and task, with Wilson 95% intervals, side by side.

Every evaluation trial is an episode like a demonstration, marked in its sidecar (`episode.extra`): `kind` =
"eval", `checkpoint` (the checkpoint's identity) and optionally `label` (an ablation's name). Its outcome's
`success` is the operator's label (or, on the sim rig, the simulator's verdict). The table is a pure function
of those trials, so it can be rebuilt from the recording folders at any time:

    trials = trials_from_folders([Path("data/recordings/eval")])
    print(to_markdown(results(trials)))
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from collect.recorder.episode import read_sidecar

Z_95 = 1.959963984540054  # the two-sided 95% normal quantile


@dataclass(frozen=True)
class Trial:
    checkpoint: str  # the checkpoint's identity (run name and step, or a hash)
    task: str
    success: bool | None  # None: not labelled yet (left out of the rates, counted as pending)
    episode: str = ""  # the episode file's name


@dataclass(frozen=True)
class Row:
    checkpoint: str
    task: str
    successes: int
    trials: int  # labelled trials
    pending: int  # trials not labelled yet

    @property
    def rate(self) -> float | None:
        return self.successes / self.trials if self.trials else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return wilson_interval(self.successes, self.trials) if self.trials else None


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); well-behaved at 0 and n successes."""
    if trials <= 0:
        raise ValueError(f"a confidence interval needs at least one trial, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be between 0 and the {trials} trials, got {successes}")
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def results(trials: Iterable[Trial]) -> list[Row]:
    """One row per (checkpoint, task), in the order they first appear."""
    counts: dict[tuple[str, str], list[int]] = {}
    for t in trials:
        c = counts.setdefault((t.checkpoint, t.task), [0, 0, 0])
        if t.success is None:
            c[2] += 1
        else:
            c[0] += int(t.success)
            c[1] += 1
    return [Row(ck, task, s, n, pending) for (ck, task), (s, n, pending) in counts.items()]


def trials_from_folders(folders: Iterable[Path]) -> list[Trial]:
    """The evaluation trials recorded in these folders (demonstrations and unreadable sidecars are skipped)."""
    out = []
    for folder in folders:
        for mcap in sorted(Path(folder).glob("*.mcap")):
            sidecar = read_sidecar(mcap)
            if sidecar is None:
                continue
            episode = sidecar.get("episode") or {}
            extra = episode.get("extra") or {}
            if extra.get("kind") != "eval":
                continue
            checkpoint = str(extra.get("checkpoint") or "?")
            if extra.get("label"):
                checkpoint = f"{checkpoint} ({extra['label']})"
            success = (sidecar.get("outcome") or {}).get("success")
            out.append(Trial(checkpoint, str(episode.get("task", "?")), success, mcap.name))
    return out


def _cell(row: Row | None) -> str:
    if row is None:
        return "-"
    if row.trials == 0:
        return f"pending {row.pending}"
    lo, hi = row.interval or (0.0, 0.0)
    text = (
        f"{row.successes}/{row.trials} ({100 * (row.rate or 0):.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)"
    )
    return text + (f", {row.pending} pending" if row.pending else "")


def to_markdown(rows: list[Row]) -> str:
    """Tasks down, checkpoints across: each cell successes/trials, the rate and its Wilson 95% interval."""
    checkpoints = list(dict.fromkeys(r.checkpoint for r in rows))
    tasks = list(dict.fromkeys(r.task for r in rows))
    by_key = {(r.checkpoint, r.task): r for r in rows}
    lines = [
        "| task | " + " | ".join(checkpoints) + " |",
        "|---|" + "---|" * len(checkpoints),
    ]
    for task in tasks:
        lines.append(f"| {task} | " + " | ".join(_cell(by_key.get((c, task))) for c in checkpoints) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows: list[Row]) -> str:
    """One line per checkpoint and task: counts, rate and interval bounds as plain numbers."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["checkpoint", "task", "successes", "trials", "pending", "rate", "ci95_low", "ci95_high"])
    for r in rows:
        lo, hi = r.interval or (None, None)
        writer.writerow(
            [
                r.checkpoint,
                r.task,
                r.successes,
                r.trials,
                r.pending,
                "" if r.rate is None else f"{r.rate:.4f}",
                "" if lo is None else f"{lo:.4f}",
                "" if hi is None else f"{hi:.4f}",
            ]
        )
    return buffer.getvalue()
