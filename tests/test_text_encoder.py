"""The local T5 text encoder (train/text.py) and the caption cache that uses it, on tiny T5s made here."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors import safe_open

from train import text
from train.config import ConfigError, TrainConfig, preset
from train.data import CaptionCache
from train.text import inspect_text_encoder, load_text_encoder

WORDS = ["stack", "the", "red", "block", "open", "drawer", "pick", "up", "cup", "and", "place", "it", "in"]


def unigram_vocab() -> list[tuple[str, float]]:
    """T5's special tokens, whole words, then single characters as the fallback (a Unigram vocabulary)."""
    vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    vocab += [(f"▁{w}", -1.0 - i / 10) for i, w in enumerate(WORDS)]
    return vocab + [(c, -20.0) for c in "▁abcdefghijklmnopqrstuvwxyz"]


def make_t5(folder: Path, *, d_model: int = 16, seed: int = 0, half: bool = False) -> Path:
    """A randomly initialised 2-layer T5 encoder and its fast tokenizer (tokenizer.json) in `folder`."""
    from transformers import T5Config, T5EncoderModel, T5Tokenizer

    tokenizer = T5Tokenizer(vocab=unigram_vocab(), extra_ids=0)
    sizes: dict[str, Any] = {"d_model": d_model, "d_kv": 8, "d_ff": 32, "num_layers": 2, "num_heads": 2}
    config = T5Config(**sizes | {"vocab_size": len(tokenizer)})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = T5EncoderModel(config)
    if half:
        model.half()
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def t5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_t5(tmp_path_factory.mktemp("t5"))


def with_encoder(folder: Path | None, *, caption_channels: int | None = None) -> TrainConfig:
    """The tiny preset (16 caption channels, 4 tokens) with `folder` as its text encoder."""
    tiny = preset("tiny")
    channels = caption_channels or tiny.model.caption_channels
    model = dataclasses.replace(tiny.model, caption_channels=channels)
    return dataclasses.replace(tiny, text_encoder=folder, model=model)


@pytest.fixture
def loads(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """The folders `load_text_encoder` is called with, in order (the caption cache's encoder loads)."""
    calls: list[Path] = []
    real = text.load_text_encoder

    def counting(path: Path, **kwargs: object) -> text.TextEncoder:
        calls.append(Path(path))
        return real(path, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(text, "load_text_encoder", counting)
    return calls


def test_embeddings_are_padded_to_the_caption_length_and_masked(t5: Path) -> None:
    encoder = load_text_encoder(t5, tokens=8, channels=16)
    short, long = "stack the red block", "open the drawer and pick up the cup and place it in the drawer"
    embeddings, mask = encoder.encode([short, long])
    assert embeddings.shape == (2, 8, 16) and embeddings.dtype == torch.float32
    assert mask.shape == (2, 8) and mask.dtype == torch.bool
    assert mask[0].tolist() == [True] * 5 + [False] * 3  # 4 words + </s>, then padding
    assert mask[1].all()  # truncated to 8 tokens
    assert torch.count_nonzero(embeddings[0, ~mask[0]]) == 0
    assert not torch.allclose(embeddings[0, :4], embeddings[1, :4])
    alone, _ = encoder.encode([short])
    torch.testing.assert_close(alone[0], embeddings[0])  # batching does not change a caption


def test_captions_are_encoded_once_per_task_and_read_back_without_the_encoder(
    t5: Path, tmp_path: Path, loads: list[Path]
) -> None:
    config = with_encoder(t5)
    first = CaptionCache(config, tmp_path, device="cpu")
    (a, mask_a), (b, _), (a_again, _) = first.get_many(
        ["stack the red block", "open the drawer", "stack the red block"]
    )
    assert loads == [t5] and first.computed == 2
    assert a.shape == (config.model.caption_tokens, config.model.caption_channels)
    assert mask_a.dtype == torch.bool and not torch.equal(a, b) and torch.equal(a, a_again)
    first.get("open the drawer")
    assert loads == [t5]

    second = CaptionCache(config, tmp_path, device="cpu")
    a2, mask_a2 = second.get("stack the red block")
    assert loads == [t5] and second.computed == 0
    assert torch.equal(a, a2) and torch.equal(mask_a, mask_a2)
    with safe_open(str(second.path("stack the red block")), "pt") as f:
        metadata = f.metadata()
    assert metadata["task"] == "stack the red block" and metadata["kind"].startswith("t5-v1:")

    standin = CaptionCache(with_encoder(None), tmp_path)
    assert standin.path("stack the red block") != second.path("stack the red block")
    assert not torch.equal(standin.get("stack the red block")[0], a)


def test_another_encoder_never_reuses_the_cached_captions(
    t5: Path, tmp_path: Path, loads: list[Path]
) -> None:
    other = make_t5(tmp_path / "other", seed=1)
    cache = CaptionCache(with_encoder(t5), tmp_path / "cache", device="cpu")
    theirs = CaptionCache(with_encoder(other), tmp_path / "cache", device="cpu")
    assert cache.path("open the drawer") != theirs.path("open the drawer")
    ours, _ = cache.get("open the drawer")
    their, _ = theirs.get("open the drawer")
    assert loads == [t5, other] and theirs.computed == 1 and not torch.equal(ours, their)

    # a copy of an encoder shares its captions; the same folder with retrained weights does not
    retrained = make_t5(tmp_path / "retrained", seed=0)
    assert CaptionCache(with_encoder(retrained), tmp_path / "cache").path("x") == cache.path("x")
    make_t5(retrained, seed=2)
    assert CaptionCache(with_encoder(retrained), tmp_path / "cache").path("x") != cache.path("x")


def test_float16_weights_run_in_bfloat16(tmp_path: Path) -> None:
    """T5's activations overflow float16, so a float16 checkpoint is run in bfloat16 (embeddings in float32)."""
    encoder = load_text_encoder(make_t5(tmp_path / "fp16", half=True), tokens=4)
    assert next(encoder.model.parameters()).dtype == torch.bfloat16
    embeddings, _ = encoder.encode(["open the drawer"])
    assert embeddings.dtype == torch.float32 and torch.isfinite(embeddings).all()


def test_a_t5_folder_in_the_diffusers_layout_with_a_sentencepiece_tokenizer(tmp_path: Path) -> None:
    """LTX-Video's layout (text_encoder/ + tokenizer/) with spiece.model only, as T5-XXL checkpoints ship."""
    import io

    import sentencepiece
    from transformers import T5Tokenizer

    model = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter([" ".join(WORDS), "stack the red block", "open the drawer"] * 10),
        model_writer=model,
        vocab_size=40,
        hard_vocab_limit=False,
        model_type="unigram",
        pad_id=0,
        eos_id=1,
        unk_id=2,
        bos_id=-1,
        minloglevel=2,
    )
    root = tmp_path / "pipeline"
    make_t5(root / "text_encoder")
    for name in ("tokenizer.json", "tokenizer_config.json"):
        (root / "text_encoder" / name).unlink()
    (root / "tokenizer").mkdir()
    (root / "tokenizer" / "spiece.model").write_bytes(model.getvalue())
    T5Tokenizer(vocab_file=str(root / "tokenizer" / "spiece.model"), extra_ids=0).save_pretrained(
        root / "tokenizer"
    )
    (root / "tokenizer" / "tokenizer.json").unlink()

    folder = inspect_text_encoder(root, channels=16)
    assert (folder.model, folder.tokenizer) == (root / "text_encoder", root / "tokenizer")
    embeddings, mask = load_text_encoder(root, tokens=16).encode(["stack the red block"])
    assert embeddings.shape == (1, 16, 16) and mask[0, 0] and not mask[0, -1]


def break_folder(t5: Path, tmp_path: Path, how: str) -> Path:
    broken = tmp_path / "broken"
    if how == "missing":
        return broken
    shutil.copytree(t5, broken)
    if how == "no-config":
        (broken / "config.json").unlink()
    elif how == "not-t5":
        (broken / "config.json").write_text(json.dumps({"_class_name": "AutoencoderKLLTXVideo"}))
    elif how == "no-tokenizer":
        (broken / "tokenizer.json").unlink()
    elif how == "no-weights":
        (broken / "model.safetensors").unlink()
    return broken


@pytest.mark.parametrize(
    ("how", "needle"),
    [
        ("missing", "does not exist"),
        ("no-config", "no config.json"),
        ("not-t5", "'AutoencoderKLLTXVideo' model, not a T5 encoder"),
        ("no-tokenizer", "has no tokenizer"),
        ("no-weights", "no weights"),
    ],
)
def test_a_broken_folder_fails_with_its_path_and_the_fix(
    t5: Path, tmp_path: Path, how: str, needle: str
) -> None:
    broken = break_folder(t5, tmp_path, how)
    with pytest.raises(ConfigError, match=needle) as raised:
        CaptionCache(with_encoder(broken), tmp_path / "cache")
    assert str(broken) in str(raised.value)


def test_a_width_mismatch_names_the_preset_field(t5: Path, tmp_path: Path, loads: list[Path]) -> None:
    with pytest.raises(
        ConfigError, match=r"16 channels .* model\.caption_channels = 32: .*--model\.caption-channels 16"
    ):
        CaptionCache(with_encoder(t5, caption_channels=32), tmp_path)
    with pytest.raises(ConfigError, match="caption-channels"):
        load_text_encoder(t5, channels=4096)
    assert loads == []


def test_a_tiny_run_with_text_encoder_from_the_command_line(
    tiny_dataset: Path, t5: Path, tmp_path: Path, loads: list[Path]
) -> None:
    from train.loop import read_checkpoint
    from vtam.cli import train_main

    run = tmp_path / "run"
    cache = tmp_path / "cache"
    args = ["--preset", "tiny", "--dataset", str(tiny_dataset), "--out", str(run), "--text-encoder", str(t5)]
    args += ["--cache-dir", str(cache)]
    assert train_main([*args, "--steps", "2"]) == 0
    assert loads == [t5]
    captions = sorted((cache / "captions").glob("*.safetensors"))
    assert captions
    for path in captions:
        with safe_open(str(path), "pt") as f:
            assert f.metadata()["kind"].startswith("t5-v1:")
    _, description = read_checkpoint(run)
    assert description["config"]["text_encoder"] == str(t5)


def test_a_wrong_text_encoder_fails_before_the_run_starts(tiny_dataset: Path, tmp_path: Path) -> None:
    from vtam.cli import train_main

    out = tmp_path / "run"
    code = train_main(
        [
            "--preset",
            "tiny",
            "--dataset",
            str(tiny_dataset),
            "--out",
            str(out),
            "--text-encoder",
            str(tmp_path / "none"),
        ]
    )
    assert code == 2 and not out.exists()
