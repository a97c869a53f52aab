"""Are the 1-sigma uncertainties of ``ldvtool refine`` honest? A seeded Monte-Carlo.

For each run (seed s): a random well-conditioned rig (the example rig for s = 0) is the
calibration; the "true" beams are its beams perturbed by ``perturb_rig`` (0.2 deg about each
axis in direction, 1 mm across the line, per beam) and a recording of the ``random`` motion (half
the default amplitude) is simulated with them (1 mm/s beam noise, time-division at 1500 Hz
slots). No image is rendered: the reference is built from the simulator's truth, in one of two
ways (--reference):

- ``camera`` (default): a tracked camera's poses, the exact ones with per-frame noise about the
  rig's origin (rotation 2e-4, 2e-4, 1e-4 rad; translation 5e-3, 5e-3, 0.1 mm, depth the worst),
  differentiated by :func:`ldvtool.core.reference.twist_from_poses` over the window (a cubic):
  noise correlated over the window and far larger in depth, as a tracked camera's is;
- ``white``: the true twist through the same cubic's fit (``derivative_fit_weights``), plus white
  noise of 2e-4 rad/s and 0.1 mm/s per DOF (as ``tests/test_refine_cli.py`` builds it).

The reference runs at 500 fps with its clock 4 ms behind the LDV's, and is labelled 1 ms late
(the residual offset a cross-correlation leaves), so the true fitted offset is -3 ms. The beams
are smoothed with the reference's filter (:func:`ldvtool.core.refine.smoothed_beam_values`) and
:func:`ldvtool.core.refine.refine_beams` fits the lines and the offset (lowest-level API, as
``ldvtool refine`` calls it).

Per run and parameter: ``z = (estimate - truth) / sigma``; the truth of the 24 line parameters is
the move that takes each calibrated line onto its true one in refine's parametrisation. Reported:
std(z) (RMS of z, the truth being known) per group, tau / direction angles / shifts, with a 90 %
bootstrap interval over runs (runs are resampled, so the parameters of one run stay together);
target 1 (an honest sigma). The fraction of |z| < 2 (0.954 for a Gaussian) is shown too.

Configurations: every (duration, window) pair of --durations and --windows (default 4,8 and
0.3,0.6), --runs seeds each (default 40; --quick: 16, 4 s only). About 10 min on 2 cores
(--quick: 1 min).

Usage: ``python benchmarks/bench_refine_sigma.py [--quick] [--runs N] [--durations 4,8]
[--windows 0.3,0.6] [--reference camera|white] [--workers N] [--seed0 S]``.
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

LAG_S = 0.004
LABEL_S = 0.001
TAU_TRUE = LABEL_S - LAG_S
FPS = 500.0
WHITE_SIGMA = (2e-4,) * 3 + (0.1,) * 3


def true_params(cb, tb) -> list[float]:  # type: ignore[no-untyped-def]
    """The four parameters that move calibrated beam ``cb`` onto the true line ``tb``."""
    from ldvtool.core.se3 import perpendicular_basis

    e1, e2 = perpendicular_basis(cb.direction)
    d = tb.direction / (tb.direction @ cb.direction)
    p = tb.point_mm + ((cb.point_mm - tb.point_mm) @ tb.direction) * tb.direction
    return [
        math.atan(d @ e1),
        math.atan(d @ e2),
        float((p - cb.point_mm) @ e1),
        float((p - cb.point_mm) @ e2),
    ]


def _white_reference(motion, t, seed: int, window: float, scale: float):  # type: ignore[no-untyped-def]
    from ldvtool.core.reference import derivative_fit_weights

    u = np.linspace(-window / 2, window / 2, 201)
    k = derivative_fit_weights(u, window, 3) * (u[1] - u[0])
    ok = (t > t[0] + window / 2) & (t < t[-1] - window / 2)
    X = np.full((len(t), 6), np.nan)
    tt = t[ok]
    grid = (tt[:, None] + u).ravel()
    X[ok] = np.einsum("j,kjd->kd", k, motion.twist(grid).reshape(len(tt), len(u), 6))
    rng = np.random.default_rng([seed, 8])
    X[ok] += rng.normal(0, 1, (len(tt), 6)) * np.asarray(WHITE_SIGMA) * scale
    return X, ok


def one_run(
    seed: int,
    duration: float,
    window: float,
    kind: str,
    beam_noise: float = 1.0,
    ref_noise: float = 1.0,
) -> dict[str, object]:
    """z of tau and of the 24 line parameters for one seeded run (noises: scale factors)."""
    from conftest import well_conditioned_rig

    from ldvtool.core.motion import make_motion
    from ldvtool.core.reference import CAMERA_POSE_SIGMA, resample, tracked_twist
    from ldvtool.core.refine import refine_beams, smoothed_beam_values
    from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    rng = np.random.default_rng(seed)
    rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=math.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=seed, origin_mm=c, scale=0.5)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=beam_noise)
    s = simulate(rig, motion, duration, cfg, seed=seed, true_rig=true_rig).samples
    cols = rig.rows_of(s.beam)
    t_cam = np.arange(0.0, duration, 1 / FPS)
    if kind == "camera":
        ref, ok = tracked_twist(
            motion,
            c,
            t_cam + LAG_S,
            window,
            np.asarray(CAMERA_POSE_SIGMA) * ref_noise,
            rng=np.random.default_rng([seed, 7]),
        )
    else:
        ref, ok = _white_reference(motion, t_cam + LAG_S, seed, window, ref_noise)
    t_ref, ref = t_cam[ok] + LABEL_S, ref[ok]
    vals, avail = smoothed_beam_values(
        t_ref, s.t_s, cols, s.velocity_mm_s, s.valid, rig.n_beams, window, 3, 0.01
    )
    full = avail.all(axis=1)
    tk, B = t_ref[full], vals[full]
    res = refine_beams(rig, tk, B, resample(t_ref, ref, tk), reference=(t_ref, ref))
    truth = np.array(
        [true_params(cb, tb) for cb, tb in zip(rig.beams, true_rig.beams, strict=True)]
    )
    z = (res.theta - truth) / res.theta_sigma
    return {
        "tau": (res.time_offset_s - TAU_TRUE) / res.time_offset_sigma_s,
        "angles": z[:, :2].ravel(),
        "shifts": z[:, 2:].ravel(),
        "tau_sigma_ms": res.time_offset_sigma_s * 1e3,
        "tau_err_ms": (res.time_offset_s - TAU_TRUE) * 1e3,
    }


def _job(args: tuple[int, float, float, str]) -> dict[str, object]:
    return one_run(*args)


def rms_with_interval(
    per_run: list[np.ndarray], n_boot: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """RMS of z pooled over runs, and a 90 % bootstrap interval (runs resampled)."""
    sq = np.array([np.sum(np.asarray(z) ** 2) for z in per_run])
    cnt = np.array([np.size(z) for z in per_run])
    est = math.sqrt(sq.sum() / cnt.sum())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(sq), (n_boot, len(sq)))
    boot = np.sqrt(sq[idx].sum(axis=1) / cnt[idx].sum(axis=1))
    lo, hi = np.percentile(boot, [5, 95])
    return est, float(lo), float(hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="16 runs of 4 s, windows 0.3 and 0.6 s")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--durations", default=None, help="comma-separated, s")
    ap.add_argument("--windows", default=None, help="comma-separated, s")
    ap.add_argument("--reference", choices=["camera", "white"], default="camera")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed0", type=int, default=0)
    a = ap.parse_args()
    runs = a.runs or (16 if a.quick else 40)
    durations = [float(x) for x in (a.durations or ("4" if a.quick else "4,8")).split(",")]
    windows = [float(x) for x in (a.windows or "0.3,0.6").split(",")]
    print(
        f"refine sigma Monte-Carlo: reference={a.reference}, {runs} runs per configuration "
        f"(seeds {a.seed0}..{a.seed0 + runs - 1}), target std(z) = 1"
    )
    print(
        f"{'dur s':>5} {'win s':>5} {'group':>7} {'std(z)':>7} {'90% interval':>15} "
        f"{'|z|<2':>6} {'n':>4}"
    )
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as pool:
        for dur in durations:
            for win in windows:
                jobs = [(a.seed0 + i, dur, win, a.reference) for i in range(runs)]
                out = list(pool.map(_job, jobs))
                for g in ("tau", "angles", "shifts"):
                    zs = [np.atleast_1d(np.asarray(o[g], dtype=float)) for o in out]
                    est, lo, hi = rms_with_interval(zs)
                    flat = np.concatenate(zs)
                    print(
                        f"{dur:5.1f} {win:5.2f} {g:>7} {est:7.2f} [{lo:5.2f}, {hi:5.2f}]   "
                        f"{np.mean(np.abs(flat) < 2):6.3f} {len(flat):4d}"
                    )
                sig = np.array([o["tau_sigma_ms"] for o in out], dtype=float)
                err = np.array([o["tau_err_ms"] for o in out], dtype=float)
                print(
                    f"{'':>11} tau: median sigma {np.median(sig):.3f} ms, "
                    f"RMS error {math.sqrt(np.mean(err**2)):.3f} ms"
                )
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
