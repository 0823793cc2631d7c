"""`vtam episodes ...`: curation from the command line, on a dataset or a folder of recordings.

Thin wrappers over `dataset.curation` (the web app puts a UI on the same functions).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro


def _episode_ref(text: str) -> int | str:
    """A dataset's episode index, or a recording's file name (a number is a position in the listing)."""
    return int(text) if text.isdigit() else text


def _error(e: Exception) -> int:
    print(f"error: {e}", file=sys.stderr)
    return 2


@dataclass
class EpisodesList:
    """List the episodes of a dataset or a folder of recordings: duration, task, label, sync, tags, notes."""

    path: tyro.conf.Positional[Path]
    """A dataset folder, or a folder of recorded episodes (.mcap + .json)."""
    deleted: bool = False
    """Also list the episodes in the trash (restore them by their trash index or file name)."""
    json: bool = False
    """Print one JSON object ({"episodes": [...], "stats": {...}}) instead of a table."""

    def run(self) -> int:
        from dataset.curation import dataset_stats, list_episodes

        try:
            episodes = list_episodes(self.path, include_deleted=self.deleted)
            stats = dataset_stats(self.path)
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        if self.json:
            print(json.dumps({"episodes": [e.to_dict() for e in episodes], "stats": stats}))
            return 0
        label = {True: "success", False: "failure", None: "-"}
        for e in episodes:
            name = e.file or Path(e.source or "").name
            sync = {True: "ok", False: "BAD", None: "-"}[e.sync_ok]
            where = "trash" if e.deleted else ""
            extra = " ".join(
                [*(f"#{t}" for t in e.tags), *(f"{t:.1f}s:{lab}" for t, lab in e.events), e.notes]
            )
            print(
                f"{where:<5} {e.index:>4}  {name:<44} {e.duration_s:6.1f} s {e.frames:>6}  "
                f"{label[e.success]:<8} sync {sync:<3}  {e.task}  {extra}".rstrip()
            )
        rate = "-" if stats["success_rate"] is None else f"{stats['success_rate']:.0%}"
        print(
            f"{stats['episodes']} episode(s), {stats['duration_s']:.1f} s, success {rate} of "
            f"{stats['labelled']} labelled, {stats['deleted']} in the trash"
        )
        return 0


@dataclass
class EpisodesRelabel:
    """Set an episode's success label: a dataset's jsonl and next.success column, or a recording's sidecar."""

    path: tyro.conf.Positional[Path]
    """A dataset folder, or a folder of recordings."""
    episode: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="EPISODE")]
    """The episode: a dataset's episode index, or a recording's file name (or position in the listing)."""
    label: Annotated[
        tyro.conf.Positional[Literal["success", "failure", "unknown"]], tyro.conf.arg(metavar="LABEL")
    ]
    """The new label."""

    def run(self) -> int:
        from dataset.curation import relabel

        success = {"success": True, "failure": False, "unknown": None}[self.label]
        try:
            summary = relabel(self.path, _episode_ref(self.episode), success)
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        print(f"episode {summary.file or summary.index}: {self.label}")
        return 0


@dataclass
class EpisodesAnnotate:
    """Annotate an episode: replace its notes, add or remove tags, add a time-stamped event."""

    path: tyro.conf.Positional[Path]
    """A dataset folder, or a folder of recordings."""
    episode: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="EPISODE")]
    """The episode: a dataset's episode index, or a recording's file name (or position in the listing)."""
    notes: str | None = None
    """Replace the episode's notes with this text."""
    tag: tuple[str, ...] = ()
    """Tags to add."""
    untag: tuple[str, ...] = ()
    """Tags to remove."""
    event: tuple[float, str] | None = None
    """An event: seconds from the episode's start and a label, e.g. `--event 1.2 contact`."""

    def run(self) -> int:
        from dataset.curation import annotate

        try:
            e = annotate(
                self.path,
                _episode_ref(self.episode),
                notes=self.notes,
                tags_add=self.tag,
                tags_remove=self.untag,
                event=self.event,
            )
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        events = ", ".join(f"{t:.2f} s {label}" for t, label in e.events)
        print(f"episode {e.file or e.index}: tags {e.tags}, events [{events}], notes {e.notes!r}")
        return 0


@dataclass
class EpisodesDelete:
    """Move episodes to the trash (a dataset's remaining episodes are renumbered 0..N-1)."""

    path: tyro.conf.Positional[Path]
    """A dataset folder, or a folder of recordings."""
    episodes: Annotated[tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(metavar="EPISODE")]
    """Episode indices, or recording file names."""

    def run(self) -> int:
        from dataset.curation import delete

        try:
            where = delete(self.path, [_episode_ref(e) for e in self.episodes])
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        print(f"moved {len(where)} episode(s) to the trash: {', '.join(map(str, where))}")
        return 0


@dataclass
class EpisodesRestore:
    """Bring episodes back from the trash (restored dataset episodes are appended at the end)."""

    path: tyro.conf.Positional[Path]
    """A dataset folder, or a folder of recordings."""
    episodes: Annotated[tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(metavar="EPISODE")]
    """Trash indices (see `vtam episodes list --deleted`), or recording file names."""

    def run(self) -> int:
        from dataset.curation import restore

        try:
            where = restore(self.path, [_episode_ref(e) for e in self.episodes])
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        print(f"restored {len(where)} episode(s): {', '.join(map(str, where))}")
        return 0


@dataclass
class EpisodesSplit:
    """Split a dataset into OUT/train and OUT/val, each with its episode index renumbered."""

    dataset: tyro.conf.Positional[Path]
    """The dataset to split (left as it is)."""
    out: tyro.conf.Positional[Path]
    """A new folder for the two datasets."""
    val_fraction: float = 0.1
    """Fraction of the episodes for validation (at least one)."""
    seed: int = 0
    """Seed of the random choice."""
    by: Literal["episode", "source"] = "episode"
    """`source`: keep every span of one recording on the same side."""

    def run(self) -> int:
        from dataset.curation import split

        try:
            parts = split(self.dataset, self.out, val_fraction=self.val_fraction, seed=self.seed, by=self.by)
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        for name, root in parts.items():
            print(f"{name}: {root}")
        return 0


@dataclass
class EpisodesMerge:
    """Merge datasets with the same features into a new one (episodes in order, index renumbered)."""

    datasets: tyro.conf.Positional[tuple[Path, ...]]
    """The datasets to merge (left as they are)."""
    out: Path
    """The new merged dataset's folder."""

    def run(self) -> int:
        from dataset.curation import list_episodes, merge

        try:
            root = merge(list(self.datasets), self.out)
        except (ValueError, OSError, RuntimeError) as err:
            return _error(err)
        print(f"merged {len(list_episodes(root))} episodes into {root}")
        return 0


EpisodesCommand = (
    Annotated[EpisodesList, tyro.conf.subcommand("list")]
    | Annotated[EpisodesRelabel, tyro.conf.subcommand("relabel")]
    | Annotated[EpisodesAnnotate, tyro.conf.subcommand("annotate")]
    | Annotated[EpisodesDelete, tyro.conf.subcommand("delete")]
    | Annotated[EpisodesRestore, tyro.conf.subcommand("restore")]
    | Annotated[EpisodesSplit, tyro.conf.subcommand("split")]
    | Annotated[EpisodesMerge, tyro.conf.subcommand("merge")]
)


@dataclass
class Episodes:
    """Curate a dataset or a folder of recordings: list, relabel, annotate, delete/restore, split, merge."""

    command: Annotated[EpisodesCommand, tyro.conf.OmitSubcommandPrefixes]

    def run(self) -> int:
        return self.command.run()
