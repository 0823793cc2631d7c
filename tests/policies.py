"""Small policies the evaluation tests drive the sim rig with (no checkpoint, no torch)."""

from __future__ import annotations

import numpy as np

from train.policy import Chunk, Observation, PolicySpec


class Still:
    """Holds the arm at its current joints with the gripper open, so it never picks anything up; with `drift`
    (rad per action) it turns the base joint slowly. It checks it was given the observation its spec asks for."""

    def __init__(
        self,
        *,
        checkpoint: str = "still/step_000000",
        views: tuple[str, ...] = ("front", "wrist", "tactile"),
        drift: float = 0.0,
    ) -> None:
        self.spec = PolicySpec(
            views=views, memory_frames=1, memory_stride=8, horizon=54, checkpoint=checkpoint
        )
        self.drift = drift
        self.calls = 0

    def predict(self, observation: Observation) -> Chunk:
        self.calls += 1
        assert set(observation.images) == set(self.spec.views), observation.images.keys()
        assert all(len(frames) == self.spec.memory_frames + 1 for frames in observation.images.values())
        horizon = self.spec.horizon
        action = np.tile(np.r_[observation.state[:6], 1.0], (horizon, 1))
        action[:, 0] += self.drift * np.arange(1, horizon + 1)
        return Chunk(action, np.zeros((horizon, 3)), np.zeros((horizon, 16)), latency_s=0.001)
