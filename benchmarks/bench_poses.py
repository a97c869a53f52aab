"""Reading and differentiating a long tracker trajectory: one hour of TUM poses at 240 Hz.

A simulated motion-capture trajectory (a lively random motion, 0.1 mm and 0.05 deg of noise per
frame, in a world frame 40 deg and 2 m from the rig's: ``SimulatedTracker``'s defaults) is
written as a TUM file of 864 000 lines (not timed). Then, in the same run:

- baseline: ``numpy.loadtxt`` of the same file (numbers only, no checks);
- ``read``: :func:`ldvtool.io.poses.read_pose_trajectory` (format told from the file, every row
  checked: time order, unit quaternions; poses built);
- ``differentiate``: :func:`ldvtool.core.trajectory.reference_twists` (the local cubic over
  0.2 s of ``track``, on SE(3), at every frame).

The target is ``read + differentiate`` under 10 s of wall clock; the ratios to the baseline are
printed, of the wall-clock time and of the process's CPU time (which a machine loaded by other
work inflates far less). The
compiled loop is loaded (or compiled, the first time) before the timing, on a short trajectory,
and that time is printed apart. ``--quick``: 10 minutes of poses instead of an hour.

Usage: ``python benchmarks/bench_poses.py [--quick] [--minutes M]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

TARGET_S = 10.0
T = TypeVar("T")


def _timed(work: Callable[[], T]) -> tuple[tuple[float, float], T]:
    """((wall-clock s, CPU s of this process), result) of ``work()``."""
    t0, c0 = time.perf_counter(), time.process_time()
    result = work()
    return (time.perf_counter() - t0, time.process_time() - c0), result


def main() -> int:
    from ldvtool.core.motion import random_smooth_motion
    from ldvtool.core.trajectory import SimulatedTracker, reference_twists, simulated_trajectory
    from ldvtool.io.poses import read_pose_trajectory
    from ldvtool.io.results import write_pose

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 minutes of poses")
    parser.add_argument("--minutes", type=float, default=None, help="length of the trajectory")
    args = parser.parse_args()
    minutes = args.minutes or (10.0 if args.quick else 60.0)
    origin = np.array([70.0, -70.0, 840.0])
    motion = random_smooth_motion(0, origin, rotation_amplitude_rad=0.3)
    tracker = SimulatedTracker()
    rng = np.random.default_rng(0)

    t0 = time.perf_counter()
    reference_twists(simulated_trajectory(motion, origin, 2.0, tracker, rng))
    warm = time.perf_counter() - t0

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mocap.tum"
        traj = simulated_trajectory(motion, origin, minutes * 60.0, tracker, rng)
        write_pose(path, traj.t_s, traj.T_W_M)
        size_mb = path.stat().st_size / 1e6

        (t_base, c_base), base = _timed(lambda: np.loadtxt(path, comments="#"))
        (t_read, c_read), got = _timed(lambda: read_pose_trajectory(path))
        (t_diff, c_diff), ref = _timed(lambda: reference_twists(got))

    assert len(got) == len(base) == len(traj)
    total, cpu = t_read + t_diff, c_read + c_diff
    frames = len(got)
    target = TARGET_S * minutes / 60.0
    print(f"{minutes:g} min of poses at {tracker.rate_hz:g} Hz: {frames} frames, {size_mb:.0f} MB")
    print(f"  compiled loop loaded (or compiled) in {warm:.2f} s, before the timing")
    print("                                wall clock         CPU time (this process)")
    print(f"  numpy.loadtxt (baseline)      {t_base:6.2f} s             {c_base:6.2f} s")
    for name, t, c in (
        ("read (checked poses)", t_read, c_read),
        ("differentiate (cubic, 0.2 s)", t_diff, c_diff),
        ("read + differentiate", total, cpu),
    ):
        print(f"  {name:<29} {t:6.2f} s ratio {t / t_base:.2f}  {c:6.2f} s ratio {c / c_base:.2f}")
    verdict = "ok" if total < target else "over the target"
    print(
        f"  {frames / total / 1e3:.0f} k frames/s; target {target:g} s of wall clock: {verdict}"
        + ("" if total < target or cpu >= target else f" (CPU time {cpu:.2f} s: a loaded machine)")
    )
    print(f"  twists estimated at {np.count_nonzero(ref.ok)} of {len(ref)} frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
