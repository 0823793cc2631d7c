"""The evaluation protocol: N trials per task, each recorded like a demonstration and scored.

Every trial starts from a fresh scene (on the sim rig: the chip and plate placed from the trial's own seed, the
arm home; on a real rig the operator resets the scene and says when), then the policy drives the arm through a
`Pilot` until the sim decides (success, crushed, dropped), the time limit passes, or the operator stops it. The
episode file is a normal recording with `extra.kind = "eval"`, the checkpoint's identity, the trial's seed and
the ablation label, so `collect.eval.results` rebuilds the table from the folder at any time and the trials can
be reviewed, relabelled and converted like any other episode.
"""

from __future__ import annotations

import getpass
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from collect.config import RigConfig, interactive_sim_rig
from collect.devices import Frame, Sample, TeleopCommand, device_notes
from collect.eval.results import results, to_csv, to_markdown, trials_from_folders
from collect.eval.rollout import Pilot, PilotStats
from collect.files import folder_lock, write_text_atomic
from collect.recorder.episode import Outcome
from collect.recorder.recorder import EpisodeResult, Recorder, RecorderSettings
from collect.rig import Rig
from collect.session import (
    begin_episode,
    episode_summary,
    recover_folder,
    session_references,
    silence_note,
    silent_streams,
    wait_until_live,
    with_device_notes,
)
from collect.tactile_reference import SessionReferences
from train.policy import Policy

TERMINAL = ("success", "crushed", "dropped")
EVAL_SEED = 1_000_000  # trial seeds start here, well away from the seeds demonstrations are recorded with


@runtime_checkable
class Verdict(Protocol):
    """A device that may know how the task went: "success", "crushed", "dropped" or None while undecided. Only
    one whose `can_judge` is true (the simulator's) decides trials; on a real rig the operator does."""

    @property
    def can_judge(self) -> bool: ...

    def task_outcome(self) -> str | None: ...


@dataclass(frozen=True)
class EvalTask:
    name: str = "pick_place_chip"
    instruction: str = "pick up the chip and place it on the plate"


@dataclass
class EvalPlan:
    out: Path
    tasks: tuple[EvalTask, ...] = (EvalTask(),)
    trials: int = 20  # per task, as the paper's table 2
    seconds: float = 40.0  # a trial that has not ended by then stops (undecided on the sim: a failure)
    seed: int = EVAL_SEED  # trial k of the session gets scene seed `seed + k`
    label: str = ""  # an ablation's name, shown beside the checkpoint in the tables
    replan_s: float = 1.0  # how often the policy is asked for a new chunk
    settle_s: float = 0.5  # recording continues this long after the sim's verdict
    operator: str = field(default_factory=getpass.getuser)
    calibrate_tactile: bool = False


@dataclass
class TrialResult:
    episode: EpisodeResult
    task: str
    seed: int
    verdict: str | None  # the sim's ("success", "crushed", "dropped") or None on a real rig / undecided
    stats: PilotStats
    limited: int  # actions the arm's safety limits changed (joint limits, step, workspace)

    @property
    def success(self) -> bool | None:
        return self.episode.outcome.success


class TrialControl:
    """What the operator can do while trials run, from any thread: pause the policy, take over, stop a trial or
    the whole evaluation. `poll` is called about 50 times a second during a trial (a console reads keys there)."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._abort = threading.Event()
        self.reason = ""
        self.taken_over = False
        self._rig: Rig | None = None
        self._pilot: Pilot | None = None

    def attach(self, rig: Rig, pilot: Pilot) -> None:
        self._rig, self._pilot = rig, pilot

    def poll(self) -> None:
        pass

    def toggle_pause(self) -> bool:
        """Pause the policy (the arm holds) or let it go on; True when now paused."""
        pilot = self._pilot
        if pilot is None:
            return False
        if pilot.paused:
            pilot.resume()
        else:
            pilot.pause()
        return pilot.paused

    def take_over(self) -> None:
        """Hand the arm to the rig's teleop input for the rest of the trial (it keeps recording)."""
        if self._rig is not None and self._pilot is not None and self._rig.driver is self._pilot:
            self._rig.drive(None)
            self.taken_over = True

    def stop_trial(self, reason: str = "stopped by the operator") -> None:
        self.reason = reason
        self._stop.set()

    def abort(self) -> None:
        """Stop the trial and the session."""
        self._abort.set()
        self.stop_trial("the evaluation was stopped")

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def aborted(self) -> bool:
        return self._abort.is_set()

    def next_trial(self) -> None:
        self._stop.clear()
        self.reason = ""
        self.taken_over = False


def run_evaluation(
    plan: EvalPlan,
    policy: Policy | Callable[[Rig], Policy],
    rig_config: RigConfig | None = None,
    settings: RecorderSettings | None = None,
    *,
    ask: Callable[[int, EvalTask], bool | None] | None = None,
    ready: Callable[[int, EvalTask], None] | None = None,
    control: TrialControl | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    log: Callable[[str], None] = print,
) -> list[TrialResult]:
    """Run `plan.trials` trials of every task with `policy` and write the tables into `plan.out`.

    `ready(k, task)` is called before trial k (a real rig's operator resets the scene); `ask(k, task)` labels a
    trial the sim cannot judge (None leaves it pending); `control` pauses, stops a trial or the session.
    `policy` may also be a function of the opened rig (the sim's oracle policy reads its world).
    """
    if plan.trials < 1:
        raise ValueError(f"trials must be at least 1, got {plan.trials}")
    # on the sim rig nothing drives the arm between trials or after a take-over but the app-style target input
    rig_config = rig_config or interactive_sim_rig(plan.seed)
    control = control or TrialControl()
    done: list[TrialResult] = []
    with folder_lock(plan.out, what="evaluation"):
        recover_folder(plan.out, log=log)
        with Rig(rig_config) as rig, Recorder(rig.streams(), settings) as recorder:
            rig.subscribe(recorder.sink)
            wait_until_live(rig)
            references = session_references(plan.out, rig, log, calibrate=plan.calibrate_tactile)
            verdict = next((d for d in rig.devices.values() if isinstance(d, Verdict) and d.can_judge), None)
            driver = policy if isinstance(policy, Policy) else policy(rig)
            pilot = Pilot(driver, driver.spec, _frames(rig), task="", replan_s=plan.replan_s)
            control.attach(rig, pilot)
            try:
                k = 0
                for task in plan.tasks:
                    for trial in range(plan.trials):
                        if control.aborted:
                            break
                        if ready is not None:
                            ready(k, task)
                        result = _trial(
                            plan,
                            task,
                            trial,
                            plan.seed + k,
                            rig,
                            recorder,
                            pilot,
                            verdict,
                            references,
                            control,
                            ask,
                            log,
                            rig_config,
                        )
                        k += 1
                        done.append(result)
                        if on_trial is not None:
                            on_trial(result)
                        if result.episode.outcome.stop_reason in ("disk_full", "write_error", "device_error"):
                            log("stopping the evaluation: " + result.episode.outcome.notes.splitlines()[-1])
                            control.abort()
            finally:
                rig.drive(None)
                pilot.close()
    write_tables(plan.out)
    return done


def _frames(rig: Rig) -> Callable[[str], Frame | None]:
    def latest(stream: str) -> Frame | None:
        sample = rig.latest(stream)
        return sample if isinstance(sample, Frame) else None

    return latest


def _trial(
    plan: EvalPlan,
    task: EvalTask,
    trial: int,
    seed: int,
    rig: Rig,
    recorder: Recorder,
    pilot: Pilot,
    verdict: Verdict | None,
    references: SessionReferences,
    control: TrialControl,
    ask: Callable[[int, EvalTask], bool | None] | None,
    log: Callable[[str], None],
    rig_config: RigConfig,
) -> TrialResult:
    control.next_trial()
    rig.start_episode(trial, seed=seed, task=task.name)  # the sim places the task's scene, the arm goes home
    if rig.stopped:
        rig.resume()
    pilot.reset()
    pilot.task = task.instruction
    limited = LimitCounter()
    rig.subscribe(limited)
    begin_episode(
        recorder,
        rig,
        references,
        plan.out,
        task=task.name,
        instruction=task.instruction,
        operator=plan.operator,
        rig_config=rig_config,
        index=trial,
        extra=trial_extra(
            pilot.spec.checkpoint, trial=trial, seed=seed, label=plan.label, replan_s=plan.replan_s
        ),
        planned_seconds=plan.seconds,
    )
    log(f"[trial {trial + 1}/{plan.trials}] {task.name}: {pilot.spec.checkpoint} drives, seed {seed}")
    rig.drive(pilot)
    reason, notes, decided = "completed", "", None
    decided_at: float | None = None
    try:
        deadline = time.monotonic() + plan.seconds
        while time.monotonic() < deadline and recorder.failure is None:
            time.sleep(0.02)
            control.poll()
            if control.stopping:
                reason, notes = "stopped", f"[eval] {control.reason}"
                break
            if pilot.error is not None or rig.stopped:
                reason = "device_error" if "arm" in rig.errors else "stopped"
                why = rig.error_summary() or pilot.error or "the emergency stop was pressed"
                notes = f"[eval] the arm was stopped: {why}"
                break
            silent = silent_streams(rig)
            if silent:
                reason, notes = "device_error", silence_note(rig, silent, who="eval")
                break
            if verdict is not None and decided is None:
                decided = verdict.task_outcome()
                if decided in TERMINAL:
                    decided_at = time.monotonic()
            if decided_at is not None and time.monotonic() - decided_at >= plan.settle_s:
                break
    except KeyboardInterrupt:
        reason, notes = "interrupted", "[eval] interrupted"
        control.abort()
    finally:
        rig.drive(None)  # the operator's input holds the arm where the policy left it
        rig.unsubscribe(limited)
    if verdict is not None and decided is None:
        decided = verdict.task_outcome()
    stats = pilot.stats
    summary = trial_notes(stats, limited.count, sim_says(verdict, decided))
    if control.taken_over:
        summary += "; the operator took over"
    notes = "\n".join(n for n in (notes, summary) if n)
    success: bool | None = (decided == "success") if verdict is not None else None
    if success is None and ask is not None and reason not in ("interrupted", "device_error"):
        success = ask(trial, task)  # the recording runs on while the operator answers; the arm holds
    notes = with_device_notes(notes, rig.devices)
    result = recorder.stop(Outcome(success=success, stop_reason=reason, notes=notes))
    log(episode_summary(result, rig.errors, device_notes(rig.devices)))
    return TrialResult(result, task.name, seed, decided, stats, limited.count)


def trial_extra(
    checkpoint: str, *, trial: int, seed: int, label: str = "", replan_s: float = 1.0
) -> dict[str, str]:
    """What marks an episode as an evaluation trial (`EpisodeInfo.extra`; `results` reads it back)."""
    extra = {"kind": "eval", "checkpoint": checkpoint, "trial": str(trial), "seed": str(seed)}
    extra["replan_s"] = f"{replan_s:g}"
    if label:
        extra["label"] = label
    return extra


def sim_says(judge: Verdict | None, verdict: str | None) -> str | None:
    """What the sim says of a trial, in the notes' words: its verdict, or why an undecided trial failed ("never
    grasped", "not placed in time"); None without a judge (a real rig: the operator labels)."""
    if judge is None:
        return None
    if verdict:
        return verdict
    why = getattr(judge, "undecided_why", None)
    return "never grasped" if callable(why) and why() == "never grasped" else "not placed in time"


def trial_notes(stats: PilotStats, limited: int, sim: str | None) -> str:
    """The line every trial's outcome notes end with: the policy's figures (the held share among them), how
    many of its actions the arm's limits changed, and what the sim says (`sim_says`)."""
    summary = f"[eval] {stats.summary()}; {limited}/{stats.ticks} actions limited by the arm's safety limits"
    return summary + (f"; sim: {sim}" if sim else "")


class LimitCounter:
    """Counts the policy's actions that the arm driver changed before sending (a safety limit engaged), each
    once, on the tick that sent it. A held tick is no action: it repeats the last target, which the step limit
    cuts again every tick while the arm is still short of it (counting those gave more limited than sent)."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self, stream: str, sample: Sample) -> None:
        if (
            isinstance(sample, TeleopCommand)
            and sample.source == "policy"
            and sample.joints is not None
            and "hold" not in sample.meta
        ):
            sent = sample.sent_joints
            if sent is None or not np.allclose(sent, sample.joints, atol=1e-6):
                self.count += 1


def write_tables(folder: Path) -> tuple[Path, Path]:
    """results.md and results.csv of every evaluation trial in `folder`, rebuilt from the sidecars."""
    rows = results(trials_from_folders([folder]))
    md, csv = folder / "results.md", folder / "results.csv"
    write_text_atomic(md, to_markdown(rows))
    write_text_atomic(csv, to_csv(rows))
    return md, csv
