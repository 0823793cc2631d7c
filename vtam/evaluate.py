"""`vtam eval` (run a stage-II policy on the rig for N trials per task and score it) and `vtam serve-policy`."""

from __future__ import annotations

import collections
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collect.eval.protocol import EVAL_SEED, TrialControl


@dataclass
class Eval:
    """Evaluate a trained policy: N trials per task on the (simulated) rig, each recorded like a demonstration
    and scored; the table (successes / trials with Wilson 95% intervals, checkpoints side by side) is printed
    and written to <out>/results.md and results.csv.

    `vtam eval --checkpoint runs/s2 --trials 20` serves the policy from a `vtam serve-policy` child process of
    its own, as the app does (the model's inference stays out of the process that runs the rig's control loop
    and recorder); `--policy-url ws://gpu-box:8765` uses `vtam serve-policy` elsewhere. On the sim rig the
    simulator judges each trial; with --rig the operator resets the scene before each trial and labels it
    after. `vtam eval --results DIR...` only prints the table.
    """

    checkpoint: Path | None = None
    """A stage-II checkpoint: a run folder (its latest checkpoint) or one checkpoints/step_N folder."""
    lerobot_policy: Path | None = None
    """Instead of --checkpoint: a policy saved by lerobot (ACT, Diffusion, ...: its pretrained_model/ folder, or
    the lerobot-train output folder for its last checkpoint), served the same way, with its own pre- and
    post-processors, so it is scored on the same rig and protocol as a VTAM checkpoint."""
    policy_url: str | None = None
    """Instead of --checkpoint: the websocket URL of a policy server (`vtam serve-policy`)."""
    policy_token: str | None = None
    """With --policy-url: the server's access token (default: $VTAM_POLICY_TOKEN; a server on loopback may need
    none)."""
    out: Path = Path("recordings/eval")
    """Folder the trials go into (the app's Evaluate view uses data/recordings/eval)."""
    trials: int = 20
    """Trials per task (the paper reports 20)."""
    seconds: float = 40.0
    """Time limit of one trial."""
    task: str = "pick_place_chip"
    """Task name, recorded in every trial."""
    instruction: str | None = None
    """The language instruction the policy is conditioned on (default: the sim task's own, as `vtam record`
    writes it)."""
    label: str = ""
    """An ablation's name, shown beside the checkpoint in the tables."""
    rig: Path | None = None
    """A rig TOML file naming the devices (default: the built-in simulated rig); a TOML of sim devices with the
    autopilot (e.g. smaller cameras) is still judged by the sim, one without it by the operator."""
    seed: int = EVAL_SEED
    """Trial k uses scene seed seed + k (the sim places the chip and plate from it)."""
    replan_s: float = 1.0
    """How often the policy is asked for a new chunk (it holds 54 actions, 1.8 s)."""
    device: str = "cpu"
    """With --checkpoint: where the policy's server process runs the model (cpu, cuda, cuda:1)."""
    denoise_steps: int = 10
    """Denoising steps of the action expert per chunk."""
    noise: float = 1.0
    """Scale of the action sampler's starting noise, 0 to 1: 1 samples the learned distribution of chunks, 0 gives
    the same chunk for the same observation (deterministic)."""
    results: tuple[Path, ...] = ()
    """Instead of running trials: print the table of the trials recorded in these folders."""

    def run(self) -> int:
        from collect.config import ConfigError, RigConfig, interactive_sim_rig
        from collect.devices import DeviceError
        from collect.eval.protocol import EvalPlan, EvalTask, run_evaluation
        from collect.eval.results import results, to_markdown, trials_from_folders
        from collect.files import FolderLockedError
        from collect.recorder.recorder import RecorderError
        from collect.sim.tasks import sim_task

        if self.results:
            missing = [str(p) for p in self.results if not p.is_dir()]
            if missing:
                print(f"error: no such folder: {', '.join(missing)}", file=sys.stderr)
                return 2
            rows = results(trials_from_folders(list(self.results)))
            if not rows:
                print("no evaluation trials in these folders", file=sys.stderr)
                return 1
            print(to_markdown(rows), end="")
            return 0
        if sum(p is not None for p in (self.checkpoint, self.lerobot_policy, self.policy_url)) != 1:
            print(
                "error: name one policy: --checkpoint RUN, --lerobot-policy PATH or --policy-url ws://HOST:PORT",
                file=sys.stderr,
            )
            return 2
        if self.trials < 1 or self.seconds <= 0 or self.replan_s <= 0 or not 0.0 <= self.noise <= 1.0:
            print(
                "error: --trials must be >= 1, --seconds and --replan-s > 0, --noise from 0 to 1",
                file=sys.stderr,
            )
            return 2
        try:
            rig = RigConfig.from_toml(self.rig) if self.rig is not None else None
            if rig is None or rig.simulated:  # a sim rig's TOML (other camera sizes) is judged by the sim too
                rig = interactive_sim_rig(self.seed, rig)
            policy, release = self._policy()
        except (ConfigError, FileNotFoundError, ValueError, ConnectionError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        real = not rig.simulated
        plan = EvalPlan(
            out=self.out,
            tasks=(EvalTask(self.task, self.instruction or sim_task(self.task).instruction),),
            trials=self.trials,
            seconds=self.seconds,
            seed=self.seed,
            label=self.label,
            replan_s=self.replan_s,
        )
        print(f"evaluating {policy.spec.checkpoint}: {self.trials} trials of {self.task} into {self.out}")
        console = ConsoleControl() if real or sys.stdin.isatty() else None
        if console is not None:
            print(console.HELP)
        try:
            done = run_evaluation(
                plan,
                policy,
                rig,
                ask=console.ask if real and console is not None else None,
                ready=console.ready if real and console is not None else None,
                control=console,
                on_trial=lambda r: print(_trial_line(r), flush=True),
            )
        except (ConfigError, DeviceError, RecorderError, FolderLockedError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: the trial in progress was kept", file=sys.stderr)
            return 130
        finally:
            release()
        print()
        print(to_markdown(results(trials_from_folders([self.out]))), end="")
        print(f"tables: {self.out / 'results.md'}, {self.out / 'results.csv'}")
        return 0 if len(done) == self.trials and (console is None or not console.aborted) else 1

    def _policy(self) -> tuple[Any, Callable[[], object]]:
        """The policy, and how to let it go when the trials are done."""
        if self.policy_url is not None:
            from train.policy import TOKEN_ENV, RemotePolicy

            token = self.policy_token or os.environ.get(TOKEN_ENV) or None
            remote = RemotePolicy(self.policy_url, token=token)
            return remote, remote.close
        from collect.eval.policy_process import PolicyProcess
        from train.checkpoints import describe_checkpoint, resolve_checkpoint

        # a wrong checkpoint or folder is said at once, before a child spends seconds loading torch
        if self.lerobot_policy is not None:
            from train.lerobot_policy import resolve_pretrained

            resolve_pretrained(self.lerobot_policy)
            process = PolicyProcess(self.lerobot_policy, device=self.device, lerobot=True)
        else:
            assert self.checkpoint is not None
            stage = describe_checkpoint(self.checkpoint).get("stage")
            if stage != 2:
                folder = resolve_checkpoint(self.checkpoint)
                raise ValueError(f"{folder} is a stage-{stage} checkpoint; a policy needs stage 2")
            process = PolicyProcess(
                self.checkpoint, device=self.device, denoise_steps=self.denoise_steps, noise=self.noise
            )
        print(
            f"loading {process.checkpoint} into a `vtam serve-policy` child on {self.device} ...", flush=True
        )
        try:
            policy = process.start()
        except BaseException:  # a failed or interrupted load leaves no child behind
            process.stop()
            raise
        print(f"the policy is served by pid {process.pid} at {process.url}", flush=True)
        return policy, process.stop


def _trial_line(result: Any) -> str:
    label = {None: "unlabelled", True: "success", False: "failure"}[result.success]
    verdict = f" (sim: {result.verdict})" if result.verdict else ""
    return f"trial seed {result.seed}: {label}{verdict}; {result.stats.summary()}"


class ConsoleControl(TrialControl):
    """The terminal as the operator's panel: during a trial `p` pauses or resumes the policy, `t` hands the arm
    to the rig's teleop input, `s` stops the trial and `q` the evaluation (each followed by Enter); between
    trials it asks the operator to reset the scene and to label the trial."""

    KEYS = ("p", "t", "s", "q")
    HELP = "keys during a trial (then Enter): p pause/resume, t take over, s stop the trial, q stop the evaluation"

    def __init__(self) -> None:
        super().__init__()
        self._lines: collections.deque[str | None] = collections.deque()
        self._arrived = threading.Condition()
        threading.Thread(target=self._read, name="console", daemon=True).start()

    def _read(self) -> None:
        for line in sys.stdin:
            with self._arrived:
                self._lines.append(line.strip().lower())
                self._arrived.notify_all()
        with self._arrived:
            self._lines.append(None)  # end of input: nothing more will come
            self._arrived.notify_all()

    def _line(self) -> str | None:
        with self._arrived:
            self._arrived.wait_for(lambda: bool(self._lines))
            line = self._lines[0]
            if line is not None:  # the end of input stays, for every later prompt
                self._lines.popleft()
            return line

    def poll(self) -> None:
        # only the trial's keys are taken here; anything else typed ahead waits for the next prompt
        while True:
            with self._arrived:
                if not self._lines or self._lines[0] not in self.KEYS:
                    return
                line = self._lines.popleft()
            if line == "p":
                print(
                    "paused: the arm holds" if self.toggle_pause() else "resumed: the policy drives",
                    flush=True,
                )
            elif line == "t":
                self.take_over()
                print("taken over: the teleop input drives; the trial keeps recording", flush=True)
            elif line == "s":
                self.stop_trial()
            else:
                self.abort()

    def ready(self, k: int, task: Any) -> None:
        print(
            f"trial {k + 1}: reset the scene for {task.name!r}, then press Enter to let the policy drive",
            flush=True,
        )
        if self._line() in (None, "q"):
            self.abort()

    def ask(self, k: int, task: Any) -> bool | None:
        while True:
            print(f"trial {k + 1}: did it succeed? [y/n, Enter leaves it unlabelled]", flush=True)
            answer = self._line()
            if answer in ("y", "yes"):
                return True
            if answer in ("n", "no"):
                return False
            if answer in ("", None):
                return None


@dataclass
class ServePolicy:
    """Serve a stage-II checkpoint (or a policy saved by lerobot) over a websocket, for `vtam eval --policy-url`
    and the app's Evaluate view (run it on the GPU box; the rig's machine needs no torch)."""

    checkpoint: Path | None = None
    """A stage-II checkpoint: a run folder (its latest checkpoint) or one checkpoints/step_N folder."""
    lerobot_policy: Path | None = None
    """Instead of --checkpoint: a policy saved by lerobot (ACT, Diffusion, ...: its pretrained_model/ folder, or
    the lerobot-train output folder for its last checkpoint), run with its own pre- and post-processors."""
    host: str = "127.0.0.1"
    """Interface to bind; anything but loopback serves the policy to the network and needs --token."""
    token: str | None = None
    """An access token every client must send (`vtam eval --policy-token`); default $VTAM_POLICY_TOKEN. Required
    for any host but loopback; make one with `python -c "import secrets; print(secrets.token_urlsafe())"`."""
    port: int = 8765
    """Port to listen on (0: any free one, printed)."""
    device: str = "cpu"
    """Where the model runs (cpu, cuda, cuda:1)."""
    denoise_steps: int = 10
    """Denoising steps of the action expert per chunk."""
    noise: float = 1.0
    """Scale of the action sampler's starting noise, 0 to 1: 1 samples the learned distribution of chunks, 0 gives
    the same chunk for the same observation (deterministic)."""
    exit_with_stdin: bool = False
    """End when standard input closes: the app's child server ends with the app, even one killed with SIGKILL."""

    def run(self) -> int:
        from train.policy import TOKEN_ENV, is_loopback

        if (self.checkpoint is None) == (self.lerobot_policy is None):
            print(
                "error: give the policy to serve: --checkpoint RUN (a VTAM stage-II run) or --lerobot-policy "
                "PATH (a policy folder lerobot saved), one of the two",
                file=sys.stderr,
            )
            return 2
        # before the checkpoint loads (which takes a while): a server the network can reach needs a token
        token = self.token if self.token is not None else os.environ.get(TOKEN_ENV) or None
        if token is not None and not token.strip():
            print("error: the access token is empty; give a real one or none", file=sys.stderr)
            return 2
        if not is_loopback(self.host):
            if token is None:
                print(
                    f"error: --host {self.host} would serve the policy to the network without access control; "
                    f"give an access token with --token TOKEN (or {TOKEN_ENV}) that clients send with "
                    "`vtam eval --policy-token`, or keep the default --host 127.0.0.1",
                    file=sys.stderr,
                )
                return 2
            print(
                f"warning: serving the policy to the network on {self.host}:{self.port}; only clients with the "
                "access token are served, and the token travels in clear text (use a trusted network)",
                file=sys.stderr,
                flush=True,
            )
        from train.checkpoints import resolve_checkpoint
        from train.policy import LocalPolicy, Policy, PolicyServer

        try:
            policy: Policy
            if self.lerobot_policy is not None:
                from train.lerobot_policy import LeRobotPolicy, resolve_pretrained

                resolve_pretrained(self.lerobot_policy)  # a wrong folder is said at once, before torch loads
                policy = LeRobotPolicy(self.lerobot_policy, device=self.device)
            else:
                assert self.checkpoint is not None
                resolve_checkpoint(self.checkpoint)  # a missing one is said at once, before torch loads
                policy = LocalPolicy(
                    self.checkpoint, device=self.device, denoise_steps=self.denoise_steps, noise=self.noise
                )
            server = PolicyServer(policy, host=self.host, port=self.port, token=token).start()
        except (FileNotFoundError, ValueError, RuntimeError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        # SIGTERM (how the app's Evaluate view and service managers stop it) ends it as cleanly as Ctrl-C
        stop = threading.Event()
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
        if self.exit_with_stdin:

            def watch() -> None:
                # the raw descriptor: a thread blocked in sys.stdin's buffered reader aborts the interpreter's exit
                while os.read(0, 4096):
                    pass  # end of input: the parent has gone
                stop.set()

            threading.Thread(target=watch, name="stdin-watch", daemon=True).start()
        print(f"serving {policy.spec.checkpoint} at ws://{self.host}:{server.port}", flush=True)
        try:
            while not stop.wait(1.0):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            server.stop()
            signal.signal(signal.SIGTERM, previous)
        return 0
