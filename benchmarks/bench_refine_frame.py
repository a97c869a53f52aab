"""refine against a tracker: T_R_W, the offset and the lines fitted together, over seeds.

Per run (seed s): the example rig with each beam's 1-sigma stated (0.2 deg and 1 mm per axis);
true beams 0.2 deg and 1 mm off each, drawn from that covariance with their common rigid part
removed (no tracker can see it); 10 s of the ``random`` motion (every DOF); a simulated tracker
with :class:`ldvtool.core.trajectory.SimulatedTracker`'s defaults (240 Hz, 0.1 mm and 0.05 deg
per frame, its frame 40 deg about an oblique axis and 2 m away, its clock 12 ms behind),
differentiated as ``refine`` reads a pose file. Reported per run: the frame's error (deg, mm)
of a first alignment with the calibrated beams
(:func:`ldvtool.core.frame_align.align_frame`) and of the joint fit
(:func:`ldvtool.core.refine.refine_against_reference`), the joint fit's offset error (ms), its
frame errors in units of its own 1-sigma (rotation and translation, RMS over the three axes),
and the twist error against the truth on held-out data (in units of each DOF's noise 1-sigma,
the beams through the tracker's filter) after over before. Targets: within 0.1 deg and 3 mm,
and the held-out error at most half.

Usage: ``python benchmarks/bench_refine_frame.py [--quick] [--runs N] [--workers N]`` (default
8 runs, about 2 min on 2 cores; --quick: 3).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def one_run(seed: int) -> dict[str, float]:
    from ldvtool.core.calibration_error import perturbed_rig
    from ldvtool.core.frame_align import TrackerReference, align_frame
    from ldvtool.core.model import Beam
    from ldvtool.core.motion import make_motion
    from ldvtool.core.pipeline import solve_samples
    from ldvtool.core.refine import refine_against_reference
    from ldvtool.core.refine_frame import without_rigid_part
    from ldvtool.core.se3 import so3_log
    from ldvtool.core.simulate import AcquisitionConfig, simulate
    from ldvtool.core.trajectory import SimulatedTracker, reference_twists, simulated_trajectory
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    sa, ss = math.radians(0.2), 1.0
    stated = {"direction_sigma_deg": 0.2 * math.sqrt(2), "position_sigma_mm": math.sqrt(2)}
    base = load_rig(example_rig_path())
    rig = base.with_beams(
        [Beam(b.id, b.point_mm, b.direction, {**b.extra, "refined": stated}) for b in base.beams]
    )
    n, c = rig.n_beams, rig.origin_mm
    rng = np.random.default_rng([seed, 31])
    theta = np.column_stack([rng.normal(0, sa, (n, 2)), rng.normal(0, ss, (n, 2))]).ravel()
    weight = np.diag(np.tile([sa**-2, sa**-2, ss**-2, ss**-2], n))
    true_rig = perturbed_rig(rig, without_rigid_part(rig, theta, weight))
    motion = make_motion("random", seed=seed, origin_mm=c)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, 10.0, cfg, seed=seed, true_rig=true_rig).samples
    tracker = SimulatedTracker()
    T_true = tracker.T_R_W()
    poses = simulated_trajectory(motion, c, 10.0, tracker, np.random.default_rng([seed, 5]))
    tw = reference_twists(poses)
    ref = TrackerReference(tw.series(), tw.window_s, tw.polyorder)

    def frame_error(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return so3_log(T[:3, :3] @ T_true[:3, :3].T), T[:3, 3] - T_true[:3, 3]

    first = align_frame(solve_samples(s, rig, 0.01), ref, check_frame=False)
    fit = refine_against_reference(
        rig, s, ref, mode="time-division", rate_hz=1500.0, window_s=tw.window_s,
        polyorder=tw.polyorder,
    )  # fmt: skip
    fr = fit.offset.frame
    assert fr is not None
    r0, p0 = frame_error(first.T_R_W)
    r1, p1 = frame_error(fr.T_R_W)
    from test_refine_frame import held_out_error

    err = held_out_error(rig, s, tw.window_s, tw.polyorder, motion, 10.0)
    return {
        "first_deg": math.degrees(float(np.linalg.norm(r0))),
        "first_mm": float(np.linalg.norm(p0)),
        "fit_deg": math.degrees(float(np.linalg.norm(r1))),
        "fit_mm": float(np.linalg.norm(p1)),
        "z_rot": float(np.sqrt(np.mean((r1 / fr.rotation_sigma_rad) ** 2))),
        "z_pos": float(np.sqrt(np.mean((p1 / fr.translation_sigma_mm) ** 2))),
        "offset_ms": (fit.offset.offset_s - tracker.offset_s) * 1e3,
        "ratio": err(fit.result.rig) / err(rig),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 runs")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    runs = a.runs or (3 if a.quick else 8)
    print(f"refine against a simulated tracker, {runs} runs (seeds 0..{runs - 1})")
    print(
        f"{'seed':>4} {'first deg':>9} {'first mm':>8} {'fit deg':>8} {'fit mm':>7} "
        f"{'z rot':>6} {'z pos':>6} {'offset ms':>9} {'held-out after/before':>21}"
    )
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as pool:
        out = list(pool.map(one_run, range(runs)))
    for seed, o in enumerate(out):
        print(
            f"{seed:4d} {o['first_deg']:9.3f} {o['first_mm']:8.2f} {o['fit_deg']:8.4f} "
            f"{o['fit_mm']:7.3f} {o['z_rot']:6.2f} {o['z_pos']:6.2f} {o['offset_ms']:9.3f} "
            f"{o['ratio']:21.3f}"
        )
    worst = {k: max(o[k] for o in out) for k in ("fit_deg", "fit_mm", "ratio")}
    print(
        f"worst: {worst['fit_deg']:.4f} deg, {worst['fit_mm']:.3f} mm (targets 0.1 deg, 3 mm); "
        f"held-out error after/before {worst['ratio']:.3f} (target <= 0.5); RMS z rotation "
        f"{math.sqrt(np.mean([o['z_rot'] ** 2 for o in out])):.2f}, translation "
        f"{math.sqrt(np.mean([o['z_pos'] ** 2 for o in out])):.2f}"
    )
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
