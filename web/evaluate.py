"""The Evaluate view's session: load a trained policy, run scored trials on the rig through the RecordSession.

A policy is either a stage-II checkpoint under DATA/runs, served by a `vtam serve-policy` child process of its
own (`PolicyProcess`: torch stays out of the app), or a policy server the operator names by URL (a GPU box
running `vtam serve-policy`). Either way the app talks to it through `RemotePolicy`.

A trial (`TrialRun`) is a recording of the RecordSession into DATA/recordings/eval, marked by
`collect.eval.protocol.trial_extra`, during which the policy's `Pilot` drives the arm (`Rig.drive`). It ends a
moment after the sim's verdict is terminal, at the protocol's time limit, when the operator stops it, or when
the policy fails (the rig then stops the arm); then it is reviewed, labelled, kept or discarded like any
episode, and the results tables (`collect.eval.results`) are rebuilt from the folder.

Trial k of a checkpoint (and label) on a task gets scene seed `EVAL_SEED + k`, as `vtam eval` does, so every
checkpoint is scored on the same scenes, and a discarded trial is redone on its scene.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from collect.eval.policy_process import SERVER, PolicyError, PolicyProcess
from collect.eval.protocol import (
    EVAL_SEED,
    TERMINAL,
    LimitCounter,
    Verdict,
    sim_says,
    trial_extra,
    trial_notes,
)
from collect.eval.results import Trial, results, to_markdown, trials_from_folders
from collect.eval.rollout import Pilot
from collect.recorder.episode import Outcome
from collect.rig import Rig
from train.checkpoints import CHECKPOINTS
from train.policy import TOKEN_ENV, RemotePolicy
from web.paths import check_name, shown
from web.record import NotAllowed, RecordSession, Review, Status
from web.train import ACTIVE, TrainJobs

LEROBOT_MODEL = "pretrained_model"  # what lerobot-train saves in each of its checkpoints/NNNNNN/
EVAL_SET = "eval"  # DATA/recordings/eval: the trials, and results.md / results.csv
# where the app's policy server runs: one argument of its command line, so one plain word
DEVICE_RE = re.compile(r"cpu|cuda(:\d{1,2})?")

PolicyState = Literal["none", "loading", "loaded", "failed"]


# ---- one trial, as the RecordSession runs it -------------------------------------------------------------------


@dataclass(frozen=True)
class TrialStatus:
    """An evaluation trial as the pages show it."""

    checkpoint: str
    label: str
    number: int  # 0-based: this checkpoint's (and label's) trial number on the task
    seed: int
    seconds: float  # the time limit
    driving_s: float  # how long the trial has run, pauses excluded (what the time limit counts)
    paused: bool
    taken_over: bool
    verdict: str | None  # the sim's so far ("success", "crushed", "dropped"), None while undecided or real
    ended: str  # why it ended, "" while it runs
    failed: bool  # it ended because the policy failed or the arm was stopped
    figures: str  # the policy's figures (PilotStats.summary())
    latency_ms: float | None  # median chunk latency
    control_hz: float | None  # achieved control rate
    held_share: float | None  # of the policy's ticks, those the arm held waiting for a chunk (pauses apart)


class TrialRun:
    """One trial: the pilot drives from `begin` until `check` says it is over (or the session stops it),
    `end` gives the arm back and writes the trial's figures into the outcome notes.

    Its methods are called by the RecordSession under its lock; `status` from any thread.
    """

    def __init__(
        self,
        pilot: Pilot,
        *,
        folder: Path,
        instruction: str,
        number: int,
        seed: int,
        seconds: float,
        label: str = "",
        replan_s: float = 1.0,
        settle_s: float = 0.5,
    ) -> None:
        self.pilot = pilot
        self.folder = folder  # where the episode goes
        self.instruction = instruction  # what the policy is conditioned on
        self.number = number
        self.seed = seed
        self.seconds = seconds
        self.label = label
        self.replan_s = replan_s
        self.settle_s = settle_s  # recording continues this long after a terminal verdict
        self.checkpoint = pilot.spec.checkpoint
        self.limits = LimitCounter()
        self.sim = False  # whether the rig is the simulator (whose verdict judges the trial)
        self.verdict: str | None = None
        self.ended = ""
        self.failed = False
        self._judge: Verdict | None = None
        self._started = 0.0
        self._ended_at: float | None = None
        self._decided_at: float | None = None
        self._paused_at: float | None = None
        self._paused_s = 0.0
        self._taken_over_s: float | None = None  # into the recording

    def extra(self) -> dict[str, str]:
        """The episode's `extra`: what marks it as this checkpoint's trial."""
        return trial_extra(
            self.checkpoint, trial=self.number, seed=self.seed, label=self.label, replan_s=self.replan_s
        )

    def describe(self) -> str:
        return f"trial {self.number + 1} of {self.checkpoint}, seed {self.seed}"

    # ---- called by the RecordSession --------------------------------------------------------------------------
    def begin(self, rig: Rig) -> None:
        """The recording has started: the pilot takes the arm."""
        # only a device that knows the truth (the simulator's) judges; on a real rig the operator does
        self._judge = next((d for d in rig.devices.values() if isinstance(d, Verdict) and d.can_judge), None)
        self.sim = self._judge is not None
        self.pilot.reset()
        self.pilot.task = self.instruction
        rig.subscribe(self.limits)
        self._started = time.monotonic()
        rig.drive(self.pilot)

    def check(self, rig: Rig) -> Outcome | None:
        """Whether the trial is over now (called ~10 times a second while it records)."""
        # the rig stopped the arm itself (the pilot raised, an arm fault); the operator's emergency stop, which
        # sets no error, is the session's to record
        if self.pilot.error is not None or (rig.stopped and rig.driver is self.pilot and rig.errors):
            rig.emergency_stop()  # a policy that failed never leaves the arm moving
            why = self.pilot.error or rig.error_summary() or "the rig stopped the arm"
            self.ended, self.failed = f"{why}; the arm was stopped", True
            reason = "device_error" if "arm" in rig.errors else "stopped"
            return Outcome(stop_reason=reason, notes=f"[eval] {self.ended}")
        if self._judge is not None and self.verdict is None:
            decided = self._judge.task_outcome()
            if decided in TERMINAL:
                self.verdict, self._decided_at = decided, time.monotonic()
        if self._decided_at is not None and time.monotonic() - self._decided_at >= self.settle_s:
            self.ended = f"the sim says: {self.verdict}"
            return Outcome(stop_reason="completed", notes=f"[eval] {self.ended}")
        if self.driving_s() >= self.seconds:
            self.ended = f"time limit ({self.seconds:g} s) reached"
            return Outcome(stop_reason="completed", notes=f"[eval] {self.ended}")
        return None

    def pause(self, paused: bool) -> None:
        if self._taken_over_s is not None:
            raise NotAllowed("you drive this trial (taken over): the policy has no part in it any more")
        if paused == (self._paused_at is not None):
            return
        if paused:
            self.pilot.pause()  # the arm holds where it is; the chunk is dropped
            self._paused_at = time.monotonic()
        else:
            assert self._paused_at is not None
            self._paused_s += time.monotonic() - self._paused_at
            self._paused_at = None
            self.pilot.resume()  # asks the policy afresh from where the arm is now

    def take_over(self, rig: Rig, elapsed_s: float) -> None:
        if self._taken_over_s is not None:
            raise NotAllowed("already taken over: you drive the arm")
        if self._paused_at is not None:
            self._paused_s += time.monotonic() - self._paused_at
            self._paused_at = None
        self.pilot.pause()
        rig.drive(None)  # the operator's input holds where the arm is, then follows the gizmo and keys
        self._taken_over_s = elapsed_s

    def end(self, rig: Rig, outcome: Outcome) -> Outcome:
        """The recording stops: the operator's input gets the arm; the outcome notes end with the figures."""
        if rig.driver is self.pilot:
            rig.drive(None)
        rig.unsubscribe(self.limits)
        now = time.monotonic()
        if self._paused_at is not None:
            self._paused_s += now - self._paused_at
            self._paused_at = None
        self._ended_at = now
        if self._judge is not None and self.verdict is None:
            self.verdict = self._judge.task_outcome()
        if not self.ended:
            self.ended = outcome.notes.removeprefix("[app] ").removeprefix("[eval] ") or outcome.stop_reason
        notes = [outcome.notes]
        if self._taken_over_s is not None:
            notes.append(f"[eval] taken over by the operator at {self._taken_over_s:.1f} s")
        notes.append(trial_notes(self.pilot.stats, self.limits.count, sim_says(self._judge, self.verdict)))
        return replace(outcome, notes="\n".join(n for n in notes if n))

    # ---- any thread -------------------------------------------------------------------------------------------
    def driving_s(self) -> float:
        now = self._ended_at or time.monotonic()
        paused = self._paused_s + (now - self._paused_at if self._paused_at is not None else 0.0)
        return max(0.0, now - self._started - paused) if self._started else 0.0

    def status(self) -> TrialStatus:
        stats = self.pilot.stats
        latency = list(stats.latency_s)
        return TrialStatus(
            checkpoint=self.checkpoint,
            label=self.label,
            number=self.number,
            seed=self.seed,
            seconds=self.seconds,
            driving_s=self.driving_s(),
            paused=self._paused_at is not None,
            taken_over=self._taken_over_s is not None,
            verdict=self.verdict,
            ended=self.ended,
            failed=self.failed,
            figures=stats.summary(),
            latency_ms=float(np.median(latency)) * 1e3 if latency else None,
            control_hz=stats.control_hz,
            held_share=stats.held_share,
        )


def recovered_trial(extra: dict[str, Any], review: Review) -> TrialStatus | None:
    """A trial the app was killed in, as recovered (`review`), from its episode's `extra`; None if the episode
    is no trial. Its policy's figures and the sim's verdict were lost with the app."""
    if extra.get("kind") != "eval":
        return None

    def whole(key: str) -> int:
        try:
            return int(extra.get(key) or 0)
        except (TypeError, ValueError):
            return 0

    return TrialStatus(
        checkpoint=str(extra.get("checkpoint") or "?"),
        label=str(extra.get("label") or ""),
        number=whole("trial"),
        seed=whole("seed"),
        seconds=review.duration_s,
        driving_s=review.duration_s,
        paused=False,
        taken_over=False,
        verdict=None,
        ended="interrupted: the app was killed during the trial (recovered)",
        failed=False,
        figures="not known: the app was killed before the trial ended",
        latency_ms=None,
        control_hz=None,
        held_share=None,
    )


# ---- the Evaluate view's session ---------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalProtocol:
    """How a checkpoint is scored."""

    trials: int = 20  # per task (the paper's table 2 reports 20)
    label: str = ""  # an ablation's name, shown beside the checkpoint in the tables
    seconds: float = 40.0  # a trial stops after this long (pauses excluded); undecided on the sim: a failure
    replan_s: float = 1.0  # how often the policy is asked for a new chunk

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or not 1 <= self.trials <= 1000:
            raise ValueError(f"trials per task must be a whole number from 1 to 1000, not {self.trials!r}")
        label = self.label.strip()
        object.__setattr__(self, "label", label)
        if len(label) > 64 or any(c in label for c in "|\n\r\t"):
            raise ValueError(
                f"label {label!r} is not allowed: up to 64 characters, no '|', tabs or line breaks "
                "(it heads a column of the results table)"
            )
        if not 1 <= self.seconds <= 600:
            raise ValueError(f"the time limit must be between 1 and 600 s, not {self.seconds!r}")
        if not 0.05 <= self.replan_s <= 10:
            raise ValueError(f"replan_s must be between 0.05 and 10 s, not {self.replan_s!r}")

    def scored_as(self, checkpoint: str) -> str:
        """The checkpoint's column in the results table (`collect.eval.results.trials_from_folders`)."""
        return f"{checkpoint} ({self.label})" if self.label else checkpoint


@dataclass(frozen=True)
class EvalStatus:
    """The policy and the protocol, as the pages show them."""

    policy: PolicyState
    text: str  # what the view says about the policy: loading progress, what is loaded, why it failed
    checkpoint: str | None  # the loaded policy's identity
    protocol: EvalProtocol
    last: TrialStatus | None  # the latest trial (recording, in review, or the one before)


@dataclass(frozen=True)
class Scores:
    """What the eval folder holds, for the loaded checkpoint and the current task."""

    done: int  # its trials on the task (kept, labelled or not), the one recording or in review left out
    table: str  # every checkpoint's success rates, markdown
    tables: tuple[Path, Path] | None  # results.md and results.csv, once written


class Evaluation:
    """Load a policy, keep the protocol, run its trials through the app's `RecordSession`. Thread-safe.

    Every action checks, through the session, that the calling tab holds control.
    """

    def __init__(
        self,
        session: RecordSession,
        jobs: TrainJobs,
        *,
        load_timeout_s: float = 180.0,
        server: Sequence[str] = SERVER,
    ) -> None:
        self.session = session
        self.jobs = jobs
        self.folder = session.data.resolve("recordings", EVAL_SET)
        self.load_timeout_s = load_timeout_s
        self.server = tuple(server)
        self._lock = threading.Lock()
        self._protocol = EvalProtocol()
        self._state: PolicyState = "none"
        self._text = "no policy loaded"
        self._generation = 0  # a load that finishes after an unload (or a newer load) is thrown away
        self._process: PolicyProcess | None = None
        self._policy: RemotePolicy | None = None
        self._pilot: Pilot | None = None
        self._last: TrialStatus | None = None
        self._stages: dict[Path, tuple[int, int | None]] = {}  # config.json: (mtime, stage)
        self._trials_key: tuple[int, float] | None = None
        self._trials: list[Trial] = []  # the eval folder's, read again when it changes
        session.open_eval_folder(self.folder)  # trials a crash cut short are offered for review

    # ---- checkpoints ------------------------------------------------------------------------------------------
    def checkpoints(self) -> list[str]:
        """`RUN/step_NNNNNN` of every stage-II checkpoint of the runs that are not training, and `RUN/NNNNNN`
        of every checkpoint a `lerobot-train` run under DATA/runs saved (ACT, Diffusion, ...), newest first."""
        found = []
        for job in self.jobs.jobs():
            if job.status in ACTIVE:
                continue
            for c in self.jobs.checkpoints(job.name):
                if self._stage(c.path) == 2 and (c.path / "model.safetensors").is_file():
                    found.append((c.saved_at, f"{job.name}/{c.name}"))
        runs = self.session.data.area("runs")
        for saved in runs.glob(f"*/{CHECKPOINTS}/[0-9]*/{LEROBOT_MODEL}"):
            run = saved.parent.parent.parent
            if run.is_symlink() or not (saved / "model.safetensors").is_file():
                continue  # a run linked in from elsewhere is not read (web.paths)
            with contextlib.suppress(OSError):
                found.append((saved.stat().st_mtime, f"{run.name}/{saved.parent.name}"))
        return [name for _, name in sorted(found, reverse=True)]

    def _stage(self, folder: Path) -> int | None:
        path = folder / "config.json"
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            return None
        cached = self._stages.get(folder)
        if cached is None or cached[0] != mtime:
            try:
                stage = json.loads(path.read_text()).get("stage")
            except (OSError, ValueError, AttributeError):
                stage = None
            cached = self._stages[folder] = (mtime, stage if isinstance(stage, int) else None)
        return cached[1]

    def _resolve(self, name: str) -> tuple[Path, bool]:
        """The checkpoint folder `name` names, and whether it is a policy saved by lerobot."""
        runs = self.session.data.area("runs")
        run, _, step = name.strip().partition("/")
        if not run or not step or "/" in step:
            raise PolicyError(
                f"cannot load the policy: {shown(name)} names no checkpoint; choose one as RUN/step_NNNNNN "
                "(no stage-II checkpoint yet: train one in the Train tab)"
            )
        folder = self.session.data.resolve("runs", run) / CHECKPOINTS / check_name(step, what="checkpoint")
        lerobot = folder / LEROBOT_MODEL
        if (lerobot / "model.safetensors").is_file() and (lerobot / "config.json").is_file():
            return self.session.data.inside(lerobot, what=f"lerobot policy {name.strip()!r}"), True
        if not (folder / "model.safetensors").is_file():
            raise PolicyError(
                f"cannot load the policy: there is no checkpoint {shown(name)} in {runs} "
                "(choose one from the list; train one in the Train tab)"
            )
        self.session.data.inside(folder, what=f"checkpoint {name.strip()!r}")  # a symlink planted in the run
        stage = self._stage(folder)
        if stage != 2:
            raise PolicyError(
                f"cannot load the policy: {name} is a stage-{stage or '?'} checkpoint; the rig needs a stage-II "
                "policy (train stage 2 on it in the Train tab)"
            )
        return folder, False

    # ---- the policy -------------------------------------------------------------------------------------------
    def load(
        self, client: str, *, checkpoint: str = "", url: str = "", token: str = "", device: str = "cpu"
    ) -> None:
        """Start loading a policy (returns at once; `status` follows it): a checkpoint under DATA/runs served by
        a child `vtam serve-policy` on `device`, or, when `url` is given, the policy server at that address
        (`token`: its access token, by default $VTAM_POLICY_TOKEN; a server on loopback may need none)."""
        self._require(client)
        url, device = url.strip(), device.strip() or "cpu"
        if not DEVICE_RE.fullmatch(device):
            raise PolicyError(f"cannot load the policy: device {shown(device)} is not cpu, cuda or cuda:N")
        if url:
            if not re.fullmatch(r"wss?://[^\s/]+(/\S*)?", url):
                raise PolicyError(
                    f"cannot load the policy: {url!r} is not a policy server address; give it as "
                    "ws://HOST:PORT (what `vtam serve-policy` prints)"
                )
            folder, lerobot = None, False
            what = url
        else:
            folder, lerobot = self._resolve(checkpoint)
            what = checkpoint.strip()
        with self._lock:
            if self._state == "loading":
                raise NotAllowed("a policy is loading: wait for it, or Unload to cancel")
            self._unload_locked()
            self._generation += 1
            generation = self._generation
            self._state, self._text = "loading", f"loading {what} ..."
        threading.Thread(
            target=self._load,
            args=(generation, what, folder, lerobot, url, token.strip() or os.environ.get(TOKEN_ENV) or None),
            kwargs={"device": device},
            name="policy-load",
            daemon=True,
        ).start()

    def _load(
        self,
        generation: int,
        what: str,
        folder: Path | None,
        lerobot: bool,
        url: str,
        token: str | None,
        *,
        device: str,
    ) -> None:
        process = None
        try:
            if folder is not None:
                process = PolicyProcess(
                    folder, device=device, timeout_s=self.load_timeout_s, command=self.server, lerobot=lerobot
                )
                with self._lock:
                    if generation != self._generation:
                        return
                    self._process = process
                policy = process.start(lambda text: self._progress(generation, f"loading {what}: {text}"))
                where = f"a policy server of this app (pid {process.pid}, {device})"
            else:
                try:
                    policy = RemotePolicy(url, token=token)
                except PermissionError as e:  # the server's access token is missing or wrong
                    raise PolicyError(f"cannot load the policy: {e}; here: the 'Server token' field") from e
                except ConnectionError as e:
                    raise PolicyError(f"cannot load the policy: {e}") from e
                where = url
        except (PolicyError, RuntimeError, OSError, ValueError) as e:
            if process is not None:
                process.stop()
            text = (
                str(e) if str(e).startswith(("cannot load", "cancelled")) else f"cannot load the policy: {e}"
            )
            with self._lock:
                if generation == self._generation:
                    self._state, self._text, self._process = "failed", text, None
            return
        with self._lock:
            if generation == self._generation:
                self._policy, self._process = policy, process
                self._state = "loaded"
                self._text = (
                    f"loaded **{policy.spec.checkpoint}** from {where}; views {', '.join(policy.spec.views)}"
                )
                return
        with contextlib.suppress(Exception):  # unloaded meanwhile
            policy.close()
        if process is not None:
            process.stop()

    def _progress(self, generation: int, text: str) -> None:
        with self._lock:
            if generation == self._generation and self._state == "loading":
                self._text = text

    def unload(self, client: str) -> None:
        """Let the policy go (and end its server process, if the app started one); cancels a load."""
        self._require(client)
        with self._lock:
            self._generation += 1
            self._unload_locked()
            self._state, self._text = "none", "no policy loaded"

    def _unload_locked(self) -> None:
        pilot, policy, process = self._pilot, self._policy, self._process
        self._pilot = self._policy = self._process = None
        if pilot is not None:
            pilot.close()
        if policy is not None:
            with contextlib.suppress(Exception):
                policy.close()
        if process is not None:
            threading.Thread(target=process.stop, name="policy-stop", daemon=True).start()

    def close(self) -> None:
        """At the app's end: the policy server child ends with it."""
        with self._lock:
            self._generation += 1
            process = self._process
            self._process = None
            self._unload_locked()
        if process is not None:
            process.stop()

    # ---- the protocol and the trials --------------------------------------------------------------------------
    def configure(self, client: str, **changes: object) -> EvalProtocol:
        """Change the protocol (not while a trial records)."""
        self.session.require(client, "idle", "review", "reset")
        with self._lock:
            self._protocol = replace(self._protocol, **changes)  # type: ignore[arg-type]  # validated by it
            return self._protocol

    def start_trial(self, client: str) -> TrialRun:
        """The next trial of the loaded checkpoint: its scene, the policy drives, it records."""
        self._require(client)
        session = self.session.status()
        with self._lock:
            policy, protocol = self._policy, self._protocol
            if self._state == "loading":
                raise NotAllowed("the policy is still loading: wait for it")
            if policy is None:
                raise NotAllowed("load a policy first (a checkpoint, or a policy server's URL)")
            if self._pilot is not None and self._pilot.error is not None:
                raise NotAllowed(f"{self._pilot.error}: Unload it and Load it again (is its server running?)")
            streams = {s.name for s in self.session.rig.streams()}
            missing = [v for v in policy.spec.views if v not in streams]
            if missing:
                raise NotAllowed(
                    f"the policy looks at {', '.join(missing)}, which this rig does not stream "
                    f"(it has {', '.join(sorted(streams))}): use a rig config with those cameras"
                )
            pilot = self._pilot
            if pilot is None or pilot.replan_ticks != max(1, round(protocol.replan_s * 30.0)):
                if pilot is not None:
                    pilot.close()
                pilot = self._pilot = Pilot(
                    policy, policy.spec, self.session.latest, task="", replan_s=protocol.replan_s
                )
        done = self.scores(protocol=protocol).done
        name = protocol.scored_as(policy.spec.checkpoint)
        if done >= protocol.trials:
            raise NotAllowed(
                f"all {protocol.trials} trials of {name} on {session.setup.task} are done: raise "
                "'Trials per task' or set another label to run more"
            )
        trial = TrialRun(
            pilot,
            folder=self.folder,
            instruction=session.setup.instruction,
            number=done,
            seed=EVAL_SEED + done,
            seconds=protocol.seconds,
            label=protocol.label,
            replan_s=protocol.replan_s,
        )
        self.session.start_trial(client, trial)
        return trial

    def pause(self, client: str) -> None:
        self.session.pause_trial(client, True)

    def resume(self, client: str) -> None:
        self.session.pause_trial(client, False)

    def take_over(self, client: str) -> None:
        self.session.take_over(client)

    def stop_trial(self, client: str) -> None:
        self.session.require(client, "recording")
        if self.session.status().trial is None:
            raise NotAllowed("no trial is running (a demonstration records: stop it in the Record tab)")
        self.session.stop(client)

    # ---- what the pages show ----------------------------------------------------------------------------------
    def status(self, session: Status | None = None) -> EvalStatus:
        """The policy and the protocol; `session` (the RecordSession's status) updates the latest trial."""
        if session is not None and session.trial is not None:
            self._last = session.trial
        with self._lock:
            state, text = self._state, self._text
            if self._process is not None and state == "loaded" and self._process.returncode() is not None:
                state, text = (
                    "failed",
                    (
                        f"the policy server (pid {self._process.pid}) exited with code {self._process.returncode()}: "
                        f"{self._process.tail() or 'no output'}; Load it again"
                    ),
                )
            elif self._pilot is not None and self._pilot.error is not None and state == "loaded":
                state, text = "failed", f"{self._pilot.error}: Unload it and Load it again"
            return EvalStatus(
                policy=state,
                text=text,
                checkpoint=self._policy.spec.checkpoint if self._policy is not None else None,
                protocol=self._protocol,
                last=self._last,
            )

    def scores(self, *, protocol: EvalProtocol | None = None) -> Scores:
        """The loaded checkpoint's trial count and every checkpoint's table, from the eval folder's sidecars
        (read again only when the folder changed)."""
        with self._lock:
            protocol = protocol or self._protocol
            checkpoint = self._policy.spec.checkpoint if self._policy is not None else None
        status = self.session.status()
        current = status.episode or (status.review.path.name if status.review is not None else None)
        trials = self._folder_trials()
        name = protocol.scored_as(checkpoint) if checkpoint is not None else None
        done = sum(
            1 for t in trials if t.checkpoint == name and t.task == status.setup.task and t.episode != current
        )
        md, csv = self.folder / "results.md", self.folder / "results.csv"
        return Scores(
            done=done,
            table=to_markdown(results(trials)) if trials else "",
            tables=(md, csv) if md.is_file() and csv.is_file() else None,
        )

    def _folder_trials(self) -> list[Trial]:
        try:
            mtime = self.folder.stat().st_mtime_ns
        except OSError:
            return []
        now = time.monotonic()
        with self._lock:
            key = self._trials_key
            if key is not None and key[0] == mtime and now - key[1] < 5.0:
                return list(self._trials)
        trials = trials_from_folders([self.folder])
        with self._lock:
            self._trials, self._trials_key = trials, (mtime, now)
        return list(trials)

    def _require(self, client: str) -> None:
        self.session.require(client)
        if self.session.status().state == "recording":
            raise NotAllowed("a recording is in progress: stop it first")
