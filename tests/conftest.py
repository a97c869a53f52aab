"""Shared fixtures: seeded random rigs and twists (synthetic ground truth)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from ldvtool.core.model import Rig
from ldvtool.io.examples import example_rig_path

# Property tests draw their examples from a fixed seed, so that a failure repeats on every run
# (a test's own @settings still sets its number of examples and deadline).
settings.register_profile("ldvtool", derandomize=True)
settings.load_profile("ldvtool")


def make_random_rig(
    rng: np.random.Generator,
    n_viewpoints: int = 3,
    beams_per_viewpoint: int = 2,
    target_z_mm: float = 1500.0,
    spread_mm: float = 600.0,
    pattern_radius_mm: float = 100.0,
) -> Rig:
    """A random multi-view rig: viewpoints near z = 0, beams to random spots on a target.

    Parameters
    ----------
    rng:
        Seeded generator.
    n_viewpoints, beams_per_viewpoint:
        Layout (the paper's minimal rig is 3 x 2).
    target_z_mm:
        Depth of the target plane, mm.
    spread_mm:
        Viewpoints are drawn in a square of this half-size on z ~ 0, mm.
    pattern_radius_mm:
        Spots lie within this radius of the target centre, mm.
    """
    vps = np.column_stack(
        [
            rng.uniform(-spread_mm, spread_mm, (n_viewpoints, 2)),
            rng.uniform(-200, 200, n_viewpoints),
        ]
    )
    origins, directions = [], []
    for vp in vps:
        for _ in range(beams_per_viewpoint):
            r = pattern_radius_mm * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            spot = np.array([r * np.cos(phi), r * np.sin(phi), target_z_mm])
            origins.append(vp)
            directions.append(spot - vp)
    c = rng.uniform([-300, -300, 0], [300, 300, target_z_mm])
    # each beam's stored point is its viewpoint, off the z = 0 plane where files store it (Eq. 4
    # says the point on the line does not matter; test_origin slides points along the lines)
    rig = Rig.from_arrays(np.array(origins), np.array(directions), origin_mm=c)
    return rig


def well_conditioned_rig(rng: np.random.Generator, **kwargs: object) -> Rig:
    """A random rig whose kappa is below 1e5 (redraws until it is)."""
    from ldvtool.core.solver import condition_number

    while True:
        rig = make_random_rig(rng, **kwargs)  # type: ignore[arg-type]
        if condition_number(rig.matrix()) < 1e5:
            return rig


def random_twist(
    rng: np.random.Generator, w_rad_s: float = 1.0, v_mm_s: float = 200.0
) -> np.ndarray:
    """A random twist (6,): w ~ N(0, w_rad_s), v ~ N(0, v_mm_s)."""
    return np.concatenate([rng.normal(0, w_rad_s, 3), rng.normal(0, v_mm_s, 3)])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def example_rig_file():
    return example_rig_path()


@pytest.fixture(autouse=True)
def _no_progress_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    """Off a terminal the commands print a progress line every few seconds; on a loaded
    machine a test's command may take that long, so the tests that check stderr line by line
    would see them. Tests of the lines set the interval themselves."""
    import math

    from ldvtool.cli import progress

    monkeypatch.setattr(progress, "PROGRESS_INTERVAL_S", math.inf)
