"""The whole test suite, N times in a row, each in a new random order, while busy processes load every core:
`.venv/bin/python -m bench.suite_under_load --runs 10`.

A suite that passes only on a quiet machine fails CI at random (issue 14). This runs `pytest` (what
`./studio test` runs after lint and type check) `--runs` times, each with a fresh `--randomly-seed` from
pytest-randomly, while `--load` busy-looping processes (default: one per core) compete for the CPU, and prints
per run: the seed, pass/fail with the failing tests, and the wall time; then the pass count. Replay a failing
order with `./studio test --randomly-seed=SEED`. `--no-load` gives the quiet-machine figure.
Every run's full output is kept under `--out` (default build/suite-under-load/).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _spin(stop: Any) -> None:
    """Burn one core until `stop` is set (the load generator; stress-ng --cpu does the same)."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def _failed(output: str) -> list[str]:
    return re.findall(r"^(?:FAILED|ERROR) (\S+)", output, flags=re.M)


def _summary(output: str) -> str:
    pattern = r"^=*\s*\d+ (passed|failed|error).* in [\d.]+s"
    lines = [line for line in output.splitlines() if re.match(pattern, line)]
    return lines[-1].strip("= ") if lines else "no pytest summary (killed?)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument(
        "--load", type=int, default=os.cpu_count() or 2, help="busy processes (default: cores)"
    )
    parser.add_argument("--no-load", action="store_true", help="run on the quiet machine")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "suite-under-load")
    parser.add_argument("pytest_args", nargs="*", help="passed to pytest (e.g. a test file)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    stop = mp.Event()
    spinners = (
        []
        if args.no_load
        else [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.load)]
    )
    for p in spinners:
        p.start()
    load = "no load" if args.no_load else f"{args.load} busy processes"
    print(f"{args.runs} runs of the suite, {load}, on {os.cpu_count()} cores", flush=True)
    rows: list[tuple[int, bool, float, str, list[str]]] = []
    try:
        for k in range(args.runs):
            seed = random.SystemRandom().randrange(1, 2**31)
            command = [
                sys.executable,
                "-m",
                "pytest",
                "-q",
                "-p",
                "randomly",
                "-p",
                "no:cacheprovider",
                f"--randomly-seed={seed}",
                *args.pytest_args,
            ]
            start = time.monotonic()
            done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
            wall = time.monotonic() - start
            output = done.stdout + done.stderr
            (args.out / f"run-{k + 1:02d}-seed-{seed}.log").write_text(output)
            ok = done.returncode == 0
            summary, failed = _summary(output), _failed(output)
            rows.append((seed, ok, wall, summary, failed))
            print(
                f"run {k + 1}/{args.runs}: seed {seed} {'PASS' if ok else 'FAIL'} in {wall / 60:.1f} min "
                f"({summary})",
                flush=True,
            )
            for name in failed:
                print(f"    {name}", flush=True)
    finally:
        stop.set()
        for p in spinners:
            p.join(timeout=5)
    walls = sorted(r[2] for r in rows)
    passed = sum(r[1] for r in rows)
    print(
        f"{passed} of {len(rows)} runs passed ({load}); wall time median {walls[len(walls) // 2] / 60:.1f} min, "
        f"max {walls[-1] / 60:.1f} min; seeds {', '.join(str(r[0]) for r in rows)}"
    )
    sys.exit(0 if passed == len(rows) else 1)


if __name__ == "__main__":
    main()
