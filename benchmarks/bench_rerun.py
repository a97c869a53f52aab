"""``ldvtool measure`` with the 3-D view logged to an ``.rrd`` file (``--rerun-save``) against
without it, measured in the same run: sustained throughput and processing delay per block.

The loop is :func:`ldvtool.acquisition.run.run_measurement` as ``measure`` runs it (source ->
checks -> HDF5 recording of samples and twists -> estimator ``interp``), with the view as
``measure`` wires it: a :class:`ldvtool.plots.rerun_view.RerunLog` as a sink and its
``update`` called after every block (the live counters). The data are those of
``bench_measure.py``: a time-division rig at 200 kHz slots, pre-generated in memory.

1. Sustained throughput, unpaced, blocks of 0.1 s (20,000 samples): best of 3 each, the runs
   with and without the view alternating. Target: with the view >= 0.8 of without.
2. Processing delay per block (block received -> outputs and view done) with 1 kHz blocks
   (200 samples each): p50 / p99 / max, wall clock and CPU time of the loop's thread.
   Target: p99 < 5 ms with the view.

Usage: ``python benchmarks/bench_rerun.py [--quick]``. Needs the extra ``viz``
(``pip install "ldvtool[viz]"``); without it the benchmark says so and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_measure import FAST_SLOT_RATE_HZ, MemorySource, fast_data, load_note, run_pipeline

from ldvtool.core.simulate import AcquisitionConfig, Simulator


@dataclass
class Run:
    """What one measurement gave: samples per second of the loop in wall-clock time (its
    :func:`run_measurement` and the outputs' closing, as ``bench_measure.run_pipeline`` times
    it) and in CPU time of the whole process (every thread: the recorder's flusher, Rerun's
    encoder and writer), and the summary."""

    loop: float
    loop_cpu: float
    summary: Any
    #: The .rrd file's bytes and the view's opening time, s (zeros without it).
    view: tuple[int, float] = (0, 0.0)


def run(blocks: list[Any], rig: Any, folder: Path, tag: str, view: bool, clock: Any) -> Run:
    """One measurement through the real loop (``bench_measure.run_pipeline``), with or
    without the view as ``measure --rerun-save`` wires it (a sink, and its counters updated
    after every block)."""
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

    rrd = folder / f"view_{tag}.rrd"
    log = RerunLog(RerunTarget(save=rrd), rig, beam_noise_mm_s=0.5)
    t_open = 0.0

    @contextlib.contextmanager
    def timed_open() -> Iterator[Any]:
        nonlocal t_open
        t0 = time.perf_counter()
        with log as opened:
            t_open = time.perf_counter() - t0
            yield opened

    source = MemorySource(blocks, FAST_SLOT_RATE_HZ, rig.ids)
    cpu0 = time.process_time()
    rate, summary = run_pipeline(
        source, rig, FAST_SLOT_RATE_HZ, folder, "h5", tag, clock=clock,
        sinks=[timed_open()] if view else [], on_update=log.update if view else None,
    )  # fmt: skip
    cpu = time.process_time() - cpu0
    size = rrd.stat().st_size if view else 0
    return Run(rate, summary.state.samples / cpu, summary, (size, t_open))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes")
    args = parser.parse_args()
    try:
        import rerun  # noqa: F401
    except ImportError:
        print('rerun-sdk is not installed (pip install "ldvtool[viz]"): nothing measured')
        return 0
    duration_s = 5.0 if args.quick else 20.0
    block_s = 0.1
    rig, motion, _, _, blocks = fast_data(duration_s, block_s)
    n = sum(len(b) for b in blocks)
    print(
        f"data: {n:,} samples ({duration_s:g} s), time-division, 6 beams, "
        f"{FAST_SLOT_RATE_HZ:,.0f} slots/s, blocks of {block_s:g} s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        runs: dict[bool, list[Run]] = {False: [], True: []}
        for rep in range(3):
            for view in (False, True):
                runs[view].append(
                    run(blocks, rig, folder, f"t{rep}{view}", view, time.perf_counter)
                )
        # each side's best run by the loop's wall-clock rate
        off, on = (max(runs[v], key=lambda r: r.loop) for v in (False, True))
        cpu_off, cpu_on = (max(r.loop_cpu for r in runs[v]) for v in (False, True))
        print("\n1. sustained throughput, unpaced (best of 3 each, alternating), samples/s")
        print("                                 wall clock   CPU time of the process")
        for label, r, cpu in (
            ("without the view", off, cpu_off),
            ("with --rerun-save", on, cpu_on),
        ):
            print(f"   {label:28s} {r.loop:12,.0f} {cpu:16,.0f}")
        ratio, ratio_cpu = on.loop / off.loop, cpu_on / cpu_off
        print(
            f"   {'ratio with / without':28s} {ratio:12.2f} {ratio_cpu:16.2f}"
            f"   target >= 0.8 (wall clock): {'PASS' if ratio >= 0.8 else 'FAIL'}"
        )
        print(
            f"   (the view: {on.view[0] / 1e6:.1f} MB for {duration_s:g} s of data; opening it "
            f"{on.view[1] * 1e3:.0f} ms, once per run, before the time starts; its closing, the "
            "last drawing and the rename, is timed. CPU time counts every thread of the "
            "process, Rerun's encoder and file writer too)"
        )

        print("\n2. processing delay per block at 1 kHz blocks (200 samples per block)")
        nb = 2000 if args.quick else 5000
        cfg_b = AcquisitionConfig(
            slot_rate_hz=FAST_SLOT_RATE_HZ, noise_mm_s=0.5, dropout_rate_hz=1.0
        )
        sim_b = Simulator(rig, motion, cfg_b, seed=3)
        small = [sim_b.generate(k * 1e-3, (k + 1) * 1e-3) for k in range(nb)]
        for label, clock in (("wall", time.perf_counter), ("CPU of the loop", time.thread_time)):
            for view in (False, True):
                summ = run(small, rig, folder, f"d{view}", view, clock).summary
                d = summ.delays_ms
                p99 = float(np.percentile(d, 99))
                verdict = f"   target p99 < 5 ms: {'PASS' if p99 < 5 else 'FAIL'}" if view else ""
                print(
                    f"   {label:15s} {'with' if view else 'without':7s} the view: "
                    f"p50 {np.percentile(d, 50):.3f} ms  p99 {p99:.3f} ms  max {d.max():.2f} ms"
                    f"{verdict}"
                )
    print(load_note())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
