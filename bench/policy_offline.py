"""Does a trained policy look? Its chunks against the demos' own, offline, in a minute instead of a rig hour.

    .venv/bin/python -m bench.policy_offline --checkpoint RUN/checkpoints/latest --dataset DATA
    .venv/bin/python -m bench.policy_offline --checkpoint RUN --dataset DATA --episodes 12 --at 0 10 30 90

For `--episodes` episodes of a LeRobot dataset (spread over it, fixed seed), at each frame of `--at`, the policy
(a stage-II checkpoint, as `vtam eval` loads it) is given the episode's own observation (memory frames, current
frame, state, task) and its chunk is compared with the actions the demo took next: the mean absolute joint error
in radians. The same observation with another episode's images (same state) gives the error of a policy that
ignores what it sees where the scenes differ; holding the current target gives the error of doing nothing.
At frame 0 every demo starts from the same pose, so only the images can tell the scenes apart: the bench prints
how far the first chunk's end spreads over the episodes compared with the demos' own spread (the `reach`: 1 =
as varied as the demos, 0 = the same first chunk whatever the scene, the mean demo) and how well it follows the
demos' (their correlation). A policy whose reach is far below 1 goes to the middle of where the demos went,
whatever the camera shows: it cannot succeed in closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro


@dataclass
class Args:
    checkpoint: Path  # a stage-II checkpoint (or run folder)
    dataset: Path  # a LeRobot dataset made by `vtam convert` (the training set, or held-out demos)
    episodes: int = 8
    at: list[int] = field(default_factory=lambda: [0, 10, 30])  # frames of each episode to predict at
    seed: int = 0
    device: str = "cpu"
    noise: float = (
        1.0  # the scale of the action sampler's starting noise (0: deterministic; `vtam eval --noise`)
    )


def main(args: Args) -> None:
    import pyarrow.parquet as pq
    import torch

    from train.data import _numeric_columns, check_dataset, episode_frames
    from train.policy import LocalPolicy, Observation

    policy = LocalPolicy(args.checkpoint, device=args.device, seed=args.seed, noise=args.noise)
    config = policy.config
    if config.threads:
        torch.set_num_threads(config.threads)
    info = check_dataset(config, args.dataset)
    rows = pq.read_table(sorted((args.dataset / "meta" / "episodes").glob("*/*.parquet"))).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    if len(rows) < 2:
        raise SystemExit(f"{args.dataset} has {len(rows)} episode(s); the bench compares at least 2")
    rng = np.random.default_rng(args.seed)
    picked = [rows[i] for i in sorted(rng.choice(len(rows), min(args.episodes, len(rows)), replace=False))]
    wanted = {int(r["episode_index"]) for r in picked}
    columns = _numeric_columns(args.dataset, ["observation.state", "action"])
    d = config.data
    frames = {
        (view, int(ep["episode_index"])): pixels.permute(0, 2, 3, 1).numpy()
        for view in policy.views
        for ep, pixels in episode_frames(info, view, d.height, d.width, only=wanted)
    }
    memory, stride, horizon = d.memory_frames, d.memory_stride, d.action_horizon
    print(
        f"{policy.spec.checkpoint}: {len(picked)} episodes of {args.dataset.name}, frames {args.at}, "
        f"{horizon}-action chunks"
    )
    reach_truth, reach_pred = [], []
    for t in args.at:
        errors: dict[str, list[float]] = {"own images": [], "another episode's": [], "hold": []}
        for k, ep in enumerate(picked):
            start, length = (
                int(ep["dataset_from_index"]),
                int(ep["dataset_to_index"] - ep["dataset_from_index"]),
            )
            if t >= length:
                continue
            other = int(picked[(k + 1) % len(picked)]["episode_index"])
            ticks = np.array([max(0, t - stride * (memory - j)) for j in range(memory)] + [t])
            state = columns["observation.state"][start + t]
            truth = columns["action"][start + t : start + min(length, t + horizon)]
            task = ep["tasks"][0] if isinstance(ep["tasks"], list) else ep["tasks"]
            for kind, source in (("own images", int(ep["episode_index"])), ("another episode's", other)):
                images = {
                    view: frames[(view, source)][np.minimum(ticks, len(frames[(view, source)]) - 1)]
                    for view in policy.views
                }
                chunk = policy.predict(Observation(images=images, state=state, task=task))
                errors[kind].append(float(np.abs(chunk.action[: len(truth), :6] - truth[:, :6]).mean()))
                if t == 0 and kind == "own images":
                    reach_truth.append(truth[-1, :6])
                    reach_pred.append(chunk.action[len(truth) - 1, :6])
            errors["hold"].append(float(np.abs(truth[:, :6] - truth[:1, :6]).mean()))
        figures = ", ".join(f"{kind} {np.median(v):.3f}" for kind, v in errors.items() if v)
        ratio = float(np.median(errors["another episode's"])) / max(
            float(np.median(errors["own images"])), 1e-9
        )
        print(f"frame {t:4d}: median joint error (rad): {figures}; another episode's images x{ratio:.2f}")
    if len(reach_truth) > 2:
        truth_end, pred_end = np.stack(reach_truth), np.stack(reach_pred)
        parts = []
        for j in np.flatnonzero(truth_end.std(axis=0) > 1e-3):
            reach = pred_end[:, j].std() / truth_end[:, j].std()
            corr = np.corrcoef(pred_end[:, j], truth_end[:, j])[0, 1]
            parts.append(f"j{j + 1} reach {reach:.2f} corr {corr:+.2f}")
        print(
            f"from the home pose (the first chunk's end over the episodes, against the demos'): {'; '.join(parts)}"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
