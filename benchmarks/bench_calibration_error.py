"""The calibration error model against Monte-Carlo, its budget, and what it costs replay.

1. Propagation (``ldvtool.core.calibration_error``): for three rigs (the bundled paper-like rig,
   a random rig of 3-4 scanners with 2-3 beams each, the Fig. 2 design rig), each beam's stated
   covariance is that of a chessboard line fit (:func:`ldvtool.calibration.geometry.line_covariance`
   of five spots between 900 and 1700 mm with 0.25 mm of scatter) and the camera frame's
   rotation has 0.01 deg 1-sigma. 200 calibrations are drawn from that covariance around the
   true beams; a noise-free simultaneous recording (500 Hz, 10 s) of a lively motion is replayed
   with each (the paper's pipeline, ``solve_samples``). Per DOF, the RMS over the draws and rows
   of the twist error is compared with the predicted calibration 1-sigma (the RMS over the rows
   of ``sqrt(diag(M(X) Sigma M(X)^T))``), and the spread of the pose drift after 10 s (as
   ``replay --truth`` takes it) with the predicted drift 1-sigma. Target: within 10 %. The same
   prediction with the draws' own sample covariance (``sample``) separates the propagation's
   error from the sampling error of 200 draws (about 5 % in a 1-sigma).
2. Budget: the per-beam parts sum to the total variance; making one beam's 1-sigmas 5 times
   worse puts it first in the budget of every DOF where it held a tenth or more.
3. Cost: ``replay_recording`` of a time-division recording (interp) to an ``.h5`` twist table,
   without covariance, with the noise's covariance only, and with the calibration's parts (the
   per-row ``sigma_cal_*``/``sigma_total_*`` columns, the drift and the summary), in the same run.
   Target: with the calibration's parts, within 2x the replay with the noise's covariance only
   (``--covariance`` before them).

Usage: ``python benchmarks/bench_calibration_error.py [--quick] [--draws N]
[--only-propagation]`` (``--quick``: 50 draws, 1 M samples; ``--draws``: calibrations per rig,
to see the sampling error of the Monte-Carlo spread shrink).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ldvtool.calibration.geometry import line_covariance
from ldvtool.core.calibration_error import (
    DRIFT_STEP_S,
    DriftAccumulator,
    apply_parameters,
    calibration_variance,
    drift_jacobian,
    drift_sigma,
    error_model,
    expected_covariance,
    second_moment,
    theta_samples,
)
from ldvtool.core.design import separation_rig
from ldvtool.core.metrics import compare
from ldvtool.core.model import DOF_NAMES, Beam, Rig
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.samples import TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_origin import random_rig

FRAME_SIGMA_DEG = 0.01
SPOT_SCATTER_MM = 0.25
DURATION_S = 10.0


def with_stated_covariance(rig: Rig, rng: np.random.Generator) -> Rig:
    """Each beam with the (6, 6) covariance of a line fitted to five noisy spots on it."""
    beams = []
    for b in rig.beams:
        b0 = b.canonical()
        z = np.linspace(900.0, 1700.0, 5)
        pts = b0.point_mm + ((z - b0.point_mm[2]) / b0.direction[2])[:, None] * b0.direction
        pts = pts + rng.normal(0, SPOT_SCATTER_MM, pts.shape)
        cov = line_covariance(pts, b0.point_mm, b0.direction)
        beams.append(Beam(b0.id, b0.point_mm, b0.direction, {"covariance": cov.tolist()}))
    return rig.with_beams(beams)


def rigs() -> list[tuple[str, Rig]]:
    rng = np.random.default_rng(7)
    rand = random_rig(np.random.default_rng(3)).with_origin([0.0, 0.0, 1500.0])
    design = separation_rig(600.0)
    design = design.with_origin([0.0, 0.0, float(np.mean(design.points_mm[:, 2])) + 1500.0])
    out = [("paper rig", load_rig(example_rig_path())), ("random rig", rand)]
    out.append(("Fig. 2 design rig", design))
    return [(name, with_stated_covariance(r, rng)) for name, r in out]


def monte_carlo(name: str, rig: Rig, n_draws: int) -> list[float]:
    model = error_model(rig, frame_rotation_sigma_deg=FRAME_SIGMA_DEG)
    motion = make_motion("random", seed=4, origin_mm=rig.origin_mm, scale=2.0)
    cfg = AcquisitionConfig(mode="simultaneous", sample_rate_hz=500.0)
    sim = simulate(rig, motion, DURATION_S, cfg)
    t, X = sim.truth.t_s, sim.truth.twist
    truth = TwistSeries(t, X, rig.origin_mm)
    theta = theta_samples(model, n_draws, seed=11)
    err2 = np.zeros(6)
    drifts = []
    for th in theta:
        series = solve_samples(sim.samples, apply_parameters(model, th), 0.01)
        e = series.twist - X
        err2 += np.mean(e**2, axis=0)
        m = compare(series, truth, drift_after_s=DURATION_S)
        drifts.append(np.concatenate([np.radians(m.drift_rotation_deg), m.drift_translation_mm]))
    spread = np.sqrt(err2 / n_draws)
    predicted = np.sqrt(np.mean(calibration_variance(model, X), axis=0))
    # the same with the draws' own covariance, through M(X) = sum_e T[:, :, e] X_e
    T, S_x = model.tensor(), X.T @ X / len(X)
    S_th = theta.T @ theta / n_draws
    sample = np.sqrt(np.diag(np.einsum("ape,pq,bqf,ef->ab", T, S_th, T, S_x, optimize=True)))
    d_spread = np.sqrt(np.mean(np.array(drifts) ** 2, axis=0))
    d_pred = drift_sigma(model, t, X)
    L = drift_jacobian(model, t, X)
    d_sample = np.sqrt(np.diag(L @ S_th @ L.T))
    acc = DriftAccumulator(model)
    acc.update(t, X)
    rms_w = np.degrees(np.sqrt(np.mean(X[:, :3] ** 2)))
    rms_v = np.sqrt(np.mean(X[:, 3:] ** 2))
    print(
        f"  {name}: {rig.n_beams} beams, motion RMS {rms_w:.0f} deg/s and {rms_v:.0f} mm/s "
        f"per component, {n_draws} draws"
    )
    scale = np.array([np.degrees(1.0)] * 3 + [1.0] * 3)
    print(
        "    DOF  unit   spread  predicted  ratio  (sample cov.) | drift  unit  spread  "
        "predicted  ratio  (sample cov.)"
    )
    ratios = []
    dnames = ("rx", "ry", "rz", "tx", "ty", "tz")
    for j in range(6):
        r, rs, rd = spread[j] / predicted[j], spread[j] / sample[j], d_spread[j] / d_pred[j]
        rds = d_spread[j] / d_sample[j]
        ratios += [r, rd]
        unit, dunit = ("deg/s", "deg") if j < 3 else ("mm/s", "mm")
        print(
            f"    {DOF_NAMES[j]:3s} {unit:5s} {spread[j] * scale[j]:8.4f} "
            f"{predicted[j] * scale[j]:9.4f} {r:6.3f}  ({rs:5.3f})       | {dnames[j]}   "
            f"{dunit:4s} {d_spread[j] * scale[j]:7.4f} {d_pred[j] * scale[j]:9.4f} {rd:6.3f}  "
            f"({rds:5.3f})"
        )
    win = float(np.max(np.abs(acc.sigma() / d_pred - 1)))
    print(f"    drift over {DRIFT_STEP_S * 1e3:g} ms windows (as replay sums it): within {win:.1e}")
    return ratios


def budget(name: str, rig: Rig) -> None:
    base = expected_covariance(error_model(rig), second_moment(0.5, 50.0))
    total = base.beam_variance.sum(axis=0) + base.frame_variance
    err = float(np.max(np.abs(total / np.diag(base.covariance) - 1)))
    right = checked = 0
    for k, b in enumerate(rig.beams):
        bad = expected_covariance(error_model(rig, scale={b.id: 5.0}), second_moment(0.5, 50.0))
        for j in np.flatnonzero(base.shares()[k] > 0.1):
            checked += 1
            right += int(np.argmax(bad.shares()[:, j]) == k)
    print(
        f"  {name}: parts sum to the total to {err:.1e}; a beam 5x worse comes first in "
        f"{right} of {checked} (beam, DOF) budgets where it held >= 10 %"
    )


def replay_cost(n_samples: int) -> None:
    from bench_replay import SLOT_RATE_HZ, write_h5

    from ldvtool.core.estimators import EstimatorSpec
    from ldvtool.core.replay import replay_recording
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.calibration_error import load_error_model
    from ldvtool.io.recording import RecordingReader
    from ldvtool.io.results import TwistTableWriter

    cal = load_calibration(example_rig_path())
    rig = cal.rig
    model = load_error_model(cal)
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        rec = Path(tmp) / "rec.h5"
        write_h5(rec, rig, n_samples)
        out = Path(tmp) / "tw.h5"

        def run(cov: bool, with_model: bool) -> tuple[float, float]:
            spec = EstimatorSpec("interp", 0.1, 0.5, "ca", float("inf"), cov)
            m = model if with_model else None

            def open_output(meta: dict) -> TwistTableWriter:
                return TwistTableWriter(out, rig.origin_mm, meta, sigma_columns=cov, calibration=m)

            t0, c0 = time.perf_counter(), time.process_time()
            replay_recording(
                RecordingReader(rec, known_ids=rig.ids, chunk_rows=1 << 18),
                rig,
                spec,
                open_output=open_output,
                calibration=m,
            )
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            out.unlink()
            return wall, cpu

        run(False, False)  # warm the compiled kernels and the file cache
        configs = {"plain": (False, False), "noise": (True, False), "both": (True, True)}
        runs: dict[str, list[tuple[float, float]]] = {key: [] for key in configs}
        for _ in range(3):  # interleaved, so that a busy spell of the machine hits all three
            for key, (cov, with_model) in configs.items():
                runs[key].append(run(cov, with_model))
        for i, what in enumerate(("wall", "CPU (both threads)")):
            best = {key: min(r[i] for r in runs[key]) for key in configs}
            parts = [
                f"  {n_samples:,} samples ({n_samples / SLOT_RATE_HZ:.0f} s at "
                f"{SLOT_RATE_HZ / 1e3:.0f} kHz) -> .h5, {what} time:",
                f"no covariance {best['plain']:.2f} s,",
                f"the noise's covariance {best['noise']:.2f} s,",
                f"the noise's and the calibration's parts {best['both']:.2f} s:",
                f"{best['both'] / best['noise']:.2f}x the replay with --covariance before",
                "(target: within 2x);",
                f"{best['both'] / best['plain']:.2f}x the replay without any covariance",
            ]
            print(" ".join(parts))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer draws, a shorter recording")
    ap.add_argument(
        "--draws", type=int, default=None, help="calibrations drawn per rig (default 200)"
    )
    ap.add_argument(
        "--only-propagation", action="store_true", help="only part 1, the Monte-Carlo check"
    )
    args = ap.parse_args()
    n_draws, n_samples = (50, 1_000_000) if args.quick else (200, 4_000_000)
    n_draws = args.draws or n_draws
    print(f"machine: {os.cpu_count()} CPUs (shared: timings vary between runs)")
    print("[1] Monte-Carlo check of the propagation (spread / predicted: target 0.9-1.1)")
    ratios = []
    all_rigs = rigs()
    for name, rig in all_rigs:
        ratios += monte_carlo(name, rig, n_draws)
    r = np.array(ratios)
    print(
        f"  all ratios: {r.min():.3f} ... {r.max():.3f}; {np.sum(np.abs(r - 1) <= 0.1)} of "
        f"{len(r)} within 10 %"
    )
    if args.only_propagation:
        return 0
    print("[2] budget per beam")
    for name, rig in all_rigs:
        budget(name, rig)
    print("[3] cost in replay (interp, time-division)")
    replay_cost(n_samples)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
