"""Beam calibration: accuracy on synthetic 1280x1024 datasets, robustness, and speed.

Figures measured, with their targets:

- 8 board poses per beam over a 500 mm depth range, realistic noise (speckle, saturation, blur,
  shot and read noise): beam direction error < 0.05 deg and line position error at
  z = 1500 mm < 0.5 mm, for the robust and the paper's fit, (A) with the camera's intrinsics
  given and (B) with them calibrated from the dataset's 12 chessboard views, raw and after
  removing the common rotation of the frame that a principal-point error causes;
- the same with two deliberately wrong spot detections per beam (moved 8-20 px on the image);
- spots across edges as good as spots inside squares (``--places-only``: just this): datasets
  (camera known) whose spots all land on edges and corners of the print, and the same rig with
  spots inside squares as the baseline, two wrong spots per beam, over ``--place-seeds`` seeds:
  worst beam within 0.05 deg and 0.3 mm at z = 1500 mm for both;
- 100 images of 1280x1024 calibrated in < 15 s with a process pool (``--speed-only``: just this).

Prints measured figures and their ratio to the target (< 1 meets it). Run:
``.venv/bin/python benchmarks/bench_calibrate.py [--seed N] [--workers N] [--place-seeds 5]
[--accuracy-only]``.
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ldvtool.calibration.board import Board
from ldvtool.calibration.camera import pixel_rays
from ldvtool.calibration.geometry import angle_between_deg, intersect_rays_with_board
from ldvtool.calibration.pipeline import calibrate_dataset
from ldvtool.calibration.render import DatasetSpec, default_camera, write_dataset
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

DIR_TARGET_DEG = 0.05
POS_TARGET_MM = 0.5
SPEED_TARGET_S = 15.0
PLACE_POS_TARGET_MM = 0.3
Z_EVAL_MM = 1500.0


def _errors(run, truth, align: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name in ("robust", "paper"):
        ang, pos = [], []
        fits = {bid: (bc.robust if name == "robust" else bc.paper) for bid, bc in run.beams.items()}
        R = np.eye(3)
        if align:  # Kabsch, rotation only: points of every line at z = 1250 and 1750 mm
            A = np.array([f.point_at_z(z) for f in fits.values() for z in (1250.0, 1750.0)])
            B = np.array(
                [
                    truth.beams[truth.index_of(b)].point_at_z(z)
                    for b in fits
                    for z in (1250.0, 1750.0)
                ]
            )
            U, _, Vt = np.linalg.svd(A.T @ B)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
            R = (U @ D @ Vt).T
        for bid, f in fits.items():
            t = truth.beams[truth.index_of(bid)]
            d = R @ f.direction
            ang.append(angle_between_deg(d, t.direction))
            p = R @ f.point_at_z(Z_EVAL_MM)
            p_line = p + (Z_EVAL_MM - p[2]) / d[2] * d
            pos.append(float(np.linalg.norm(p_line - t.point_at_z(Z_EVAL_MM))))
        out[name] = (np.array(ang), np.array(pos))
    return out


def _report(title: str, errs) -> None:
    print(f"  {title}")
    for name, (ang, pos) in errs.items():
        print(
            f"    {name:6s} direction error mean {ang.mean():.4f} max {ang.max():.4f} deg "
            f"(max/target {ang.max() / DIR_TARGET_DEG:.2f});  position at z={Z_EVAL_MM:.0f} mm "
            f"mean {pos.mean():.3f} max {pos.max():.3f} mm "
            f"(max/target {pos.max() / POS_TARGET_MM:.2f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--speed-only", action="store_true", help="only the speed figure")
    ap.add_argument("--places-only", action="store_true", help="only the spot-places figure")
    ap.add_argument(
        "--accuracy-only", action="store_true", help="only the accuracy figures of --seed"
    )
    ap.add_argument("--place-seeds", type=int, default=5, help="seeds of the spot-places figure")
    ap.add_argument("--quick", action="store_true", help="two seeds for the spot-places figure")
    args = ap.parse_args()
    if args.quick:
        args.place_seeds = min(args.place_seeds, 2)
    rig = load_rig(example_rig_path())
    cam = default_camera((1280, 1024))
    board = Board(9, 6, 30.0)
    with tempfile.TemporaryDirectory() as tmp:
        if args.places_only:
            _places(Path(tmp), args, rig, cam, board)
            return
        if not args.speed_only:
            _accuracy(Path(tmp), args, rig, cam, board)
            if args.accuracy_only:
                return
            _places(Path(tmp), args, rig, cam, board)
        _speed(Path(tmp), args, rig, cam, board)


def _wrong_spots(rig, camera, seed: int):
    """A ``spot_override`` that moves two spots per beam by 8-20 px on the image, and the names
    of the images it moved, per beam."""
    rng = np.random.default_rng(seed)
    chosen = {b.id: set(rng.choice(8, 2, replace=False).tolist()) for b in rig.beams}
    corrupted: dict[int, list[str]] = {b.id: [] for b in rig.beams}

    def corrupt(r) -> None:
        index = int(Path(r.path).stem.split("_")[1])
        if r.point_mm is None or r.pose is None or index not in chosen[r.beam]:
            return
        phi = rng.uniform(0, 2 * np.pi)
        px = r.spot_px + rng.uniform(8, 20) * np.array([np.cos(phi), np.sin(phi)])
        ray = pixel_rays(px.reshape(1, 2), camera)[0]
        r.point_mm = intersect_rays_with_board(ray, r.pose.R_cam_board, r.pose.t_cam_board_mm)
        corrupted[r.beam].append(r.name)

    return corrupt, corrupted


def _spot_errors(run, folder: Path) -> np.ndarray:
    import yaml

    truth = yaml.safe_load((folder / "truth" / "images.yaml").read_text())["images"]
    pixel = {i["file"]: np.array(i["spot_pixel"]) for i in truth if "spot_pixel" in i}
    found = [r for r in run.beam_images if r.spot_px is not None]
    return np.array([np.linalg.norm(r.spot_px - pixel[r.name]) for r in found])


def _places(tmp: Path, args: argparse.Namespace, rig, cam, board) -> None:
    """Spots on edges and corners against spots inside squares, two wrong spots per beam."""
    worst: dict[str, list[tuple[float, float]]] = {"squares": [], "edges": []}
    spots: dict[str, list[np.ndarray]] = {"squares": [], "edges": []}
    t0 = time.perf_counter()
    for seed in range(1, args.place_seeds + 1):
        for places in ("squares", "edges"):
            ds = tmp / f"places-{places}-{seed}"
            spec = DatasetSpec(
                rig,
                cam,
                board,
                poses_per_beam=8,
                intrinsic_views=0,
                camera_file=True,
                seed=seed,
                spot_places=places,
            )
            write_dataset(ds, spec, workers=args.workers)
            corrupt, _ = _wrong_spots(rig, cam, seed + 100)
            run = calibrate_dataset(ds, board, workers=args.workers, spot_override=corrupt)
            run.raise_for_errors()
            ang, pos = _errors(run, rig)["robust"]
            worst[places].append((float(ang.max()), float(pos.max())))
            spots[places].append(_spot_errors(run, ds))
            shutil.rmtree(ds)
    print(
        f"spots inside squares against spots on edges and corners, two wrong spots per beam, "
        f"{args.place_seeds} seeds ({time.perf_counter() - t0:.0f} s):"
    )
    for places, rows in worst.items():
        ang = np.array([a for a, _ in rows])
        pos = np.array([p for _, p in rows])
        e = np.concatenate(spots[places])
        print(
            f"  {places:7s}: spot centres RMS {math.sqrt(np.mean(e**2) / 2):.3f} px per axis, "
            f"max {e.max():.3f} px; worst beam per seed "
            + ", ".join(f"{a:.3f} deg/{p:.3f} mm" for a, p in rows)
            + f"; worst {ang.max():.4f} deg (/target {ang.max() / DIR_TARGET_DEG:.2f}), "
            f"{pos.max():.3f} mm (/target {pos.max() / PLACE_POS_TARGET_MM:.2f})"
        )
    edge = np.array(worst["edges"]).max(axis=0)
    inner = np.array(worst["squares"]).max(axis=0)
    print(
        f"  edges / squares, worst beam: direction {edge[0] / inner[0]:.2f}, "
        f"position {edge[1] / inner[1]:.2f}"
    )


def _accuracy(tmp: Path, args: argparse.Namespace, rig, cam, board) -> None:
    ds = Path(tmp) / "accuracy"
    t0 = time.perf_counter()
    spec = DatasetSpec(
        rig,
        cam,
        board,
        poses_per_beam=8,
        depth_mm=1500,
        depth_range_mm=500,
        intrinsic_views=12,
        camera_file=True,
        seed=args.seed,
    )
    write_dataset(ds, spec, workers=args.workers)
    print(
        "rendered 60 images of 1280x1024 (12 camera views, 6 beams x 8) in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    cam_true = Path(tmp) / "camera_true.yaml"
    (ds / "camera.yaml").rename(cam_true)
    run = calibrate_dataset(ds, board, intrinsics_file=cam_true, workers=args.workers)
    run.raise_for_errors()
    spot_err = []
    import yaml

    truth_imgs = {
        i["file"]: i for i in yaml.safe_load((ds / "truth" / "images.yaml").read_text())["images"]
    }
    for r in run.beam_images:
        if r.spot_px is not None:
            spot_err.append(np.linalg.norm(r.spot_px - truth_imgs[r.name]["spot_pixel"]))
    spot_err_a = np.array(spot_err)
    print(
        f"spot centres: {len(spot_err_a)} of 48 found; error RMS "
        f"{math.sqrt(np.mean(spot_err_a**2)):.3f} px, "
        f"max {spot_err_a.max():.3f} px; images skipped: {len(run.problems())}"
    )
    _report("A. true intrinsics (camera.yaml), 8 poses per beam over 500 mm:", _errors(run, rig))

    runb = calibrate_dataset(ds, board, workers=args.workers)  # intrinsics/ views
    runb.raise_for_errors()
    K, Kt = runb.camera.matrix, cam.matrix
    print(
        f"B. intrinsics calibrated from 12 views: RMS {runb.camera.rms_px:.3f} px, fx error "
        f"{K[0, 0] - Kt[0, 0]:+.2f} px, cx {K[0, 2] - Kt[0, 2]:+.2f} px, "
        f"cy {K[1, 2] - Kt[1, 2]:+.2f} px"
    )
    _report("B. raw (a principal-point error rotates the whole frame):", _errors(runb, rig))
    _report(
        "B. after the best rotation of the frame about the camera centre:",
        _errors(runb, rig, align=True),
    )

    corrupt, corrupted = _wrong_spots(rig, run.camera, args.seed + 100)
    run2 = calibrate_dataset(
        ds, board, intrinsics_file=cam_true, workers=args.workers, spot_override=corrupt
    )
    run2.raise_for_errors()
    caught = sum(
        set(corrupted[b]) == {n for n, k in zip(bc.images, bc.robust.inliers, strict=True) if not k}
        for b, bc in run2.beams.items()
    )
    print(
        f"two wrong spots per beam (moved 8-20 px): robust fit rejected exactly them in "
        f"{caught}/6 beams"
    )
    _report("A. with two wrong spots per beam (true intrinsics):", _errors(run2, rig))


def _speed(tmp: Path, args: argparse.Namespace, rig, cam, board) -> None:
    ds2 = Path(tmp) / "speed"
    write_dataset(
        ds2,
        DatasetSpec(
            rig,
            cam,
            board,
            poses_per_beam=17,
            intrinsic_views=0,
            camera_file=True,
            seed=args.seed + 1,
        ),
        workers=args.workers,
    )
    n = sum(1 for _ in ds2.glob("beam_*/*.png"))
    t0 = time.perf_counter()
    run3 = calibrate_dataset(ds2, board, workers=args.workers)
    dt = time.perf_counter() - t0
    run3.raise_for_errors()
    print(
        f"speed: {n} images of 1280x1024 calibrated in {dt:.1f} s with "
        f"{args.workers or 'all'} workers ({dt / n * 1000:.0f} ms per image; "
        f"time/target {dt / SPEED_TARGET_S * 100 / n:.2f} scaled to 100 images)"
    )


if __name__ == "__main__":
    main()
