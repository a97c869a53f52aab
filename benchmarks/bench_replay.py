"""Replay throughput and memory, as ratios measured in one run.

1. Solve throughput of the interpolation pipeline on in-memory arrays (10 M samples), against
   a plain numpy copy of the same arrays (the memory-bound limit) and against a per-sample
   ``numpy.linalg.lstsq`` loop (timed on a subset and extrapolated; the loop is even given the
   already interpolated beam values).
2. End to end: ``ldvtool replay rec.h5 -c rig.yaml -o twist.h5`` on a 10 M-sample HDF5 file.
3. Peak memory of ``ldvtool replay`` streaming a 50 M-sample HDF5 file (peak RSS of the process).

Usage: ``python benchmarks/bench_replay.py [--quick]`` (``--quick``: 1 M / 1 M / 5 M samples).
The compiled kernels (numba, cached on disk) are warmed up before timing; ``replay``'s times
include the start-up of the process (imports, loading the cached kernels).
The samples are a time-division recording of the example rig at 100 kHz (one hour of it would
be 360 M samples).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ldvtool.core.pipeline import (
    beam_values_at,
    run_pipeline,
    solve_samples,
)
from ldvtool.core.samples import BeamSamples
from ldvtool.core.timing import default_max_gap_s
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recording import RecordingWriter

SLOT_RATE_HZ = 100_000.0


def synthetic(rig, n: int, start: int = 0) -> BeamSamples:
    """n time-division samples (rows start ... start + n) of a smooth motion, 0.1 mm/s noise."""
    k = np.arange(start, start + n, dtype=np.int64)
    t = k / SLOT_RATE_HZ
    bi = k % rig.n_beams
    X = np.empty((n, 6))
    for d, (amp, f) in enumerate(
        [(0.5, 0.5), (0.3, 0.7), (0.2, 0.3), (100.0, 0.4), (80.0, 0.6), (50.0, 0.9)]
    ):
        X[:, d] = amp * np.sin(2 * np.pi * f * t + d)
    A = rig.matrix()
    v = np.einsum("mj,mj->m", A[bi], X)
    v += np.random.default_rng(start).normal(0, 0.1, n)
    return BeamSamples(t, np.asarray(rig.ids)[bi], v, np.ones(n, dtype=bool))


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def write_h5(path: Path, rig, n: int) -> None:
    meta = {"mode": "time-division", "slot_rate_hz": SLOT_RATE_HZ, "beam_ids": rig.ids}
    block = 1 << 22
    with RecordingWriter(path, meta) as w:
        for lo in range(0, n, block):
            w.write(synthetic(rig, min(block, n - lo), lo))


def run_replay(rec: Path, out: Path) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB, polled every 20 ms) of ``ldvtool replay``."""
    import psutil

    exe = Path(sys.executable).with_name("ldvtool")
    cmd = [str(exe), "replay", str(rec), "-c", str(example_rig_path()), "-o", str(out), "-q"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    ps = psutil.Process(proc.pid)
    peak = 0
    while proc.poll() is None:
        try:
            peak = max(peak, ps.memory_info().rss)
        except psutil.Error:
            break
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.wait() != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed")
    return wall, peak / 2**20


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    args = ap.parse_args()
    n_mem, n_file, n_stream = (
        (1_000_000, 1_000_000, 5_000_000) if args.quick else (10_000_000, 10_000_000, 50_000_000)
    )
    rig = load_calibration(example_rig_path()).rig
    gap = default_max_gap_s(rig.n_beams, "time-division", SLOT_RATE_HZ)
    print(f"machine: {os.cpu_count()} CPUs (shared: figures vary between runs)")

    # 1. in-memory solve
    s = synthetic(rig, n_mem)
    t_solve = best_of(lambda: solve_samples(s, rig, gap, chunk_rows=1 << 18))
    t_solve2 = best_of(lambda: solve_samples(s, rig, gap, chunk_rows=1 << 18, threads=2))
    t_pipe = best_of(
        lambda: list(
            run_pipeline((s.slice(k, k + (1 << 18)) for k in range(0, n_mem, 1 << 18)), rig, gap)
        )
    )
    t_copy = best_of(lambda: (s.t_s.copy(), s.beam.copy(), s.velocity_mm_s.copy(), s.valid.copy()))
    n_loop = 20_000
    sub = s.slice(0, n_loop)
    idx = np.searchsorted(np.asarray(rig.ids), sub.beam)
    values, _ = beam_values_at(
        sub.t_s, sub.t_s, idx, sub.velocity_mm_s, sub.valid, rig.n_beams, gap
    )
    A = rig.matrix()

    def loop() -> None:
        for k in range(n_loop):
            np.linalg.lstsq(A, values[k], rcond=None)

    t_loop = best_of(loop, 1) * n_mem / n_loop
    rate = n_mem / t_solve
    print(f"[1] solve {n_mem:,} in-memory samples: {t_solve:.3f} s = {rate / 1e6:.2f} M samples/s")
    print(f"    with 2 threads: {t_solve2:.3f} s = {n_mem / t_solve2 / 1e6:.2f} M samples/s")
    print(
        f"    chunk by chunk (InterpolationPipeline, as replay runs it): {t_pipe:.3f} s = "
        f"{n_mem / t_pipe / 1e6:.2f} M samples/s"
    )
    print(
        f"    plain numpy copy of the same arrays: {t_copy:.3f} s (solve / copy = "
        f"{t_solve / t_copy:.1f}x the memory-bound time)"
    )
    print(
        f"    per-sample lstsq loop: {t_loop:.1f} s (timed on {n_loop:,} rows, extrapolated; "
        f"pipeline is {t_loop / t_solve:.0f}x faster)"
    )
    s = synthetic(rig, 1)  # release the big arrays

    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        d = Path(tmp)
        # the compiled kernels are cached on disk on first use: warm the cache first
        write_h5(d / "warm.h5", rig, 10_000)
        run_replay(d / "warm.h5", d / "warm_twist.h5")
        # 2. end to end from HDF5
        rec = d / "rec.h5"
        write_h5(rec, rig, n_file)
        wall, peak = run_replay(rec, d / "twist.h5")
        print(
            f"[2] ldvtool replay of a {n_file:,}-sample .h5 -> .h5: {wall:.2f} s = "
            f"{n_file / wall / 1e6:.2f} M samples/s end to end (incl. start-up), "
            f"peak RSS {peak:.0f} MB"
        )
        rec.unlink()
        (d / "twist.h5").unlink()
        # 3. bounded memory
        rec = d / "big.h5"
        write_h5(rec, rig, n_stream)
        wall, peak = run_replay(rec, d / "big_twist.h5")
        size_gb = rec.stat().st_size / 1e9
        print(
            f"[3] ldvtool replay of a {n_stream:,}-sample .h5 ({size_gb:.2f} GB): {wall:.1f} s, "
            f"peak RSS {peak:.0f} MB (chunked: memory does not grow with the length)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
