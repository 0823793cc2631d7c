"""The xArm6 IK's solve time from a nearby seed, as teleop calls it: `.venv/bin/python -m bench.kinematics`.

Teleop solves IK at 30-100 Hz from the last solution, so it must leave most of a 10 ms period to everything
else (budget: a median under 1 ms on one core). Solves `--targets` random in-limit, in-workspace poses from a
seed about 0.02 rad away per joint, pinned to one core, and prints the median, p95 and max microseconds and
how many converged.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from collect.kinematics import DEFAULT_WORKSPACE, JOINT_LIMITS, IKError, ik, tcp_pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=500)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    lower, upper = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    rng = np.random.default_rng(3)
    us: list[float] = []
    failed = 0
    while len(us) + failed < args.targets:
        joints = rng.uniform(lower, upper)
        if not DEFAULT_WORKSPACE.contains(tcp_pose(joints)[:3, 3]):
            continue
        seed = np.clip(joints + rng.normal(0.0, 0.02, 6), lower, upper)
        target = tcp_pose(joints)
        start = time.perf_counter()
        try:
            ik(target, seed)
        except IKError:
            failed += 1
            continue
        us.append((time.perf_counter() - start) * 1e6)
    times = np.array(us)
    print(
        f"ik from a nearby seed, {args.targets} targets, one core: median {np.median(times):.0f} us, "
        f"p95 {np.percentile(times, 95):.0f} us, max {times.max():.0f} us; {failed} did not converge"
    )


if __name__ == "__main__":
    main()
