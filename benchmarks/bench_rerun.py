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
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bench_measure import FAST_SLOT_RATE_HZ, MemorySource

from ldvtool.acquisition.run import Outputs, run_measurement
from ldvtool.core.estimators import make_estimator
from ldvtool.core.motion import make_motion
from ldvtool.core.simulate import AcquisitionConfig, Simulator
from ldvtool.core.solver import condition_number
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recorder import open_sample_recorder, open_twist_recorder


@dataclass
class Run:
    """What one measurement gave: samples per second over the loop (:func:`run_measurement`)
    in wall-clock and in CPU time of the whole process (every thread: the recorder's flusher,
    Rerun's encoder and writer), over the whole run (files and view opened and closed too),
    the summary, the .rrd file's size and the view's opening and closing times, s."""

    loop: float
    loop_cpu: float
    whole: float
    summary: Any
    rrd_bytes: int = 0
    open_s: float = 0.0
    close_s: float = 0.0


def run(blocks: list[Any], rig: Any, folder: Path, tag: str, view: bool, clock: Any) -> Run:
    """One measurement through the real loop, with or without the view."""
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

    est = make_estimator("interp", rig, mode="time-division", rate_hz=FAST_SLOT_RATE_HZ)
    md = {"mode": "time-division", "slot_rate_hz": FAST_SLOT_RATE_HZ}
    rrd = folder / f"view_{tag}.rrd"
    source = MemorySource(blocks, FAST_SLOT_RATE_HZ, rig.ids)
    t0 = time.perf_counter()
    with (
        open_sample_recorder(folder / f"rec_{tag}.h5", md) as srec,
        open_twist_recorder(folder / f"tw_{tag}.h5", md) as trec,
        source,
        contextlib.ExitStack() as stack,
    ):
        log = RerunLog(RerunTarget(save=rrd), rig, beam_noise_mm_s=0.5)
        t_open = time.perf_counter()
        logs = [stack.enter_context(log)] if view else []
        t_loop, cpu_loop = time.perf_counter(), time.process_time()
        summary = run_measurement(
            source,
            est,
            Outputs(srec, trec, sinks=logs),
            rig_ids=list(rig.ids),
            kappa=condition_number(rig.matrix()),
            on_update=logs[0].update if logs else None,
            integrate_pose=False,
            clock=clock,
        )
        t_end, cpu_end = time.perf_counter(), time.process_time()
        stack.close()  # the .rrd file written, inside the time of the whole run
        t_closed = time.perf_counter()
        srec.flush()
        trec.flush()
    n = summary.state.samples
    return Run(
        loop=n / (t_end - t_loop),
        loop_cpu=n / (cpu_end - cpu_loop),
        whole=n / (time.perf_counter() - t0),
        summary=summary,
        rrd_bytes=rrd.stat().st_size if view else 0,
        open_s=t_loop - t_open if view else 0.0,
        close_s=t_closed - t_end if view else 0.0,
    )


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
    rig = load_calibration(example_rig_path()).rig
    motion = make_motion("random", seed=1, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(slot_rate_hz=FAST_SLOT_RATE_HZ, noise_mm_s=0.5, dropout_rate_hz=1.0)
    sim = Simulator(rig, motion, cfg, seed=2)
    block_s = 0.1
    blocks = [sim.generate(k * block_s, (k + 1) * block_s) for k in range(round(duration_s / 0.1))]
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
        print("                                  the loop    the whole run   CPU time of the loop")
        for label, r, cpu in (
            ("without the view", off, cpu_off),
            ("with --rerun-save", on, cpu_on),
        ):
            print(f"   {label:28s} {r.loop:12,.0f} {r.whole:14,.0f} {cpu:16,.0f}")
        ratios = (on.loop / off.loop, on.whole / off.whole, cpu_on / cpu_off)
        print(
            f"   {'ratio with / without':28s} {ratios[0]:12.2f} {ratios[1]:14.2f} {ratios[2]:16.2f}"
            f"   target >= 0.8 (the loop): {'PASS' if ratios[0] >= 0.8 else 'FAIL'}"
        )
        print(
            f"   (the view: {on.rrd_bytes / 1e6:.1f} MB for {duration_s:g} s of data; opening it "
            f"{on.open_s * 1e3:.0f} ms, closing it {on.close_s * 1e3:.0f} ms, once per run; CPU"
            " time counts every thread of the process, Rerun's encoder and file writer too)"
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
    load = os.getloadavg()
    print(
        f"\n(load average during the run: {load[0]:.1f} / {load[1]:.1f} on "
        f"{os.cpu_count()} cores; wall-clock delays include time the loop waited for a CPU)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
