"""Reference motion from rendered chessboard frames, time offset, and beam refinement.

The example rig's beams are perturbed (0.2 deg in direction and 1 mm in position per beam, the
"true" beams) and a recording is simulated with them, while the calibration keeps the stored
beams. The calibration camera films a chessboard moving with the same slow motion at --fps
(rendered, then tracked with the detector and planar PnP of ``calibrate``), and the camera's
clock lags the LDV's by 5 ms. The figures:

- track: the reference twist against the truth, per DOF, next to the LDV's predicted 1-sigma
  for the simulated beam noise (target: below it, for slow motions);
- time offset: found within one frame;
- refine: the held-out twist RMS error at least halved.

Usage: ``python benchmarks/bench_reference.py [--quick] [--fps F] [--size WxH]``.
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
from ldvtool.core.metrics import truth_at
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import InterpolationPipeline, beam_values_at, default_max_gap_s
from ldvtool.core.reference import estimate_time_offset, poses_from_twist_truth, twist_from_poses
from ldvtool.core.refine import refine_beams
from ldvtool.core.se3 import so3_exp
from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

BOARD = Board(9, 6, 30.0)
LAG_S = 0.005
NOISE_MM_S = 1.0


def _frame(args: tuple[Any, ...]) -> Any:
    camera, G, seed = args
    img, _ = render_view(camera, BOARD, View(G[:3, :3], G[:3, 3], (), seed=seed))
    det = detect_corners(img, BOARD)
    if det is None:
        return None
    pose = board_pose(det.corners_px, BOARD, camera)
    out = np.eye(4)
    out[:3, :3] = pose.R_cam_board
    out[:3, 3] = pose.t_cam_board_mm
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--fps", type=float, default=500.0)
    ap.add_argument("--size", default="1280x1024")
    ap.add_argument("--window", type=float, default=0.1, help="track's fitting window, s")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    duration = 3.0 if args.quick else 6.0
    rig = load_rig(example_rig_path())
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=7, angle_sigma_rad=math.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=3, origin_mm=c, scale=0.5)
    camera = default_camera((w, h))
    # frames: the board tilted away from the planar-pose ambiguity, centred on c
    start = np.eye(4)
    start[:3, :3] = so3_exp(np.radians([20.0, 15.0, 0.0])) @ np.diag([1.0, -1.0, -1.0])
    half = np.array(
        [(BOARD.cols - 1) * BOARD.square_mm / 2, (BOARD.rows - 1) * BOARD.square_mm / 2, 0]
    )
    start[:3, 3] = c - start[:3, :3] @ half
    t_cam = np.arange(0.0, duration, 1.0 / args.fps)  # camera clock
    poses_true = poses_from_twist_truth(motion.pose(t_cam + LAG_S), c, start)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(2) as pool:
        tracked = list(
            pool.map(_frame, [(camera, G, k) for k, G in enumerate(poses_true)], chunksize=16)
        )
    lost = sum(p is None for p in tracked)
    poses = np.array([np.full((4, 4), np.nan) if p is None else p for p in tracked])
    print(
        f"rendered and tracked {len(t_cam)} frames of {w}x{h} at {args.fps:g} fps in "
        f"{time.perf_counter() - t0:.1f} s; board lost in {lost}"
    )
    ref, ok = twist_from_poses(t_cam, poses, c, args.window, 2, max_gap_s=4 / args.fps)
    truth_ref = motion.twist(t_cam + LAG_S)
    err = ref[ok] - truth_ref[ok]
    rms = np.sqrt(np.mean(err**2, axis=0))
    sig = analyse_rig(rig, noise_mm_s=NOISE_MM_S).sigma
    sig_v = np.array([sig[k] for k in ("wx", "wy", "wz", "vx", "vy", "vz")])
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    print(f"\ntrack (window {args.window * 1e3:g} ms), slow random motion, against the truth:")
    print("  DOF   RMS error   LDV 1-sigma (1 mm/s per beam)   ratio")
    for k, n in enumerate(names):
        f = math.degrees if k < 3 else float
        unit = "deg/s" if k < 3 else "mm/s"
        print(f"  {n}   {f(rms[k]):9.3f}   {f(sig_v[k]):9.3f} {unit:5}   {rms[k] / sig_v[k]:6.2f}")
    track_ok = bool(np.all(rms < sig_v))

    # the recording, made with the true beams, solved with the stored ones
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=NOISE_MM_S)
    sim = simulate(rig, motion, duration, cfg, seed=11, true_rig=true_rig)
    s = sim.samples
    gap = default_max_gap_s(rig.n_beams, "time-division", 1500.0)
    pipe = InterpolationPipeline(rig, gap)
    parts = [pipe.push(s), pipe.finish()]
    t_ldv = np.concatenate([p.t_s for p in parts])
    X_ldv = np.concatenate([p.twist for p in parts])
    good = ok & np.all(np.isfinite(ref), axis=1)
    off = estimate_time_offset(t_ldv, X_ldv, t_cam[good], ref[good], max_offset_s=0.5)
    # refine, with the reference on the LDV clock; the fit also refines the offset
    t_ref = t_cam[good] + off.offset_s
    inside = (t_ref > s.t_s[0]) & (t_ref < s.t_s[-1])
    cols = np.array([rig.index_of(int(b)) for b in s.beam])
    vals, avail = beam_values_at(t_ref[inside], s.t_s, cols, s.velocity_mm_s, s.valid, 6, gap)
    full = avail.all(axis=1)
    res = refine_beams(
        rig,
        t_ref[inside][full],
        vals[full],
        ref[good][inside][full],
        reference=(t_ref, ref[good]),
    )
    offset = off.offset_s - res.time_offset_s
    frame = 1.0 / args.fps
    print(
        f"\ntime offset: correlation {off.offset_s * 1e3:+.3f} ms, after the fit "
        f"{offset * 1e3:+.3f} ms; true {LAG_S * 1e3:+.3f} ms (one frame: {frame * 1e3:.1f} ms)"
    )
    offset_ok = abs(offset - LAG_S) < frame
    ratio = res.rms_after / res.rms_before
    print("\nrefine: held-out RMS against the reference, before -> after (deg/s, mm/s)")
    for k, n in enumerate(names):
        f = math.degrees if k < 3 else float
        before, after = f(res.rms_before[k]), f(res.rms_after[k])
        print(f"  {n}   {before:8.3f} -> {after:8.3f}   ratio {ratio[k]:.2f}")
    truth_err_before = X_ldv - truth_at(sim.truth, t_ldv)
    print(
        "  (against the truth, all rows: before "
        + ", ".join(f"{x:.3f}" for x in np.sqrt(np.nanmean(truth_err_before**2, axis=0)))
        + ")"
    )
    refine_ok = bool(np.all(ratio <= 0.5))
    print()
    for label, good_ in (
        ("track below the LDV's sigma", track_ok),
        ("offset within one frame", offset_ok),
        ("refine halves the held-out error", refine_ok),
    ):
        print(f"{label}: {'reached' if good_ else 'NOT REACHED'}")
    return 0 if (track_ok and offset_ok and refine_ok) else 1


if __name__ == "__main__":
    raise SystemExit(main())
