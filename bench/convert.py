"""Conversion and read-back benchmarks on episodes recorded on the sim rig.

    .venv/bin/python -m bench.convert                      # records 3 x 10 s episodes first
    .venv/bin/python -m bench.convert --episodes DIR       # or converts the episodes in DIR

1. End-to-end `vtam convert` speed as a multiple of real time (episode seconds per wall second), with the share
   of each phase: reading + alignment and virtual force (worker processes), frame decoding, and lerobot's
   writing (video encoding, parquet); peak memory (RSS of the process and its workers).
2. Read-back through lerobot with the trainer's access pattern: 4 memory frames + a 9-frame future chunk of all
   three views and a 54-step action chunk per item; items per second.
"""

from __future__ import annotations

import contextlib
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import psutil
import tyro

from collect.recorder.recorder import RecorderSettings
from collect.session import SessionPlan, record_episodes
from dataset.convert import ConvertOptions, convert


@dataclass
class Args:
    episodes: Path | None = None  # a folder of episodes (default: record some on the sim rig)
    record: int = 3  # how many to record when no folder is given
    seconds: float = 10.0  # their length
    codec: str = "h264"
    workers: int | None = None
    items: int = 40  # read-back items to time


def peak_rss(stop: threading.Event, out: list[int]) -> None:
    me = psutil.Process()
    while not stop.wait(0.2):
        procs = [me, *me.children(recursive=True)]
        total = 0
        for p in procs:
            with contextlib.suppress(psutil.Error):
                total += p.memory_info().rss
        out.append(total)


def main(args: Args) -> None:
    with tempfile.TemporaryDirectory(prefix="vtam-bench-convert-") as tmp:
        folder = args.episodes
        if folder is None:
            folder = Path(tmp) / "episodes"
            print(f"recording {args.record} x {args.seconds:g} s on the sim rig ...", flush=True)
            record_episodes(
                SessionPlan(out=folder, episodes=args.record, seconds=args.seconds, seed=1),
                settings=RecorderSettings(min_free_bytes=1 << 28),
                log=lambda line: None,
            )
        sources = sorted(folder.glob("*.mcap"))
        root = Path(tmp) / "dataset"
        samples: list[int] = []
        stop = threading.Event()
        watcher = threading.Thread(target=peak_rss, args=(stop, samples), daemon=True)
        watcher.start()
        t0 = time.perf_counter()
        options = ConvertOptions(codec=args.codec, workers=args.workers, on_gap="drop-span")
        report = convert(sources, root, options)
        wall = time.perf_counter() - t0
        stop.set()
        watcher.join()
        frames = sum(e.frames for e in report.episodes)
        seconds = frames / options.fps
        print(report.summary())
        print(
            f"\n1. conversion: {seconds:.1f} s of episodes in {wall:.1f} s wall = {seconds / wall:.2f}x real time "
            f"(target >= 2x, codec {args.codec})"
        )
        t = report.timings
        phases = {
            "read + align (workers)": t["read_align"],
            "virtual force (workers)": t["virtual_force"],
            "decode frames (main)": t["decode"],
            "lerobot write + encode (main, excl. decode)": t["write"] - t["decode"],
        }
        for name, value in phases.items():
            print(f"   {name:<44} {value:6.2f} s  {value / wall:5.0%} of wall")
        print(f"   peak RSS (process + workers): {max(samples) / 2**20:.0f} MiB")

        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        fps = options.fps
        memory = [-k * 8 / fps for k in (4, 3, 2, 1)]  # 4 memory frames, the paper's stride
        future = [k / fps for k in range(9)]
        delta = {f"observation.images.{v}": [*memory, *future] for v in ("front", "wrist", "tactile")}
        delta["action"] = [k / fps for k in range(54)]
        ds = LeRobotDataset(f"local/{root.name}", root=root, delta_timestamps=delta)
        n = min(args.items, len(ds))
        step = max(1, len(ds) // n)
        times = []
        for i in range(0, step * n, step):
            t1 = time.perf_counter()
            item = ds[i]
            times.append(time.perf_counter() - t1)
        shape = tuple(item["observation.images.front"].shape)
        print(
            f"\n2. read-back: {n} items of 13 frames x 3 views {shape} + a 54-step action chunk: "
            f"median {statistics.median(times) * 1e3:.0f} ms/item = {1 / statistics.median(times):.1f} items/s "
            f"(one process)"
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
