"""Caption (task instruction) embeddings from a local T5 text encoder.

The backbone reads one T5 caption per sample: (caption_tokens, caption_channels) = (128, 4096) for T5-XXL at
the paper's size. The encoder (9.5 GB in bf16) is only needed to fill `train.data.CaptionCache`, once per task
string; training and inference then read the cached embeddings.

Weights come from a local folder only, never the hub. Two layouts are accepted:

* a transformers folder: ``config.json`` of a T5 (``T5EncoderModel``, or a whole T5 whose decoder is not
  loaded), its weights (``*.safetensors`` or ``*.bin``) and its tokenizer (``tokenizer.json``, or
  ``spiece.model`` read through sentencepiece), e.g. a copy of google/t5-v1_1-xxl;
* a diffusers pipeline folder with ``text_encoder/`` and ``tokenizer/`` subfolders, e.g. Lightricks/LTX-Video.

Every problem with the folder is a `ConfigError` that names the path and the fix, raised by
`inspect_text_encoder` without loading any weights, so the trainer can check it before any compute.
"""

from __future__ import annotations

import gc
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from train.config import ConfigError

TOKENIZER_FILES = ("tokenizer.json", "spiece.model")  # either one makes a T5 tokenizer
WEIGHT_SUFFIXES = (".safetensors", ".bin")
HASHED_BYTES = 16 << 20  # files up to this size are hashed whole; larger ones (weights) by size and mtime
BATCH = 16  # captions per encoder forward pass


@dataclass(frozen=True)
class TextEncoderFolder:
    """A checked text-encoder folder: where its parts are, its width, and a fingerprint for cache keys."""

    path: Path  # as given
    model: Path  # config.json + weights
    tokenizer: Path  # tokenizer.json or spiece.model
    channels: int  # the encoder's hidden size (T5's d_model)
    fingerprint: str  # sha256 over the config, the tokenizer files and the weights' sizes and mtimes


def _fingerprint(*folders: Path) -> str:
    digest = hashlib.sha256()
    for folder in dict.fromkeys(folders):  # the model and tokenizer folders may be one
        for file in sorted(p for p in folder.iterdir() if p.is_file()):
            st = file.stat()
            digest.update(f"{file.name}:{st.st_size}".encode())
            if st.st_size <= HASHED_BYTES:
                digest.update(file.read_bytes())
            else:
                digest.update(f":{st.st_mtime_ns}".encode())
    return digest.hexdigest()


def inspect_text_encoder(path: Path, *, channels: int | None = None) -> TextEncoderFolder:
    """Check `path` holds a T5 encoder and its tokenizer (reads config.json only, loads no weights).

    With `channels`, the encoder's hidden size must equal it (`model.caption_channels` of the preset).
    """
    path = Path(path)
    if not path.is_dir():
        raise ConfigError(
            f"text encoder folder {path} does not exist: pass --text-encoder a local folder holding a T5 encoder "
            "(config.json, weights, tokenizer), e.g. a copy of google/t5-v1_1-xxl or of Lightricks/LTX-Video; "
            "nothing is downloaded"
        )
    model = path if (path / "config.json").is_file() else path / "text_encoder"
    if not (model / "config.json").is_file():
        raise ConfigError(
            f"text encoder folder {path} has no config.json (nor a text_encoder/ subfolder with one): it should "
            "be a transformers folder of a T5 encoder (config.json, model.safetensors, tokenizer.json or "
            "spiece.model)"
        )
    try:
        config = json.loads((model / "config.json").read_text(encoding="utf-8"))
    except ValueError as e:
        raise ConfigError(f"text encoder {model / 'config.json'} is not valid JSON ({e})") from e
    kind = config.get("model_type") or config.get("_class_name") or "unknown"
    if kind != "t5" or "d_model" not in config:
        raise ConfigError(
            f"text encoder folder {model} holds a {kind!r} model, not a T5 encoder: pass the folder of a "
            "T5EncoderModel (config.json with model_type 't5'), e.g. the text_encoder subfolder of "
            "Lightricks/LTX-Video"
        )
    if not any(p.suffix in WEIGHT_SUFFIXES for p in model.iterdir()):
        raise ConfigError(
            f"text encoder folder {model} has a config.json but no weights (*.safetensors or *.bin): copy the "
            "model's weight files beside it"
        )
    candidates = [model, path / "tokenizer"]
    tokenizer = next((d for d in candidates if any((d / f).is_file() for f in TOKENIZER_FILES)), None)
    if tokenizer is None:
        raise ConfigError(
            f"text encoder folder {path} has no tokenizer: put the T5 tokenizer's files (tokenizer.json or "
            f"spiece.model, with tokenizer_config.json) in {model} or in {path / 'tokenizer'}"
        )
    width = int(config["d_model"])
    if channels is not None and width != channels:
        raise ConfigError(
            f"text encoder {model} gives {width} channels per token but model.caption_channels = {channels}: "
            f"train with --model.caption-channels {width} (or change caption_channels in the preset), or use a "
            f"T5 whose d_model is {channels} (T5-XXL has 4096)"
        )
    return TextEncoderFolder(path, model, tokenizer, width, _fingerprint(model, tokenizer))


class TextEncoder:
    """A loaded T5 encoder + tokenizer that turns instructions into padded caption embeddings."""

    def __init__(self, folder: TextEncoderFolder, model: Any, tokenizer: Any, *, tokens: int) -> None:
        self.folder, self.model, self.tokenizer, self.tokens = folder, model, tokenizer, tokens

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """N texts -> (embeddings (N, L, C) float32 on the CPU, mask (N, L) bool), L = `tokens`.

        Texts are tokenized with T5's end-of-sequence token, truncated to L tokens and padded to L on the
        right; padded positions are zero in the embeddings and False in the mask.
        """
        if not texts:
            empty = torch.zeros(0, self.tokens, self.folder.channels)
            return empty, torch.zeros(0, self.tokens, dtype=torch.bool)
        embeddings, masks = [], []
        for start in range(0, len(texts), BATCH):
            chunk = list(texts[start : start + BATCH])
            batch = self.tokenizer(
                chunk, padding="max_length", max_length=self.tokens, truncation=True, return_tensors="pt"
            )
            mask = batch["attention_mask"].bool()
            with torch.no_grad():
                hidden = self.model(
                    input_ids=batch["input_ids"].to(self.device), attention_mask=mask.to(self.device)
                ).last_hidden_state
            hidden = hidden.float().cpu() * mask[..., None]
            if not torch.isfinite(hidden).all():
                raise ValueError(f"text encoder {self.folder.model} gave non-finite embeddings for {chunk}")
            embeddings.append(hidden)
            masks.append(mask)
        return torch.cat(embeddings), torch.cat(masks)

    def close(self) -> None:
        """Free the weights (9.5 GB for T5-XXL in bf16) once the captions are computed."""
        if self.model is None:
            return
        on_gpu = self.device.type == "cuda"
        self.model = None
        gc.collect()
        if on_gpu:
            torch.cuda.empty_cache()

    def __enter__(self) -> TextEncoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def load_text_encoder(
    path: Path,
    *,
    tokens: int = 128,
    channels: int | None = None,
    device: str | torch.device = "cpu",
) -> TextEncoder:
    """Load the T5 encoder + tokenizer in `path` (local files only) onto `device`, in eval mode.

    `tokens` is the caption length (`model.caption_tokens`); with `channels` the encoder's width must match
    (`model.caption_channels`). Weights keep the dtype they are stored in, except float16, which runs in
    bfloat16: T5's activations overflow float16.
    """
    from transformers import AutoTokenizer, T5EncoderModel

    folder = inspect_text_encoder(path, channels=channels)
    try:
        tokenizer = AutoTokenizer.from_pretrained(folder.tokenizer, local_files_only=True)
    except (OSError, ValueError) as e:
        raise ConfigError(f"cannot load the T5 tokenizer in {folder.tokenizer}: {e}") from e
    stored = json.loads((folder.model / "config.json").read_text(encoding="utf-8"))
    stored_dtype = stored.get("dtype") or stored.get("torch_dtype")
    dtype: str | torch.dtype = torch.bfloat16 if stored_dtype == "float16" else "auto"
    try:
        model = T5EncoderModel.from_pretrained(folder.model, local_files_only=True, dtype=dtype)
    except (OSError, ValueError) as e:
        raise ConfigError(
            f"cannot load T5EncoderModel from {folder.model}: {e}; the folder should hold config.json and the "
            "weights of a T5 encoder"
        ) from e
    return TextEncoder(folder, model.eval().to(device), tokenizer, tokens=tokens)
