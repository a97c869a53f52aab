"""Honesty of calibrate's beam covariance: repeated rendered calibrations of the same rig.

For each of two rigs (the example rig and a wide one of two scanners), ``--datasets N``
datasets are rendered with different seeds (image noise, speckle, board poses; the spots land
anywhere on the printed squares) and calibrated with the camera's intrinsics given. Each
beam's error against the truth is expressed in the four line parameters of
:mod:`ldvtool.core.calibration_error` (two direction angles, two shifts perpendicular to the
line at z = 1500 mm) and divided by the 1-sigma that calibrate's stored 6 x 6 covariance gives
each of them (:func:`~ldvtool.core.calibration_error.line_covariance_from_stored`).

Figure (target): the RMS of these normalised errors, per parameter over all beams and datasets
of a rig, between 0.8 and 1.25; also printed: the mean of the squared Mahalanobis distance over
4 (1 for an honest covariance), and the spot centres' errors over their reported sigma.
Run: ``.venv/bin/python benchmarks/bench_calibration_covariance.py [--datasets 20]
[--poses 6] [--workers N]`` (``--quick``: 3 datasets).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from ldvtool.calibration.board import Board
from ldvtool.calibration.geometry import line_covariance
from ldvtool.calibration.pipeline import calibrate_dataset
from ldvtool.calibration.render import DatasetSpec, default_camera, write_dataset
from ldvtool.core.calibration_error import line_covariance_from_stored
from ldvtool.core.model import Beam, Rig
from ldvtool.core.se3 import perpendicular_basis
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

Z_REF_MM = 1500.0
LOW, HIGH = 0.8, 1.25
PARAMS = ("angle 1", "angle 2", "shift 1", "shift 2")


def wide_rig() -> Rig:
    """Six beams from two scanners 400 mm apart, crossing a ring of spots at 1500 mm."""
    src = np.array([[-200.0, 30.0, -100.0]] * 3 + [[200.0, -30.0, -80.0]] * 3)
    phi = np.radians([0.0, 120.0, 240.0, 60.0, 180.0, 300.0])
    spots = np.column_stack([90 * np.cos(phi), 70 * np.sin(phi), np.full(6, 1500.0)])
    return Rig(
        tuple(Beam(k + 1, s, p - s) for k, (s, p) in enumerate(zip(src, spots, strict=True)))
    )


def normalised_errors(beam: Beam, cov6: np.ndarray, truth: Beam) -> tuple[np.ndarray, float]:
    """(4,) errors of ``beam`` against ``truth`` over their 1-sigma, and the squared
    Mahalanobis distance, in the four line parameters at z = Z_REF_MM."""
    at = Beam(beam.id, _point_at_z(beam, Z_REF_MM), beam.direction)
    C = line_covariance_from_stored(at, cov6)
    e1, e2 = perpendicular_basis(at.direction)
    dd = truth.direction - at.direction
    dp = _point_at_z(truth, Z_REF_MM) - at.point_mm
    err = np.array([dd @ e1, dd @ e2, dp @ e1, dp @ e2])
    return err / np.sqrt(np.diag(C)), float(err @ np.linalg.solve(C, err))


def _point_at_z(beam: Beam, z_mm: float) -> np.ndarray:
    d = beam.direction
    return np.asarray(beam.point_mm + (z_mm - beam.point_mm[2]) / d[2] * d)


def run_rig(
    rig: Rig, tag: str, args: argparse.Namespace, tmp: Path, seed0: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normalised errors (K, 4), squared Mahalanobis distances (K,) and spot errors over their
    sigma (M,) of ``args.datasets`` calibrations of ``rig``, and the normalised errors (K, 4)
    with the covariance from the spots' scatter alone (isotropic, as calibrate had it before:
    the baseline)."""
    import yaml

    camera = default_camera((args.width, args.width * 4 // 5))
    board = Board(9, 6, 30.0)
    z, m2, spot_z, z_scatter = [], [], [], []
    for k in range(args.datasets):
        folder = tmp / f"{tag}-{k}"
        spec = DatasetSpec(
            rig,
            camera,
            board,
            poses_per_beam=args.poses,
            intrinsic_views=0,
            camera_file=True,
            seed=seed0 + k,
        )
        write_dataset(folder, spec, workers=args.workers)
        run = calibrate_dataset(folder, board, workers=args.workers)
        run.raise_for_errors()
        truth = yaml.safe_load((folder / "truth" / "images.yaml").read_text())["images"]
        pixel = {i["file"]: np.array(i["spot_pixel"]) for i in truth if "spot_pixel" in i}
        for r in run.beam_images:
            if r.spot_px is not None and r.spot is not None:
                e = np.linalg.norm(r.spot_px - pixel[r.name]) / math.sqrt(2.0)
                spot_z.append(e / float(r.spot["sigma_px"]))
        for bid, bc in run.beams.items():
            fit = bc.fit
            zk, mk = normalised_errors(
                Beam(bid, fit.point_mm, fit.direction), fit.covariance, rig.beams[rig.index_of(bid)]
            )
            z.append(zk)
            m2.append(mk)
            used = bc.points_mm[fit.inliers]
            zs, _ = normalised_errors(
                Beam(bid, fit.point_mm, fit.direction),
                line_covariance(used, fit.point_mm, fit.direction),
                rig.beams[rig.index_of(bid)],
            )
            z_scatter.append(zs)
        for p in folder.rglob("*.png"):
            p.unlink()
    return np.array(z), np.array(m2), np.array(spot_z), np.array(z_scatter)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=int, default=20, help="rendered datasets per rig")
    ap.add_argument("--poses", type=int, default=6, help="board poses per beam")
    ap.add_argument("--width", type=int, default=640, help="image width, px (height 4/5 of it)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="3 datasets per rig")
    args = ap.parse_args()
    if args.quick:
        args.datasets = min(args.datasets, 3)
    rigs = {"example rig": load_rig(example_rig_path()), "wide rig": wide_rig()}
    t0 = time.perf_counter()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for n, (name, rig) in enumerate(rigs.items()):
            z, m2, spot_z, z_scatter = run_rig(rig, f"r{n}", args, Path(tmp), 5000 + 1000 * n)
            rms = np.sqrt(np.mean(z**2, axis=0))
            rms_scatter = np.sqrt(np.mean(z_scatter**2, axis=0))
            print(
                f"{name}: {args.datasets} datasets x {len(z) // args.datasets} beams, "
                f"{args.poses} poses per beam, {args.width} px wide"
            )
            for p, r, r0 in zip(PARAMS, rms, rms_scatter, strict=True):
                inside = LOW <= r <= HIGH
                ok &= inside
                print(
                    f"  RMS of error/sigma, {p:7s}: {r:.2f} ({'within' if inside else 'OUTSIDE'} "
                    f"{LOW}-{HIGH}); with the scatter-only covariance {r0:.2f}"
                )
            print(f"  mean squared Mahalanobis distance / 4: {np.mean(m2) / 4:.2f}")
            print(
                f"  spot centres: RMS of error/sigma per axis {np.sqrt(np.mean(spot_z**2)):.2f} "
                f"over {len(spot_z)} spots"
            )
    print(f"all parameters within {LOW}-{HIGH}: {ok}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
