"""Rollout speed: chunk latency, the share of ticks the arm held, and the safety limits, while a policy drives.

    .venv/bin/python -m bench.eval_rollout                         # builds a tiny stage-II checkpoint first
    .venv/bin/python -m bench.eval_rollout --preset cpu            # the same for the cpu preset
    .venv/bin/python -m bench.eval_rollout --checkpoint RUN --device cuda --trials 3
    .venv/bin/python -m bench.eval_rollout --oracle --seconds 20   # the pipeline alone, paper-sized observations

Without --checkpoint it records two 3 s sim demos, converts them and trains `--preset` 2 steps per stage (about
a minute for tiny here), as the tests do: the weights are untrained, the speed is the preset's. It then runs
`--trials` trials on the simulated rig twice: with the policy in this process (beside the rig's threads), and
served by a `vtam serve-policy` child process, as `vtam eval --checkpoint` and the app run it. Printed per
mode: chunk latency (observation taken -> chunk ready) median and max, the policy's own compute time, the
chunks (how many were computed with the arm held still because the policy was slower than its chunk, how
many arrived stale), the actions sent, the share of the policy's ticks the arm held for want of a chunk, how
many of the actions the arm's safety limits changed (an untrained policy's are far off: most are), and the
control rate achieved.
"""

from __future__ import annotations

import collections
import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from collect.eval.protocol import EvalPlan, TrialResult, run_evaluation
from collect.recorder.recorder import RecorderSettings


@dataclass
class Args:
    checkpoint: Path | None = None  # a stage-II run; default: train one of --preset from sim demos
    preset: str = "tiny"  # without --checkpoint: the preset to train (2 steps a stage)
    device: str = "cpu"
    denoise_steps: int = 10
    trials: int = 2
    seconds: float = 8.0  # per trial
    replan_s: float = 1.0
    oracle: bool = False  # instead of a checkpoint: the sim's oracle, sent the paper's observation (3 views,
    # 4 memory frames 8 apart, full size): the rollout pipeline's own cost, with a 54-step chunk


class SeesEverything:
    """The oracle policy, asked with the observation a paper-preset policy gets (it ignores the images)."""

    def __init__(self, oracle: Any) -> None:
        self.oracle = oracle
        self.spec = dataclasses.replace(
            oracle.spec, views=("front", "wrist", "tactile"), memory_frames=4, memory_stride=8
        )

    def predict(self, observation: Any) -> Any:
        return self.oracle.predict(observation)


def untrained_checkpoint(root: Path, preset_name: str) -> Path:
    from collect.session import SessionPlan, record_episodes
    from dataset.convert import ConvertOptions, convert
    from train.config import preset
    from train.loop import train

    settings = RecorderSettings(min_free_bytes=1 << 26)
    recorded = record_episodes(
        SessionPlan(out=root / "rec", episodes=2, seconds=3.0, seed=5), settings=settings, log=lambda s: None
    )
    convert(
        [r.path for r in recorded],
        root / "ds",
        ConvertOptions(workers=1, on_gap="drop-span", min_span_s=1.0, tolerance_ms=250.0),
    )
    base = dataclasses.replace(preset(preset_name), dataset=root / "ds", steps=2, checkpoint_every=2)
    if base.model.vae == "learned":  # the VAE trained on the dataset's frames first: 2 steps too
        base = dataclasses.replace(base, autoencoder=dataclasses.replace(base.autoencoder, steps=2))
    train(dataclasses.replace(base, out=root / "s1"), log=lambda s: None)
    return train(dataclasses.replace(base, out=root / "s2", stage=2, init=root / "s1"), log=lambda s: None)


def report(mode: str, done: list[TrialResult]) -> None:
    latency = np.concatenate([np.asarray(r.stats.latency_s) for r in done]) * 1e3
    compute = np.concatenate([np.asarray(r.stats.policy_s) for r in done]) * 1e3
    intervals = np.concatenate([np.asarray(r.stats.tick_interval_s) for r in done])
    chunks = sum(r.stats.chunks for r in done)
    blocked = sum(r.stats.blocked_chunks for r in done)
    stale = sum(r.stats.stale_chunks for r in done)
    ticks = sum(r.stats.ticks for r in done)
    held = sum(r.stats.held_ticks for r in done)
    startup = sum(r.stats.startup_ticks for r in done)
    limited = sum(r.limited for r in done)
    ended = collections.Counter(r.episode.outcome.stop_reason for r in done)
    if set(ended) != {"completed"}:  # a policy that failed (a server's timeout) ends its trial early
        notes = [
            r.episode.outcome.notes.splitlines()[0]
            for r in done
            if r.episode.outcome.stop_reason != "completed"
        ]
        print(f"{mode:7s}: trials ended {dict(ended)}: {'; '.join(notes)}")
    if not len(latency):
        print(f"{mode:7s}: no chunk arrived in {len(done)} trials; {held} ticks held")
        return
    print(
        f"{mode:7s}: chunk latency median {np.median(latency):.0f} ms "
        f"(p90 {np.percentile(latency, 90):.0f}, max {latency.max():.0f}), "
        f"policy compute median {np.median(compute):.0f} ms; held {held / max(1, ticks + held):.1%} of ticks"
    )
    p90_ms = np.percentile(intervals, 90) * 1e3
    print(
        f"{mode:7s}: {chunks} chunks ({blocked} blocking, {stale} stale), {ticks} actions sent, "
        f"{held} ticks held ({startup} before a trial's first chunk), "
        f"{limited}/{ticks} actions changed by the safety limits; "
        f"control {1 / np.median(intervals):.1f} Hz (tick interval p90 {p90_ms:.1f} ms)"
    )


def oracle_runs(args: Args, root: Path, settings: RecorderSettings) -> None:
    from collect.eval.oracle import OraclePolicy
    from train.policy import PolicyServer, RemotePolicy

    plan = EvalPlan(out=root / "local", trials=args.trials, seconds=args.seconds, replan_s=args.replan_s)
    print(
        "the sim's oracle, sent 3 full-size views with 4 memory frames (its server runs in a thread here: the "
        f"oracle reads the sim's world); replan every {args.replan_s:g} s"
    )

    def local(rig: Any) -> Any:
        return SeesEverything(OraclePolicy(rig.devices["arm"].world))

    done = run_evaluation(plan, local, settings=settings, log=lambda s: None)
    report("local", done)
    servers: list[Any] = []

    def remote(rig: Any) -> Any:
        servers.append(PolicyServer(local(rig), port=0).start())
        return RemotePolicy(f"ws://127.0.0.1:{servers[-1].port}")

    try:
        done += (
            more := run_evaluation(
                dataclasses.replace(plan, out=root / "server"), remote, settings=settings, log=lambda s: None
            )
        )
        report("server", more)
    finally:
        for server in servers:
            server.stop()
    print(f"sim verdicts: {[r.verdict for r in done]}")


def main(args: Args) -> None:
    from collect.eval.policy_process import PolicyProcess
    from train.policy import LocalPolicy

    settings = RecorderSettings(min_free_bytes=1 << 26)
    with tempfile.TemporaryDirectory(prefix="vtam-bench-eval-") as tmp:
        if args.oracle:
            oracle_runs(args, Path(tmp), settings)
            return
        root = Path(tmp)
        checkpoint = args.checkpoint or untrained_checkpoint(root, args.preset)
        policy = LocalPolicy(checkpoint, device=args.device, denoise_steps=args.denoise_steps)
        spec = policy.spec
        print(
            f"checkpoint {spec.checkpoint}, preset {policy.config.preset}, {spec.horizon}-action chunks "
            f"({spec.horizon / 30:.2f} s), device {args.device}, {args.denoise_steps} denoising steps, "
            f"replan every {args.replan_s:g} s, {args.trials} trials of {args.seconds:g} s"
        )
        plan = EvalPlan(out=root / "local", trials=args.trials, seconds=args.seconds, replan_s=args.replan_s)
        report("local", run_evaluation(plan, policy, settings=settings, log=lambda s: None))
        del policy  # the server child gets the cores to itself
        process = PolicyProcess(checkpoint, device=args.device, denoise_steps=args.denoise_steps)
        try:
            remote = process.start()
            plan = dataclasses.replace(plan, out=root / "server")
            report("server", run_evaluation(plan, remote, settings=settings, log=lambda s: None))
        finally:
            process.stop()


if __name__ == "__main__":
    main(tyro.cli(Args))
