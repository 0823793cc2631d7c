"""Soak: the simulated rig recording at 30 Hz for a long time, watching drops, memory, files and threads.

    .venv/bin/python -m bench.soak --minutes 10                 # one 10-minute episode
    .venv/bin/python -m bench.soak --minutes 10 --episodes 20   # the same time as back-to-back episodes

Dropped frames are split by cause: `recorder` drops are samples the recorder refused because its queues were
full (the target is 0); `device` drops are frame-counter gaps the simulator injects on purpose to exercise the
synchronisation code.
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import psutil
import tyro

from collect.recorder.recorder import EpisodeResult, RecorderSettings
from collect.session import SessionPlan, record_episodes


@dataclass
class Args:
    minutes: float = 10.0  # total recording time
    episodes: int = 1  # split the time into this many back-to-back episodes
    out: Path | None = None  # keep the episodes here (default: a temporary folder, deleted)


def main(args: Args) -> None:
    proc = psutil.Process()
    samples: list[tuple[float, int, int, int]] = []  # t, rss, open files, threads
    stop = threading.Event()

    def watch() -> None:
        t0 = time.monotonic()
        while not stop.wait(1.0):
            samples.append(
                (time.monotonic() - t0, proc.memory_info().rss, proc.num_fds(), proc.num_threads())
            )

    watcher = threading.Thread(target=watch, daemon=True)
    with tempfile.TemporaryDirectory(prefix="vtam-soak-") as tmp:
        out = args.out or Path(tmp)
        seconds = args.minutes * 60 / args.episodes
        plan = SessionPlan(out=out, episodes=args.episodes, seconds=seconds, task="soak")
        print(
            f"soak: {args.episodes} episode(s) of {seconds:.0f} s on the simulated rig into {out}", flush=True
        )
        watcher.start()
        t_start = time.monotonic()
        cpu0 = proc.cpu_times()
        results = record_episodes(plan, settings=RecorderSettings(), log=lambda line: None)
        wall = time.monotonic() - t_start
        cpu = sum(proc.cpu_times()[:2]) - sum(cpu0[:2])
        stop.set()
        watcher.join()
        size = sum(r.bytes for r in results)

    print_drops(results)
    rss = [s[1] for s in samples]
    minute = max(1, min(60, len(samples) // 4))
    early, late = rss[minute : 2 * minute], rss[-minute:]
    early_mib = sorted(early)[len(early) // 2] / 2**20
    late_mib = sorted(late)[len(late) // 2] / 2**20
    print(
        f"peak RSS {max(rss) / 2**20:.0f} MiB; median RSS early {early_mib:.0f} MiB, "
        f"in the last minute {late_mib:.0f} MiB"
    )
    print(
        f"open files: {samples[minute][2]} -> {samples[-1][2]}; threads: {samples[minute][3]} -> {samples[-1][3]}"
    )
    print(f"process CPU (sim rig rendering + recorder): {cpu / wall:.2f} cores over {wall:.0f} s")
    print(
        f"written: {size / 2**20:.0f} MiB ({size / 2**20 / (wall / 60):.0f} MiB/min); "
        f"stop -> ready median {sorted(r.stop_to_ready_s for r in results)[len(results) // 2] * 1e3:.0f} ms"
    )


def print_drops(results: list[EpisodeResult]) -> int:
    """Print samples and drops per stream, by cause, summed over the episodes; return the recorder's drops."""
    per_stream: dict[str, list[int]] = {}
    for r in results:
        for s in r.sync.streams:
            acc = per_stream.setdefault(s.name, [0, 0, 0])
            acc[0] += s.count
            acc[1] += s.dropped
            acc[2] += s.recorder_dropped
    print(f"{'stream':<10}{'samples':>10}{'device drops':>14}{'recorder drops':>16}")
    for name, (count, dev, rec) in per_stream.items():
        print(f"{name:<10}{count:>10}{dev:>14}{rec:>16}")
    recorder_drops = sum(v[2] for v in per_stream.values())
    print(f"dropped frames caused by the recorder: {recorder_drops} (target 0)")
    return recorder_drops


if __name__ == "__main__":
    main(tyro.cli(Args))
