"""A policy saved by lerobot (`lerobot-train`'s `pretrained_model/`) driving the rig through the `Policy` interface.

Labs train many policy types on their LeRobot datasets (ACT, Diffusion Policy, ...); `LeRobotPolicy` runs any of
them on the rig's observations with lerobot's own pre- and post-processors (the ones saved beside the weights:
normalisation with the training set's statistics, batching, device), so the same trial loop
(`collect.eval.rollout.Pilot`), the policy server and the results table serve them and VTAM checkpoints alike.

What a lerobot policy is given, from its `config.json`:

    observation.images.<view>   (1, C, H, W) float in [0, 1], or (1, T, C, H, W) with T = n_obs_steps frames
                                (the Pilot's memory frames, one control tick apart, then the current one); the
                                rig's frames are resized (antialiased bilinear, no crop) to the feature's H, W
    observation.state           (1, 16) float in dataset units (or (1, T, 16): the current state repeated, since
                                an `Observation` carries only the current state)
    task                        [task name], as `vtam convert` writes it into the dataset

and the chunk it answers is its whole `predict_action_chunk` (ACT: `chunk_size` actions; Diffusion:
`n_action_steps`), unnormalised by the post-processor into the dataset's units: 6 joint targets (rad) + gripper
(0..1). lerobot policies predict neither force nor future state: those columns of the `Chunk` are NaN.

`select_action` is not used: its action queue (and ACT's temporal ensembling) would re-plan on lerobot's
schedule, while the Pilot decides when to ask and executes each chunk against the time its observation was
taken. `predict_action_chunk` keeps no state between calls, so trials need no reset.

The rig provides the three views and the 16-D state. A vtam dataset also holds `observation.virtual_force`,
which lerobot lists among a policy's inputs (it types every `observation.*` key as state) although its models
read only `observation.state` (`config.robot_state_feature`); such extra state features are not given, and a
policy that does read one fails at load, naming it.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from train.policy import Chunk, Observation, PolicySpec

RIG_VIEWS = ("front", "wrist", "tactile")  # the image streams an Observation can carry
STATE_DIM = 16  # observation.state as `vtam convert` writes it
ACTION_DIM = 7  # 6 joint targets + gripper: what the rig's Pilot executes
IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
CONFIG = "config.json"
WEIGHTS = "model.safetensors"
PREPROCESSOR = "policy_preprocessor.json"
POSTPROCESSOR = "policy_postprocessor.json"
WHERE = "the pretrained_model/ folder lerobot-train saved (OUTPUT_DIR/checkpoints/NNNNNN/pretrained_model)"


class LeRobotPolicyError(ValueError):
    """A folder that cannot run on the rig as a lerobot policy; the message names the file or feature and the fix."""


def resolve_pretrained(path: Path) -> Path:
    """The `pretrained_model/` folder that `path` names: that folder itself, a checkpoint folder holding one, or a
    lerobot-train output folder (its `checkpoints/last`)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; give {WHERE}")
    candidates = [path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"]
    for folder in candidates:
        if (folder / CONFIG).is_file():
            return folder
    raise LeRobotPolicyError(
        f"{path} is not a lerobot policy: no {CONFIG} in it, its pretrained_model/ or checkpoints/last/"
        f"pretrained_model/; give {WHERE}"
    )


def policy_identity(folder: Path, policy_type: str) -> str:
    """How results name a lerobot policy: `<type>:<run>/<step>` (e.g. `act:chip_act/000020`), or
    `<type>:<folder>` for a pretrained_model/ outside a lerobot-train output folder."""
    folder = folder.resolve()
    step = folder.parent if folder.name == "pretrained_model" else folder
    if step.parent.name == "checkpoints":
        return f"{policy_type}:{step.parent.parent.name}/{step.name}"
    return f"{policy_type}:{step.name}"


def _read_json(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, ValueError) as e:
        raise LeRobotPolicyError(
            f"{file} is not readable JSON ({e}); save the policy again with lerobot"
        ) from e
    if not isinstance(data, dict):
        raise LeRobotPolicyError(f"{file} is not a JSON object; save the policy again with lerobot")
    return data


def _check_processor_files(folder: Path) -> dict[str, dict[str, Any]]:
    """The two processor configs, after checking that every state file they name is there: lerobot would
    otherwise look for a missing one on the Hugging Face Hub, and the rig's machine may be offline."""
    configs = {}
    for name in (PREPROCESSOR, POSTPROCESSOR):
        file = folder / name
        if not file.is_file():
            raise LeRobotPolicyError(
                f"{folder} has no {name}: it is not a policy saved by lerobot >= 0.4 with its processors; "
                f"give {WHERE} (an older checkpoint needs lerobot's migrate_policy_normalization first)"
            )
        config = _read_json(file)
        for step in config.get("steps", []):
            state = step.get("state_file") if isinstance(step, dict) else None
            if state and not (folder / state).is_file():
                raise LeRobotPolicyError(
                    f"{folder} has no {state}, which {name} names (the statistics of its "
                    f"{step.get('registry_name', 'step')}); copy the whole pretrained_model/ folder"
                )
        configs[name] = config
    return configs


def _rig_inputs(config: Any, folder: Path) -> tuple[dict[str, tuple[int, int]], bool, list[str]]:
    """Which of the policy's input features the rig provides: image views with their (H, W), whether it
    reads the state; and the extra state features it lists but lerobot's models do not read."""
    from lerobot.configs.types import FeatureType

    views: dict[str, tuple[int, int]] = {}
    state = False
    ignored: list[str] = []
    missing: list[str] = []
    for key, feature in (config.input_features or {}).items():
        shape = tuple(int(s) for s in feature.shape)
        if feature.type is FeatureType.VISUAL:
            view = key.removeprefix(IMAGE_PREFIX)
            if not key.startswith(IMAGE_PREFIX) or view not in RIG_VIEWS or len(shape) != 3 or shape[0] != 3:
                missing.append(f"{key} {list(shape)}")
                continue
            views[view] = (shape[1], shape[2])
        elif key == STATE_KEY:
            if shape != (STATE_DIM,):
                missing.append(f"{key} {list(shape)} (the rig's is [{STATE_DIM}])")
                continue
            state = True
        elif feature.type is FeatureType.STATE:
            ignored.append(key)
        else:
            missing.append(f"{key} ({feature.type.value})")
    if missing:
        raise LeRobotPolicyError(
            f"{folder / CONFIG}: the policy was trained on features the rig does not provide: "
            f"{', '.join(missing)}. The rig provides {', '.join(IMAGE_PREFIX + v for v in RIG_VIEWS)} "
            f"(RGB, any size) and {STATE_KEY} [{STATE_DIM}]: train it on a dataset from `vtam convert`"
        )
    if not views:
        raise LeRobotPolicyError(
            f"{folder / CONFIG}: the policy reads no camera; the rig's policies see at least one of {RIG_VIEWS}"
        )
    action = (config.output_features or {}).get("action")
    action_shape = tuple(int(s) for s in action.shape) if action is not None else None
    if action_shape != (ACTION_DIM,):
        raise LeRobotPolicyError(
            f"{folder / CONFIG}: the policy's action is {list(action_shape) if action_shape else 'missing'}; the "
            f"rig executes [{ACTION_DIM}] (6 joint targets in rad + gripper 0..1): train it on a dataset "
            "converted with `vtam convert --action-space joint` (the default; `ee` gives 10)"
        )
    return views, state, ignored


def _memory(config: Any, folder: Path) -> tuple[int, int]:
    """(memory frames, ticks between them) from the policy's observation window; the dataset runs at the rig's
    30 Hz control rate, so a dataset frame is a control tick."""
    deltas = config.observation_delta_indices
    if deltas is None:
        return 0, 1
    deltas = [int(d) for d in deltas]
    steps = {b - a for a, b in itertools.pairwise(deltas)}
    if deltas[-1] != 0 or len(steps) > 1 or (steps and min(steps) <= 0):
        raise LeRobotPolicyError(
            f"{folder / CONFIG}: the policy observes frames {deltas} relative to now; the rig gives evenly "
            "spaced past frames ending with the current one"
        )
    return len(deltas) - 1, steps.pop() if steps else 1


class LeRobotPolicy:
    """A lerobot policy folder in this process (CPU or a GPU), run with its saved pre- and post-processors."""

    def __init__(self, path: Path, *, device: str = "cpu") -> None:
        import torch

        folder = resolve_pretrained(path)
        processors = _check_processor_files(folder)
        if not (folder / WEIGHTS).is_file():
            raise LeRobotPolicyError(f"{folder} has no {WEIGHTS}; copy the whole pretrained_model/ folder")
        policy_type = _read_json(folder / CONFIG).get("type")
        if not isinstance(policy_type, str):
            raise LeRobotPolicyError(
                f"{folder / CONFIG} names no policy type; it is not a lerobot policy config"
            )

        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        try:
            config = PreTrainedConfig.from_pretrained(folder)
        except Exception as e:  # draccus raises its own types for unknown policy types and bad fields
            raise LeRobotPolicyError(
                f"{folder / CONFIG} (policy type {policy_type!r}) does not parse in this lerobot: {e}"
            ) from e
        views, self._reads_state, self.ignored_features = _rig_inputs(config, folder)
        memory, stride = _memory(config, folder)
        config.device = device
        # model.safetensors holds the trained backbone: the ImageNet weights a config may name (ACT's default)
        # would only be downloaded to be overwritten, and the rig's machine may be offline
        if getattr(config, "pretrained_backbone_weights", None) is not None:
            config.pretrained_backbone_weights = None
        try:
            policy_cls = get_policy_class(policy_type)
            # lerobot prints its loading notes to stdout, which `vtam serve-policy` keeps for its address line
            with contextlib.redirect_stdout(sys.stderr):
                policy = policy_cls.from_pretrained(folder, config=config, strict=True)
        except (ImportError, ValueError) as e:
            raise LeRobotPolicyError(f"{folder}: cannot build a {policy_type!r} policy here: {e}") from e
        except RuntimeError as e:  # a strict load that finds other tensors than the config builds
            raise LeRobotPolicyError(
                f"{folder / WEIGHTS} does not match its {CONFIG} ({e}); copy config.json and model.safetensors "
                "from the same checkpoint"
            ) from e
        overrides = (
            {"device_processor": {"device": device}}
            if any(s.get("registry_name") == "device_processor" for s in processors[PREPROCESSOR]["steps"])
            else {}
        )
        try:
            pre, post = make_pre_post_processors(
                config, pretrained_path=str(folder), preprocessor_overrides=overrides
            )
        # lerobot raises KeyError, ValueError, ImportError and its own migration errors here
        except Exception as e:
            raise LeRobotPolicyError(
                f"{folder}: lerobot cannot load its {PREPROCESSOR} / {POSTPROCESSOR} ({type(e).__name__}: {e})"
            ) from e
        _check_unnormalises_actions(post, folder, config)
        self.folder = folder
        self.config = config
        self.policy = policy.eval()
        self.preprocessor, self.postprocessor = pre, post
        self.device = torch.device(device)
        self._views = views
        self._n_obs = memory + 1
        self._lock = threading.Lock()  # the processors hold per-call state; the server may call from threads
        horizon = self._dry_run()
        self._spec = PolicySpec(
            views=tuple(views),
            memory_frames=memory,
            memory_stride=stride,
            horizon=horizon,
            checkpoint=policy_identity(folder, policy_type),
        )

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def _dry_run(self) -> int:
        """One chunk from a grey scene at load: the chunk's length, and any input the model reads that the rig
        does not give fails here (naming it) rather than in the first trial."""
        images = {
            view: np.full((self._n_obs, h, w, 3), 128, np.uint8) for view, (h, w) in self._views.items()
        }
        observation = Observation(images=images, state=np.zeros(STATE_DIM, np.float32), task="")
        try:
            chunk = self._predict(observation)
        except KeyError as e:
            key = str(e.args[0]) if e.args else ""
            if key in self.ignored_features:
                raise LeRobotPolicyError(
                    f"{self.folder / CONFIG}: the policy reads {key}, which the rig does not provide (it gives "
                    f"{', '.join(IMAGE_PREFIX + v for v in self._views)} and {STATE_KEY})"
                ) from e
            raise
        except NotImplementedError as e:
            raise LeRobotPolicyError(
                f"{self.folder}: a {self.config.type!r} policy predicts no action chunk; the rig's trial loop runs "
                "chunked policies (ACT, Diffusion, ...)"
            ) from e
        return len(chunk.action)

    def predict(self, observation: Observation) -> Chunk:
        """A chunk (H, 7) in dataset units for the observation; `latency_s` is the time this call took."""
        for view in self._views:
            frames = observation.images.get(view)
            if frames is None:
                raise ValueError(
                    f"the observation has no {view!r} images; this policy needs {tuple(self._views)}"
                )
            if frames.ndim != 4 or frames.shape[0] != self._n_obs or frames.shape[-1] != 3:
                raise ValueError(
                    f"{view}: frames of shape {frames.shape} given; the policy takes {self._n_obs} RGB "
                    f"frame(s) (T, H, W, 3): {self._n_obs - 1} memory frame(s) + the current one"
                )
            if frames.dtype != np.uint8:
                raise ValueError(
                    f"{view}: frames of dtype {frames.dtype} given; the rig's frames are uint8 RGB"
                )
        state = np.asarray(observation.state, dtype=np.float32)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"observation.state has shape {state.shape}; the policy takes ({STATE_DIM},)")
        return self._predict(observation)

    def _predict(self, observation: Observation) -> Chunk:
        import torch

        from train.data import resize_frames

        t0 = time.perf_counter()
        batch: dict[str, Any] = {"task": [observation.task]}
        for view, (h, w) in self._views.items():
            x = torch.as_tensor(np.ascontiguousarray(observation.images[view])).permute(0, 3, 1, 2)
            x = resize_frames(x, h, w).float() / 255.0  # (T, 3, h, w) in [0, 1], as lerobot's decoder gives
            batch[IMAGE_PREFIX + view] = x[None] if self._n_obs > 1 else x[-1:]
        if self._reads_state:
            state = torch.as_tensor(np.asarray(observation.state, dtype=np.float32))
            batch[STATE_KEY] = state.expand(self._n_obs, -1)[None] if self._n_obs > 1 else state[None]
        with self._lock, torch.inference_mode():
            actions = self.policy.predict_action_chunk(self.preprocessor(batch))  # (1, H, 7) normalised
            action = self.postprocessor(actions)[0].float().cpu().numpy()
        horizon = len(action)
        return Chunk(
            action=action.astype(np.float64),
            force=np.full((horizon, 3), np.nan),
            state=np.full((horizon, STATE_DIM), np.nan),
            latency_s=time.perf_counter() - t0,
        )


def _check_unnormalises_actions(postprocessor: Any, folder: Path, config: Any) -> None:
    """lerobot's unnormaliser passes a feature it has no statistics for through unchanged: without them the
    arm would be sent normalised numbers as joint targets."""
    from lerobot.configs.types import FeatureType, NormalizationMode
    from lerobot.processor import UnnormalizerProcessorStep

    if config.normalization_mapping.get(FeatureType.ACTION.value) in (NormalizationMode.IDENTITY, None):
        return  # trained on raw actions: nothing to undo
    for step in postprocessor.steps:
        if isinstance(step, UnnormalizerProcessorStep) and "action" in step._tensor_stats:
            return
    raise LeRobotPolicyError(
        f"{folder / POSTPROCESSOR} does not unnormalise the action (no unnormalizer_processor with action "
        "statistics): its actions would reach the arm in normalised units; save the policy again with lerobot"
    )
