"""How a calibration's uncertainty reaches every twist and pose: the line error model.

Each beam's line has four error parameters ``theta_i = (a1, a2, s1, s2)``: a tilt of the
direction ``l_i`` by the angles ``a1, a2`` (rad) towards the two axes ``e1, e2`` perpendicular
to it (:func:`ldvtool.core.se3.perpendicular_basis`), about the line's stored point ``o_i``, and
a shift of that point by ``s1, s2`` (mm) along the same axes (:func:`perturbed_rig`; a shift
along the line changes nothing, Eq. 4). Their covariance ``Sigma_i`` (4, 4) comes from

- the ``covariance`` that ``calibrate`` stores per beam, (6, 6) of ``(o_i at z = 0 [mm], l_i)``,
  projected to first order: ``a_k = e_k . dl``, ``s_k = e_k . do`` at the z = 0 point, moved to
  the beam's point (:func:`line_covariance_from_stored`);
- or, for a beam ``refine`` moved, its ``refined`` 1-sigmas (``direction_sigma_deg``,
  ``position_sigma_mm``: the length of each pair, split evenly over its two axes) or its
  ``refined.covariance`` (4, 4) when it wrote one;
- or else a stated default (:data:`DEFAULT_DIRECTION_SIGMA_DEG`,
  :data:`DEFAULT_POSITION_SIGMA_MM` per axis), named in a warning.

The camera frame's own rotation (1-sigma ``sigma_phi`` from the principal point, about the
camera's x and y axes) turns every beam and the computation origin together by ``phi``; it
adds three parameters shared by all beams.

Propagation (first order). With the beam values ``b = A X`` of the true twist, the twist solved
with the calibrated lines is ``A(theta)^+ b``, so ``dX = M(X) theta`` with

    M(X) = -A^+ dA/dtheta X        (6, 4N), column (i, k): -p_i (g_ik . X),

``p_i`` the column i of ``A^+`` and ``g_ik = d a_i / d theta_ik`` (6,) the derivative of row i
of A: ``[(o_i - c) x e_k, e_k]`` for a tilt, ``[e_k x l_i, 0]`` for a shift. The frame rotation
gives ``dX = (phi x w, phi x v)``. Then

    Cov_cal(X) = M(X) Sigma_theta M(X)^T = sum_i (X^T Q_i X) p_i p_i^T + M_phi Sigma_phi M_phi^T,

with ``Q_i = G_i^T Sigma_i G_i`` (6, 6): ``X^T Q_i X`` is the variance of beam i's own error
``da_i . X``, and the share of beam i in DOF j is ``(X^T Q_i X) p_ij^2 / Cov_cal_jj``. ``M(X)`` is
linear in X, so over twists with second moment ``S = E[X X^T]`` the expected covariance is
``sum_i tr(Q_i S) p_i p_i^T`` plus the frame's part (:func:`expected_covariance`).

A calibration error is the same at every sample, so it does not average out: the pose drift
``eps`` (left perturbation, ``G_est = exp(eps^) G``) after the recording is
``sum_k dt_k Ad(G_K G_k^-1) M(Xbar_k) theta`` on the trapezoid steps of
:func:`ldvtool.core.se3.integrate_twists` (:func:`drift_jacobian`).

Units: rad/s and mm/s for twists, rad and mm for the parameters, rad and mm for the drift.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray
from ldvtool.core.model import DOF_NAMES, Beam, Rig
from ldvtool.core.se3 import perpendicular_basis

#: Error parameters per beam: two direction angles (rad) and two perpendicular shifts (mm).
PARAMS_PER_BEAM = 4
#: The default 1-sigma of a beam's direction, per axis (deg), where the file gives none.
DEFAULT_DIRECTION_SIGMA_DEG = 0.05
#: The default 1-sigma of a beam's line position, per axis (mm), where the file gives none.
DEFAULT_POSITION_SIGMA_MM = 0.5
#: A stored covariance's correlation matrix may have eigenvalues down to minus this (rounding).
PSD_TOLERANCE = 1e-6
#: Keys of a calibration 1-sigma or budget entry (those of ``inspect --json``'s ``sigma``).
SIGMA_KEYS = ("wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
#: Where each beam's covariance came from.
SOURCES = ("covariance", "refined", "default")


class CovarianceError(ValueError):
    """A beam's stored uncertainty is unusable.

    Attributes
    ----------
    index, beam_id:
        The beam's position in the file's list and its id.
    key:
        The key at fault (``covariance`` or ``refined``).
    problem:
        What is wrong, in words.
    """

    def __init__(self, index: int, beam_id: int, key: str, problem: str) -> None:
        self.index, self.beam_id, self.key, self.problem = index, beam_id, key, problem
        super().__init__(f"beams[{index}].{key}: beam {beam_id}: {problem}")


def perturbed_rig(rig: Rig, theta: ArrayLike) -> Rig:
    """The rig with each beam's line moved by its four parameters (see the module docstring).

    Parameters
    ----------
    rig:
        N beams.
    theta:
        (N, 4) or (4N,) per beam: direction angles a1, a2 (rad), shifts s1, s2 (mm).
    """
    th = np.asarray(theta, dtype=np.float64).reshape(rig.n_beams, PARAMS_PER_BEAM)
    beams = []
    for b, (a1, a2, s1, s2) in zip(rig.beams, th, strict=True):
        e1, e2 = perpendicular_basis(b.direction)
        d = b.direction + math.tan(a1) * e1 + math.tan(a2) * e2
        beams.append(Beam(b.id, b.point_mm + s1 * e1 + s2 * e2, d, dict(b.extra)))
    return rig.with_beams(beams)


def _z0_point(beam: Beam) -> FloatArray:
    lz = beam.direction[2]
    if abs(lz) < 1e-9:
        return beam.point_mm.copy()
    return np.asarray(beam.point_mm - beam.point_mm[2] / lz * beam.direction, dtype=np.float64)


def stored_covariance_problem(value: Any) -> str | None:
    """What is wrong with a stored ``covariance`` entry (None when it is usable).

    It must be a 6 x 6 list of finite numbers, symmetric (to 1e-9 relative) and positive
    semi-definite (its correlation matrix's eigenvalues above -:data:`PSD_TOLERANCE`; rows of
    zeros, such as that of the z = 0 point's z, are allowed).
    """
    try:
        C = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        return "expected a 6 x 6 list of numbers"
    if C.shape != (6, 6):
        return f"expected a 6 x 6 matrix, got shape {' x '.join(map(str, C.shape)) or 'scalar'}"
    if not np.all(np.isfinite(C)):
        return "contains NaN or infinite numbers"
    scale = float(np.max(np.abs(C))) or 1.0
    asym = float(np.max(np.abs(C - C.T)))
    if asym > 1e-9 * scale:
        i, j = np.unravel_index(int(np.argmax(np.abs(C - C.T))), C.shape)
        return f"not symmetric (entries [{i}][{j}] and [{j}][{i}] differ by {asym:.3g})"
    d = np.diag(C)
    if np.any(d < 0):
        return f"a negative variance on the diagonal ({float(d.min()):.3g})"
    live = d > 1e-300
    s = np.sqrt(d[live])
    corr = C[np.ix_(live, live)] / np.outer(s, s)
    if live.any() and float(np.linalg.eigvalsh(0.5 * (corr + corr.T))[0]) < -PSD_TOLERANCE:
        return "not positive semi-definite (a negative eigenvalue)"
    if np.any(np.abs(C[~live]) > 1e-9 * scale):
        return "not positive semi-definite (a zero variance with non-zero covariances)"
    return None


def line_covariance_from_stored(beam: Beam, stored: ArrayLike) -> FloatArray:
    """(4, 4) covariance of the beam's ``(a1, a2, s1, s2)`` (rad, mm) from the stored (6, 6)
    covariance of ``(point at z = 0 [mm], unit direction)``.

    To first order a change ``(do, dl)`` of the stored line is ``a_k = e_k . dl`` and, at the z = 0
    point, ``s_k = e_k . do`` (a move along the line changes nothing); at the beam's own point
    ``o + t l`` the shift is ``s_k + t a_k``.
    """
    C6 = np.asarray(stored, dtype=np.float64).reshape(6, 6)
    e1, e2 = perpendicular_basis(beam.direction)
    t = float((beam.point_mm - _z0_point(beam)) @ beam.direction)
    J = np.zeros((4, 6))
    J[0, 3:], J[1, 3:] = e1, e2
    J[2, :3], J[3, :3] = e1, e2
    J[2, 3:], J[3, 3:] = t * e1, t * e2
    out = J @ C6 @ J.T
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


def line_covariance_from_sigmas(direction_sigma_deg: float, position_sigma_mm: float) -> FloatArray:
    """(4, 4) diagonal covariance of ``(a1, a2, s1, s2)`` from a direction's and a position's
    1-sigma given as the length of each pair (refine's ``refined`` entry): each axis takes
    half of the variance."""
    va = math.radians(direction_sigma_deg) ** 2 / 2
    vs = position_sigma_mm**2 / 2
    return np.diag([va, va, vs, vs]).astype(np.float64)


def default_line_covariance(
    direction_sigma_deg: float = DEFAULT_DIRECTION_SIGMA_DEG,
    position_sigma_mm: float = DEFAULT_POSITION_SIGMA_MM,
) -> FloatArray:
    """(4, 4) the default covariance of ``(a1, a2, s1, s2)``: these 1-sigmas on each axis."""
    va, vs = math.radians(direction_sigma_deg) ** 2, position_sigma_mm**2
    return np.diag([va, va, vs, vs]).astype(np.float64)


def _positive(value: Any) -> bool:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )


def beam_line_covariance(beam: Beam, index: int = 0) -> tuple[FloatArray | None, str]:
    """(4, 4) covariance of one beam's ``(a1, a2, s1, s2)`` from what its file entry holds, and
    its source (:data:`SOURCES`); ``(None, "default")`` when it holds none.

    A ``refined`` entry wins over ``covariance`` (that is of the chessboard line, before refine
    moved it). Raises :class:`CovarianceError` naming the beam when the entry is unusable.
    """
    refined = beam.extra.get("refined")
    if refined is not None:
        if not isinstance(refined, Mapping):
            raise CovarianceError(index, beam.id, "refined", "expected a mapping")
        if refined.get("covariance") is not None:
            C = np.array(refined["covariance"], dtype=np.float64, ndmin=2)
            ok = C.shape == (4, 4) and np.all(np.isfinite(C)) and np.allclose(C, C.T)
            if not ok or float(np.linalg.eigvalsh(C)[0]) < -PSD_TOLERANCE * float(
                np.max(np.abs(np.diag(C)))
            ):
                raise CovarianceError(
                    index, beam.id, "refined.covariance", "expected a symmetric PSD 4 x 4 matrix"
                )
            return C, "refined"
        sd, sp = refined.get("direction_sigma_deg"), refined.get("position_sigma_mm")
        if sd is not None or sp is not None:
            sig: list[float] = []
            for key, v in (("direction_sigma_deg", sd), ("position_sigma_mm", sp)):
                if not _positive(v):
                    raise CovarianceError(
                        index, beam.id, f"refined.{key}", f"expected a positive number, got {v!r}"
                    )
                sig.append(float(v))  # type: ignore[arg-type]
            return line_covariance_from_sigmas(*sig), "refined"
    stored = beam.extra.get("covariance")
    if stored is None:
        return None, "default"
    problem = stored_covariance_problem(stored)
    if problem is not None:
        raise CovarianceError(index, beam.id, "covariance", problem)
    return line_covariance_from_stored(beam, stored), "covariance"


@dataclass
class ErrorModel:
    """The calibration's uncertainty in the line parameters of a rig: the calibrated ``rig``
    (N beams, computation origin c), ``line_covariance`` (N, 4, 4), the covariance of each
    beam's ``(a1, a2, s1, s2)`` (rad^2, mm^2), ``sources`` (N,), where each came from
    (:data:`SOURCES`), ``frame_covariance`` (3, 3), that of the camera frame's rotation vector
    (rad^2; zeros when unknown), and ``warnings``: the beams that took the default, in one
    line."""

    rig: Rig
    line_covariance: FloatArray
    sources: tuple[str, ...]
    frame_covariance: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    warnings: list[str] = field(default_factory=list)

    @property
    def has_frame(self) -> bool:
        return bool(np.any(self.frame_covariance != 0))

    @property
    def n_params(self) -> int:
        """4N, plus 3 with the frame rotation."""
        return PARAMS_PER_BEAM * self.rig.n_beams + (3 if self.has_frame else 0)

    def parameter_covariance(self) -> FloatArray:
        """(P, P) block-diagonal covariance of all parameters (beams in order, then the frame)."""
        n = self.rig.n_beams
        P = self.n_params
        out = np.zeros((P, P))
        for i in range(n):
            s = slice(PARAMS_PER_BEAM * i, PARAMS_PER_BEAM * (i + 1))
            out[s, s] = self.line_covariance[i]
        if self.has_frame:
            out[-3:, -3:] = self.frame_covariance
        return out

    def pinv(self) -> FloatArray:
        """(6, N) ``A^+`` of the whole rig at its origin."""
        from ldvtool.core.solver import pseudo_inverse

        return pseudo_inverse(self.rig.matrix())

    def row_gradients(self) -> FloatArray:
        """(N, 4, 6) ``g_ik = d a_i / d theta_ik``: the derivative of row i of A(c)."""
        return row_gradients(self.rig)

    def beam_forms(self) -> FloatArray:
        """(N, 6, 6) ``Q_i = G_i^T Sigma_i G_i``: ``X^T Q_i X`` is beam i's error variance."""
        G = self.row_gradients()
        return np.asarray(np.einsum("nke,nkl,nlf->nef", G, self.line_covariance, G))

    def tensor(self) -> FloatArray:
        """(6, P, 6) ``T`` with ``M(X)[a, p] = sum_e T[a, p, e] X_e``."""
        n = self.rig.n_beams
        pinv, G = self.pinv(), self.row_gradients()
        T = np.zeros((6, self.n_params, 6))
        T[:, : PARAMS_PER_BEAM * n, :] = -np.einsum("an,nke->anke", pinv, G).reshape(
            6, PARAMS_PER_BEAM * n, 6
        )
        if self.has_frame:
            T[:, -3:, :] = _FRAME_TENSOR
        return T


def _frame_tensor() -> FloatArray:
    """(6, 3, 6): ``dX = (phi x w, phi x v) = sum_e T[:, c, e] X_e phi_c``."""
    eps = np.zeros((3, 3, 3))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eps[a, b, c], eps[a, c, b] = 1.0, -1.0
    T = np.zeros((6, 3, 6))
    # (phi x w)_a = eps[a, c, e] phi_c w_e
    T[:3, :, :3] = eps
    T[3:, :, 3:] = eps
    return T


_FRAME_TENSOR = _frame_tensor()


def row_gradients(rig: Rig) -> FloatArray:
    """(N, 4, 6) derivatives of the rows ``a_i = [(o_i - c) x l_i, l_i]`` of A(c) by each
    beam's ``(a1, a2, s1, s2)`` at zero: ``[(o_i - c) x e_k, e_k]`` and ``[e_k x l_i, 0]``."""
    G = np.zeros((rig.n_beams, PARAMS_PER_BEAM, 6))
    c = rig.origin_mm
    for i, b in enumerate(rig.beams):
        for k, e in enumerate(perpendicular_basis(b.direction)):
            G[i, k, :3] = np.cross(b.point_mm - c, e)
            G[i, k, 3:] = e
            G[i, 2 + k, :3] = np.cross(e, b.direction)
    return G


def error_model(
    rig: Rig,
    *,
    frame_rotation_sigma_deg: float | None = None,
    default_direction_sigma_deg: float = DEFAULT_DIRECTION_SIGMA_DEG,
    default_position_sigma_mm: float = DEFAULT_POSITION_SIGMA_MM,
    scale: Mapping[int, float] | None = None,
) -> ErrorModel:
    """The error model of a calibrated rig, from what each beam's entry holds.

    Parameters
    ----------
    rig:
        The rig, with each beam's file entry in ``Beam.extra`` (``covariance``, ``refined``).
    frame_rotation_sigma_deg:
        The camera frame's rotation 1-sigma (deg, the length over its x and y axes), as
        ``calibrate`` reports it; None or NaN: not counted.
    default_direction_sigma_deg, default_position_sigma_mm:
        Per-axis 1-sigmas of the beams whose entry holds no uncertainty (named in the warning).
    scale:
        Optional beam id -> factor on that beam's 1-sigmas (a what-if: "this beam 5 x worse").

    Raises
    ------
    CovarianceError
        A beam's ``covariance`` or ``refined`` entry is unusable (naming the beam).
    """
    covs, sources, missing = [], [], []
    for k, b in enumerate(rig.beams):
        C, src = beam_line_covariance(b, k)
        if C is None:
            C = default_line_covariance(default_direction_sigma_deg, default_position_sigma_mm)
            missing.append(b.id)
        f = (scale or {}).get(b.id, 1.0)
        covs.append(C * f * f)
        sources.append(src)
    warnings = []
    if missing:
        warnings.append(
            f"{'beam' if len(missing) == 1 else 'beams'} {', '.join(map(str, missing))}: no "
            "covariance in the calibration file (calibrate writes one); the calibration error "
            f"takes a default of {default_direction_sigma_deg:g} deg and "
            f"{default_position_sigma_mm:g} mm 1-sigma per axis"
        )
    frame = np.zeros((3, 3))
    if frame_rotation_sigma_deg is not None and math.isfinite(frame_rotation_sigma_deg):
        v = math.radians(frame_rotation_sigma_deg) ** 2 / 2
        frame = np.diag([v, v, 0.0])
    return ErrorModel(rig, np.array(covs).reshape(-1, 4, 4), tuple(sources), frame, warnings)


def calibration_covariance(model: ErrorModel, twist: ArrayLike) -> FloatArray:
    """The calibration part of each twist's covariance, ``M(X) Sigma_theta M(X)^T``.

    Parameters
    ----------
    model:
        The error model.
    twist:
        (6,) or (K, 6) twists at the rig's origin (rad/s, mm/s); NaN rows give NaN.

    Returns
    -------
    (6, 6) or (K, 6, 6) covariance, (rad/s)^2, (rad/s)(mm/s), (mm/s)^2.
    """
    X = np.asarray(twist, dtype=np.float64)
    X2 = X.reshape(-1, 6)
    pinv = model.pinv()
    Q = model.beam_forms()
    n = model.rig.n_beams
    q = np.einsum("ke,nef,kf->kn", X2, Q, X2, optimize=True)  # (K, N)
    outer = np.einsum("an,bn->nab", pinv, pinv).reshape(n, 36)
    out = (q @ outer).reshape(-1, 6, 6)
    if model.has_frame:
        Mf = np.einsum("ace,ke->kac", _FRAME_TENSOR, X2)
        out += Mf @ model.frame_covariance @ np.swapaxes(Mf, 1, 2)
    return out.reshape(6, 6) if X.ndim == 1 else out


def second_moment(w_rms_rad_s: float, v_rms_mm_s: float) -> FloatArray:
    """(6, 6) ``E[X X^T]`` of the ``--motion-scale W,V`` twists: each angular component RMS W,
    each linear one RMS V, all independent."""
    return np.diag([w_rms_rad_s**2] * 3 + [v_rms_mm_s**2] * 3).astype(np.float64)


def twists_second_moment(twist: ArrayLike) -> FloatArray:
    """(6, 6) ``E[X X^T]`` over the finite rows of (K, 6) twists (``--like REC``)."""
    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    X = X[np.all(np.isfinite(X), axis=1)]
    if len(X) == 0:
        raise ValueError("no finite twist to take the motion from")
    return np.asarray(X.T @ X / len(X), dtype=np.float64)


@dataclass
class ExpectedError:
    """The calibration's error over a distribution of twists.

    Attributes
    ----------
    covariance:
        (6, 6) ``E[M(X) Sigma M(X)^T]``, rad/s and mm/s units.
    beam_variance:
        (N, 6) each beam's part of each DOF's variance (they sum to the diagonal, with
        :attr:`frame_variance`).
    frame_variance:
        (6,) the camera frame rotation's part (zeros when not counted).
    ids:
        (N,) the beam ids.
    direction_part, position_part:
        (N,) the fraction of each beam's part that its direction alone (a1, a2) and its position
        alone (s1, s2) cause, about the point where their errors are uncorrelated (the same in
        every DOF; the rest, small, is their correlation).
    """

    covariance: FloatArray
    beam_variance: FloatArray
    frame_variance: FloatArray
    ids: list[int]
    direction_part: FloatArray = field(default_factory=lambda: np.zeros(0))
    position_part: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def sigma(self) -> FloatArray:
        """(6,) calibration 1-sigma per DOF, rad/s and mm/s."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def shares(self) -> FloatArray:
        """(N, 6) each beam's share of each DOF's variance (with the frame's, they sum to 1)."""
        total = np.diag(self.covariance)
        return np.asarray(self.beam_variance / np.where(total > 0, total, np.nan))

    def dominant(self, threshold: float = 0.5) -> list[tuple[int, list[str]]]:
        """Beams holding more than ``threshold`` of some DOF's variance, with those DOFs."""
        sh = self.shares()
        out = []
        for i, bid in enumerate(self.ids):
            dofs = [DOF_NAMES[j] for j in range(6) if sh[i, j] > threshold]
            if dofs:
                out.append((bid, dofs))
        return out

    def to_dict(self) -> dict[str, Any]:
        """``calibration_sigma`` (deg/s, mm/s) and ``calibration_budget`` (beam id -> shares; a
        ``frame`` entry when the frame rotation is counted) for ``--json``."""
        sh = self.shares()
        budget: dict[str, Any] = {
            str(bid): _by_key(sh[i], degrees=False) for i, bid in enumerate(self.ids)
        }
        if np.any(self.frame_variance):
            total = np.diag(self.covariance)
            budget["frame"] = _by_key(self.frame_variance / total, degrees=False)
        parts = {
            str(bid): {"direction": float(d), "position": float(p)}
            for bid, d, p in zip(self.ids, self.direction_part, self.position_part, strict=True)
        }
        return {
            "calibration_sigma": _by_key(self.sigma),
            "calibration_budget": budget,
            "calibration_beam_parts": parts,
        }


def _by_key(values: ArrayLike, degrees: bool = True) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if degrees:
        v = np.concatenate([np.degrees(v[:3]), v[3:]])
    return {k: float(x) for k, x in zip(SIGMA_KEYS, v, strict=True)}


def expected_covariance(model: ErrorModel, moment: ArrayLike) -> ExpectedError:
    """The calibration covariance expected over twists with second moment ``moment`` (6, 6)
    (:func:`second_moment`, :func:`twists_second_moment`): ``sum_i tr(Q_i S) p_i p_i^T`` and
    the frame rotation's part, in closed form since ``M(X)`` is linear in X."""
    S = np.asarray(moment, dtype=np.float64).reshape(6, 6)
    pinv = model.pinv()
    q = np.einsum("nef,ef->n", model.beam_forms(), S)  # E[X^T Q_i X]
    beam_cov = np.einsum("n,an,bn->nab", q, pinv, pinv)
    cov = beam_cov.sum(axis=0)
    frame_var = np.zeros(6)
    if model.has_frame:
        fc = np.einsum("ace,cd,bdf,ef->ab", _FRAME_TENSOR, model.frame_covariance, _FRAME_TENSOR, S)
        cov = cov + fc
        frame_var = np.diag(fc).copy()
    beam_var = np.einsum("naa->na", beam_cov)
    direction, position = _line_parts(model, S, q)
    return ExpectedError(cov, beam_var, frame_var, model.rig.ids, direction, position)


def _line_parts(model: ErrorModel, S: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N,) the fractions of each beam's ``E[X^T Q_i X]`` (``q``) from its direction alone and
    from its position alone. The split depends on the point the line is tilted about: it is
    taken about the point where the shift's and the tilt's errors are uncorrelated (the middle
    of what the calibration saw, for a chessboard fit), ``o + t l`` with
    ``t = -(cov(s1, a1) + cov(s2, a2)) / (var(a1) + var(a2))``."""
    C = model.line_covariance
    va = C[:, 0, 0] + C[:, 1, 1]
    t = np.where(va > 0, -(C[:, 0, 2] + C[:, 1, 3]) / np.where(va > 0, va, 1.0), 0.0)
    J = np.broadcast_to(np.eye(4), C.shape).copy()
    J[:, 2, 0] = J[:, 3, 1] = t
    Ct = J @ C @ np.swapaxes(J, 1, 2)  # the shifts at o + t l
    pivots = [b.moved_along(x) for b, x in zip(model.rig.beams, t, strict=True)]
    G = row_gradients(model.rig.with_beams(pivots))
    out = []
    for block in (slice(0, 2), slice(2, 4)):
        Qb = np.einsum("nke,nkl,nlf->nef", G[:, block], Ct[:, block, block], G[:, block])
        out.append(np.einsum("nef,ef->n", Qb, S) / np.where(q > 0, q, np.nan))
    return out[0], out[1]


def adjoint(G: ArrayLike) -> FloatArray:
    """(..., 6, 6) adjoint of (..., 4, 4) rigid transforms for twists ``(w, v)``:
    ``[[R, 0], [p^ R, R]]``."""
    from ldvtool.core.se3 import hat

    G_ = np.asarray(G, dtype=np.float64)
    R, p = G_[..., :3, :3], G_[..., :3, 3]
    out = np.zeros((*G_.shape[:-2], 6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = hat(p) @ R
    return out


#: The drift's Jacobian sums the rows' steps over windows of this length (s), each taken at the
#: pose in its middle (on a lively motion, 100 deg/s and 500 mm/s, the drift is within 0.1 %
#: of the per-row sum), and a 100 kHz recording needs a pose per window, not per row.
DRIFT_STEP_S = 0.005


def _transposed(X: ArrayLike) -> FloatArray:
    """(6, K) contiguous ``X.T`` of (K, 6) twists (no copy for a column-major block)."""
    return np.ascontiguousarray(np.asarray(X, dtype=np.float64).reshape(-1, 6).T)


def _drift_terms(
    t0: float, x0: FloatArray, t: FloatArray, X: FloatArray, G0: FloatArray, step_s: float | None
) -> tuple[FloatArray, FloatArray]:
    """``H = sum_w Ad(G_w^-1) (x) S_w`` (6, 6, 6) over the trapezoid steps from the row
    (``t0``, ``x0``) through the rows (K,), (K, 6) (summed ``S_w = sum dt_k Xbar_k`` over
    windows of ``step_s``; None: each step its own), with ``G_w`` the pose at the middle of
    window w, and the pose at the end (4, 4), the poses integrated from ``G0`` at ``t0`` with
    each window's twist held constant."""
    from ldvtool.core._calibration_kernels import window_steps
    from ldvtool.core.se3 import integrate_twists, invert, se3_exp

    inc = window_steps(
        float(t0), np.ascontiguousarray(x0, dtype=np.float64), np.ascontiguousarray(t),
        _transposed(X), step_s or 0.0,
    )  # fmt: skip
    n = len(inc)
    # window w's twist inc[w] held over a unit of "time", with zero-length steps between
    times = np.repeat(np.arange(n + 1, dtype=np.float64), 2)[1:-1]
    G = integrate_twists(times, np.repeat(inc, 2, axis=0), G0)
    mid = se3_exp(0.5 * inc) @ G[0::2]
    Ad = adjoint(invert(mid)).reshape(n, 36)
    return (Ad.T @ inc).reshape(6, 6, 6), G[-1]


def _drift_from(model: ErrorModel, H: FloatArray, G: FloatArray) -> FloatArray:
    """(6, P) the drift's Jacobian from :func:`_drift_terms`: ``Ad(G_K) H . T``, its translation
    rows turned into the difference of the translations."""
    from ldvtool.core.se3 import hat

    L = adjoint(G) @ np.einsum("abe,bpe->ap", H, model.tensor())
    out = L.copy()
    out[3:] = L[3:] - hat(G[:3, 3]) @ L[:3]
    return np.asarray(out, dtype=np.float64)


def drift_jacobian(model: ErrorModel, t_s: ArrayLike, twist: ArrayLike) -> FloatArray:
    """(6, P) first-order pose drift at the last time per unit of each parameter.

    The drift is that of :func:`ldvtool.core.metrics.compare`: rows 0-2 the rotation vector
    of ``G_est G^-1`` (rad), rows 3-5 the difference of the translations (mm), for the twists
    (K, 6) at times (K,) integrated from the identity at ``t_s[0]``. Linearising the trapezoid
    steps ``G_k = exp(dt_k Xbar_k^) G_k-1`` gives ``eps_K = Ad(G_K) sum_k Ad(G_k-1/2^-1) dt_k
    M(Xbar_k) theta`` to second order in each step, ``G_k-1/2`` the pose in its middle.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    H, G = _drift_terms(t[0], X[0], t[1:], X[1:], np.eye(4), None)
    return _drift_from(model, H, G)


def drift_sigma(model: ErrorModel, t_s: ArrayLike, twist: ArrayLike) -> FloatArray:
    """(6,) predicted 1-sigma of the pose drift at the last time from the calibration alone:
    rotation vector (rad) then translation (mm), as :func:`drift_jacobian` defines them."""
    L = drift_jacobian(model, t_s, twist)
    C = L @ model.parameter_covariance() @ L.T
    return np.sqrt(np.maximum(np.diag(C), 0.0))


def theta_samples(model: ErrorModel, n: int, seed: int = 0) -> FloatArray:
    """(n, P) parameters drawn from the model's covariance (for Monte-Carlo checks)."""
    rng = np.random.default_rng(seed)
    C = model.parameter_covariance()
    w, V = np.linalg.eigh(C)
    return np.asarray(rng.standard_normal((n, len(w))) * np.sqrt(np.maximum(w, 0)) @ V.T)


def apply_parameters(model: ErrorModel, theta: ArrayLike) -> Rig:
    """The rig moved by all parameters (P,): each line by its four, then every beam and the
    origin turned by the frame rotation about the calibration frame's origin (the camera)."""
    from ldvtool.core.se3 import so3_exp

    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    n4 = PARAMS_PER_BEAM * model.rig.n_beams
    rig = perturbed_rig(model.rig, th[:n4])
    if not model.has_frame:
        return rig
    R = so3_exp(th[n4:])
    beams = [Beam(b.id, R @ b.point_mm, R @ b.direction, dict(b.extra)) for b in rig.beams]
    return Rig(tuple(beams), R @ rig.origin_mm)


def budget_lines(expected: ExpectedError, threshold: float = 0.5) -> list[str]:
    """Advice from the budget: "take more images of beam 3" where one beam holds more than
    ``threshold`` of some DOF's calibration variance, with what of its line causes it."""
    lines = []
    for bid, dofs in expected.dominant(threshold):
        k = expected.ids.index(bid)
        d, p = expected.direction_part[k], expected.position_part[k]
        what = "its direction" if d > 2 * p else "its position" if p > 2 * d else "its line"
        lines.append(
            f"beam {bid} holds most of the calibration error in {', '.join(dofs)} ({what}): "
            f"take more calibration images of beam {bid}"
        )
    return lines


def sigma_dict(sigma: Sequence[float]) -> dict[str, float]:
    """(6,) 1-sigmas (rad/s, mm/s) by :data:`SIGMA_KEYS` (deg/s, mm/s)."""
    return _by_key(sigma)


def calibration_variance(model: ErrorModel, twist: ArrayLike) -> FloatArray:
    """(K, 6) the diagonal of :func:`calibration_covariance` for (K, 6) twists, without
    forming the (K, 6, 6) stack (what ``replay --covariance`` writes per row; a transposed
    view of a (6, K) array, each DOF's values contiguous); NaN rows give NaN. Each DOF's
    variance is a quadratic form of the twist, ``X^T W_a X`` (:func:`variance_forms`),
    evaluated row by row in a compiled loop."""
    from ldvtool.core._calibration_kernels import quadratic_forms

    return np.asarray(quadratic_forms(_transposed(twist), variance_forms(model)).T)


def calibration_sigma_columns(
    model: ErrorModel, twist: ArrayLike, ok: ArrayLike, noise_sigma: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """The calibration's 1-sigma (6, K) of each row's twist (K, 6) and the total's (6, K) with
    the noise's 1-sigma ``noise_sigma`` (K, 6) (rad/s, mm/s; NaN where the noise's is), NaN
    where ``ok`` (K,) is False: the twist table's ``sigma_cal_*`` and ``sigma_total_*``
    columns, one row of each per DOF, float32."""
    from ldvtool.core._calibration_kernels import sigma_columns

    okb = np.ascontiguousarray(np.asarray(ok, dtype=np.bool_).reshape(-1))
    W = variance_forms(model)
    noise = np.asarray(noise_sigma, dtype=np.float64).reshape(-1, 6)
    cal, total = sigma_columns(_transposed(twist), W, okb, noise)
    return np.asarray(cal), np.asarray(total)


def variance_forms(model: ErrorModel) -> FloatArray:
    """(6, 6, 6) ``W_a`` with ``Cov_cal(X)_aa = X^T W_a X``: ``sum_i p_ia^2 Q_i`` and the frame
    rotation's part."""
    pinv = model.pinv()
    W = np.einsum("an,nef->aef", pinv**2, model.beam_forms())
    if model.has_frame:
        T = _FRAME_TENSOR
        W = W + np.einsum("ace,cd,adf->aef", T, model.frame_covariance, T)
    return np.asarray(W, dtype=np.float64)


class DriftAccumulator:
    """The calibration's pose-drift Jacobian (:func:`drift_jacobian`) built block by block, so
    that a recording of any length needs no more memory than a block.

    Rows without a twist are bridged as :func:`ldvtool.core.metrics.compare` does, by linear
    interpolation within each block (a block that starts or ends without one takes its nearest
    twist, and the first block's start is its first finite row).

    Parameters
    ----------
    model:
        The error model.
    at_s:
        Also keep the drift this long after the first row (s), as the metrics take it.
    step_s:
        Steps are summed over windows of this length (s) (see :data:`DRIFT_STEP_S`; None:
        each row's step is its own, as :func:`drift_jacobian` takes them).
    """

    def __init__(
        self, model: ErrorModel, at_s: float | None = None, step_s: float | None = DRIFT_STEP_S
    ) -> None:
        self.model = model
        self.at_s = at_s
        self.step_s = step_s
        self._H = np.zeros((6, 6, 6))
        self._G = np.eye(4)
        self._last: tuple[float, FloatArray] | None = None
        self._t0: float | None = None
        self._snapshot: tuple[float, FloatArray, FloatArray] | None = None

    def update(self, t_s: ArrayLike, twist: ArrayLike, ok: ArrayLike | None = None) -> None:
        """Add rows (K,) times, (K, 6) twists, (K,) ``ok``: the rows to use, all finite
        (default: the finite rows)."""
        from ldvtool.core.metrics import fill_missing

        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
        good = np.asarray(np.isfinite(X).all(axis=1) if ok is None else ok, dtype=np.bool_).reshape(
            -1
        )
        if self._last is None:
            have = np.flatnonzero(good)
            if len(have) == 0:
                return
            t, X, good = t[have[0] :], X[have[0] :], good[have[0] :]
            self._last = (float(t[0]), X[0].copy())
            self._t0 = float(t[0])
            t, X, good = t[1:], X[1:], good[1:]
        if len(t) == 0:
            return
        X = fill_missing(t, np.where(good[:, None], X, np.nan)) if not good.all() else X
        last = (float(t[-1]), X[-1].copy())
        t0, x0 = self._last
        if self.at_s is not None and self._snapshot is None:
            assert self._t0 is not None
            cut = int(np.searchsorted(t, self._t0 + self.at_s, side="right"))
            if cut < len(t):
                self._add(t0, x0, t[:cut], X[:cut])
                if cut > 0:
                    t0, x0 = float(t[cut - 1]), X[cut - 1]
                self._snapshot = (t0, self._H.copy(), self._G.copy())
                t, X = t[cut:], X[cut:]
        self._add(t0, x0, t, X)
        self._last = last

    def _add(self, t0: float, x0: FloatArray, t: FloatArray, X: FloatArray) -> None:
        if len(t) == 0:
            return
        H, self._G = _drift_terms(t0, x0, t, X, self._G, self.step_s)
        self._H += H

    def _jacobian(self, H: FloatArray, G: FloatArray) -> FloatArray:
        return _drift_from(self.model, H, G)

    def _sigma(self, H: FloatArray, G: FloatArray) -> FloatArray:
        L = self._jacobian(H, G)
        C = L @ self.model.parameter_covariance() @ L.T
        return np.sqrt(np.maximum(np.diag(C), 0.0))

    @property
    def duration_s(self) -> float:
        """Time from the first row to the last added, s (0 before any)."""
        if self._last is None or self._t0 is None:
            return 0.0
        return self._last[0] - self._t0

    def jacobian(self) -> FloatArray:
        """(6, P) :func:`drift_jacobian` of all rows added so far."""
        return self._jacobian(self._H, self._G)

    def sigma(self) -> FloatArray:
        """(6,) the drift's 1-sigma after all rows added so far: rotation (rad), translation
        (mm)."""
        return self._sigma(self._H, self._G)

    def sigma_at(self) -> tuple[float, FloatArray] | None:
        """(time after the first row, s; (6,) 1-sigma) at ``at_s`` (None when the rows did not
        reach it: then :meth:`sigma` is the drift at their end)."""
        if self._snapshot is None or self._t0 is None:
            return None
        t, H, G = self._snapshot
        return t - self._t0, self._sigma(H, G)


#: The fractions of a normal variable within 1, 2 and 3 sigma.
NORMAL_COVERAGE = (0.6826894921370859, 0.9544997361036416, 0.9973002039367398)


def coverage(error: ArrayLike, variance: ArrayLike) -> FloatArray:
    """(3, 6) fraction of the rows whose error lies within 1, 2 and 3 predicted sigma, per DOF.

    Parameters
    ----------
    error:
        (K, 6) estimate minus truth (rad/s, mm/s).
    variance:
        (K, 6) the predicted variance of each (noise and calibration); rows with a NaN in
        either are left out.
    """
    E = np.asarray(error, dtype=np.float64).reshape(-1, 6)
    V = np.asarray(variance, dtype=np.float64).reshape(-1, 6)
    use = np.all(np.isfinite(E), axis=1) & np.all(np.isfinite(V), axis=1)
    if not use.any():
        return np.full((3, 6), np.nan)
    z = np.abs(E[use]) / np.sqrt(np.maximum(V[use], 1e-300))
    return np.array([np.mean(z <= n, axis=0) for n in (1, 2, 3)])


@dataclass
class ReplayCalibration:
    """What the calibration's uncertainty means for a replayed recording.

    Attributes
    ----------
    noise_sigma:
        (6,) RMS over the rows of the noise's 1-sigma per DOF (the estimator's covariance
        where it gives one, else that of the least squares with every beam), rad/s and mm/s.
    calibration_sigma:
        (6,) RMS over the solved rows of the calibration's 1-sigma per DOF.
    drift_time_s, drift_sigma:
        The recording's length from its first solved row (s) and the 1-sigma of the pose drift
        the calibration alone predicts at its end: rotation vector (rad, 3), translation (mm, 3).
    drift_at:
        The same at the metrics' drift time (its time, s, and (6,) 1-sigma), when the
        recording reaches it.
    coverage:
        With a truth or reference: (3, 6) the fraction of the compared rows whose error lies
        within 1, 2 and 3 sigma of the predicted total (noise and calibration) per DOF.
    coverage_rows:
        Rows in :attr:`coverage`.
    rows:
        Solved rows counted.
    """

    noise_sigma: FloatArray
    calibration_sigma: FloatArray
    drift_time_s: float
    drift_sigma: FloatArray
    drift_at: tuple[float, FloatArray] | None = None
    coverage: FloatArray | None = None
    coverage_rows: int = 0
    rows: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` object (deg/s and mm/s per DOF; drift in deg and mm)."""

        def drift(t: float, s: FloatArray) -> dict[str, Any]:
            return {
                "after_s": t,
                "rotation_deg": np.degrees(s[:3]).tolist(),
                "translation_mm": s[3:].tolist(),
            }

        out: dict[str, Any] = {
            "rows": self.rows,
            "noise_sigma_rms": _by_key(self.noise_sigma),
            "calibration_sigma_rms": _by_key(self.calibration_sigma),
            "total_sigma_rms": _by_key(np.sqrt(self.noise_sigma**2 + self.calibration_sigma**2)),
            "pose_drift_sigma": drift(self.drift_time_s, self.drift_sigma),
            "pose_drift_sigma_at_drift_time": None
            if self.drift_at is None
            else drift(*self.drift_at),
        }
        if self.coverage is not None:
            out["coverage"] = {
                "rows": self.coverage_rows,
                **{
                    f"within_{n + 1}_sigma": _by_key(self.coverage[n], degrees=False)
                    for n in range(3)
                },
                "normal": list(NORMAL_COVERAGE),
            }
        return out


class ReplayTracker:
    """Accumulates, block by block, what :class:`ReplayCalibration` reports: the second moment
    of the twists (the mean of the rows' calibration covariance follows from it, since
    ``M(X)`` is linear in X), the noise's mean variance and the drift (:class:`DriftAccumulator`).

    Parameters
    ----------
    model:
        The error model.
    drift_at_s:
        The metrics' drift time (s after the first solved row).
    noise_mm_s:
        (N,) the beam noise the estimator assumed, mm/s: the noise's part of the rows without
        a covariance of their own is the least squares' with every beam for it.
    """

    def __init__(
        self, model: ErrorModel, drift_at_s: float | None = None, noise_mm_s: Any = 1.0
    ) -> None:
        from ldvtool.core.solver import covariance

        self.model = model
        self._ls = np.diag(covariance(model.rig.matrix(), noise_mm_s))
        self.drift = DriftAccumulator(model, drift_at_s)
        self._S = np.zeros((6, 6))
        self._rows = 0
        self._noise = np.zeros(6)
        self._noise_rows = 0

    def update(self, t_s: ArrayLike, twist: ArrayLike, ok: ArrayLike, cov: Any = None) -> None:
        """Add a block: (K,) times, (K, 6) twists, (K,) ``ok``, optional (K, 6, 6) noise
        covariance (NaN rows are left out of the noise's mean)."""
        from ldvtool.core._calibration_kernels import row_moments

        X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
        c = np.zeros((0, 6, 6)) if cov is None else np.asarray(cov, dtype=np.float64)
        okb = np.asarray(ok, dtype=np.bool_).reshape(-1)
        good, S, noise, n = row_moments(_transposed(X), okb, c, self._ls)
        self._S += S
        self._rows += n
        self._noise += noise
        self._noise_rows += n
        self.drift.update(t_s, X, good)

    def finish(self) -> ReplayCalibration:
        """The summary of all blocks added."""
        n = max(self._rows, 1)
        cal = expected_covariance(self.model, self._S / n).sigma
        noise = np.sqrt(self._noise / max(self._noise_rows, 1))
        return ReplayCalibration(
            noise_sigma=noise,
            calibration_sigma=cal,
            drift_time_s=self.drift.duration_s,
            drift_sigma=self.drift.sigma(),
            drift_at=self.drift.sigma_at(),
            rows=self._rows,
        )


def predicted_variance(
    model: ErrorModel, twist: ArrayLike, noise_covariance: Any, beam_noise_mm_s: ArrayLike
) -> FloatArray:
    """(K, 6) the predicted total variance of each row: the calibration's part for the twists
    (K, 6) plus the noise's, from ``noise_covariance`` (K, 6, 6) where it is finite, else that
    of the least squares with every beam for ``beam_noise_mm_s`` (N,) mm/s."""
    from ldvtool.core.solver import covariance

    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    ls = np.diag(covariance(model.rig.matrix(), beam_noise_mm_s))
    noise = np.broadcast_to(ls, X.shape).copy()
    if noise_covariance is not None:
        d = np.einsum("kaa->ka", np.asarray(noise_covariance))
        fin = np.all(np.isfinite(d), axis=1)
        noise[fin] = d[fin]
    return np.asarray(calibration_variance(model, X) + noise, dtype=np.float64)
