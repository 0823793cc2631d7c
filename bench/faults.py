"""Fault injection, repeated: `vtam record` and `vtam convert` killed with SIGKILL at random moments.

    PYTHONPATH=. .venv/bin/python -m bench.faults --times 10
    PYTHONPATH=. .venv/bin/python -m bench.faults --times 3 --seed 7    # the same kill moments again

The test suite injects each fault once (tests/test_crash_safety.py, tests/test_convert.py); this repeats them so
that the closing note of issue 8 can quote how often each was tried and what was lost.

1. Recorder: `vtam record` on the sim rig, one episode of `--seconds`, killed 1.5 .. 7 s after it printed that
   the episode began, then `vtam record --recover`. Lost = the kill's time (host clock, `collect.clock.now_ns`,
   the recorder's stamps' clock) minus the last receive stamp of the stream that ends earliest among front,
   wrist, tactile, arm, gripper and teleop; the target is at most 1 s. Every file already in the folder (an
   episode recorded first, then those of the earlier tries) must stay byte-identical, and the damaged original
   kept aside must be the bytes the kill left.
2. Converter: a dataset holding one converted episode, `vtam convert` of two more recordings killed 0.5 s ..
   its typical run time after it started (its whole process group, workers included). The dataset must be
   byte-identical and load in lerobot with the same episodes and frames (or, if the kill came after the commit,
   hold all three); a following `vtam convert` must get the lock and leave all three episodes.

Loaded machines stretch every phase; the kill windows follow the measured run time, not a fixed guess.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal

import tyro

from collect.clock import now_ns
from collect.recorder.recover import is_complete
from collect.session import SessionPlan, record_episodes
from dataset.convert import convert, read_index
from dataset.episode import EpisodeError, read_episode
from tests.test_convert import FAST, SETTINGS, load, tree_digest

VTAM = [sys.executable, "-m", "vtam"]
CONVERT_FLAGS = [
    "--workers",
    "1",
    "--on-gap",
    "drop-span",
    "--min-span-s",
    "0.5",
]  # as tests.test_convert.FAST
STREAMS = ("front", "wrist", "tactile", "arm", "gripper", "teleop")
TARGET_S = 1.0  # nothing may be lost beyond the last second of an interrupted episode


@dataclass
class Args:
    times: int = 10  # tries per fault
    seconds: float = 9.0  # length of each recorder episode (the kill comes 1.5 .. 7 s in)
    seed: int | None = None  # of the kill moments (default: a fresh one, printed)
    only: Literal["recorder", "converter"] | None = None  # run one fault only


@dataclass
class Row:
    fault: str
    tries: int = 0
    intact: int = 0  # recovered (recorder) or loadable with the expected content (converter)
    lost: list[float] = field(default_factory=list)
    unit: str = "s"
    beyond: list[str] = field(default_factory=list)  # tries that lost more than the target, or failed a check
    wall_s: float = 0.0


def digests(folder: Path) -> dict[str, str]:
    """sha256 of every file under `folder`, but the folder lock (each session writes its pid into it)."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def watch_output(
    stream: IO[str],
    pattern: re.Pattern[str],
    seen: threading.Event,
    lines: list[str],
    at: list[tuple[int, str]],
) -> None:
    """Collect the child's output; at the first line matching `pattern`, note the host time and the match's first
    group in `at`, then set `seen`."""
    for line in stream:
        lines.append(line)
        match = pattern.search(line)
        if match and not seen.is_set():
            at.append((now_ns(), match.group(1)))
            seen.set()


# --- 1. the recorder --------------------------------------------------------------------------------------------


def recorder_try(k: int, folder: Path, rng: random.Random, seconds: float, row: Row) -> None:
    before = digests(folder)
    delay = rng.uniform(1.5, 7.0)
    proc = subprocess.Popen(
        [
            *VTAM,
            "record",
            "--out",
            str(folder),
            "--episodes",
            "1",
            "--seconds",
            f"{seconds:g}",
            "--seed",
            str(k),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    began = threading.Event()
    output: list[str] = []
    at: list[tuple[int, str]] = []
    pattern = re.compile(r"\[1/1\] recording (\S+\.mcap) for")
    reader = threading.Thread(
        target=watch_output, args=(proc.stdout, pattern, began, output, at), daemon=True
    )
    reader.start()
    try:
        if not began.wait(120):
            fail(row, k, f"try {k}: the recorder never began an episode: {''.join(output)[-400:]}")
            return
        began_ns, name = at[0]
        time.sleep(max(0.0, began_ns / 1e9 + delay - now_ns() / 1e9))
        if proc.poll() is not None:
            fail(row, k, f"try {k}: the recorder exited (rc {proc.returncode}) before the kill")
            return
        killed_ns = now_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        reader.join(timeout=10)
    path = folder / name
    left = hashlib.sha256(path.read_bytes()).hexdigest()
    size_mb = path.stat().st_size / 1e6
    complete_before = is_complete(path)

    recovery = subprocess.run(
        [*VTAM, "record", "--recover", str(path)], capture_output=True, text=True, timeout=300
    )
    problems: list[str] = []
    if recovery.returncode != 0:
        problems.append(f"--recover failed (rc {recovery.returncode}): {recovery.stderr.strip()[-300:]}")
    try:
        episode = read_episode(path, recover_truncated=False)
    except EpisodeError as e:
        fail(row, k, f"try {k}: killed {delay:.2f} s in; not readable after recovery: {e}")
        return
    start_ns = int(episode.info.get("start_time_ns") or began_ns)
    lasts = {s: int(episode.streams[s].receive_ns[-1]) for s in STREAMS if len(episode.streams[s].receive_ns)}
    missing = [s for s in STREAMS if s not in lasts]
    worst = min(lasts, key=lambda s: lasts[s]) if lasts else "all"
    lost_s = (killed_ns - lasts[worst]) / 1e9 if lasts else (killed_ns - start_ns) / 1e9
    newest_s = (killed_ns - max(lasts.values())) / 1e9 if lasts else lost_s
    if missing:
        problems.append(f"no {', '.join(missing)} in the recovered file")
    sidecar = json.loads(path.with_suffix(".json").read_text())
    if sidecar.get("status") != "recovered":
        problems.append(f"sidecar status {sidecar.get('status')!r}, not 'recovered'")
    kept = list(folder.glob(f"{path.name}.truncated*"))
    if len(kept) != 1 or hashlib.sha256(kept[0].read_bytes()).hexdigest() != left:
        problems.append(
            f"the damaged original is not kept aside as the kill left it ({[p.name for p in kept]})"
        )
    after = digests(folder)
    changed = [name for name, digest in before.items() if after.get(name) != digest]
    if changed:
        problems.append(f"files recorded before changed: {changed}")
    if lost_s > TARGET_S:
        problems.append(f"lost {lost_s:.2f} s > {TARGET_S:g} s")

    row.tries += 1
    if recovery.returncode == 0 and not missing:
        row.intact += 1
    row.lost.append(lost_s)
    if problems:
        row.beyond.append(f"try {k}: " + "; ".join(problems))
    print(
        f"  recorder try {k}: killed {(killed_ns - start_ns) / 1e9:.2f} s into the episode (planned {delay:.2f} s "
        f"after it began), {size_mb:.1f} MB on disk, {'complete' if complete_before else 'incomplete'} at the "
        f"kill; {'recovered' if recovery.returncode == 0 else 'NOT recovered'}: last message "
        f"{newest_s:.3f} s before the kill, earliest-ending stream {worst} {lost_s:.3f} s; "
        f"{len(before)} files already there {'changed: ' + str(changed) if changed else 'unchanged'}"
        + (f" -- {'; '.join(problems)}" if problems else ""),
        flush=True,
    )


def fail(row: Row, k: int, why: str) -> None:
    row.tries += 1
    row.beyond.append(why)
    print(f"  {why}", flush=True)


def recorder_fault(args: Args, rng: random.Random, tmp: Path) -> Row:
    row = Row("recorder SIGKILL mid-episode")
    t0 = time.perf_counter()
    folder = tmp / "recordings"
    record_episodes(
        SessionPlan(out=folder, episodes=1, seconds=2.0, seed=1), settings=SETTINGS, log=lambda _: None
    )
    print(
        f"1. recorder: {args.times} x `vtam record` ({args.seconds:g} s episodes) killed 1.5 .. 7 s in",
        flush=True,
    )
    for k in range(1, args.times + 1):
        recorder_try(k, folder, rng, args.seconds, row)
    row.wall_s = time.perf_counter() - t0
    return row


# --- 2. the converter -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Content:
    episodes: int
    frames: int
    sources: frozenset[str]

    def describe(self) -> str:
        return f"{self.episodes} episodes / {self.frames} frames from {len(self.sources)} recordings"


def content(root: Path) -> Content:
    """What lerobot sees in the dataset at `root`, after checking it agrees with the converter's index and that
    its last frame decodes (videos included)."""
    dataset = load(root)
    records = read_index(root)
    if dataset.num_episodes != len(records):
        raise RuntimeError(f"lerobot sees {dataset.num_episodes} episodes, the index holds {len(records)}")
    _ = dataset[dataset.num_frames - 1]  # decodes every camera's video at the dataset's last frame
    return Content(
        dataset.num_episodes, dataset.num_frames, frozenset(Path(r["source"]).name for r in records)
    )


def run_convert(sources: list[Path], root: Path) -> subprocess.CompletedProcess[str]:
    command = [*VTAM, "convert", *map(str, sources), "--dataset", str(root), *CONVERT_FLAGS]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def converter_try(
    k: int,
    base: Path,
    sources: list[Path],
    expected: tuple[Content, Content],
    typical_s: float,
    rng: random.Random,
    tmp: Path,
    row: Row,
) -> None:
    previous, full = expected
    parent = tmp / f"convert-{k}"
    root = parent / "ds"
    shutil.copytree(base, root)
    before = tree_digest(root)
    delay = rng.uniform(0.5, typical_s)
    proc = subprocess.Popen(
        [*VTAM, "convert", *map(str, sources), "--dataset", str(root), *CONVERT_FLAGS],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # so that its worker processes die with it
    )
    started = time.perf_counter()
    try:
        time.sleep(delay)
        finished_first = proc.poll() is not None
        if not finished_first:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    at = time.perf_counter() - started
    staging = sorted(p.name for p in parent.iterdir() if p.name.startswith(".ds.staging-"))
    unchanged = tree_digest(root) == before
    problems: list[str] = []
    seen: Content | None = None
    try:
        seen = content(root)
    except Exception as e:  # whatever lerobot raises, the try counts as lost
        problems.append(f"does not load: {type(e).__name__}: {e}")
    intact = seen is not None and seen == (previous if unchanged else full)
    if seen is not None and not intact:
        what = "unchanged files, yet lerobot sees" if unchanged else "files changed; it holds"
        problems.append(f"{what} {seen.describe()}, neither the dataset before nor after")
    state = "unchanged" if unchanged else "committed (the kill came after the commit)"

    follow = run_convert(sources, root)
    if follow.returncode != 0:
        problems.append(f"the next convert failed (rc {follow.returncode}): {follow.stderr.strip()[-300:]}")
    try:
        final = content(root)
        if final != full:
            problems.append(f"after the next convert it holds {final.describe()}, not {full.describe()}")
    except Exception as e:
        problems.append(f"after the next convert it does not load: {type(e).__name__}: {e}")
    left = [p.name for p in parent.iterdir() if p.name.startswith(".ds.staging-")]
    if left:
        problems.append(f"staging left after the next convert: {left}")

    row.tries += 1
    row.intact += intact
    # frames of the episodes held before that are no longer there
    row.lost.append(
        float(max(0, previous.frames - seen.frames)) if seen is not None else float(previous.frames)
    )
    if problems:
        row.beyond.append(f"try {k}: " + "; ".join(problems))
    print(
        f"  converter try {k}: {'killed' if not finished_first else 'finished before the kill,'} {at:.2f} s after "
        f"start (planned {delay:.2f} s); dataset {state}, "
        f"{seen.describe() if seen is not None else 'NOT loadable'}; staging left by the kill: {len(staging)}; "
        f"next convert rc {follow.returncode}"
        + (f" -- {'; '.join(problems)}" if problems else ", then all three episodes"),
        flush=True,
    )
    shutil.rmtree(parent)


def converter_fault(args: Args, rng: random.Random, tmp: Path) -> Row:
    row = Row("converter SIGKILL mid-run", unit="frames")
    t0 = time.perf_counter()
    folder = tmp / "to-convert"
    # as tests.test_convert, shorter to keep the tries quick: one episode with a tactile reference, then two more
    first = record_episodes(
        SessionPlan(out=folder / "b", episodes=1, seconds=2.0, seed=12, calibrate_tactile=True),
        settings=SETTINGS,
        log=lambda _: None,
    )
    more = record_episodes(
        SessionPlan(out=folder / "a", episodes=2, seconds=3.0, seed=11), settings=SETTINGS, log=lambda _: None
    )
    sources = [r.path for r in more]
    base = tmp / "base" / "ds"
    convert([r.path for r in first], base, FAST)
    previous = content(base)
    # the typical run time of the conversion that the tries kill, on a copy
    reference = tmp / "reference" / "ds"
    shutil.copytree(base, reference)
    started = time.perf_counter()
    done = run_convert(sources, reference)
    typical_s = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"the reference conversion failed: {done.stderr}")
    full = content(reference)
    if len(full.sources) != 3:
        raise SystemExit(f"the reference conversion holds {full.describe()}, not 3 recordings")
    shutil.rmtree(reference.parent)
    print(
        f"2. converter: {args.times} x `vtam convert` of 2 recordings onto a dataset of {previous.describe()}, "
        f"killed 0.5 .. {typical_s:.1f} s in (an uninterrupted run took {typical_s:.1f} s and left "
        f"{full.describe()})",
        flush=True,
    )
    for k in range(1, args.times + 1):
        converter_try(k, base, sources, (previous, full), typical_s, rng, tmp, row)
    row.wall_s = time.perf_counter() - t0
    return row


# --- the table --------------------------------------------------------------------------------------------------


def table(rows: list[Row]) -> str:
    head = ("fault", "tries", "intact", "lost median", "lost max", "beyond target", "wall s")
    lines = [head]
    for r in rows:
        median = worst = "-"
        if r.lost:
            digits = 3 if r.unit == "s" else 0
            median = f"{statistics.median(r.lost):.{digits}f} {r.unit}"
            worst = f"{max(r.lost):.{digits}f} {r.unit}"
        lines.append(
            (
                r.fault,
                str(r.tries),
                f"{r.intact}/{r.tries}",
                median,
                worst,
                f"{len(r.beyond)} tries" if r.beyond else "none",
                f"{r.wall_s:.0f}",
            )
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)) for line in lines)


def main(args: Args) -> None:
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(1 << 31)
    print(f"kill moments from seed {seed} (rerun with --seed {seed})", flush=True)
    rng = random.Random(seed)
    rows: list[Row] = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vtam-bench-faults-") as tmp:
        if args.only in (None, "recorder"):
            rows.append(recorder_fault(args, rng, Path(tmp)))
        if args.only in (None, "converter"):
            rows.append(converter_fault(args, rng, Path(tmp)))
    print()
    print(table(rows))
    print(
        f"\nintact: recovered and readable with every stream (recorder); loadable in lerobot with the episodes "
        f"and frames it held before (converter). lost: the kill's time minus the last message of the stream "
        f"that ends earliest (recorder); frames of the episodes held before that are gone (converter). "
        f"target: nothing lost beyond the last {TARGET_S:g} s of the interrupted episode, no earlier file or "
        f"dataset changed. total wall {time.perf_counter() - t0:.0f} s"
    )
    beyond = [line for r in rows for line in r.beyond]
    for line in beyond:
        print(f"  beyond target: {line}")
    if beyond:
        raise SystemExit(1)


if __name__ == "__main__":
    main(tyro.cli(Args))
