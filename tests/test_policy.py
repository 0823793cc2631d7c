"""Inference from a stage-II checkpoint, in process and through the websocket policy server."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from train.policy import LocalPolicy, Observation, PolicyServer, RemotePolicy


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoints: tuple[Path, Path]) -> tuple[Path, Path]:
    return tiny_checkpoints


def observation(frames: int) -> Observation:
    rng = np.random.default_rng(0)
    images = {
        "front": rng.integers(0, 255, (frames, 480, 640, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 255, (frames, 480, 640, 3), dtype=np.uint8),
        "tactile": rng.integers(0, 255, (frames, 240, 320, 3), dtype=np.uint8),
    }
    return Observation(images=images, state=np.zeros(16, np.float32), task="pick_place_chip")


def test_local_policy_predicts_a_chunk_in_dataset_units(checkpoints: tuple[Path, Path]) -> None:
    policy = LocalPolicy(checkpoints[1], denoise_steps=3)
    d = policy.config.data
    chunk = policy.predict(observation(d.memory_frames + 1))
    assert chunk.action.shape == (d.action_horizon, 7)
    assert chunk.force.shape == (d.action_horizon, 3) and chunk.state.shape == (d.action_horizon, 16)
    assert np.isfinite(chunk.action).all() and chunk.latency_s > 0
    with pytest.raises(ValueError, match="memory frames"):
        policy.predict(observation(1))


def test_a_stage_1_checkpoint_is_not_a_policy(checkpoints: tuple[Path, Path]) -> None:
    with pytest.raises(ValueError, match="stage-1"):
        LocalPolicy(checkpoints[0])


def test_remote_policy_matches_the_local_one(checkpoints: tuple[Path, Path]) -> None:
    local = LocalPolicy(checkpoints[1], denoise_steps=3, seed=7)
    served = LocalPolicy(checkpoints[1], denoise_steps=3, seed=7)
    server = PolicyServer(served, port=0).start()
    try:
        remote = RemotePolicy(f"ws://127.0.0.1:{server.port}")
        obs = observation(local.config.data.memory_frames + 1)
        a, b = local.predict(obs), remote.predict(obs)
        # the same weights, seed and observation; the server computes on another thread, whose float32
        # reductions may run in another order, so equal to within float noise amplified by 3 Euler steps
        np.testing.assert_allclose(a.action, b.action, atol=1e-2)
        np.testing.assert_allclose(a.force, b.force, atol=1e-2)
        assert not np.allclose(a.action, 0.0)
        with pytest.raises(RuntimeError, match="memory frames"):
            remote.predict(observation(1))
        remote.close()
    finally:
        server.stop()
