"""``ldvtool measure`` throughput and processing delay, as ratios measured in one run.

1. Sustained throughput of the unpaced pipeline, display off: source -> checks -> estimator
   (``interp``) -> recorder (raw samples and twists, HDF5) -> pose integration, exactly the loop
   of ``ldvtool measure`` (:func:`ldvtool.acquisition.run.run_measurement`). The source hands
   out blocks of 0.1 s (a DAQ read ten times a second) of a time-division rig at 200 kHz slots,
   pre-generated in memory (a hardware source does no physics); also shown: the same with the
   simulator generating the data live, and with CSV files. Compared with replay's batch
   pipeline (:func:`ldvtool.core.pipeline.solve_samples`) on the same samples, and with the
   paper's output rate (250 Hz).
2. Processing delay per block (block received -> samples and twists written) with 1 kHz
   blocks (1 ms of data each): at the paper's 1500 slots/s (1-2 samples per block) and at
   200 kHz (200 per block); p50 / p99 / max, in wall-clock time and in CPU time of the loop's
   thread (which leaves out the waits for a CPU on a loaded machine).

Usage: ``python benchmarks/bench_measure.py [--quick]``. The machine may be shared: figures
are best of a few runs where stated.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ldvtool.acquisition.base import Source
from ldvtool.acquisition.run import Outputs, run_measurement
from ldvtool.acquisition.sim import SimSource
from ldvtool.core.estimators import make_estimator
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, Simulator
from ldvtool.core.solver import condition_number
from ldvtool.core.timing import default_max_gap_s
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recorder import open_sample_recorder, open_twist_recorder

FAST_SLOT_RATE_HZ = 200_000.0
PAPER_OUTPUT_HZ = 250.0


class MemorySource(Source):
    """Pre-generated blocks, handed out as fast as the loop takes them."""

    def __init__(self, blocks: list[BeamSamples], rate_hz: float, ids: list[int]) -> None:
        super().__init__()
        self._blocks = blocks
        self.rate_hz = rate_hz
        self.nominal_rate_hz = rate_hz
        self._ids = ids
        self.name = "memory"

    @property
    def beam_ids(self) -> list[int]:
        return list(self._ids)

    def blocks(self) -> Iterator[BeamSamples]:
        for b in self._blocks:
            yield self._count(b)


def run_pipeline(
    source: Source,
    rig,
    rate_hz: float,
    folder: Path,
    ext: str,
    tag: str,
    clock=time.perf_counter,
    bag: bool = False,
    sinks: Sequence[Any] = (),
    on_update: Any = None,
):
    """One measurement through the real loop; returns (samples/s, summary). ``bag``: also
    write a ROS 2 bag (MCAP) as ``measure --bag`` does; ``sinks``: further outputs (context
    managers, entered before the time starts and closed inside it), ``on_update``: called with
    the live state after every block, as the display is."""
    est = make_estimator("interp", rig, mode="time-division", rate_hz=rate_hz)
    md = {"mode": "time-division", "slot_rate_hz": rate_hz}
    with contextlib.ExitStack() as stack:
        srec = stack.enter_context(open_sample_recorder(folder / f"rec_{tag}.{ext}", md))
        trec = stack.enter_context(open_twist_recorder(folder / f"tw_{tag}.{ext}", md))
        stack.enter_context(source)
        opened = [stack.enter_context(live_bag(folder / f"bag_{tag}", rig))] if bag else []
        opened += [stack.enter_context(sink) for sink in sinks]
        t0 = time.perf_counter()
        summary = run_measurement(
            source,
            est,
            Outputs(srec, trec, sinks=opened),
            rig_ids=list(rig.ids),
            kappa=condition_number(rig.matrix()),
            on_update=on_update,
            integrate_pose=False,  # display off: the pose is a live-view item
            clock=clock,
        )
        srec.flush()
        trec.flush()
        stack.close()  # the bag is written and renamed into place
        wall = time.perf_counter() - t0
    return summary.state.samples / wall, summary


def live_bag(path: Path, rig):
    """The sink of ``measure --bag`` (io.rosbag.LiveBag); needs the ros extra."""
    from ldvtool.io.rosbag_runs import BagTarget, LiveBag

    return LiveBag(BagTarget(path), rig, "calibration text", 0.5)


def bag_ratio(blocks, rig, folder: Path, reps: int) -> None:
    """3. the same with ``--bag``: runs with and without alternated, best of ``reps`` each."""
    try:
        import rosbags  # noqa: F401
    except ImportError:
        print('\n3. --bag: skipped (rosbags not installed: pip install "ldvtool[ros]")')
        return
    plain, bagged = [], []
    for rep in range(reps):
        src = MemorySource(blocks, FAST_SLOT_RATE_HZ, rig.ids)
        plain.append(run_pipeline(src, rig, FAST_SLOT_RATE_HZ, folder, "h5", f"p{rep}")[0])
        src = MemorySource(blocks, FAST_SLOT_RATE_HZ, rig.ids)
        r, _ = run_pipeline(src, rig, FAST_SLOT_RATE_HZ, folder, "h5", f"b{rep}", bag=True)
        bagged.append(r)
        size = sum(f.stat().st_size for f in (folder / f"bag_b{rep}").iterdir())
        shutil.rmtree(folder / f"bag_b{rep}")
    print(f"\n3. with a live ROS 2 bag (--bag, MCAP), alternated, best of {reps}")
    print(f"   without --bag:                                   {max(plain):12,.0f} samples/s")
    print(
        f"   with --bag:                                      {max(bagged):12,.0f} samples/s"
        f"   ({size / 1e6:,.0f} MB of bag)"
    )
    print(f"   ratio with / without:                            {max(bagged) / max(plain):12.2f}")


def fast_data(duration_s: float, block_s: float) -> tuple[Any, Any, Any, Any, list[BeamSamples]]:
    """The example rig, the random motion, the acquisition at :data:`FAST_SLOT_RATE_HZ`, its
    simulator, and ``duration_s`` of its samples in blocks of ``block_s``."""
    rig = load_calibration(example_rig_path()).rig
    motion = make_motion("random", seed=1, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(slot_rate_hz=FAST_SLOT_RATE_HZ, noise_mm_s=0.5, dropout_rate_hz=1.0)
    sim = Simulator(rig, motion, cfg, seed=2)
    n_blocks = round(duration_s / block_s)
    return (
        rig,
        motion,
        cfg,
        sim,
        [sim.generate(k * block_s, (k + 1) * block_s) for k in range(n_blocks)],
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes")
    args = parser.parse_args()
    duration_s = 5.0 if args.quick else 20.0
    block_s = 0.1
    rig, motion, cfg, sim, blocks = fast_data(duration_s, block_s)
    samples = BeamSamples.concatenate(blocks)
    n = len(samples)
    print(
        f"data: {n:,} samples, time-division, 6 beams, {FAST_SLOT_RATE_HZ:,.0f} slots/s, "
        f"blocks of {block_s:g} s ({len(blocks[0]):,} samples)"
    )

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rates = []
        for rep in range(3):
            r, summary = run_pipeline(
                MemorySource(blocks, FAST_SLOT_RATE_HZ, rig.ids),
                rig,
                FAST_SLOT_RATE_HZ,
                folder,
                "h5",
                f"m{rep}",
            )
            rates.append(r)
        measure_rate = max(rates)
        gap = default_max_gap_s(rig.n_beams, "time-division", FAST_SLOT_RATE_HZ)
        replay_times = []
        for _ in range(3):
            t0 = time.perf_counter()
            batch = solve_samples(samples, rig, gap)
            replay_times.append(time.perf_counter() - t0)
        replay_rate = n / min(replay_times)
        assert len(batch) == summary.state.estimates
        print("\n1. sustained throughput, display off (best of 3)")
        print(
            f"   measure pipeline, memory source, HDF5 recording: {measure_rate:12,.0f} samples/s"
            f"   target >= 200,000: {'PASS' if measure_rate >= 200_000 else 'FAIL'}"
            f"  ({measure_rate / 200_000:.2f} x target)"
        )
        print(f"   replay batch pipeline (in memory), same data:    {replay_rate:12,.0f} samples/s")
        print(
            "   ratio measure / replay:                          "
            f"{measure_rate / replay_rate:12.2f}"
        )
        print(
            f"   ratio measure / paper output rate (250 Hz):      "
            f"{measure_rate / PAPER_OUTPUT_HZ:12,.0f}"
        )

        n_live = n // 4
        live_src = SimSource(
            rig,
            motion,
            cfg,
            seed=2,
            block_s=block_s,
            fast=True,
            duration_s=n_live / FAST_SLOT_RATE_HZ,
        )
        r_live, _ = run_pipeline(live_src, rig, FAST_SLOT_RATE_HZ, folder, "h5", "live")
        t0 = time.perf_counter()
        for k in range(round(n_live / FAST_SLOT_RATE_HZ / block_s)):
            sim.generate(k * block_s, (k + 1) * block_s)
        sim_rate = n_live / (time.perf_counter() - t0)
        print(
            f"   same with the simulator generating live:         {r_live:12,.0f} samples/s"
            f"   (the simulator alone: {sim_rate:,.0f} samples/s)"
        )
        few = blocks[: max(1, len(blocks) // 8)]
        r_csv, _ = run_pipeline(
            MemorySource(few, FAST_SLOT_RATE_HZ, rig.ids),
            rig,
            FAST_SLOT_RATE_HZ,
            folder,
            "csv",
            "csv",
        )
        print(f"   same with CSV files (text formatting bound):     {r_csv:12,.0f} samples/s")
        bag_ratio(blocks, rig, folder, 3)

        print("\n2. processing delay per block at 1 kHz blocks (block in -> twists written)")
        for rate in (1500.0, FAST_SLOT_RATE_HZ):
            cfg_b = AcquisitionConfig(slot_rate_hz=rate, noise_mm_s=0.5, dropout_rate_hz=1.0)
            sim_b = Simulator(rig, motion, cfg_b, seed=3)
            nb = 2000 if args.quick else 5000
            small = [sim_b.generate(k * 1e-3, (k + 1) * 1e-3) for k in range(nb)]
            for label, clock in (
                ("wall", time.perf_counter),
                ("CPU of the loop", time.thread_time),
            ):
                for bag in (False, True) if rate == FAST_SLOT_RATE_HZ else (False,):
                    src = MemorySource(small, rate, rig.ids)
                    tag = f"d{int(rate)}{label[:3]}{'bag' if bag else ''}"
                    _, summ = run_pipeline(src, rig, rate, folder, "h5", tag, clock=clock, bag=bag)
                    d = summ.delays_ms
                    p99 = float(np.percentile(d, 99))
                    print(
                        f"   {rate:9,.0f} slots/s ({len(small[1]):3d} samples/block, {nb} "
                        f"blocks), {label:15s}{' --bag' if bag else '      '}: p50 "
                        f"{np.percentile(d, 50):.3f} ms  p99 {p99:.3f} ms  max {d.max():.2f} ms"
                        f"   target p99 < 5 ms: {'PASS' if p99 < 5 else 'FAIL'}"
                    )
        print(load_note())
    return 0


def load_note() -> str:
    """The closing line of the delay figures: the machine's load during the run."""
    load = os.getloadavg()
    return (
        f"\n(load average during the run: {load[0]:.1f} / {load[1]:.1f} on "
        f"{os.cpu_count()} cores; wall-clock delays include time the loop waited for a CPU)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
