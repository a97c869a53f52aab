"""Build calib_data/paper_rig.yaml, an example rig modelled on the paper's system.

The paper's system: Sec. 3.1 and Fig. 4.

Run from the repository root: ``python calib_data/make_paper_rig.py``. The output is deterministic.
See calib_data/README.md for the geometry and the assumptions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import brentq, minimize

from ldvtool.core.model import Beam, Rig
from ldvtool.core.solver import condition_number
from ldvtool.io.calibration import save_calibration

BEAM_ANGLE_DEG = 4.31  # angle between the two beams of one viewpoint (paper Fig. 4)
TARGET_Z_MM = 1500.0  # target distance (paper Sec. 4.2)
PAIR_RADIUS_MM = 40.0  # each viewpoint's pair of spots is centred this far from the target centre


def unit(v: np.ndarray | list[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def viewpoints_mm() -> list[np.ndarray]:
    """Scanner (o1) and the two mirror-equivalent viewpoints, 685 mm and 651 mm from it."""
    o1 = np.array([120.0, 60.0, 0.0])  # the galvo, beside the camera
    o2 = o1 + 685.0 * unit([-0.95, -0.05, -0.3])  # image of o1 in mirror pair MR1/MR2
    o3 = o1 + 651.0 * unit([-0.1, -0.95, -0.3])  # image of o1 in mirror pair MR3/MR4
    return [o1, o2, o3]


def build_rig() -> tuple[Rig, np.ndarray]:
    centre = np.array([0.0, 0.0, TARGET_Z_MM])
    angle = np.radians(BEAM_ANGLE_DEG)
    beams = []
    spots = []
    for k, (o, phi_deg, theta_deg) in enumerate(
        zip(viewpoints_mm(), (90, 210, 330), (0, 120, 240), strict=True)
    ):
        mid = centre + PAIR_RADIUS_MM * np.array(
            [np.cos(np.radians(phi_deg)), np.sin(np.radians(phi_deg)), 0]
        )
        u = np.array([np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg)), 0.0])

        def gap(h: float, o: np.ndarray = o, mid: np.ndarray = mid, u: np.ndarray = u) -> float:
            cos = float(unit(mid + h * u - o) @ unit(mid - h * u - o))
            return float(np.arccos(np.clip(cos, -1, 1)) - angle)

        h = brentq(gap, 1.0, 300.0)
        for j, s in enumerate((1.0, -1.0)):
            spot = mid + s * h * u
            d = unit(spot - o)
            # illustrative galvo commands: 1 V per mechanical degree (optical angle / 2)
            scan = [
                round(float(np.degrees(np.arctan2(d[0], d[2]))) / 2, 4),
                round(float(np.degrees(np.arctan2(d[1], d[2]))) / 2, 4),
            ]
            beams.append(Beam(2 * k + j + 1, o, d, {"scan": scan}))
            spots.append(spot)
    rig = Rig(tuple(beams), np.zeros(3))

    def log_kappa(c: np.ndarray) -> float:
        return float(np.log(condition_number(rig.matrix(c))))

    rng = np.random.default_rng(20171127)
    best = None
    for c0 in rng.uniform([-500, -500, 0], [500, 500, 3000], (20, 3)):
        res = minimize(
            log_kappa,
            c0,
            method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-12, "maxiter": 6000},
        )
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    return rig.with_origin(np.round(best.x, 1)), np.array(spots)


def main() -> None:
    rig, spots = build_rig()
    out = Path(__file__).with_name("paper_rig.yaml")
    save_calibration(
        out,
        rig,
        {
            "acquisition": {
                "mode": "time-division",
                "slot_rate_hz": 1500.0,
                "settle_s": 0.0002,
                "ldv": {"scale_mm_s_per_v": 100.0, "sign": 1},
            }
        },
        command="python calib_data/make_paper_rig.py",
        details={
            "description": "example rig modelled on Hu et al. 2017, Sec. 3.1 / Fig. 4",
            "kappa_at_origin": round(condition_number(rig.matrix()), 2),
            "target_spots_mm": np.round(spots, 2),
        },
    )
    print(f"wrote {out}: kappa {condition_number(rig.matrix()):.1f} at origin {rig.origin_mm}")


if __name__ == "__main__":
    main()
