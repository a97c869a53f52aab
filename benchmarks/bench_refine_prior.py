"""refine with the chessboard's covariance as a prior (MAP) against refine on the motion alone.

For each run (seed s): a random well-conditioned rig (the example rig for s = 0) is the
calibration; the true beams are its beams perturbed by ``perturb_rig`` (0.2 deg about each axis,
1 mm across the line, per beam), so that the calibration's honest covariance is 0.2 deg and 1 mm
1-sigma per parameter, which is the prior given (``--prior honest``; ``default``: the error
model's default for a file without covariances, 0.05 deg and 0.5 mm, four and two times too
small). A recording (1 mm/s beam noise, time-division at 1500 Hz slots) of one of two motions is
simulated with the true beams, and a camera-like reference (500 fps, a cubic over 0.3 s, the
noise of :data:`ldvtool.core.reference.CAMERA_POSE_SIGMA`, 4 ms late and labelled 1 ms late):

- ``gentle``: 4 s of the paper's pattern ``wz`` at a twentieth of its amplitude (0.75 deg back
  and forth, the others a tenth of it): a board barely moved;
- ``weak``: the same at a third of its amplitude (one dominant DOF);
- ``rich``: 6 s of the ``random`` motion at half its amplitude (every DOF), as the refine tests.

Both fits (``prior=None``: today's refine; ``prior``: the MAP fit) run on the same data in the
same run. The figure is the calibration's own error in the held-out twists: per DOF, the RMS of
``A_r^+ b - A_true^+ b`` over the held-out rows (``b`` the smoothed beam values; the noise of the
data cancels, what is left is the lines' error), for the calibration and for each refined rig.
Reported per motion and DOF over the runs: the median ratio after/before, its 90th percentile,
and how many (run, DOF) pairs got worse than 1.1 times the calibration's (``worse``), and how many
got worse beyond noise (``beyond noise``: by more than twice the error the fit's own 1-sigma
predicts for that DOF on those rows, ``M(X) Sigma_post M(X)^T`` of
:mod:`ldvtool.core.calibration_error` with the fit's covariance); then the
error summed over the DOFs in units of each DOF's noise 1-sigma, after over before (the halving
of ``tests/test_refine.py``), and how often the MAP fit left the lines as calibrated.

Usage: ``python benchmarks/bench_refine_prior.py [--quick] [--runs N] [--prior honest|default]
[--motions gentle,weak,rich] [--workers N]`` (default 12 runs per motion, about 12 min on a
2-core machine shared with other work; --quick: 4).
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

DOFS = ("wx", "wy", "wz", "vx", "vy", "vz")
MOTIONS = {
    "gentle": ("wz", 4.0, 0.05),
    "weak": ("wz", 4.0, 1 / 3),
    "rich": ("random", 6.0, 0.5),
}


def one_run(seed: int, kind: str, prior_kind: str) -> dict[str, object]:
    """Held-out calibration error per DOF (rad/s, mm/s) of the calibration and both fits."""
    from conftest import well_conditioned_rig

    from ldvtool.core.calibration_error import default_line_covariance
    from ldvtool.core.motion import make_motion
    from ldvtool.core.reference import resample, tracked_twist
    from ldvtool.core.refine import holdout_mask, refine_beams, smoothed_beam_values
    from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
    from ldvtool.core.solver import predicted_sigma, pseudo_inverse
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    rng = np.random.default_rng(seed)
    rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=math.radians(0.2), offset_sigma_mm=1.0)
    name, duration, scale = MOTIONS[kind]
    motion = make_motion(name, seed=seed, origin_mm=c, scale=scale)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, duration, cfg, seed=seed, true_rig=true_rig).samples
    cols = rig.rows_of(s.beam)
    window = 0.3
    t_cam = np.arange(0.0, duration, 1 / 500)
    ref, ok = tracked_twist(motion, c, t_cam + 0.004, window, rng=np.random.default_rng([seed, 7]))
    t_ref, ref = t_cam[ok] + 0.001, ref[ok]
    vals, avail = smoothed_beam_values(
        t_ref, s.t_s, cols, s.velocity_mm_s, s.valid, rig.n_beams, window, 3, 0.01
    )
    full = avail.all(axis=1)
    tk, B = t_ref[full], vals[full]
    if prior_kind == "honest":
        one = np.diag([math.radians(0.2) ** 2] * 2 + [1.0, 1.0])
    else:
        one = default_line_covariance()
    prior = np.repeat(one[None], rig.n_beams, axis=0)
    Xk = resample(t_ref, ref, tk)
    alone = refine_beams(rig, tk, B, Xk, reference=(t_ref, ref))
    fused = refine_beams(rig, tk, B, Xk, reference=(t_ref, ref), prior=prior)
    held = holdout_mask(tk)
    base = B[held] @ pseudo_inverse(true_rig.matrix()).T

    def err(r):  # type: ignore[no-untyped-def]
        return np.sqrt(np.mean((B[held] @ pseudo_inverse(r.matrix()).T - base) ** 2, axis=0))

    assert fused.motion is not None
    from bench_refine_sigma import true_params

    truth = np.array([true_params(a, b) for a, b in zip(rig.beams, true_rig.beams, strict=True)])
    from ldvtool.core.calibration_error import ErrorModel

    def band(res):  # type: ignore[no-untyped-def]
        """(6,) the RMS error each DOF keeps from the fit's own 1-sigma (its noise)."""
        m = ErrorModel(res.rig, res.theta_covariance, ("refined",) * rig.n_beams)
        T = m.tensor()
        M = np.einsum("ape,ke->kap", T, base)
        C = np.einsum("kap,pq,kbq->kab", M, res.covariance, M)
        return np.sqrt(np.mean(np.einsum("kaa->ka", C), axis=0))

    return {
        "band_alone": band(alone),
        "band_map": band(fused),
        "z": ((fused.theta - truth) / fused.theta_sigma).ravel(),
        "before": err(rig),
        "alone": err(alone.rig),
        "map": err(fused.rig),
        "sigma": predicted_sigma(rig.matrix(), 1.0),
        "left": not fused.motion.informative,
        "gain": float(np.nanmax(fused.gain)) if fused.gain is not None else math.nan,
        "missing": ",".join(fused.motion.missing),
    }


def _job(args: tuple[int, str, str]) -> dict[str, object]:
    return one_run(*args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 runs per motion")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--prior", choices=["honest", "default"], default="honest")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--motions", default="gentle,weak,rich")
    a = ap.parse_args()
    runs = a.runs or (4 if a.quick else 12)
    print(f"refine with a prior ({a.prior}) against the motion alone, {runs} runs per motion")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as pool:
        for kind in a.motions.split(","):
            out = list(pool.map(_job, [(i, kind, a.prior) for i in range(runs)]))
            before = np.array([o["before"] for o in out], dtype=float)
            sig = np.array([o["sigma"] for o in out], dtype=float)
            print(f"-- {kind}: {MOTIONS[kind][0]}, {MOTIONS[kind][1]:g} s")
            print(
                f"{'fit':>6} {'DOF':>3} {'median after/before':>20} {'p90':>6} {'worse':>6} "
                f"{'beyond noise':>12}"
            )
            for fit in ("alone", "map"):
                after = np.array([o[fit] for o in out], dtype=float)
                ratio = after / before
                beyond = after > before + 2 * np.array([o[f"band_{fit}"] for o in out])
                for j, d in enumerate(DOFS):
                    print(
                        f"{fit:>6} {d:>3} {np.median(ratio[:, j]):20.3f} "
                        f"{np.percentile(ratio[:, j], 90):6.3f} "
                        f"{int(np.sum(ratio[:, j] > 1.1)):3d}/{runs} "
                        f"{int(np.sum(beyond[:, j])):9d}/{runs}"
                    )
                tot = np.sqrt(np.sum((after / sig) ** 2, axis=1))
                tot0 = np.sqrt(np.sum((before / sig) ** 2, axis=1))
                q = tot / tot0
                print(
                    f"{fit:>6} all DOFs (in noise sigmas): median after/before {np.median(q):.3f},"
                    f" worst {q.max():.3f}, runs above 0.5: {int(np.sum(q > 0.5))}/{runs}"
                )
            z = np.concatenate([np.asarray(o["z"], dtype=float) for o in out])
            print(
                f"   map: posterior z = (estimate - truth) / sigma: "
                f"RMS {np.sqrt(np.mean(z**2)):.2f},"
                f" |z| < 2 for {np.mean(np.abs(z) < 2):.3f} (Gaussian 0.954)"
            )
            left = sum(bool(o["left"]) for o in out)
            gains = np.array([o["gain"] for o in out], dtype=float)
            print(
                f"   map: lines left as calibrated in {left}/{runs} runs; largest gain median "
                f"{np.median(gains):.3g}; missing DOFs: "
                + "; ".join(sorted({str(o["missing"]) or "-" for o in out}))
            )
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
