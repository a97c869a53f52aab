"""A tracker's frame and clock found by ``replay --reference``: accuracy and honest sigmas.

For each seed s: the example rig with its true beams records a lively motion (the ``random``
motion at twice its amplitude, seed s: every DOF excited, 0.2-1.0 Hz sinusoids, peaks of about
100-300 deg/s and 300-900 mm/s, as a board moved briskly by hand) for --duration s, time-division
at 1500 Hz slots with 1 mm/s of beam noise. A tracker (:class:`ldvtool.core.trajectory.
SimulatedTracker`, the poses ``ldvtool simulate`` writes) films a marker on the board at 240 Hz
with 0.1 mm and 0.05 deg of noise per frame; its world frame W is turned 40 deg about an oblique
axis (1, -2, 0.5) and its origin 2 m from the rig's (the calibration camera) in a direction
drawn with the seed; its clock is 12 ms behind the LDV's. Its poses are differentiated into
spatial twists in W (:func:`ldvtool.core.trajectory.reference_twists`: a cubic over 0.2 s) and
handed to :func:`ldvtool.core.replay.replay_recording` (what
``replay --reference`` runs), which finds ``T_R_W`` and the offset
(:func:`ldvtool.core.frame_align.align_frame`).

Reported per seed: the rotation error (deg), the translation error (mm) and the offset error
(ms), each with its reported 1-sigma; then over all seeds the largest errors against the targets
(0.05 deg, 1 mm, 0.5 ms), the largest error in units of its sigma (target below 3), and the RMS
of the normalised errors per parameter (rotation about R's x, y, z; translation x, y, z;
offset), which is 1 for honest sigmas.

Usage: ``python benchmarks/bench_reference_frame.py [--quick] [--seeds N] [--duration S]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from ldvtool.core.estimators import EstimatorSpec
from ldvtool.core.frame_align import TrackerReference
from ldvtool.core.motion import make_motion
from ldvtool.core.replay import replay_recording
from ldvtool.core.samples import BeamSamples
from ldvtool.core.se3 import so3_log
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.trajectory import SimulatedTracker, reference_twists, simulated_trajectory
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path


class _Reader:
    """The simulated recording, in chunks, as replay reads a file."""

    def __init__(self, samples: BeamSamples) -> None:
        self.samples = samples
        self.metadata = {"mode": "time-division", "slot_rate_hz": 1500.0}

    def chunks(self):  # type: ignore[no-untyped-def]
        for lo in range(0, len(self.samples), 1 << 16):
            yield self.samples.slice(lo, lo + (1 << 16))


def run_seed(seed: int, duration_s: float) -> dict[str, float | np.ndarray]:
    rig = load_rig(example_rig_path())
    c = rig.origin_mm
    rng = np.random.default_rng([seed, 31])
    # the simulated tracker's defaults (240 Hz, 0.1 mm and 0.05 deg per frame, W turned 40 deg
    # about an oblique axis, its clock 12 ms behind), W's origin 2 m from R's in a direction
    # drawn with the seed
    tracker = SimulatedTracker(direction=tuple(rng.normal(size=3)))
    T = tracker.T_R_W()
    motion = make_motion("random", seed=seed, origin_mm=c, scale=2.0)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    sim = simulate(rig, motion, duration_s, cfg, seed=seed)
    poses = simulated_trajectory(motion, c, duration_s, tracker, rng)
    rt = reference_twists(poses)
    ref = TrackerReference(rt.series(), rt.window_s, rt.polyorder)
    spec = EstimatorSpec("interp", None, 0.5, "ca", math.inf, False)
    t0 = time.perf_counter()
    res = replay_recording(_Reader(sim.samples), rig, spec, reference=ref)
    elapsed = time.perf_counter() - t0
    assert res.offset is not None and res.offset.frame is not None
    fa = res.offset.frame
    rot = so3_log(fa.rotation_matrix @ T[:3, :3].T)
    trans = fa.translation_mm - T[:3, 3]
    off = fa.offset_s - tracker.offset_s
    z = np.r_[rot / fa.rotation_sigma_rad, trans / fa.translation_sigma_mm, off / fa.offset_sigma_s]
    truth = motion.twist(np.arange(0.0, duration_s, 1e-3))
    return {
        "rot_deg": math.degrees(float(np.linalg.norm(rot))),
        "rot_sigma_deg": math.degrees(float(np.linalg.norm(fa.rotation_sigma_rad))),
        "trans_mm": float(np.linalg.norm(trans)),
        "trans_sigma_mm": float(np.linalg.norm(fa.translation_sigma_mm)),
        "off_ms": off * 1e3,
        "off_sigma_ms": fa.offset_sigma_s * 1e3,
        "z": z,
        "peak_w_deg_s": math.degrees(float(np.max(np.linalg.norm(truth[:, :3], axis=1)))),
        "peak_v_mm_s": float(np.max(np.linalg.norm(truth[:, 3:], axis=1))),
        "replay_s": elapsed,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 seeds of 10 s")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args()
    seeds = 5 if args.quick else args.seeds
    trk = SimulatedTracker()
    print(
        f"T_R_W and clock offset by replay --reference: {seeds} seeds, {args.duration:g} s, "
        f"tracker {trk.rate_hz:g} Hz, {trk.noise_mm:g} mm / {trk.noise_deg:g} deg per frame, "
        f"W at {trk.angle_deg:g} deg about {trk.axis} and {trk.distance_mm / 1e3:g} m, clock "
        f"{trk.offset_s * 1e3:g} ms behind"
    )
    print(
        "seed  peak w deg/s  peak v mm/s   rot err deg (sigma)   trans err mm (sigma)   "
        "offset err ms (sigma)   max |z|  replay s"
    )
    rows = []
    for s in range(seeds):
        r = run_seed(s, args.duration)
        rows.append(r)
        z = np.asarray(r["z"])
        print(
            f"{s:4d}  {r['peak_w_deg_s']:12.0f}  {r['peak_v_mm_s']:11.0f}   "
            f"{r['rot_deg']:.4f} ({r['rot_sigma_deg']:.4f})       "
            f"{r['trans_mm']:.3f} ({r['trans_sigma_mm']:.3f})         "
            f"{r['off_ms']:+.4f} ({r['off_sigma_ms']:.4f})      "
            f"{np.max(np.abs(z)):5.2f}  {r['replay_s']:6.2f}",
            flush=True,
        )
    Z = np.array([r["z"] for r in rows])
    worst = {k: max(abs(float(r[k])) for r in rows) for k in ("rot_deg", "trans_mm", "off_ms")}
    print(
        f"largest errors: rotation {worst['rot_deg']:.4f} deg (target 0.05), translation "
        f"{worst['trans_mm']:.3f} mm (target 1), offset {worst['off_ms']:.4f} ms (target 0.5)"
    )
    print(f"largest |error| / sigma: {np.max(np.abs(Z)):.2f} (target below 3)")
    rms = np.sqrt(np.mean(Z**2, axis=0))
    names = ("rot x", "rot y", "rot z", "p x", "p y", "p z", "offset")
    print(
        "RMS of error / sigma (1 for honest sigmas): "
        + ", ".join(f"{n} {v:.2f}" for n, v in zip(names, rms, strict=True))
        + f"; all {math.sqrt(float(np.mean(Z**2))):.2f}"
    )


if __name__ == "__main__":
    main()
