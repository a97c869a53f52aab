"""Benchmark of the origin optimisers, with the figures it is measured against.

1. On seeded random valid rigs, ``global_method`` (default settings) against a dense grid
   search over a box larger than the method's own, followed by Nelder-Mead from the best grid
   points: target kappa within 0.5 % of the reference, in under 2 s per rig.
2. The closed-form variance-optimal origin against a numerical minimisation (Powell's method,
   restarted once) of the trace of the translational covariance: target 1e-6 relative.

Run from the repository root: ``.venv/bin/python benchmarks/bench_origin.py [--rigs 24]``.
Times are wall-clock (and process CPU time, which counts every thread numpy uses) on
whatever else the machine is doing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import minimize

from ldvtool.core.model import Rig
from ldvtool.core.origin import (
    global_method,
    kappa_of_stack,
    line_moments,
    matrices_at,
    variance_optimal_origin,
)
from ldvtool.core.solver import condition_number

GRID_LOWER_MM = np.array([-1000.0, -1000.0, -1000.0])
GRID_UPPER_MM = np.array([1000.0, 1000.0, 4000.0])
GRID_STEP_MM = 50.0


def random_rig(rng: np.random.Generator) -> Rig:
    """A random rig with 3-4 viewpoints near z = 0 and 2-3 beams each to a target at 1500 mm."""
    while True:
        n_vp = int(rng.integers(3, 5))
        bpv = int(rng.integers(2, 4))
        vps = np.column_stack([rng.uniform(-600, 600, (n_vp, 2)), rng.uniform(-200, 200, n_vp)])
        origins, directions = [], []
        for vp in vps:
            for _ in range(bpv):
                r = 100.0 * np.sqrt(rng.uniform())
                phi = rng.uniform(0, 2 * np.pi)
                spot = np.array([r * np.cos(phi), r * np.sin(phi), 1500.0])
                origins.append(vp)
                directions.append(spot - vp)
        rig = Rig.from_arrays(np.array(origins), np.array(directions))
        if condition_number(rig.matrix(np.array([0.0, 0.0, 1500.0]))) < 1e5:
            return rig


def grid_reference(rig: Rig) -> tuple[float, np.ndarray]:
    """Dense grid search then Nelder-Mead from the 5 best, well-separated grid points."""
    m = line_moments(rig.points_mm, rig.directions)
    lv = rig.directions
    axes = [
        np.arange(lo, hi + GRID_STEP_MM / 2, GRID_STEP_MM)
        for lo, hi in zip(GRID_LOWER_MM, GRID_UPPER_MM, strict=True)
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    kap = np.concatenate(
        [kappa_of_stack(matrices_at(m, lv, chunk)) for chunk in np.array_split(grid, 20)]
    )
    chosen: list[np.ndarray] = []
    for idx in np.argsort(kap):
        if all(np.linalg.norm(grid[idx] - c) > 4 * GRID_STEP_MM for c in chosen):
            chosen.append(grid[idx])
        if len(chosen) == 5:
            break

    def f(c: np.ndarray) -> float:
        return float(np.log(kappa_of_stack(matrices_at(m, lv, c))))

    best_k, best_c = np.inf, chosen[0]
    for c0 in chosen:
        x = c0
        for scale in (GRID_STEP_MM, GRID_STEP_MM / 20):
            res = minimize(
                f,
                x,
                method="Nelder-Mead",
                options={
                    "initial_simplex": np.vstack([x, x + scale * np.eye(3)]),
                    "xatol": 1e-6,
                    "fatol": 1e-13,
                    "maxiter": 5000,
                },
            )
            x = res.x
        if np.exp(res.fun) < best_k:
            best_k, best_c = float(np.exp(res.fun)), np.asarray(x)
    return best_k, best_c


def trace_v(c: np.ndarray, o: np.ndarray, lv: np.ndarray) -> float:
    A = np.hstack([np.cross(o - c, lv), lv])
    return float(np.trace(np.linalg.inv(A.T @ A)[3:, 3:]))


def numerical_variance_optimum(rig: Rig) -> tuple[float, np.ndarray]:
    x = rig.origin_mm
    for _ in range(2):
        res = minimize(
            trace_v,
            x,
            args=(rig.points_mm, rig.directions),
            method="Powell",
            options={"xtol": 1e-10, "ftol": 1e-15},
        )
        x = res.x
    return float(res.fun), np.asarray(x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=24)
    parser.add_argument("--seed", type=int, default=2017)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    header = (
        f"{'rig':>3} {'beams':>5} {'kappa global':>13} {'kappa grid+NM':>13} {'excess':>9} "
        f"{'time (s)':>8} {'cpu (s)':>7} {'agree':>6} {'var trace rel':>13} {'var c rel':>10}"
    )
    print(header)
    print("-" * len(header))
    global_method(random_rig(np.random.default_rng(0)), n_samples=10, n_starts=1)  # warm-up
    excess, times, tr_rel, c_rel = [], [], [], []
    for k in range(args.rigs):
        rig = random_rig(rng)
        t0, p0 = time.perf_counter(), time.process_time()
        res = global_method(rig)
        dt, cpu = time.perf_counter() - t0, time.process_time() - p0
        k_ref, _ = grid_reference(rig)
        ex = res.kappa / k_ref - 1.0
        var = variance_optimal_origin(rig)
        tr_num, c_num = numerical_variance_optimum(rig)
        tr_r = abs(var.trace_mm2_s2 - tr_num) / tr_num
        c_r = float(np.linalg.norm(var.origin_mm - c_num) / np.linalg.norm(c_num))
        excess.append(ex)
        times.append(dt)
        tr_rel.append(tr_r)
        c_rel.append(c_r)
        sp = res.spread
        assert sp is not None
        print(
            f"{k:>3} {rig.n_beams:>5} {res.kappa:>13.2f} {k_ref:>13.2f} {100 * ex:>+8.1e}% "
            f"{dt:>8.3f} {cpu:>7.3f} {sp.n_agree:>3}/{sp.n_starts:<2} {tr_r:>13.2e} {c_r:>10.2e}"
        )
    excess_a, times_a = np.array(excess), np.array(times)
    print()
    print(f"rigs: {args.rigs}")
    print(
        f"global vs grid+NM: max excess {100 * excess_a.max():+.1e} % "
        f"(target <= 0.5 %), min {100 * excess_a.min():+.1e} % (negative: global lower); "
        f"within 0.5 %: {int(np.sum(excess_a <= 0.005))}/{args.rigs}"
    )
    print(
        f"global time: median {np.median(times_a):.3f} s, max {times_a.max():.3f} s "
        f"(target < 2 s); under 2 s: {int(np.sum(times_a < 2.0))}/{args.rigs}"
    )
    print(
        f"variance closed form vs numerical: max relative trace difference "
        f"{max(tr_rel):.2e}, max relative origin difference {max(c_rel):.2e} (target 1e-6)"
    )


if __name__ == "__main__":
    main()
