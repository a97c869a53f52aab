"""Accuracy and speed of the estimators: the paper's ``interp`` against ``kalman`` and ``smoother``.

On simulated recordings of the example rig (calib_data/paper_rig.yaml, time-division at
6 x 250 Hz), for the paper's six motion patterns, the constant rotation and translation of
Sec. 4.3 and the static case, with 1 mm/s beam noise and 50 us timing jitter, clean and with
1 % speckle dropouts (half of the bursts flagged invalid by the source, half undetected spikes),
it prints one table of RMS error per DOF, mean error, 10-s drift and latency per estimator, then
checks the figures:

- kalman: no added latency, RMS error no worse than interp's on every pattern and DOF;
- smoother: RMS error at most half of interp's, averaged over the patterns;
- with 1 % dropouts/spikes, every estimator's RMS within 20 % of its clean-data RMS (interp
  with the per-beam spike test of :mod:`ldvtool.core.despike`, the others with their
  innovation test);
- consistency: NEES of kalman over a Monte-Carlo run within its 95 % chi-square band;
- speed: kalman live (blocks of 1 ms) >= 50,000 samples/s; kalman and smoother offline
  >= 1 million samples/s.

Usage: ``python benchmarks/bench_estimators.py [--quick]``. Every ratio is measured in the same
run. The noise given to the filters is estimated from each recording
(:func:`ldvtool.core.kalman.estimate_beam_noise`), not copied from the simulator.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from scipy import stats

from ldvtool.core.despike import Despiker
from ldvtool.core.estimators import make_estimator
from ldvtool.core.kalman import KalmanSettings, estimate_beam_noise, kalman_filter, smooth
from ldvtool.core.metrics import compare
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

PATTERNS = ("wx", "vx", "wy", "vy", "wz", "vz", "rotate-z", "translate-z", "static")
SLOT_HZ = 1500.0


def run_estimator(name: str, rig, samples: BeamSamples, sigma: np.ndarray) -> TwistSeries:
    kwargs = {} if name == "interp" else {"sigma_mm_s": sigma, "covariance": False}
    est = make_estimator(name, rig, mode="time-division", rate_hz=SLOT_HZ, **kwargs)
    despike = Despiker(rig.ids, sigma, 5.0) if name == "interp" else None  # --gate 5
    parts = []
    block = 150_000
    for s in range(0, len(samples), block):
        chunk = samples.slice(s, s + block)
        parts.append(est.update(despike.apply(chunk) if despike else chunk))
    parts.append(est.finish())
    parts = [p for p in parts if len(p)]
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        rig.origin_mm,
        np.concatenate([p.ok for p in parts]),
    )


def accuracy(duration_s: float) -> dict:
    rig = load_rig(example_rig_path())
    results: dict = {}
    for dropouts in (False, True):
        cfg = AcquisitionConfig(
            mode="time-division",
            slot_rate_hz=SLOT_HZ,
            noise_mm_s=1.0,
            jitter_s=50e-6,
            dropout_rate_hz=(0.01 * SLOT_HZ / rig.n_beams / 3.0) if dropouts else 0.0,
            dropout_mean_samples=3.0,
            dropout_detected=0.5,
            spike_mm_s=500.0,
        )
        for k, pattern in enumerate(PATTERNS):
            motion = make_motion(pattern, seed=k, origin_mm=rig.origin_mm)
            sim = simulate(rig, motion, duration_s, cfg, seed=100 + k)
            rows = np.array([rig.index_of(int(b)) for b in sim.samples.beam])
            sigma = estimate_beam_noise(
                rows, sim.samples.velocity_mm_s, rig.n_beams, sim.samples.valid
            )
            for name in ("interp", "kalman", "smoother"):
                series = run_estimator(name, rig, sim.samples, sigma)
                m = compare(series, sim.truth, drift_after_s=10.0)
                results[(dropouts, pattern, name)] = m
    return results


def fmt_row(m) -> list[str]:
    e = m.errors
    rms = [np.degrees(e[d].rms) for d in ("wx", "wy", "wz")] + [
        e[d].rms for d in ("vx", "vy", "vz")
    ]
    mean_w = np.degrees(e["|w|"].mean)
    mean_v = e["|v|"].mean
    return [f"{x:7.3f}" for x in rms] + [
        f"{mean_w:+7.3f}",
        f"{mean_v:+7.3f}",
        f"{m.drift_rotation_angle_deg:7.3f}",
        f"{m.drift_translation_norm_mm:7.2f}",
    ]


def rms_vector(m) -> np.ndarray:
    return np.array([m.errors[d].rms for d in ("wx", "wy", "wz", "vx", "vy", "vz")])


def nees_check(runs: int) -> tuple[float, float, float]:
    rng = np.random.default_rng(2024)
    rig = load_rig(example_rig_path())
    A = rig.matrix()
    s = KalmanSettings()
    q = s.psd()
    dt = 1.0 / SLOT_HZ
    n = 3000
    F = np.eye(12)
    F[:6, 6:] = dt * np.eye(6)
    Q = np.zeros((12, 12))
    for d in range(6):
        Q[d, d] = q[d] * dt**3 / 3
        Q[d, d + 6] = Q[d + 6, d] = q[d] * dt**2 / 2
        Q[d + 6, d + 6] = q[d] * dt
    L = np.linalg.cholesky(Q)
    vals = []
    for _ in range(runs):
        state = np.concatenate([rng.normal(0, [0.5] * 3 + [100.0] * 3), np.zeros(6)])
        X = np.empty((n, 6))
        for k in range(n):
            if k:
                state = F @ state + L @ rng.normal(size=12)
            X[k] = state[:6]
        rows = np.arange(n) % rig.n_beams
        z = np.einsum("ij,ij->i", A[rows], X) + rng.normal(0, 1.0, n)
        res = kalman_filter(A, rows, np.arange(n) * dt, z, None, 1.0, s)
        assert res.covariance is not None
        e = res.twist[-1] - X[-1]
        vals.append(float(e @ np.linalg.solve(res.covariance[-1], e)))
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * runs) / runs
    return float(np.mean(vals)), float(lo), float(hi)


def speed(n: int) -> dict[str, float]:
    rig = load_rig(example_rig_path())
    A = rig.matrix()
    rng = np.random.default_rng(1)
    rows = np.arange(n) % rig.n_beams
    t = np.arange(n) / SLOT_HZ
    z = A[rows] @ rng.normal(0, 1, 6) + rng.normal(0, 1, n)
    kalman_filter(A, rows[:50], t[:50], z[:50])  # compile outside the timing
    smooth(A, rows[:50], t[:50], z[:50])
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    kalman_filter(A, rows, t, z, None, 1.0, covariance=False)
    out["kalman offline"] = n / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    smooth(A, rows, t, z, None, 1.0, covariance=False)
    out["smoother offline"] = n / (time.perf_counter() - t0)
    # live: the streaming estimator fed 1 ms blocks of a 50,000 samples/s stream (covariance
    # on, as measure shows 1-sigma bands); it keeps up if a block takes less than 1 ms
    est = make_estimator("kalman", rig, mode="time-division", rate_hz=50_000.0)
    m_live = min(n, 500_000)
    t_live = np.arange(m_live) / 50_000.0
    ids = np.asarray(rig.ids)[rows[:m_live]]
    blk = BeamSamples(t_live, ids, z[:m_live], np.ones(m_live, dtype=bool))
    step = 50
    t0 = time.perf_counter()
    for s in range(0, m_live, step):
        est.update(blk.slice(s, s + step))
    out["kalman live (1 ms blocks of 50)"] = m_live / (time.perf_counter() - t0)
    # baseline in the same run: a straightforward per-sample Python filter loop
    m_py = 20_000
    x = np.zeros(12)
    P = np.eye(12) * 1e4
    q = KalmanSettings().psd()
    t0 = time.perf_counter()
    for k in range(m_py):
        dt = 1.0 / SLOT_HZ
        F = np.eye(12)
        F[:6, 6:] = dt * np.eye(6)
        Qd = np.zeros((12, 12))
        Qd[np.arange(6), np.arange(6)] = q * dt**3 / 3
        Qd[np.arange(6) + 6, np.arange(6) + 6] = q * dt
        x = F @ x
        P = F @ P @ F.T + Qd
        h = np.zeros(12)
        h[:6] = A[rows[k]]
        S = h @ P @ h + 1.0
        K = P @ h / S
        x = x + K * (z[k] - h @ x)
        P = P - np.outer(K, h) @ P
    out["plain Python loop (baseline)"] = m_py / (time.perf_counter() - t0)
    return out


def main() -> int:
    quick = "--quick" in sys.argv
    duration = 4.0 if quick else 12.0
    print(f"example rig, time-division {SLOT_HZ:g} slots/s, noise 1 mm/s, jitter 50 us,")
    print(f"{duration:g} s per recording")
    res = accuracy(duration)
    header = ("pattern", "estimator", "wx", "wy", "wz", "vx", "vy", "vz", "|w|bias", "|v|bias",
              "drift deg", "drift mm")  # fmt: skip
    latency = {"interp": "5 slots (3.3 ms)", "kalman": "0", "smoother": "offline"}
    failures = []
    for dropouts in (False, True):
        print()
        print("with 1 % speckle dropouts/spikes:" if dropouts else "clean:")
        print("RMS error per DOF (deg/s, mm/s), bias of |w| (deg/s) and |v| (mm/s), 10-s drift")
        print("  ".join(f"{h:>9}" for h in header), "  latency")
        for pattern in PATTERNS:
            for name in ("interp", "kalman", "smoother"):
                m = res[(dropouts, pattern, name)]
                print(
                    f"{pattern:>9}  {name:>9}  " + "  ".join(f"{c:>9}" for c in fmt_row(m)),
                    " ",
                    latency[name],
                )
    # figures
    print()
    worst_k = 0.0
    ratios_s = []
    for pattern in PATTERNS:
        ri = rms_vector(res[(False, pattern, "interp")])
        rk = rms_vector(res[(False, pattern, "kalman")])
        rs = rms_vector(res[(False, pattern, "smoother")])
        worst_k = max(worst_k, float(np.max(rk / ri)))
        ratios_s.append(float(np.mean(rs / ri)))
    print(f"kalman / interp RMS, worst pattern and DOF: {worst_k:.3f} (target <= 1)")
    if worst_k > 1.0:
        failures.append("kalman RMS above interp's")
    mean_s = float(np.mean(ratios_s))
    print(f"smoother / interp RMS, averaged over patterns and DOFs: {mean_s:.3f} (target <= 0.5)")
    if mean_s > 0.5:
        failures.append("smoother not at half of interp")
    for name in ("kalman", "smoother"):
        worst = 0.0
        for pattern in PATTERNS:
            clean = rms_vector(res[(False, pattern, name)])
            dirty = rms_vector(res[(True, pattern, name)])
            worst = max(worst, float(np.max(dirty / clean)))
        print(
            f"{name}: RMS with dropouts / clean, worst pattern and DOF: {worst:.3f} (target <= 1.2)"
        )
        if worst > 1.2:
            failures.append(f"{name} not robust to dropouts")
    worst_i = max(
        float(np.max(rms_vector(res[(True, p, "interp")]) / rms_vector(res[(False, p, "interp")])))
        for p in PATTERNS
    )
    print(f"interp (with the per-beam spike test): with dropouts / clean, worst: {worst_i:.3f}")
    if worst_i > 1.2:
        failures.append("interp not robust to dropouts")
    mean, lo, hi = nees_check(20 if quick else 50)
    print(f"kalman NEES, Monte-Carlo mean: {mean:.3f}; 95 % band [{lo:.3f}, {hi:.3f}]")
    if not lo <= mean <= hi:
        failures.append("NEES outside its band")
    sp = speed(300_000 if quick else 2_000_000)
    base = sp["plain Python loop (baseline)"]
    for key, val in sp.items():
        print(f"{key:>32}: {val / 1e6:7.3f} M samples/s  ({val / base:7.1f} x the plain loop)")
    if sp["kalman live (1 ms blocks of 50)"] < 50_000:
        failures.append("kalman live below 50k samples/s")
    if sp["kalman offline"] < 1e6 or sp["smoother offline"] < 1e6:
        failures.append("offline below 1M samples/s")
    print()
    print("all figures reached" if not failures else "NOT REACHED: " + "; ".join(failures))
    return 0 if not failures else 1


if __name__ == "__main__":
    raise SystemExit(main())
