"""A policy trained by lerobot's own `lerobot-train` on a `vtam convert` dataset drives the rig's trial loop.

Two short sim demos are recorded with small cameras (so lerobot's ResNet trains in seconds on a CPU, and the
rig's 640x480 frames must be resized to the dataset's size), converted, and a tiny ACT is trained for two steps
by the `lerobot-train` command; its saved `pretrained_model/` is then loaded through `LeRobotPolicy`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from collect.config import RigConfig, SimCameraConfig, SimTactileConfig
from collect.devices import ArmState, Frame, GripperState, Stamp, TeleopCommand
from collect.eval.rollout import Pilot, observation_state
from collect.kinematics import HOME_JOINTS, tcp_pose
from collect.recorder.episode import read_sidecar
from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert
from tests.waiting import wait_for
from train.lerobot_policy import LeRobotPolicy, LeRobotPolicyError
from train.policy import Chunk, Observation, PolicySpec

pytestmark = pytest.mark.slow

DATASET_SIZE = {"front": (96, 128), "wrist": (96, 128), "tactile": (60, 80)}  # (H, W) the demos record
RIG_SIZE = {"front": (480, 640), "wrist": (480, 640), "tactile": (240, 320)}  # what the default rig gives
CHUNK = 10  # the tiny ACT's chunk_size


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two 2 s demos from a sim rig with small cameras, through `vtam convert`'s converter."""
    root = tmp_path_factory.mktemp("lerobot-data")
    (fh, fw), (wh, ww), (th, tw) = (DATASET_SIZE[v] for v in ("front", "wrist", "tactile"))
    rig = RigConfig(
        devices={
            **RigConfig().devices,
            "front": SimCameraConfig(width=fw, height=fh),
            "wrist": SimCameraConfig(width=ww, height=wh),
            "tactile": SimTactileConfig(width=tw, height=th),
        }
    )
    results = record_episodes(
        SessionPlan(out=root / "rec", episodes=2, seconds=2.0, seed=21),
        rig,
        settings=RecorderSettings(min_free_bytes=1 << 26),
        log=lambda line: None,
    )
    report = convert(
        [r.path for r in results],
        root / "ds",
        ConvertOptions(workers=1, on_gap="drop-span", min_span_s=1.0, tolerance_ms=250.0),
    )
    assert len(report.converted) == 2, report.summary()
    return root / "ds"


@pytest.fixture(scope="module")
def act_run(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`lerobot-train` output folder of a tiny ACT trained 2 steps on the demos (no ImageNet weights: offline)."""
    out = tmp_path_factory.mktemp("lerobot-run") / "chip_act"
    command = [
        str(Path(sys.executable).parent / "lerobot-train"),
        "--dataset.repo_id=local/chip",
        f"--dataset.root={small_dataset}",
        "--policy.type=act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",
        "--policy.dim_model=32",
        "--policy.dim_feedforward=64",
        "--policy.n_heads=2",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.n_vae_encoder_layers=1",
        "--policy.latent_dim=8",
        f"--policy.chunk_size={CHUNK}",
        f"--policy.n_action_steps={CHUNK}",
        "--batch_size=2",
        "--num_workers=0",
        "--steps=2",
        "--save_freq=2",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(out.parent / "hf")}
    t0 = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=280)
    print(f"lerobot-train (tiny ACT, 2 steps) took {time.monotonic() - t0:.1f} s")
    assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def act(act_run: Path) -> LeRobotPolicy:
    return LeRobotPolicy(act_run)


def rig_frame(view: str, seed: int, size: dict[str, tuple[int, int]] = RIG_SIZE) -> np.ndarray:
    h, w = size[view]
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def rig_arm() -> tuple[ArmState, GripperState]:
    pose = tcp_pose(HOME_JOINTS)
    arm = ArmState(Stamp(0, 0, 0), HOME_JOINTS.copy(), np.zeros(6), pose[:3, 3], pose[:3, :3])
    return arm, GripperState(Stamp(0, 0, 0), 850.0, 850.0)


def observation(spec: PolicySpec, size: dict[str, tuple[int, int]] = RIG_SIZE) -> Observation:
    """As the Pilot builds one: per view memory frames + the current one, the state from the arm's report."""
    images = {
        view: np.stack([rig_frame(view, k, size) for k in range(spec.memory_frames + 1)])
        for view in spec.views
    }
    return Observation(images=images, state=observation_state(*rig_arm()), task="pick_place_chip")


def test_act_trained_by_lerobot_gives_its_whole_chunk_as_lerobot_itself_computes_it(
    act: LeRobotPolicy, act_run: Path
) -> None:
    import torch
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    assert act.spec == PolicySpec(
        views=("front", "wrist", "tactile"),  # from the policy's config: what it was trained on
        memory_frames=0,  # ACT sees the current frame only
        memory_stride=1,
        horizon=CHUNK,
        checkpoint="act:chip_act/000002",
    )
    assert act.ignored_features == ["observation.virtual_force"]  # in its inputs, read by no lerobot model

    # lerobot's own way, as lerobot_eval and its rollout engines run a saved policy, on dataset-sized frames
    folder = act_run / "checkpoints" / "last" / "pretrained_model"
    policy = get_policy_class("act").from_pretrained(folder).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    obs = observation(act.spec, DATASET_SIZE)
    frame = {f"observation.images.{v}": frames[-1] for v, frames in obs.images.items()}
    frame["observation.state"] = obs.state
    with torch.inference_mode():
        batch = prepare_observation_for_inference(frame, torch.device("cpu"), obs.task)
        expected = post(policy.predict_action_chunk(pre(batch)))[0].numpy()

    chunk = act.predict(obs)
    assert chunk.action.shape == (CHUNK, 7) and chunk.force.shape == (CHUNK, 3)
    assert chunk.state.shape == (CHUNK, 16) and np.isnan(chunk.state).all()  # ACT predicts no state
    np.testing.assert_allclose(chunk.action, expected, rtol=1e-5, atol=1e-6)


def test_the_chunk_is_in_the_datasets_units_and_rig_frames_are_resized_to_the_datasets(
    act: LeRobotPolicy, small_dataset: Path
) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from train.data import resize_frames

    stats = LeRobotDatasetMetadata("local/chip", root=small_dataset).stats["action"]
    mean, std = np.asarray(stats["mean"]), np.asarray(stats["std"])
    rig = observation(act.spec)  # 640x480 and 320x240 frames: the dataset's are 128x96 and 80x60
    chunk = act.predict(rig)
    # unnormalised: the actions sit where the demos' actions are, in the demos' own spread (joints in rad,
    # the gripper opening 0..1); left normalised, joints with a spread of milliradians would be far off
    z = (chunk.action - mean) / (std + 1e-8)
    assert np.abs(z).max() < 10, z
    assert np.all(chunk.action[:, 6] > -0.5) and np.all(chunk.action[:, 6] < 1.5)

    def resized(frames: np.ndarray, h: int, w: int) -> np.ndarray:
        x = resize_frames(torch.as_tensor(frames).permute(0, 3, 1, 2), h, w)
        return x.permute(0, 2, 3, 1).numpy()

    small = Observation(
        images={v: resized(f, *DATASET_SIZE[v]) for v, f in rig.images.items()},
        state=rig.state,
        task=rig.task,
    )
    np.testing.assert_allclose(chunk.action, act.predict(small).action, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def diffusion_folder(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Diffusion Policy on two observation steps, built and saved by lerobot's own Python API as
    lerobot-train saves a checkpoint (untrained: what matters is what it is given). Diffusion wants every
    image feature of one shape, so it is given the two cameras, as `--policy.input_features` would."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    meta = LeRobotDatasetMetadata("local/chip", root=small_dataset)
    h, w = DATASET_SIZE["front"]
    config = DiffusionConfig(
        device="cpu",
        push_to_hub=False,
        n_obs_steps=2,
        horizon=8,
        n_action_steps=4,
        num_inference_steps=2,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        spatial_softmax_num_keypoints=8,
        crop_shape=None,
        pretrained_backbone_weights=None,
        input_features={
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
            "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
            "observation.state": PolicyFeature(FeatureType.STATE, (16,)),
        },
    )
    policy = make_policy(config, ds_meta=meta)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    folder = tmp_path_factory.mktemp("diffusion") / "chip_diffusion" / "pretrained_model"
    for saved in (policy, pre, post):
        saved.save_pretrained(folder)
    return folder


def test_diffusion_is_given_its_observation_steps_oldest_first_as_lerobot_stacks_them(
    diffusion_folder: Path,
) -> None:
    import torch
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    diffusion = LeRobotPolicy(diffusion_folder)
    assert diffusion.spec == PolicySpec(
        views=("front", "wrist"),
        memory_frames=1,  # n_obs_steps = 2: the frame one tick ago, then the current one
        memory_stride=1,
        horizon=4,  # n_action_steps, from the current observation on
        checkpoint="diffusion:chip_diffusion",
    )
    obs = observation(diffusion.spec, DATASET_SIZE)
    policy = get_policy_class("diffusion").from_pretrained(diffusion_folder).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(diffusion_folder))
    steps = []
    for k in range(2):  # each observation step as lerobot prepares a frame, then stacked in time
        frame = {f"observation.images.{v}": frames[k] for v, frames in obs.images.items()}
        frame["observation.state"] = obs.state.copy()
        steps.append(prepare_observation_for_inference(frame, torch.device("cpu"), obs.task))
    batch: dict[str, Any] = {
        key: torch.stack([s[key] for s in steps], dim=1) for key in steps[0] if key.startswith("observation")
    }
    batch["task"] = obs.task
    with torch.inference_mode():
        torch.manual_seed(3)  # the same starting noise for lerobot's run and the adapter's
        expected = post(policy.predict_action_chunk(pre(batch)))[0].numpy()
    torch.manual_seed(3)
    chunk = diffusion.predict(obs)
    assert chunk.action.shape == (4, 7)
    np.testing.assert_allclose(chunk.action, expected, rtol=1e-5, atol=1e-6)
    # another frame one tick ago, the same current one: the policy sees the memory frame too
    earlier = {v: np.stack([rig_frame(v, 5, DATASET_SIZE), f[-1]]) for v, f in obs.images.items()}
    torch.manual_seed(3)
    assert not np.allclose(diffusion.predict(Observation(earlier, obs.state, obs.task)).action, chunk.action)


def test_bad_observations_are_refused_naming_what_is_wrong(act: LeRobotPolicy) -> None:
    obs = observation(act.spec)
    with pytest.raises(ValueError, match="no 'wrist' images"):
        act.predict(Observation({"front": obs.images["front"]}, obs.state, obs.task))
    two = {v: np.concatenate([f, f]) for v, f in obs.images.items()}
    with pytest.raises(ValueError, match=r"front: frames of shape \(2, 480, 640, 3\).*1 RGB frame"):
        act.predict(Observation(two, obs.state, obs.task))
    floats = {v: f.astype(np.float32) / 255 for v, f in obs.images.items()}
    with pytest.raises(ValueError, match="front: frames of dtype float32 given; the rig's frames are uint8"):
        act.predict(Observation(floats, obs.state, obs.task))
    with pytest.raises(ValueError, match=r"observation.state has shape \(7,\)"):
        act.predict(Observation(obs.images, obs.state[:7], obs.task))


class Recording:
    """The policy, keeping the chunks it handed out (to tell the pilot's commands came from them)."""

    def __init__(self, policy: LeRobotPolicy) -> None:
        self.policy = policy
        self.chunks: list[Chunk] = []

    @property
    def spec(self) -> PolicySpec:
        return self.policy.spec

    def predict(self, observation: Observation) -> Chunk:
        chunk = self.policy.predict(observation)
        self.chunks.append(chunk)
        return chunk


def test_a_pilot_drives_the_arm_with_the_lerobot_policys_chunks(act: LeRobotPolicy) -> None:
    policy = Recording(act)
    count = [0]

    def latest(stream: str) -> Frame:
        count[0] += 1
        return Frame(Stamp(0, 0, count[0]), rig_frame(stream, count[0] % 7))

    pilot = Pilot(policy, policy.spec, latest, task="pick_place_chip", replan_s=4 / 30)
    commands: list[TeleopCommand] = []

    class Ticker:
        def tick(self) -> None:
            commands.append(pilot.next_command(*rig_arm(), 0))

    def driven(n: int) -> Callable[[], bool]:
        return lambda: sum("hold" not in c.meta for c in commands) >= n

    try:
        wait_for(driven(2 * CHUNK), timeout_s=120, tick=Ticker())  # more actions than one chunk holds
    finally:
        pilot.close()
    assert pilot.error is None and pilot.stats.chunks >= 2 and len(policy.chunks) >= 2
    rows = np.concatenate([c.action for c in policy.chunks])
    for command in commands:
        if "hold" in command.meta:
            continue
        assert command.source == "policy" and command.joints is not None
        match = np.all(np.isclose(rows[:, :6], command.joints), axis=1)
        assert match.any(), "a command the policy's chunks do not hold"
        assert command.gripper == pytest.approx(float(np.clip(rows[match][0, 6], 0, 1)) * 850.0)


def vtam(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "VTAM_POLICY_TOKEN"}
    return subprocess.run(
        [sys.executable, "-m", "vtam", *args], capture_output=True, text=True, timeout=120, env=env
    )


def test_serve_policy_takes_one_policy_and_names_a_wrong_lerobot_folder_before_loading_torch(
    tmp_path: Path,
) -> None:
    neither = vtam("serve-policy")
    assert (
        neither.returncode == 2
        and "--checkpoint RUN" in neither.stderr
        and "--lerobot-policy" in neither.stderr
    )
    both = vtam("serve-policy", "--checkpoint", str(tmp_path), "--lerobot-policy", str(tmp_path))
    assert both.returncode == 2 and "one of the two" in both.stderr
    (tmp_path / "run").mkdir()
    wrong = vtam("serve-policy", "--lerobot-policy", str(tmp_path / "run"))
    assert wrong.returncode == 2 and "Traceback" not in wrong.stderr, wrong.stderr
    assert f"error: {tmp_path / 'run'} is not a lerobot policy: no config.json" in wrong.stderr


def test_serve_policy_serves_a_lerobot_policy_to_a_remote_client(
    act: LeRobotPolicy, act_run: Path, tmp_path: Path
) -> None:
    from train.policy import RemotePolicy

    log = tmp_path / "stderr.txt"
    with log.open("w") as stderr:
        server = subprocess.Popen(
            [sys.executable, "-m", "vtam", "serve-policy", "--lerobot-policy", str(act_run), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env={k: v for k, v in os.environ.items() if k != "VTAM_POLICY_TOKEN"},
        )
    try:
        assert server.stdout is not None
        line = (
            server.stdout.readline()
        )  # the first line on stdout is the address (lerobot's notes go to stderr)
        if not line:
            pytest.fail(f"vtam serve-policy ended (code {server.wait()}): {log.read_text()[-3000:]}")
        assert line.startswith("serving act:chip_act/000002 at ws://127.0.0.1:"), line
        remote = RemotePolicy(line.split()[-1])
        try:
            assert remote.spec == act.spec
            obs = observation(act.spec)
            chunk = remote.predict(obs)
        finally:
            remote.close()
        np.testing.assert_allclose(chunk.action, act.predict(obs).action, rtol=1e-5, atol=1e-6)
        assert np.isnan(chunk.force).all()  # what the policy does not predict travels as NaN
    finally:
        server.terminate()
        assert server.wait(timeout=60) == 0  # SIGTERM ends it cleanly


# ---- folders that are not a lerobot policy the rig can run ---------------------------------------------------


def copy_policy(act_run: Path, tmp_path: Path, edit: Callable[[Path], None] | None = None) -> Path:
    folder = tmp_path / "pretrained_model"
    shutil.copytree(act_run / "checkpoints" / "last" / "pretrained_model", folder)
    if edit is not None:
        edit(folder)
    return folder


def edit_json(file: Path, change: Callable[[dict[str, Any]], None]) -> None:
    data = json.loads(file.read_text())
    change(data)
    file.write_text(json.dumps(data))


def test_a_folder_that_is_not_a_lerobot_policy_says_what_to_give(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist; give the pretrained_model/ folder"):
        LeRobotPolicy(tmp_path / "nowhere")
    (tmp_path / "run").mkdir()
    with pytest.raises(LeRobotPolicyError, match=r"run is not a lerobot policy: no config.json"):
        LeRobotPolicy(tmp_path / "run")


def _drop(name: str) -> Callable[[Path], None]:
    return lambda folder: (folder / name).unlink()


def _feature(key: str, feature: dict[str, Any]) -> Callable[[Path], None]:
    return lambda folder: edit_json(
        folder / "config.json", lambda c: c["input_features"].update({key: feature})
    )


def _action(n: int) -> Callable[[Path], None]:
    def change(config: dict[str, Any]) -> None:
        config["output_features"]["action"]["shape"] = [n]

    return lambda folder: edit_json(folder / "config.json", change)


def _no_unnormalizer(folder: Path) -> None:
    def change(config: dict[str, Any]) -> None:
        config["steps"] = [s for s in config["steps"] if s["registry_name"] != "unnormalizer_processor"]

    edit_json(folder / "policy_postprocessor.json", change)


def _other_dims(folder: Path) -> None:
    edit_json(folder / "config.json", lambda c: c.update(dim_model=48))


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (_drop("policy_preprocessor.json"), r"has no policy_preprocessor.json"),
        (_drop("policy_postprocessor.json"), r"has no policy_postprocessor.json"),
        (
            _drop("policy_preprocessor_step_3_normalizer_processor.safetensors"),
            r"no policy_preprocessor_step_3_normalizer_processor.safetensors, which policy_preprocessor.json names",
        ),
        (_drop("model.safetensors"), r"has no model.safetensors"),
        (
            _feature("observation.images.top", {"type": "VISUAL", "shape": [3, 96, 128]}),
            r"trained on features the rig does not provide: observation.images.top \[3, 96, 128\]",
        ),
        (
            _feature("observation.environment_state", {"type": "ENV", "shape": [4]}),
            r"does not provide: observation.environment_state \(ENV\)",
        ),
        (
            _feature("observation.state", {"type": "STATE", "shape": [14]}),
            r"does not provide: observation.state \[14\] \(the rig's is \[16\]\)",
        ),
        (_action(10), r"action is \[10\]; the rig executes \[7\].*--action-space"),
        (_no_unnormalizer, r"policy_postprocessor.json does not unnormalise the action"),
        (_other_dims, r"model.safetensors does not match its config.json"),
    ],
    ids=[
        "no-preprocessor",
        "no-postprocessor",
        "no-normalizer-stats",
        "no-weights",
        "unknown-camera",
        "environment-state",
        "other-state",
        "ee-action",
        "no-unnormalizer",
        "weights-of-another-config",
    ],
)
def test_a_broken_or_foreign_policy_folder_is_refused_naming_the_file_or_feature(
    act_run: Path, tmp_path: Path, edit: Callable[[Path], None], needle: str
) -> None:
    with pytest.raises(LeRobotPolicyError, match=needle):
        LeRobotPolicy(copy_policy(act_run, tmp_path, edit))


def test_a_policy_naming_imagenet_backbone_weights_loads_offline_from_its_own(
    act: LeRobotPolicy, act_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ACT's default config names torchvision's ImageNet ResNet; its trained weights are in model.safetensors,
    so loading must not fetch those (the rig's machine may have no internet)."""

    def imagenet(folder: Path) -> None:
        edit_json(
            folder / "config.json", lambda c: c.update(pretrained_backbone_weights="ResNet18_Weights.DEFAULT")
        )

    folder = copy_policy(act_run, tmp_path, imagenet)
    torch_home = (
        tmp_path / "torch-home"
    )  # an empty torchvision cache: building the ImageNet ResNet would download
    monkeypatch.setenv("TORCH_HOME", str(torch_home))
    policy = LeRobotPolicy(folder)
    assert not torch_home.exists()
    obs = observation(policy.spec)
    np.testing.assert_allclose(policy.predict(obs).action, act.predict(obs).action, rtol=1e-5, atol=1e-6)


def test_vtam_eval_scores_a_lerobot_policy_on_the_sim_rig_through_the_same_trial_loop(
    act_run: Path, tmp_path: Path
) -> None:
    out = tmp_path / "eval"
    args = [
        "--lerobot-policy",
        str(act_run),
        "--out",
        str(out),
        "--trials",
        "1",
        "--seconds",
        "3",
        "--label",
        "act",
    ]
    run = subprocess.run(
        [sys.executable, "-m", "vtam", "eval", *args],
        capture_output=True,
        text=True,
        timeout=280,
        env={k: v for k, v in os.environ.items() if k != "VTAM_POLICY_TOKEN"},
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "into a `vtam serve-policy` child" in run.stdout  # out of the rig's process, as a VTAM checkpoint
    (mcap,) = out.glob("*.mcap")
    sidecar = read_sidecar(mcap)
    assert sidecar is not None
    extra = sidecar["episode"]["extra"]
    assert (extra["kind"], extra["checkpoint"], extra["label"]) == ("eval", "act:chip_act/000002", "act")
    assert re.search(r"\[eval\] \d+ chunks", sidecar["outcome"]["notes"])
    assert "act:chip_act/000002 (act)" in (out / "results.md").read_text().splitlines()[0]
