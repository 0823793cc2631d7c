"""Rollout speed: policy latency per chunk and the control rate the rig achieves while a policy drives it.

    .venv/bin/python -m bench.eval_rollout                         # builds a tiny stage-II checkpoint first
    .venv/bin/python -m bench.eval_rollout --checkpoint RUN --device cuda --trials 3
    .venv/bin/python -m bench.eval_rollout --oracle --seconds 20   # the pipeline alone, paper-sized observations

Without --checkpoint it records two 3 s sim demos, converts them and trains the `tiny` preset 2 steps per
stage (about a minute here), as the tests do. It then runs `--trials` trials on the simulated rig twice: with
the policy in this process and through the websocket policy server (`vtam serve-policy`'s code, on loopback).
Printed per mode: chunk latency (observation taken -> chunk ready) median and max, the policy's own compute
time, the achieved control rate (median tick interval), the share of ticks the arm held for want of a chunk,
and how many actions the arm's safety limits changed.
"""

from __future__ import annotations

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
    checkpoint: Path | None = None  # a stage-II run; default: train a tiny one from sim demos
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


def tiny_checkpoint(root: Path) -> Path:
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
    base = dataclasses.replace(preset("tiny"), dataset=root / "ds", steps=2, checkpoint_every=2)
    train(dataclasses.replace(base, out=root / "s1"), log=lambda s: None)
    return train(dataclasses.replace(base, out=root / "s2", stage=2, init=root / "s1"), log=lambda s: None)


def report(mode: str, done: list[TrialResult]) -> None:
    latency = np.concatenate([np.asarray(r.stats.latency_s) for r in done]) * 1e3
    compute = np.concatenate([np.asarray(r.stats.policy_s) for r in done]) * 1e3
    intervals = np.concatenate([np.asarray(r.stats.tick_interval_s) for r in done])
    ticks = sum(r.stats.ticks for r in done)
    held = sum(r.stats.held_ticks for r in done)
    limited = sum(r.limited for r in done)
    print(
        f"{mode:7s}: {len(latency)} chunks, latency median {np.median(latency):.0f} ms (max {latency.max():.0f}), "
        f"policy compute median {np.median(compute):.0f} ms"
    )
    p90_ms = np.percentile(intervals, 90) * 1e3
    print(
        f"{mode:7s}: control {1 / np.median(intervals):.1f} Hz (tick interval p90 {p90_ms:.1f} ms), "
        f"held {held / max(1, ticks + held):.1%} of ticks, {limited}/{ticks} actions changed by the safety limits"
    )


def oracle_runs(args: Args, root: Path, settings: RecorderSettings) -> None:
    from collect.eval.oracle import OraclePolicy
    from train.policy import PolicyServer, RemotePolicy

    plan = EvalPlan(out=root / "local", trials=args.trials, seconds=args.seconds, replan_s=args.replan_s)
    print(f"the sim's oracle, sent 3 full-size views with 4 memory frames; replan every {args.replan_s:g} s")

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
                dataclasses.replace(plan, out=root / "remote"), remote, settings=settings, log=lambda s: None
            )
        )
        report("remote", more)
    finally:
        for server in servers:
            server.stop()
    print(f"sim verdicts: {[r.verdict for r in done]}")


def main(args: Args) -> None:
    from train.policy import LocalPolicy, PolicyServer, RemotePolicy

    settings = RecorderSettings(min_free_bytes=1 << 26)
    with tempfile.TemporaryDirectory(prefix="vtam-bench-eval-") as tmp:
        if args.oracle:
            oracle_runs(args, Path(tmp), settings)
            return
        root = Path(tmp)
        checkpoint = args.checkpoint or tiny_checkpoint(root)
        policy = LocalPolicy(checkpoint, device=args.device, denoise_steps=args.denoise_steps)
        print(
            f"checkpoint {policy.spec.checkpoint}, preset {policy.config.preset}, device {args.device}, "
            f"{args.denoise_steps} denoising steps, replan every {args.replan_s:g} s"
        )
        plan = EvalPlan(out=root / "local", trials=args.trials, seconds=args.seconds, replan_s=args.replan_s)
        report("local", run_evaluation(plan, policy, settings=settings, log=lambda s: None))
        server = PolicyServer(policy, port=0).start()
        try:
            remote = RemotePolicy(f"ws://127.0.0.1:{server.port}")
            plan = dataclasses.replace(plan, out=root / "remote")
            report("remote", run_evaluation(plan, remote, settings=settings, log=lambda s: None))
            remote.close()
        finally:
            server.stop()


if __name__ == "__main__":
    main(tyro.cli(Args))
