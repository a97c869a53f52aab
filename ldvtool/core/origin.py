"""Choice of the computation origin c (paper Secs. 2.2.3 and 3.4, Eqs. 13-14).

Moving the origin to c changes the measurement matrix (Eq. 13) but not the physical motion:

    A(c) = [ (o_i - c) x l_i , l_i ]  =  [ m_i + l_i x c , l_i ],   m_i = o_i x l_i.

Two objectives are offered.

**Condition number** (the paper, Eq. 14): ``c* = argmin_c kappa(A(c))``. kappa depends on the
length unit (the paper's kappa = 520 is for mm with rad/s). Two optimisers:

- :func:`paper_method` -- Sec. 3.4 exactly: 1000 origins drawn uniformly in a box, the best one
  the start of a steepest descent on kappa that stops when kappa changes by less than 10.
- :func:`global_method` -- many origins in the box evaluated at once, then Nelder-Mead on
  log kappa from several well-separated starts (the best samples, random samples, the
  variance-optimal origin and the rig's own origin). The evidence that the result is the global
  minimum is the agreement of the starts: how many of them end within 0.1 % of the best kappa,
  and how far apart their end points lie (:class:`StartsSpread`).

**Variance** (closed form): write ``A(c) = A(c0) T(d)`` with ``d = c - c0`` and
``T(d) = [[I, 0], [D, I]]``, ``D = [d]_x`` the cross-product matrix (``D a = d x a``): since
``l^T D = (l x d)^T``, row i of ``A(c0) T(d)`` is ``[m_i + l_i x c0 + l_i x d, l_i]``.
Least squares is equivariant under the invertible T, so the estimate at c is ``T^-1`` times the
estimate at c0, i.e. ``v_c = v_c0 + w x d`` (Eq. 13), and with ``S = sigma^2 (A(c0)^T A(c0))^-1``
split in 3 x 3 blocks ``S_ww, S_wv, S_vv``:

    Cov(w at c) = S_ww                                  (does not depend on c)
    Cov(v at c) = S_vv - D S_wv - S_vw D^T + D S_ww D^T

The translational error at c is ``e_v + e_w x d``; its mean square is

    tr Cov(v at c) = tr S_vv + 2 d . g + d^T Q d,
    Q = tr(S_ww) I - S_ww,       g = E[e_v x e_w],   g_k = sum_ij eps_kij (S_vw)_ij,

a quadratic in d with ``Q`` positive definite (its eigenvalues are sums of two eigenvalues of
S_ww). Its minimum is at

    c_var = c0 - Q^-1 g,        with  tr Cov(v at c_var) = tr S_vv - g^T Q^-1 g,

the point about which the rotation error adds least to the translation error (the analogue of
a body's centre of mass, with S_ww playing the inertia tensor). Unlike kappa it does not depend
on the length unit nor on the noise level, and it needs no search.

All lengths are mm in the calibration frame; kappa is for mm with rad/s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig, as_vector3

#: The paper's sampling box (Sec. 3.4, Fig. 5): 1000 x 1000 x 3000 mm.
PAPER_BOX_SIZE_MM: tuple[float, float, float] = (1000.0, 1000.0, 3000.0)
#: Where the box is placed (an assumption, the paper does not say): centred on the camera's
#: optical axis, from the camera (z = 0) to twice the paper's 1500 mm target distance.
PAPER_BOX_CENTRE_MM: tuple[float, float, float] = (0.0, 0.0, 1500.0)
#: Origins sampled by the paper's method.
PAPER_SAMPLES = 1000
#: The paper's stopping rule: kappa changes by less than this between two descent steps.
PAPER_KAPPA_TOL = 10.0
#: Extreme eigenvalues of A^T A this close (relative) count as a kink of kappa (batched descent).
KINK_RTOL = 0.02
#: Descent end points closer than this fraction of the box's smallest edge are polished once.
MERGE_FRACTION = 0.01
#: Starts within this relative distance of the best kappa count as reaching the same minimum.
AGREE_RTOL = 1e-3

_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


# ----------------------------------------------------------------------------- the box


@dataclass(frozen=True)
class Box:
    """An axis-aligned box of candidate origins, mm, calibration frame.

    Attributes
    ----------
    centre_mm:
        (3,) centre of the box, mm.
    size_mm:
        (3,) edge lengths along x, y, z, mm, all finite and > 0.
    """

    centre_mm: FloatArray
    size_mm: FloatArray

    def __post_init__(self) -> None:
        centre = as_vector3(self.centre_mm, "box centre")
        size = as_vector3(self.size_mm, "box size")
        if not np.all(np.isfinite(centre)):
            raise ValueError(f"box centre must be finite, got {centre.tolist()}")
        if not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"box size must be three positive lengths in mm, got {size.tolist()}")
        object.__setattr__(self, "centre_mm", centre)
        object.__setattr__(self, "size_mm", size)

    @classmethod
    def paper(cls) -> Box:
        """The paper's 1000 x 1000 x 3000 mm box, placed as :data:`PAPER_BOX_CENTRE_MM`."""
        return cls(np.array(PAPER_BOX_CENTRE_MM), np.array(PAPER_BOX_SIZE_MM))

    @property
    def lower_mm(self) -> FloatArray:
        return np.asarray(self.centre_mm - self.size_mm / 2, dtype=np.float64)

    @property
    def upper_mm(self) -> FloatArray:
        return np.asarray(self.centre_mm + self.size_mm / 2, dtype=np.float64)

    def sample(self, rng: np.random.Generator, n: int) -> FloatArray:
        """``n`` origins drawn uniformly in the box, (n, 3) mm."""
        return np.asarray(rng.uniform(self.lower_mm, self.upper_mm, (n, 3)), dtype=np.float64)


# ----------------------------------------------------------------------------- kappa(c)


def line_moments(points_mm: ArrayLike, directions: ArrayLike) -> FloatArray:
    """Moments ``m_i = o_i x l_i`` of the beams' lines, shape (..., N, 3), mm."""
    return np.asarray(np.cross(np.asarray(points_mm), np.asarray(directions)), dtype=np.float64)


def matrices_at(moments_mm: ArrayLike, directions: ArrayLike, origins_mm: ArrayLike) -> FloatArray:
    """Measurement matrices A(c) for many origins at once (Eq. 13).

    Parameters
    ----------
    moments_mm:
        (..., N, 3) line moments ``m_i = o_i x l_i``, mm (see :func:`line_moments`).
    directions:
        (..., N, 3) unit directions l_i.
    origins_mm:
        (..., 3) computation origins c, mm; the leading axes broadcast with those of the beams.

    Returns
    -------
    (..., N, 6) stack of A(c), rows ``[m_i + l_i x c, l_i]``.
    """
    m = np.asarray(moments_mm, dtype=np.float64)
    lv = np.asarray(directions, dtype=np.float64)
    c = np.asarray(origins_mm, dtype=np.float64)[..., None, :]
    w_part = m + np.cross(lv, c)
    lv_b = np.broadcast_to(lv, w_part.shape)
    return np.concatenate([w_part, lv_b], axis=-1)


def kappa_of_stack(A: ArrayLike) -> FloatArray:
    """kappa of each matrix of a (..., N, 6) stack (batched SVD); ``inf`` where rank < 6."""
    s = np.linalg.svd(np.asarray(A, dtype=np.float64), compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = s[..., 0] / s[..., -1]
    k = np.where(s[..., -1] <= s[..., 0] * 1e-15, np.inf, k)
    return np.asarray(k, dtype=np.float64)


def kappa_at(rig: Rig, origins_mm: ArrayLike) -> FloatArray | float:
    """kappa(A(c)) of ``rig`` at one origin (3,) -> float, or at many (M, 3) -> (M,)."""
    c = np.asarray(origins_mm, dtype=np.float64)
    m = line_moments(rig.points_mm, rig.directions)
    k = kappa_of_stack(matrices_at(m, rig.directions, c))
    return float(k) if c.ndim == 1 else k


def log_kappa_and_gradient(
    moments_mm: ArrayLike, directions: ArrayLike, origins_mm: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """log kappa(A(c)) and its gradient with respect to c, for a stack of problems.

    With ``A = U diag(s) V^T`` the extreme singular values move as
    ``d s_k / d c = sum_i U_ik (V_w,k x l_i)`` (``V_w,k`` the rotational half of the k-th
    right singular vector), so ``d log kappa / d c = ds_1 / s_1 - ds_6 / s_6``. Valid where the
    extreme singular values are simple (almost everywhere).

    Parameters
    ----------
    moments_mm, directions:
        (..., N, 3) line moments (mm) and unit directions.
    origins_mm:
        (..., 3) origins c, mm.

    Returns
    -------
    log_kappa (...,) and gradient (..., 3) in 1/mm.
    """
    lv = np.asarray(directions, dtype=np.float64)
    A = matrices_at(moments_mm, lv, origins_mm)
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    grads = []
    for k in (0, -1):
        u = U[..., :, k]  # (..., N)
        vw = Vt[..., k, :3]  # (..., 3)
        dsk = np.einsum("...i,...ij->...j", u, np.cross(vw[..., None, :], lv))
        grads.append(dsk / s[..., k, None])
    logk = np.log(s[..., 0]) - np.log(s[..., -1])
    return np.asarray(logk, dtype=np.float64), np.asarray(grads[0] - grads[1], dtype=np.float64)


# ----------------------------------------------------------------------------- variance objective


def _weighted(rig: Rig, sigma_mm_s: float | ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Moments and directions, divided row by row by each beam's noise (unit-noise rows)."""
    sig = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (rig.n_beams,))
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise ValueError("sigma must be finite and positive")
    m = line_moments(rig.points_mm, rig.directions)
    return m / sig[:, None], rig.directions / sig[:, None]


def covariance_stack(
    moments_mm: ArrayLike, directions: ArrayLike, origins_mm: ArrayLike
) -> FloatArray:
    """``(A(c)^T A(c))^-1`` for a stack, (..., 6, 6), rad/s and mm/s per unit beam noise."""
    A = matrices_at(moments_mm, directions, origins_mm)
    return np.asarray(np.linalg.inv(np.swapaxes(A, -1, -2) @ A), dtype=np.float64)


def variance_optimal_offset(S: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The closed-form move d* of the origin from the covariance at a reference origin.

    Parameters
    ----------
    S:
        (..., 6, 6) twist covariance at the reference origin c0 (rad/s, mm/s).

    Returns
    -------
    d* (..., 3) mm, so that ``c_var = c0 + d*``, and the minimum trace of the translational
    covariance (...,) in (mm/s)^2.
    """
    S_ = np.asarray(S, dtype=np.float64)
    Sww = S_[..., :3, :3]
    Svv = S_[..., 3:, 3:]
    Svw = S_[..., 3:, :3]
    Q = np.trace(Sww, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - Sww
    g = np.einsum("kij,...ij->...k", _EPS, Svw)  # E[e_v x e_w]
    d = -np.linalg.solve(Q, g[..., None])[..., 0]
    tr_min = np.trace(Svv, axis1=-2, axis2=-1) + np.einsum("...k,...k->...", g, d)
    return np.asarray(d, dtype=np.float64), np.asarray(tr_min, dtype=np.float64)


@dataclass(frozen=True)
class VarianceOptimum:
    """The origin at which the linear velocity is best determined.

    Attributes
    ----------
    origin_mm:
        (3,) c_var, mm, calibration frame.
    trace_mm2_s2:
        tr Cov(v at c_var), (mm/s)^2, for the beam noise given.
    kappa:
        kappa(A(c_var)), mm with rad/s.
    """

    origin_mm: FloatArray
    trace_mm2_s2: float
    kappa: float


def translational_trace(
    rig: Rig, origin_mm: ArrayLike, sigma_mm_s: float | ArrayLike = 1.0
) -> float:
    """tr Cov(v at c) computed directly from A(c), (mm/s)^2 (for checks and plots)."""
    m, lv = _weighted(rig, sigma_mm_s)
    S = covariance_stack(m, lv, as_vector3(origin_mm, "origin_mm"))
    return float(np.trace(S[3:, 3:]))


def variance_optimal_origin(rig: Rig, sigma_mm_s: float | ArrayLike = 1.0) -> VarianceOptimum:
    """Closed-form ``argmin_c tr Cov(v at c)`` (see the module docstring).

    Parameters
    ----------
    rig:
        The rig (rank 6); its own origin serves as the reference c0.
    sigma_mm_s:
        1-sigma noise of each beam, mm/s: a scalar or (N,). A common scalar does not move the
        optimum; per-beam values weight the beams.
    """
    m, lv = _weighted(rig, sigma_mm_s)
    c0 = rig.origin_mm
    d, tr_min = variance_optimal_offset(covariance_stack(m, lv, c0))
    c = c0 + d
    return VarianceOptimum(np.asarray(c, dtype=np.float64), float(tr_min), float(kappa_at(rig, c)))


# ----------------------------------------------------------------------------- optimisers


@dataclass(frozen=True)
class StartsSpread:
    """How the starts of a multi-start search ended: the evidence of a global minimum.

    Attributes
    ----------
    starts_mm:
        (S, 3) start points, mm.
    ends_mm:
        (S, 3) where each local search ended, mm.
    kappas:
        (S,) kappa at each end point.
    n_agree:
        Starts that ended within :data:`AGREE_RTOL` (relative) of the best kappa.
    agree_spread_mm:
        Largest distance from the best end point to where an agreeing start's descent ended
        (before the final Nelder-Mead polish), mm.
    n_minima:
        Distinct end points (kappa more than :data:`AGREE_RTOL` apart): local minima found.
    """

    starts_mm: FloatArray
    ends_mm: FloatArray
    kappas: FloatArray
    n_agree: int
    agree_spread_mm: float
    n_minima: int

    @property
    def n_starts(self) -> int:
        return len(self.kappas)


@dataclass(frozen=True)
class OriginResult:
    """The result of a search for ``argmin_c kappa(A(c))``.

    Attributes
    ----------
    method:
        ``paper`` or ``global``.
    origin_mm:
        (3,) the origin found, mm.
    kappa:
        kappa there (mm, rad/s).
    samples_mm:
        (M, 3) the origins sampled in the box, mm (for Fig. 5-like plots).
    sample_kappa:
        (M,) kappa at each sample.
    start_mm:
        (3,) the best sample (the paper's start of the descent), mm.
    iterations:
        Descent steps (paper) or local-search iterations summed over the starts (global).
    evaluations:
        Evaluations of kappa in the local searches (the box samples not counted).
    spread:
        The multi-start evidence (global method only).
    path_mm:
        (K, 3) the descent path (paper method), mm.
    stop_reason:
        Why the paper's descent stopped (``kappa change below tolerance``, ``no descent along
        the gradient``, ``iteration limit``); empty for the global method.
    """

    method: str
    origin_mm: FloatArray
    kappa: float
    samples_mm: FloatArray
    sample_kappa: FloatArray
    start_mm: FloatArray
    iterations: int
    evaluations: int
    spread: StartsSpread | None = None
    path_mm: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    stop_reason: str = ""

    def evidence(self) -> dict[str, Any]:
        """How the optimum was reached (best sample, descent steps or the starts' agreement),
        as data and as one line of text (``text``)."""
        n = len(self.sample_kappa)
        best_sample = float(np.min(self.sample_kappa))
        if self.spread is None:
            return {
                "best_sample_kappa": best_sample,
                "descent_steps": self.iterations,
                "stop_reason": self.stop_reason,
                "text": (
                    f"paper method: best of {n} sampled origins kappa {best_sample:.1f}, then "
                    f"{self.iterations} steepest-descent steps to kappa {self.kappa:.1f} "
                    f"(stopped: {self.stop_reason})"
                ),
            }
        sp = self.spread
        return {
            "best_sample_kappa": best_sample,
            "starts": sp.n_starts,
            "starts_agreeing": sp.n_agree,
            "agree_spread_mm": sp.agree_spread_mm,
            "local_minima": sp.n_minima,
            "start_kappas": sp.kappas.tolist(),
            "text": (
                f"global method: {sp.n_agree} of {sp.n_starts} starts ended within 0.1 % of the "
                f"best kappa, their descents within {sp.agree_spread_mm:.2g} mm of the optimum; "
                f"{sp.n_minima} distinct local minim{'um' if sp.n_minima == 1 else 'a'} found "
                f"(best of {n} samples: {best_sample:.1f})"
            ),
        }


def _check_rank(rig: Rig) -> None:
    from ldvtool.core.conditions import numerical_rank

    # rank(A(c)) = rank(A(0) T(c)) and T is invertible: no origin changes the rank
    rank = numerical_rank(rig.matrix())
    if rig.n_beams < 6 or rank < 6:
        raise ValueError(f"rank(A) = {rank} < 6 at every origin")


def _sample_box(
    rig: Rig, box: Box | None, n_samples: int, seed: int | None
) -> tuple[Box, np.random.Generator, FloatArray, FloatArray]:
    """Where both optimisers start: the box (default :meth:`Box.paper`), the generator seeded
    by ``seed`` (for further draws), ``n_samples`` origins drawn in the box (M, 3) mm, and
    kappa at each of them (M,)."""
    box = box or Box.paper()
    rng = np.random.default_rng(seed)
    samples = box.sample(rng, n_samples)
    return box, rng, samples, np.asarray(kappa_at(rig, samples), dtype=np.float64)


def paper_method(
    rig: Rig,
    box: Box | None = None,
    *,
    n_samples: int = PAPER_SAMPLES,
    kappa_tol: float = PAPER_KAPPA_TOL,
    seed: int | None = 0,
    max_iterations: int = 10_000,
) -> OriginResult:
    """The paper's procedure (Sec. 3.4): box sampling, then steepest descent on kappa.

    Each descent step minimises kappa along ``-grad kappa`` (a bracketing line search
    followed by Brent's method); the descent stops when a step lowers kappa by less than
    ``kappa_tol``, or when no step along the gradient lowers it.

    Parameters
    ----------
    rig:
        A rig that can sense 6 DOF (``ValueError`` otherwise).
    box:
        Where to sample (default :meth:`Box.paper`).
    n_samples:
        Origins drawn in the box (the paper: 1000).
    kappa_tol:
        The stopping rule (the paper: 10).
    seed:
        Seed of the sampling.
    """
    from scipy.optimize import minimize_scalar

    _check_rank(rig)
    if n_samples < 1:
        raise ValueError("n_samples must be at least 1")
    box, _, samples, sample_kappa = _sample_box(rig, box, n_samples, seed)
    m = line_moments(rig.points_mm, rig.directions)
    lv = rig.directions
    start = samples[int(np.argmin(sample_kappa))]

    def kappa(c: FloatArray) -> float:
        return float(kappa_of_stack(matrices_at(m, lv, c)))

    c = start.copy()
    k = kappa(c)
    path = [c.copy()]
    evaluations = 0
    step = float(np.min(box.size_mm)) / 100.0
    iterations = 0
    stop_reason = "iteration limit"
    while iterations < max_iterations:
        _, grad = log_kappa_and_gradient(m, lv, c)
        gnorm = float(np.linalg.norm(grad))
        if not np.isfinite(gnorm) or gnorm == 0.0:
            stop_reason = "no descent along the gradient"
            break
        direction = -grad / gnorm

        def along(t: float, c: FloatArray = c, direction: FloatArray = direction) -> float:
            return kappa(c + t * direction)

        # bracket the minimum along the ray, then refine it
        hi = step
        f_hi = along(hi)
        evaluations += 1
        while f_hi < k and hi < 1e7:
            hi *= 2.0
            f_hi = along(hi)
            evaluations += 1
        res = minimize_scalar(along, bounds=(0.0, hi), method="bounded", options={"xatol": 1e-6})
        evaluations += int(res.nfev)
        t = float(res.x)
        k_new = float(res.fun)
        if not k_new < k:
            stop_reason = "no descent along the gradient"
            break
        iterations += 1
        c = c + t * direction
        path.append(c.copy())
        step = max(t, 1e-3)
        change = k - k_new
        k = k_new
        if change < kappa_tol:
            stop_reason = "kappa change below tolerance"
            break
    return OriginResult(
        method="paper",
        origin_mm=c,
        kappa=k,
        samples_mm=samples,
        sample_kappa=sample_kappa,
        start_mm=start,
        iterations=iterations,
        evaluations=evaluations,
        path_mm=np.array(path),
        stop_reason=stop_reason,
    )


def _diverse_best(points: FloatArray, values: FloatArray, n: int, min_dist: float) -> list[int]:
    """Indices of up to ``n`` lowest values whose points are at least ``min_dist`` apart."""
    chosen: list[int] = []
    for idx in np.argsort(values):
        if not np.isfinite(values[idx]):
            break
        p = points[idx]
        if all(np.linalg.norm(p - points[j]) >= min_dist for j in chosen):
            chosen.append(int(idx))
            if len(chosen) == n:
                break
    return chosen


def _nelder_mead(
    m: FloatArray, lv: FloatArray, start: FloatArray, scale_mm: float
) -> tuple[FloatArray, float, int, int]:
    """Nelder-Mead on log kappa from ``start``, restarted once from its end.

    Returns the end point (3,) mm, kappa there, iterations and evaluations.
    """
    from scipy.optimize import minimize

    def f(c: FloatArray) -> float:
        A = np.hstack([m + np.cross(lv, c), lv])
        s = np.linalg.svd(A, compute_uv=False)
        return float(np.log(s[0] / s[-1])) if s[-1] > s[0] * 1e-15 else 1e6

    x = np.asarray(start, dtype=np.float64)
    nit = nfev = 0
    for scale in (scale_mm, scale_mm / 20.0):
        simplex = np.vstack([x, x + scale * np.eye(3)])
        res = minimize(
            f,
            x,
            method="Nelder-Mead",
            options={"initial_simplex": simplex, "xatol": 1e-5, "fatol": 1e-12, "maxiter": 3000},
        )
        x = np.asarray(res.x, dtype=np.float64)
        nit += int(res.nit)
        nfev += int(res.nfev)
    return x, float(np.exp(f(x))), nit, nfev


def global_method(
    rig: Rig,
    box: Box | None = None,
    *,
    n_samples: int = 4000,
    n_starts: int = 10,
    seed: int | None = 0,
    extra_starts_mm: Sequence[ArrayLike] = (),
) -> OriginResult:
    """Multi-start minimisation of log kappa(A(c)), reporting the spread of the starts.

    ``n_samples`` origins in the box are evaluated at once (batched SVD). The starts are the
    best samples, kept at least a tenth of the box's smallest edge apart (half of the starts),
    random samples (the other half, to probe other basins), the closed-form variance-optimal
    origin, the rig's own origin and ``extra_starts_mm``. All starts descend at once (batched
    quasi-Newton on log kappa, :func:`refine_origins_stack`; unbounded, so the optimum may lie
    outside the box); end points closer than :data:`MERGE_FRACTION` of the box's smallest edge
    are grouped, and each group is polished by Nelder-Mead (robust where kappa has a kink),
    restarted once with a smaller simplex. The best end point is the result;
    :class:`StartsSpread` says how many starts agree.

    Parameters
    ----------
    rig:
        A rig that can sense 6 DOF (``ValueError`` otherwise).
    box, seed:
        Where to sample (default :meth:`Box.paper`), and the seed of the sampling.
    n_samples, n_starts:
        Box samples, and starts drawn from them (plus the variance optimum and the rig origin).
    extra_starts_mm:
        More (3,) start points, mm.
    """
    _check_rank(rig)
    if n_samples < 1 or n_starts < 1:
        raise ValueError("n_samples and n_starts must be at least 1")
    box, rng, samples, sample_kappa = _sample_box(rig, box, n_samples, seed)
    m = line_moments(rig.points_mm, rig.directions)
    lv = rig.directions
    n_best = max(1, (n_starts + 1) // 2)
    best_idx = _diverse_best(samples, sample_kappa, n_best, float(np.min(box.size_mm)) / 10.0)
    others = np.setdiff1d(np.arange(n_samples), best_idx)
    rand_idx = rng.choice(others, size=min(n_starts - len(best_idx), len(others)), replace=False)
    starts = [samples[i] for i in best_idx] + [samples[i] for i in rand_idx]
    starts.append(variance_optimal_origin(rig).origin_mm)
    starts.append(rig.origin_mm)
    starts.extend(as_vector3(s, "start") for s in extra_starts_mm)
    starts_arr = np.array(starts)
    scale = float(np.min(box.size_mm)) / 10.0
    # all starts at once: batched quasi-Newton descent on log kappa
    S = len(starts_arr)
    m_s = np.broadcast_to(m, (S, *m.shape))
    lv_s = np.broadcast_to(lv, (S, *lv.shape))
    descent_ends, _ = refine_origins_stack(m_s, lv_s, starts_arr, iterations=60, step_mm=scale)
    # then Nelder-Mead (robust at kinks of kappa) once per group of end points closer than
    # MERGE_FRACTION of the box's smallest edge, taken for every start of the group
    merge_mm = MERGE_FRACTION * float(np.min(box.size_mm))
    groups: list[list[int]] = []
    k_desc = kappa_of_stack(matrices_at(m, lv, descent_ends))
    for i in np.argsort(k_desc):
        for g in groups:
            if np.linalg.norm(descent_ends[i] - descent_ends[g[0]]) < merge_mm:
                g.append(int(i))
                break
        else:
            groups.append([int(i)])
    ends_arr = np.empty_like(starts_arr)
    kappas_arr = np.empty(S)
    nit = nfev = 0
    for g in groups:
        x, k, it, fe = _nelder_mead(m, lv, descent_ends[g[0]], merge_mm)
        ends_arr[g] = x
        kappas_arr[g] = k
        nit += it
        nfev += fe
    best = int(np.argmin(kappas_arr))
    k_best = float(kappas_arr[best])
    agree = kappas_arr <= k_best * (1.0 + AGREE_RTOL)
    spread_mm = float(np.max(np.linalg.norm(descent_ends[agree] - ends_arr[best], axis=1)))
    distinct: list[float] = []
    for k in np.sort(kappas_arr[np.isfinite(kappas_arr)]):
        if not distinct or k > distinct[-1] * (1.0 + AGREE_RTOL):
            distinct.append(float(k))
    spread = StartsSpread(
        starts_mm=starts_arr,
        ends_mm=ends_arr,
        kappas=kappas_arr,
        n_agree=int(np.sum(agree)),
        agree_spread_mm=spread_mm,
        n_minima=len(distinct),
    )
    return OriginResult(
        method="global",
        origin_mm=ends_arr[best],
        kappa=k_best,
        samples_mm=samples,
        sample_kappa=sample_kappa,
        start_mm=starts_arr[best],
        iterations=nit,
        evaluations=nfev,
        spread=spread,
    )


def _log_kappa_gram(
    m: FloatArray, lv: FloatArray, c: FloatArray, with_gradient: bool
) -> tuple[FloatArray, FloatArray | None]:
    """log kappa (and its gradient) from the eigenvalues of A^T A (faster than SVD in bulk)."""
    A = matrices_at(m, lv, c)
    M = np.swapaxes(A, -1, -2) @ A
    if not with_gradient:
        lam = np.linalg.eigvalsh(M)
        with np.errstate(divide="ignore", invalid="ignore"):
            logk = 0.5 * (np.log(lam[..., -1]) - np.log(np.maximum(lam[..., 0], 0.0)))
        return np.asarray(np.nan_to_num(logk, nan=np.inf), dtype=np.float64), None
    lam, V = np.linalg.eigh(M)
    lam = np.maximum(lam, 1e-300)

    def dlog(k: int) -> FloatArray:
        v = V[..., :, k]
        u = np.einsum("...ij,...j->...i", A, v)  # s_k u_k
        dlam = 2.0 * np.einsum("...i,...ij->...j", u, np.cross(v[..., None, :3], lv))
        return np.asarray(dlam / lam[..., k, None], dtype=np.float64)

    # kappa has kinks where the extreme eigenvalues of A^T A are double; there the steepest
    # descent direction is the shortest vector in the hull of the two branches' gradients
    g_top = _min_norm_pair(dlog(-1), dlog(-2), lam[..., -2] > lam[..., -1] * (1 - KINK_RTOL))
    g_bot = _min_norm_pair(-dlog(0), -dlog(1), lam[..., 1] < lam[..., 0] * (1 + KINK_RTOL))
    logk = 0.5 * (np.log(lam[..., -1]) - np.log(lam[..., 0]))
    return np.asarray(logk, dtype=np.float64), 0.5 * (g_top + g_bot)


def _min_norm_pair(g1: FloatArray, g2: FloatArray, kinked: NDArray[np.bool_]) -> FloatArray:
    """g1 where not ``kinked``, else the point of the segment [g1, g2] closest to 0, (..., 3)."""
    diff = g1 - g2
    dd = np.einsum("...j,...j->...", diff, diff)
    with np.errstate(divide="ignore", invalid="ignore"):
        theta = np.clip(-np.einsum("...j,...j->...", g2, diff) / dd, 0.0, 1.0)
    theta = np.where(kinked & (dd > 0), theta, 1.0)
    return np.asarray(theta[..., None] * g1 + (1 - theta[..., None]) * g2, dtype=np.float64)


def refine_origins_stack(
    moments_mm: ArrayLike,
    directions: ArrayLike,
    origins_mm: ArrayLike,
    *,
    iterations: int = 25,
    step_mm: float = 50.0,
) -> tuple[FloatArray, FloatArray]:
    """Lower kappa for many rigs at once: batched quasi-Newton (BFGS) descent on log kappa.

    Each of the K problems (stacked on the first axis) keeps its own inverse-Hessian estimate
    and step: a step that lowers log kappa enough (Armijo) is taken and updates the estimate;
    one that does not is cut to 0.3 times its length and tried again at the next iteration, so
    kappa never increases. The first step is ``step_mm`` long. Used by the design studies,
    where thousands of rigs are refined together; for one rig use :func:`global_method`,
    which is slower and more thorough.

    Parameters
    ----------
    moments_mm, directions:
        (K, N, 3) line moments (mm) and unit directions.
    origins_mm:
        (K, 3) start origins, mm.
    iterations:
        Iterations (each one batched kappa evaluation, plus gradients where a step was taken).
    step_mm:
        Length of the first step, mm.

    Returns
    -------
    origins (K, 3) mm and their kappa (K,).
    """
    m = np.asarray(moments_mm, dtype=np.float64)
    lv = np.asarray(directions, dtype=np.float64)
    c = np.array(origins_mm, dtype=np.float64, copy=True)
    K = c.shape[0]
    logk, grad = _log_kappa_gram(m, lv, c, True)
    assert grad is not None
    eye = np.broadcast_to(np.eye(3), (K, 3, 3))

    def scaled_identity(g: FloatArray) -> FloatArray:
        gn = np.linalg.norm(g, axis=-1)
        scale = np.where(np.isfinite(gn) & (gn > 0), step_mm / np.where(gn > 0, gn, 1.0), 0.0)
        return np.asarray(eye * scale[:, None, None], dtype=np.float64)

    H = scaled_identity(grad)
    t = np.ones(K)
    for _ in range(iterations):
        p = -np.einsum("kij,kj->ki", H, grad)
        slope = np.einsum("ki,ki->k", grad, p)
        uphill = ~(slope < 0)
        if np.any(uphill):  # lost the descent direction: restart from steepest descent
            H[uphill] = scaled_identity(grad[uphill])
            p[uphill] = -np.einsum("kij,kj->ki", H[uphill], grad[uphill])
            slope[uphill] = np.einsum("ki,ki->k", grad[uphill], p[uphill])
        ok = np.isfinite(slope) & (slope < 0)
        trial = c + t[:, None] * p
        logk_t, _ = _log_kappa_gram(m, lv, trial, False)
        accept = ok & (logk_t <= logk + 1e-4 * t * slope)
        t = np.where(accept, 1.0, t * 0.3)
        if not np.any(accept):
            continue
        idx = np.flatnonzero(accept)
        s_step = trial[idx] - c[idx]
        logk_n, grad_n = _log_kappa_gram(m[idx], lv[idx], trial[idx], True)
        assert grad_n is not None
        y = grad_n - grad[idx]
        sy = np.einsum("ki,ki->k", s_step, y)
        upd = sy > 1e-12 * np.linalg.norm(s_step, axis=-1) * np.linalg.norm(y, axis=-1)
        if np.any(upd):
            j = idx[upd]
            s_u, y_u, rho = s_step[upd], y[upd], 1.0 / sy[upd]
            V = eye[: len(j)] - rho[:, None, None] * np.einsum("ki,kj->kij", s_u, y_u)
            H[j] = np.einsum("kij,kjl,kml->kim", V, H[j], V) + rho[:, None, None] * np.einsum(
                "ki,kj->kij", s_u, s_u
            )
        c[idx] = trial[idx]
        logk[idx] = logk_n
        grad[idx] = grad_n
    return c, np.exp(logk)


# ----------------------------------------------------------------------------- the choice

#: What :func:`choose_origin` can minimise: kappa (the paper) or tr Cov(v) (closed form).
OBJECTIVES = ("condition", "variance")
#: The optimisers of kappa.
METHODS = ("paper", "global")


@dataclass(frozen=True)
class OriginCandidate:
    """One origin in the comparison of :func:`choose_origin`.

    Attributes
    ----------
    label:
        ``stored origin``, ``kappa optimum, <method>`` or ``variance optimum``.
    origin_mm:
        (3,) c, mm, calibration frame.
    kappa:
        kappa(A(c)), mm with rad/s.
    trace_cov_v_mm2_s2:
        tr Cov(v at c), (mm/s)^2, for the beam noise given.
    sigma:
        (6,) predicted 1-sigma error per DOF at c: rad/s for w, mm/s for v.
    """

    label: str
    origin_mm: FloatArray
    kappa: float
    trace_cov_v_mm2_s2: float
    sigma: FloatArray


@dataclass(frozen=True)
class OriginChoice:
    """The stored origin, the kappa optimum and the variance optimum side by side, and the
    one chosen by the objective.

    Attributes
    ----------
    objective, method:
        As given to :func:`choose_origin`.
    search:
        The kappa search (box samples, starts, descent).
    variance:
        The closed-form variance optimum.
    candidates:
        Stored origin, kappa optimum, variance optimum, in this order.
    chosen:
        Index in ``candidates`` of the optimum of ``objective`` (1 or 2).
    """

    objective: str
    method: str
    search: OriginResult
    variance: VarianceOptimum
    candidates: tuple[OriginCandidate, ...]
    chosen: int

    @property
    def origin_mm(self) -> FloatArray:
        """(3,) the chosen origin, mm."""
        return self.candidates[self.chosen].origin_mm

    @property
    def kappa_before(self) -> float:
        """kappa at the stored origin."""
        return self.candidates[0].kappa

    @property
    def kappa_after(self) -> float:
        """kappa at the chosen origin."""
        return self.candidates[self.chosen].kappa

    def provenance(self, rig: Rig, box: Box, seed: int | None) -> dict[str, Any]:
        """What a calibration file's provenance records of this choice."""
        return {
            "objective": self.objective,
            "method": self.method if self.objective == "condition" else "closed form",
            "kappa_before": round(self.kappa_before, 3),
            "kappa_after": round(self.kappa_after, 3),
            "origin_before_mm": [round(float(x), 6) for x in rig.origin_mm],
            "box_centre_mm": [float(x) for x in box.centre_mm],
            "box_size_mm": [float(x) for x in box.size_mm],
            "seed": seed,
        }


def choose_origin(
    rig: Rig,
    box: Box,
    *,
    objective: str = "condition",
    method: str = "global",
    n_samples: int | None = None,
    n_starts: int = 10,
    kappa_tol: float = PAPER_KAPPA_TOL,
    seed: int | None = 0,
    noise_mm_s: float = 1.0,
) -> OriginChoice:
    """Search the kappa optimum with ``method`` in ``box``, compute the variance optimum, and
    compare both with the rig's stored origin.

    Parameters
    ----------
    rig:
        The rig (rank 6).
    box:
        Where origins are sampled.
    objective:
        ``condition`` (kappa, Eq. 14) or ``variance`` (tr Cov(v)): which optimum is chosen.
    method:
        ``global`` (:func:`global_method`) or ``paper`` (:func:`paper_method`).
    n_samples:
        Origins sampled in the box (default: 1000 for paper, 4000 for global).
    n_starts:
        Local searches of the global method.
    kappa_tol:
        The paper method's stopping tolerance on kappa.
    seed:
        Seed of the sampling.
    noise_mm_s:
        1-sigma noise of each beam, mm/s, for the traces and sigmas.
    """
    from ldvtool.core.solver import predicted_sigma

    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if method == "paper":
        search = paper_method(
            rig, box, n_samples=n_samples or PAPER_SAMPLES, kappa_tol=kappa_tol, seed=seed
        )
    elif method == "global":
        search = global_method(rig, box, n_samples=n_samples or 4000, n_starts=n_starts, seed=seed)
    else:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    var_opt = variance_optimal_origin(rig, noise_mm_s)
    candidates = tuple(
        OriginCandidate(
            label,
            np.asarray(c, dtype=np.float64),
            float(kappa_at(rig, c)),
            translational_trace(rig, c, noise_mm_s),
            predicted_sigma(rig.matrix(c), noise_mm_s),
        )
        for label, c in (
            ("stored origin", rig.origin_mm),
            (f"kappa optimum, {method}", search.origin_mm),
            ("variance optimum", var_opt.origin_mm),
        )
    )
    return OriginChoice(
        objective, method, search, var_opt, candidates, 1 if objective == "condition" else 2
    )
