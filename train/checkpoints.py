"""Where a run keeps its checkpoints, and how a path names one: shared by the trainer, the policy and the app.

A run folder holds `checkpoints/step_NNNNNN/` (model.safetensors + config.json, written atomically) and a
`checkpoints/latest` pointer. Nothing here imports torch, so the app can name and describe checkpoints.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

CHECKPOINTS = "checkpoints"
LATEST = "latest"


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint folder from a run folder, its checkpoints/ folder, `.../latest`, or the folder itself."""
    path = Path(path)
    for candidate in (path, path / CHECKPOINTS):
        pointer = candidate / LATEST
        if pointer.is_file():
            return candidate / pointer.read_text().strip()
    if path.name == LATEST and path.is_file():
        return path.parent / path.read_text().strip()
    if (path / "model.safetensors").is_file():
        return path
    raise FileNotFoundError(
        f"no checkpoint at {path}: expected a run folder or checkpoints/step_N with model.safetensors"
    )


def describe_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint's config.json (stage, step, preset, config, normalizer)."""
    folder = resolve_checkpoint(path)
    try:
        return dict(json.loads((folder / "config.json").read_text()))
    except (OSError, ValueError) as e:
        raise FileNotFoundError(
            f"{folder}: config.json is missing or unreadable ({e}); retrain or copy it"
        ) from e


def checkpoint_identity(path: Path) -> str:
    """How results name a checkpoint: `<run>/step_NNNNNN` (the run folder's name and the step's folder)."""
    folder = resolve_checkpoint(path).resolve()
    run = folder.parent.parent if folder.parent.name == CHECKPOINTS else folder.parent
    return f"{run.name}/{folder.name}"
