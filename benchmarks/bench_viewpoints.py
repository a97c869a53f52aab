"""Equivalent viewpoints of calibrated rigs: rendered datasets, calibrated, then grouped.

For each rig (the bundled paper-like rig; the crossing design, where every target point is hit
by two beams of two scanners; the same design with four scanners) and each seed, a calibration
dataset is rendered (640x512 camera with distortion, its intrinsics given, ``--poses`` board
poses per beam over 1250-1750 mm), calibrated with the robust fit, and the beams are grouped by
:func:`ldvtool.core.viewpoints.find_meetings`:

- with the stored covariances (what ``inspect`` does): right when the viewpoints are exactly the
  scanners, no beam is ambiguous and every crossing found is one of the design's;
- with the same lines and the fixed 2 mm tolerance (the covariances removed), for comparison.

Target: the covariance rule right on every dataset but a fraction near its design rate (a true
meeting is rejected 0.27 % of the time, so about 1 % of three-scanner rigs split one).

Run: ``.venv/bin/python benchmarks/bench_viewpoints.py [--seeds N] [--poses 3 8] [--workers N]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from ldvtool.calibration.board import Board
from ldvtool.calibration.pipeline import calibrate_dataset
from ldvtool.calibration.render import DatasetSpec, default_camera, write_dataset
from ldvtool.core.model import Beam, Rig
from ldvtool.core.viewpoints import (
    DEFAULT_PARALLEL_TOL_DEG,
    DEFAULT_VIEWPOINT_TOL_MM,
    Meetings,
    find_meetings,
)
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

#: the paper-like rig's three scanners (equivalent viewpoints of calib_data/paper_rig.yaml), mm
SCANNERS = np.array([[120.0, 60.0, 0.0], [-532.4, 25.7, -206.0], [55.0, -557.7, -195.1]])
FOURTH = np.array([[-480.0, -520.0, -150.0]])


def meet(rig: Rig) -> Meetings:
    """:func:`find_meetings` with the tolerances ``inspect`` uses by default."""
    return find_meetings(
        rig, tol_mm=DEFAULT_VIEWPOINT_TOL_MM, parallel_tol_deg=DEFAULT_PARALLEL_TOL_DEG
    )


def _lines(sources: np.ndarray, spots: np.ndarray) -> Rig:
    rig = Rig.from_arrays(sources, spots - sources)
    return rig.with_beams([b.canonical() for b in rig.beams])


def crossing_design(n_scanners: int) -> tuple[Rig, set[tuple[int, ...]]]:
    """``n_scanners`` scanners, as many target points on a 70 mm circle at 1500 mm, point k hit
    by scanner k and scanner k - 1: two beams per scanner, two per target point."""
    scanners = np.vstack([SCANNERS, FOURTH])[:n_scanners]
    phi = 2 * np.pi * (np.arange(n_scanners) + 0.25) / n_scanners
    targets = np.column_stack([70 * np.cos(phi), 70 * np.sin(phi), np.full(n_scanners, 1500.0)])
    src, spots = [], []
    for s in range(n_scanners):
        for t in (s, (s + 1) % n_scanners):
            src.append(scanners[s])
            spots.append(targets[t])
    # beam 2s+1 and 2s+2 leave scanner s; target t is hit by beams 2t+1 and 2(t-1)+2
    crossings = {
        tuple(sorted((2 * t + 1, 2 * ((t - 1) % n_scanners) + 2))) for t in range(n_scanners)
    }
    return _lines(np.array(src), np.array(spots)), crossings


def _right(m: Meetings, n_scanners: int, crossings: set[tuple[int, ...]]) -> bool:
    scanners = [(2 * s + 1, 2 * s + 2) for s in range(n_scanners)]
    return (
        [v.beam_ids for v in m.viewpoints] == scanners
        and not m.ambiguous
        and all(c.beam_ids in crossings for c in m.crossings)
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="datasets per rig and pose count")
    ap.add_argument("--poses", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    paper = load_rig(example_rig_path())
    rigs: dict[str, tuple[Rig, int, set[tuple[int, ...]]]] = {
        "paper rig (3 scanners x 2 beams)": (paper, 3, {(2, 3), (4, 5)})
    }
    for n in (3, 4):
        design, design_crossings = crossing_design(n)
        rigs[f"crossing design, {n} scanners"] = (design, n, design_crossings)
    camera = default_camera((640, 512))
    board = Board(9, 6, 30.0)
    total = {"covariance": 0, "fixed 2 mm": 0}
    count = 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, (rig, n_scanners, crossings) in rigs.items():
            for poses in args.poses:
                right = {"covariance": 0, "fixed 2 mm": 0}
                found = 0
                for seed in range(args.seeds):
                    folder = Path(tmp) / f"{name[:5]}-{n_scanners}-{poses}-{seed}"
                    spec = DatasetSpec(
                        rig,
                        camera,
                        board,
                        poses_per_beam=poses,
                        intrinsic_views=0,
                        camera_file=True,
                        seed=1000 + seed,
                    )
                    write_dataset(folder, spec, workers=args.workers)
                    run = calibrate_dataset(folder, board, workers=args.workers)
                    run.raise_for_errors()
                    cal = run.rig()
                    bare = cal.with_beams([Beam(b.id, b.point_mm, b.direction) for b in cal.beams])
                    with_cov = meet(cal)
                    right["covariance"] += _right(with_cov, n_scanners, crossings)
                    right["fixed 2 mm"] += _right(meet(bare), n_scanners, crossings)
                    found += len(with_cov.crossings)
                    if not _right(with_cov, n_scanners, crossings):
                        print(
                            f"    seed {seed}: viewpoints "
                            f"{[v.beam_ids for v in with_cov.viewpoints]}, crossings "
                            f"{[c.beam_ids for c in with_cov.crossings]}; {list(with_cov.notes)}"
                        )
                count += args.seeds
                for k in total:
                    total[k] += right[k]
                near = " (0.3-0.7 mm apart in truth: either way)" if rig is paper else ""
                print(
                    f"{name}, {poses} poses per beam: right {right['covariance']}/{args.seeds} "
                    f"with the covariances, {right['fixed 2 mm']}/{args.seeds} with a fixed "
                    f"2 mm; crossings found {found} of {len(crossings) * args.seeds}{near}"
                )
    print(
        f"all: right {total['covariance']}/{count} with the covariances "
        f"(ratio to target {(count - total['covariance']) / max(1, 0.01 * count):.2f}: wrong "
        f"ones against 1 % of the datasets), {total['fixed 2 mm']}/{count} with the fixed "
        f"tolerance; {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
