"""Inference from a stage-II checkpoint, in process and through the websocket policy server; the server's
access control (a token off loopback, no web pages) and its data-only wire format."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from websockets.typing import Origin

from train.policy import (
    Chunk,
    LocalPolicy,
    Observation,
    PolicyAccessDenied,
    PolicyServer,
    PolicySpec,
    RemotePolicy,
    decode_message,
    encode_message,
    is_loopback,
)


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


def test_without_noise_the_sampler_gives_one_chunk_per_observation(checkpoints: tuple[Path, Path]) -> None:
    obs = observation(LocalPolicy(checkpoints[1], denoise_steps=3).config.data.memory_frames + 1)
    sampled = [LocalPolicy(checkpoints[1], denoise_steps=3, seed=s).predict(obs).action for s in (1, 2)]
    assert not np.allclose(sampled[0], sampled[1], atol=1e-4)  # two draws, two chunks
    policy = LocalPolicy(checkpoints[1], denoise_steps=3, seed=1, noise=0.0)
    first, again = policy.predict(obs).action, policy.predict(obs).action
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, sampled[0], atol=1e-4)  # the draw's part is gone
    with pytest.raises(ValueError, match=r"noise scale must be in \[0, 1\], got 1.5"):
        LocalPolicy(checkpoints[1], noise=1.5)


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


# ---- access control and the wire format, with a fake policy (no model) --------------------------------------


class Counting:
    """A policy that holds the arm where it is and counts what it was asked: the spec, and each prediction."""

    def __init__(self) -> None:
        self.asked = 0

    @property
    def spec(self) -> PolicySpec:
        self.asked += 1
        return PolicySpec(
            views=("front",), memory_frames=0, memory_stride=1, horizon=4, checkpoint="counting/step_000001"
        )

    def predict(self, observation: Observation) -> Chunk:
        self.asked += 1
        action = np.tile(np.r_[np.asarray(observation.state)[:6], 1.0], (4, 1))
        return Chunk(action, np.zeros((4, 3)), np.zeros((4, 16)), latency_s=0.001)


def small_observation() -> Observation:
    return Observation({"front": np.zeros((1, 8, 8, 3), np.uint8)}, np.arange(16, dtype=np.float32), "t")


@contextmanager
def served(policy: Counting, *, token: str | None = None) -> Iterator[str]:
    server = PolicyServer(policy, port=0, token=token).start()
    try:
        yield f"ws://127.0.0.1:{server.port}"
    finally:
        server.stop()


def test_a_server_with_a_token_serves_nothing_to_a_client_without_it() -> None:
    policy = Counting()
    with served(policy, token="s3cret-token") as url:
        with pytest.raises(
            PolicyAccessDenied, match=r"needs an access token.*--policy-token.*VTAM_POLICY_TOKEN"
        ):
            RemotePolicy(url)
        with pytest.raises(PolicyAccessDenied, match="the access token given was refused"):
            RemotePolicy(url, token="s3cret-tokeN")
        with pytest.raises(InvalidStatus) as refused:  # a client of its own: the handshake itself is refused
            connect(url, additional_headers={"Authorization": "s3cret-token"})  # no "Bearer"
        assert refused.value.response.status_code == 401
        assert b"needs its access token" in refused.value.response.body
        assert policy.asked == 0, "a refused client got neither the spec nor a prediction"
        remote = RemotePolicy(url, token="s3cret-token")
        chunk = remote.predict(small_observation())
        remote.close()
    np.testing.assert_array_equal(chunk.action[:, :6], np.tile(np.arange(6), (4, 1)))
    assert policy.asked == 2  # the spec, then one prediction
    assert issubclass(PolicyAccessDenied, ConnectionError) and issubclass(PolicyAccessDenied, PermissionError)


def test_on_loopback_without_a_token_clients_connect_as_before_but_web_pages_do_not() -> None:
    policy = Counting()
    with served(policy) as url:
        for token in (None, "unneeded"):  # a token the server does not ask for is ignored
            remote = RemotePolicy(url, token=token)
            assert remote.spec.checkpoint == "counting/step_000001"
            assert remote.predict(small_observation()).action.shape == (4, 7)
            remote.close()
        asked = policy.asked
        with pytest.raises(InvalidStatus) as refused:  # what a browser tab's websocket sends
            connect(url, origin=Origin("https://some-page.example"))
        assert refused.value.response.status_code == 403 and policy.asked == asked


def test_a_server_off_loopback_needs_a_token() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not any(is_loopback(h) for h in ("0.0.0.0", "", "::", "192.168.1.5", "gpu-box"))
    for host in ("0.0.0.0", "192.168.1.5"):
        with pytest.raises(ValueError, match="give an access token"):
            PolicyServer(Counting(), host=host)  # refused before it binds anything
    with pytest.raises(ValueError, match="token is empty"):
        PolicyServer(Counting(), token=" ")


def test_the_wire_carries_data_never_objects(tmp_path: Path) -> None:
    # an object array would carry pointers (and pickle would carry code): both are refused, the server lives on
    objects = {"__nd__": True, "dtype": "|O", "shape": [1], "data": bytes(8)}
    with pytest.raises(ValueError, match="object arrays are not accepted"):
        decode_message(msgpack.packb({"x": objects}, use_bin_type=True))
    np.testing.assert_array_equal(decode_message(encode_message({"x": np.eye(2)}))["x"], np.eye(2))
    touched = tmp_path / "unpickled"

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[object, ...]]:
            return (Path.touch, (touched,))

    policy = Counting()
    with served(policy) as url, connect(url) as ws:
        request = {"images": {"front": objects}, "state": [0.0] * 16, "task": "t"}
        for message in (pickle.dumps(Payload()), msgpack.packb(request, use_bin_type=True)):
            ws.send(message)
            reply = decode_message(ws.recv(timeout=10))  # type: ignore[arg-type]
            assert "error" in reply and "action" not in reply, reply
        assert "object arrays are not accepted" in reply["error"]
        ws.send(encode_message({"images": small_observation().images, "state": np.zeros(16), "task": "t"}))
        assert decode_message(ws.recv(timeout=10))["action"].shape == (4, 7)  # type: ignore[arg-type]
    assert not touched.exists(), "nothing the server received was unpickled"


def vtam(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if k != "VTAM_POLICY_TOKEN"}
    return subprocess.run(
        [sys.executable, "-m", "vtam", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=base | (env or {}),
    )


def test_serve_policy_off_loopback_refuses_without_a_token_and_warns_with_one(tmp_path: Path) -> None:
    missing = str(tmp_path / "no-run")  # the host check comes before the checkpoint is looked for
    refused = vtam("serve-policy", "--checkpoint", missing, "--host", "0.0.0.0")
    assert refused.returncode == 2, refused.stderr
    assert "--host 0.0.0.0 would serve the policy to the network" in refused.stderr
    assert "--token TOKEN (or VTAM_POLICY_TOKEN)" in refused.stderr and "Traceback" not in refused.stderr
    assert "no checkpoint" not in refused.stderr
    for args, env in (((("--token", "s3cret")), None), ((), {"VTAM_POLICY_TOKEN": "s3cret"})):
        warned = vtam("serve-policy", "--checkpoint", missing, "--host", "0.0.0.0", *args, env=env)
        assert "warning: serving the policy to the network on 0.0.0.0:8765" in warned.stderr, warned.stderr
        assert "s3cret" not in warned.stderr + warned.stdout  # the token is never printed
        # then the checkpoint is looked for, and it is not there: nothing was served
        assert warned.returncode == 2 and f"no checkpoint at {missing}" in warned.stderr
    loopback = vtam("serve-policy", "--checkpoint", missing)
    assert "warning" not in loopback.stderr and f"no checkpoint at {missing}" in loopback.stderr


def test_vtam_eval_sends_the_token_from_its_option_or_the_environment(tmp_path: Path) -> None:
    with served(Counting(), token="s3cret") as url:
        eval_args = ("eval", "--policy-url", url, "--trials", "1", "--seconds", "0.3", "--task", "t")
        refused = vtam(*eval_args, "--out", str(tmp_path / "a"))
        assert refused.returncode == 2 and "refused this client: it needs an access token" in refused.stderr
        assert "--policy-token" in refused.stderr and "Traceback" not in refused.stderr
        assert not (tmp_path / "a").exists()
        wrong = vtam(*eval_args, "--out", str(tmp_path / "b"), "--policy-token", "guess")
        assert wrong.returncode == 2 and "the access token given was refused" in wrong.stderr
        ran = vtam(*eval_args, "--out", str(tmp_path / "c"), env={"VTAM_POLICY_TOKEN": "s3cret"})
        assert "evaluating counting/step_000001: 1 trials of t" in ran.stdout, ran.stderr


def test_the_offline_bench_compares_chunks_with_the_demos_own_actions(
    checkpoints: tuple[Path, Path], tiny_dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """bench.policy_offline on the tiny policy: one line per frame asked for, whose 'hold' figure is the
    demos' own motion over a chunk read back through lerobot (the policy's figures are untrained noise)."""
    import re

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from bench.policy_offline import Args, main

    main(Args(checkpoint=checkpoints[1], dataset=tiny_dataset, episodes=2, at=[0, 5]))
    lines = capsys.readouterr().out.splitlines()
    frames = {
        int(m[1]): m
        for line in lines
        if (
            m := re.match(
                r"frame +(\d+): .*own images ([\d.]+), another episode's ([\d.]+), hold ([\d.]+)", line
            )
        )
    }
    assert sorted(frames) == [0, 5]
    ds = LeRobotDataset("local/ds", root=tiny_dataset)
    horizon = LocalPolicy(checkpoints[1]).spec.horizon
    holds = []
    for e in range(ds.num_episodes):
        start, stop = ds.meta.episodes[e]["dataset_from_index"], ds.meta.episodes[e]["dataset_to_index"]
        actions = np.stack(
            [ds.hf_dataset[i]["action"].numpy() for i in range(start, min(stop, start + horizon))]
        )
        holds.append(np.abs(actions[:, :6] - actions[:1, :6]).mean())
    assert float(frames[0][4]) == pytest.approx(float(np.median(holds)), abs=1e-3)
    assert all(np.isfinite(float(frames[t][k])) for t in frames for k in (2, 3))
