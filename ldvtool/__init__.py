"""ldvtool: non-contact 6-DOF rigid-body motion sensing with multi-view laser Doppler velocimeters.

The package has three layers:

- :mod:`ldvtool.core` -- pure maths: beams and rigs, the measurement matrix A(c), the solver,
  the sensing conditions and conditioning (no I/O, no printing);
- :mod:`ldvtool.io` -- files: the calibration file, recordings, result tables;
- :mod:`ldvtool.cli` -- the ``ldvtool`` command line, a thin layer over the two above.

Quick start in Python::

    import ldvtool
    rig = ldvtool.load_rig("calib_data/paper_rig.yaml")
    A = rig.matrix()                         # (N, 6), rows [((o_i - c) x l_i)^T, l_i^T]
    twist = ldvtool.solve(A, b_mm_s)         # (6,) = (wx, wy, wz [rad/s], vx, vy, vz [mm/s])
    report = ldvtool.analyse_rig(rig)        # conditions, rank, kappa, predicted sigmas
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ldvtool._version import __version__

__all__ = [
    "Beam",
    "CalibrationError",
    "LdvError",
    "Rig",
    "__version__",
    "analyse_rig",
    "load_rig",
    "measurement_matrix",
    "solve",
    "solve_weighted",
]

if TYPE_CHECKING:  # pragma: no cover
    from ldvtool.core.conditions import analyse_rig
    from ldvtool.core.model import Beam, Rig, measurement_matrix
    from ldvtool.core.solver import solve, solve_weighted
    from ldvtool.errors import CalibrationError, LdvError
    from ldvtool.io.calibration import load_rig

_LAZY = {
    "Beam": "ldvtool.core.model",
    "Rig": "ldvtool.core.model",
    "measurement_matrix": "ldvtool.core.model",
    "solve": "ldvtool.core.solver",
    "solve_weighted": "ldvtool.core.solver",
    "analyse_rig": "ldvtool.core.conditions",
    "load_rig": "ldvtool.io.calibration",
    "LdvError": "ldvtool.errors",
    "CalibrationError": "ldvtool.errors",
}


def __getattr__(name: str) -> Any:
    # Lazy re-exports keep `import ldvtool` (and `ldvtool --help`) fast.
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'ldvtool' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)
