"""Reference motion from rendered chessboard frames, time offset, and beam refinement.

For each of three seeds s (0, 1, 2): the example rig's beams are perturbed (``perturb_rig`` with
seed s: 0.2 deg about each axis in direction and 1 mm across the line in position, per beam:
the "true" beams) and a recording is simulated with them (1 mm/s beam noise, time-division at
1500 Hz slots), while the calibration keeps the stored beams. The calibration camera films a
chessboard moving with the same motion (``random`` with seed s at half the default amplitude:
sinusoids of 0.2-1.0 Hz, peaks of 30-40 deg/s and 60-330 mm/s) at --fps, rendered and tracked
with the detector and planar PnP of ``calibrate``; the camera's clock lags the LDV's by 5 ms.
Every seed is reported; none is left out.

- track: the reference twist (a cubic fit over --window s: for the default 0.3 s its
  response is flat to 1 % up to 1.6 Hz, above the motion's 1 Hz) against the truth, per DOF,
  next to the LDV's predicted 1-sigma per sample for the simulated beam noise. Target: below
  it (slow motion).
- time offset: the cross-correlation of the beam values both streams imply (as ``refine``;
  that of the angular velocities is shown too), then the joint fit of ``refine``; target:
  within one frame of the true 5 ms. The fit's 1-sigma is shown with the error in units of it.
- refine: the LDV beams smoothed with the reference's own filter at the reference's times
  (:func:`ldvtool.core.refine.smoothed_beam_values`, as ``ldvtool refine`` does), so that the
  two streams have the same bandwidth; then the lines and the offset fitted on two thirds of
  the data. The held-out twist RMS error, before and after, against the simulation's truth
  (the twist error itself: what the target uses) and against the reference (what ``refine``
  reports, which also holds the reference's own noise), with the floor set by the true beams.
  The motion is the same slow one: the calibration error it shows (0.5-6 deg/s and 0.5-11 mm/s
  per DOF on the three seeds) is well above the smoothed noise. Target: the truth error at
  least halved, as a whole (the RMS over the six DOFs of each DOF's error in units of its LDV
  1-sigma); the ratio per DOF is shown as well (a DOF whose calibration error is already near
  the noise floor cannot halve).

Rendering and tracking run in chunks of frames in a pool of --workers processes.

Usage: ``python benchmarks/bench_reference.py [--quick] [--fps F] [--size WxH] [--window S]
[--seeds N] [--workers N]``.
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from ldvtool.calibration.board import Board, board_pose, detect_corners
from ldvtool.calibration.render import View, default_camera, render_view
from ldvtool.core.conditions import analyse_rig
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.reference import (
    estimate_time_offset,
    poses_from_twist_truth,
    twist_from_poses,
)
from ldvtool.core.refine import _twists, holdout_mask, refine_beams, smoothed_beam_values
from ldvtool.core.se3 import so3_exp
from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
from ldvtool.core.timing import default_max_gap_s
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

BOARD = Board(9, 6, 30.0)
LAG_S = 0.005
NOISE_MM_S = 1.0
SLOT_RATE_HZ = 1500.0
POLYORDER = 3
NAMES = ("wx", "wy", "wz", "vx", "vy", "vz")


def _track_chunk(args: tuple[Any, ...]) -> Any:
    """Render and track a run of frames: (M, 4, 4) poses, NaN where the board is lost."""
    camera, poses, seeds = args
    out = np.full((len(poses), 4, 4), np.nan)
    for j, (G, seed) in enumerate(zip(poses, seeds, strict=True)):
        img, _ = render_view(camera, BOARD, View(G[:3, :3], G[:3, 3], (), seed=int(seed)))
        det = detect_corners(img, BOARD)
        if det is None:
            continue
        pose = board_pose(det.corners_px, BOARD, camera)
        out[j] = np.eye(4)
        out[j, :3, :3] = pose.R_cam_board
        out[j, :3, 3] = pose.t_cam_board_mm
    return out


def track_frames(camera: Any, poses: Any, seed: int, workers: int) -> Any:
    """Every frame's tracked pose (K, 4, 4), in chunks of about 100 frames."""
    n = len(poses)
    chunks = np.array_split(np.arange(n), max(2 * workers, n // 100))
    jobs = [(camera, poses[c], seed * 100_003 + c) for c in chunks if len(c)]
    with ProcessPoolExecutor(workers) as pool:
        return np.concatenate(list(pool.map(_track_chunk, jobs)))


def _deg(x: Any) -> Any:
    return np.concatenate([np.degrees(x[:3]), x[3:]])


def _fmt(x: Any) -> str:
    return " ".join(f"{v:7.3f}" for v in _deg(np.asarray(x)))


def run_seed(seed: int, args: argparse.Namespace, duration: float) -> dict[str, Any]:
    w, h = (int(x) for x in args.size.lower().split("x"))
    rig = load_rig(example_rig_path())
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=math.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=seed, origin_mm=c, scale=0.5)
    camera = default_camera((w, h))
    # the board tilted away from the planar-pose ambiguity, centred on c
    start = np.eye(4)
    start[:3, :3] = so3_exp(np.radians([20.0, 15.0, 0.0])) @ np.diag([1.0, -1.0, -1.0])
    half = np.array(
        [(BOARD.cols - 1) * BOARD.square_mm / 2, (BOARD.rows - 1) * BOARD.square_mm / 2, 0]
    )
    start[:3, 3] = c - start[:3, :3] @ half
    t_cam = np.arange(0.0, duration, 1.0 / args.fps)  # camera clock: true time - LAG_S
    t0 = time.perf_counter()
    poses = track_frames(
        camera, poses_from_twist_truth(motion.pose(t_cam + LAG_S), c, start), seed, args.workers
    )
    lost = int(np.sum(~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)))
    print(
        f"\n== seed {seed}: rendered and tracked {len(t_cam)} frames of {w}x{h} at "
        f"{args.fps:g} fps in {time.perf_counter() - t0:.1f} s; board lost in {lost}"
    )
    ref, ok = twist_from_poses(t_cam, poses, c, args.window, POLYORDER, max_gap_s=4 / args.fps)
    err = ref[ok] - motion.twist(t_cam[ok] + LAG_S)
    track_rms = np.sqrt(np.mean(err**2, axis=0))

    # the recording, made with the true beams, solved with the stored ones
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=SLOT_RATE_HZ, noise_mm_s=NOISE_MM_S)
    sim = simulate(rig, motion, duration, cfg, seed=11 + seed, true_rig=true_rig)
    s = sim.samples
    gap = default_max_gap_s(rig.n_beams, "time-division", SLOT_RATE_HZ)
    est = solve_samples(s, rig, gap)
    t_ldv, X_ldv = est.t_s, est.twist
    # the cross-correlations: of the angular velocities, and of the beam values (as refine)
    off_w = estimate_time_offset(t_ldv, X_ldv, t_cam[ok], ref[ok], max_offset_s=0.5)
    off = estimate_time_offset(t_ldv, X_ldv, t_cam[ok], ref[ok], max_offset_s=0.5, A=rig.matrix())
    # the reference on the LDV clock; the beams smoothed like it at its times
    t_ref = t_cam[ok] + off.offset_s
    inside = (t_ref > s.t_s[0]) & (t_ref < s.t_s[-1])
    cols = rig.rows_of(s.beam)
    vals, avail = smoothed_beam_values(
        t_ref[inside], s.t_s, cols, s.velocity_mm_s, s.valid, rig.n_beams, args.window,
        POLYORDER, gap,
    )  # fmt: skip
    full = avail.all(axis=1)
    tk, B = t_ref[inside][full], vals[full]
    res = refine_beams(rig, tk, B, ref[ok][inside][full], reference=(t_ref, ref[ok]))
    offset = off.offset_s - res.time_offset_s
    # the held-out rows (as refine_beams chose them) against the truth (the LDV clock is true)
    held = holdout_mask(tk)
    truth = motion.twist(tk[held])

    def truth_rms(r: Any) -> Any:
        return np.sqrt(np.mean((_twists(r, B[held]) - truth) ** 2, axis=0))

    return {
        "track_rms": track_rms,
        "offset_xcorr_w": off_w.offset_s,
        "offset_xcorr": off.offset_s,
        "offset": offset,
        "offset_sigma": res.time_offset_sigma_s,
        "ref_before": res.rms_before,
        "ref_after": res.rms_after,
        "truth_before": truth_rms(rig),
        "truth_after": truth_rms(res.rig),
        "truth_floor": truth_rms(true_rig),
        "n_holdout": int(held.sum()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 s per seed instead of 4 s")
    ap.add_argument("--fps", type=float, default=500.0)
    ap.add_argument("--size", default="1280x1024")
    ap.add_argument("--window", type=float, default=0.3, help="track's fitting window, s")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    duration = 3.0 if args.quick else 4.0
    rig = load_rig(example_rig_path())
    sig = analyse_rig(rig, noise_mm_s=NOISE_MM_S).sigma
    sig_v = np.array([sig[k] for k in NAMES])
    t_start = time.perf_counter()
    runs = []
    for seed in range(args.seeds):
        r = run_seed(seed, args, duration)
        runs.append(r)
        print(f"track RMS error (deg/s x3, mm/s x3)   {_fmt(r['track_rms'])}")
        print(f"  in units of the LDV 1-sigma          {_fmt_plain(r['track_rms'] / sig_v)}")
        print(
            f"time offset: correlation of w {r['offset_xcorr_w'] * 1e3:+.3f} ms, of the beams "
            f"{r['offset_xcorr'] * 1e3:+.3f} ms, after the fit "
            f"{r['offset'] * 1e3:+.3f} ms +/- {r['offset_sigma'] * 1e3:.3f} ms; true "
            f"{LAG_S * 1e3:+.3f} ms (error {(r['offset'] - LAG_S) / r['offset_sigma']:+.2f} sigma)"
        )
        print(f"refine, {r['n_holdout']} held-out samples (deg/s x3, mm/s x3):")
        print(f"  vs truth      before {_fmt(r['truth_before'])}")
        print(f"                after  {_fmt(r['truth_after'])}")
        print(f"                ratio  {_fmt_plain(r['truth_after'] / r['truth_before'])}")
        print(f"  true beams (floor)   {_fmt(r['truth_floor'])}")
        print(f"  vs reference  before {_fmt(r['ref_before'])}")
        print(f"                after  {_fmt(r['ref_after'])}")
        print(f"                ratio  {_fmt_plain(r['ref_after'] / r['ref_before'])}")
    frame = 1.0 / args.fps
    print(f"\nLDV 1-sigma per sample (1 mm/s per beam) {_fmt(sig_v)}")
    print(f"{args.seeds} seeds, {duration:g} s each, {time.perf_counter() - t_start:.0f} s in all")

    def total(x: Any) -> float:
        return float(np.sqrt(np.mean((x / sig_v) ** 2)))

    track_ok = all(bool(np.all(r["track_rms"] < sig_v)) for r in runs)
    offset_ok = all(abs(r["offset"] - LAG_S) < frame for r in runs)
    totals = [total(r["truth_after"]) / total(r["truth_before"]) for r in runs]
    refine_ok = all(x <= 0.5 for x in totals)
    per_dof = sum(int(np.sum(r["truth_after"] <= 0.5 * r["truth_before"])) for r in runs)
    print(
        "refine, truth error as a whole, after / before, per seed: "
        + ", ".join(f"{x:.3f}" for x in totals)
        + f"; DOFs at least halved: {per_dof} of {6 * len(runs)}"
    )
    worst = np.max([r["track_rms"] / sig_v for r in runs], axis=0)
    print("track, worst ratio to the LDV 1-sigma per DOF: " + _fmt_plain(worst))
    print(
        "offset errors (ms): "
        + ", ".join(f"{(r['offset'] - LAG_S) * 1e3:+.3f}" for r in runs)
        + f" (one frame: {frame * 1e3:.1f} ms)"
    )
    print()
    for label, good in (
        ("track below the LDV's sigma (every seed and DOF)", track_ok),
        ("offset within one frame (every seed)", offset_ok),
        ("refine halves the held-out twist error against the truth (every seed)", refine_ok),
    ):
        print(f"{label}: {'reached' if good else 'NOT REACHED'}")
    return 0 if (track_ok and offset_ok and refine_ok) else 1


def _fmt_plain(x: Any) -> str:
    return " ".join(f"{v:7.3f}" for v in np.asarray(x))


if __name__ == "__main__":
    raise SystemExit(main())
