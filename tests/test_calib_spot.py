"""The spot centre on black, white, edges and corners; no spot; two spots (rendered images)."""

from __future__ import annotations

import numpy as np
import pytest

from ldvtool.calibration.board import Board, board_pose, detect_corners
from ldvtool.calibration.render import View, default_camera, random_orientation, render_view
from ldvtool.calibration.spot import SpotError, find_spot
from ldvtool.core.model import Beam

BOARD = Board(9, 6, 30.0)
CAM = default_camera((640, 512))
SQ = BOARD.square_mm
PLACES = {
    "black square": (0.5, 0.5),
    "white square": (1.5, 0.5),
    "vertical edge": (3.0, 2.5),
    "horizontal edge": (4.5, 2.0),
    "inner corner": (5.0, 3.0),
    "outer square": (-0.5, 2.5),
}


def _scene(rng: np.random.Generator, uv_squares: tuple[float, float], z_mm: float = 1000.0):
    R = random_orientation(rng, 20.0, 10.0)
    centre = np.array([(BOARD.cols - 1) * SQ / 2, (BOARD.rows - 1) * SQ / 2, 0.0])
    t = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), z_mm]) - R @ centre
    hit = R @ np.array([uv_squares[0] * SQ, uv_squares[1] * SQ, 0.0]) + t
    source = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0])
    return R, t, Beam(1, source, hit - source)


@pytest.mark.parametrize("place", list(PLACES))
def test_spot_centre_wherever_it_lands(place: str) -> None:
    rng = np.random.default_rng(sum(map(ord, place)))
    errs, plain = [], []
    for k in range(3):
        R, t, beam = _scene(rng, PLACES[place])
        img, truth = render_view(CAM, BOARD, View(R, t, (beam,), seed=100 + k))
        det = detect_corners(img, BOARD)
        assert det is not None
        pose = board_pose(det.corners_px, BOARD, CAM)
        spot = find_spot(img, BOARD, pose, CAM)
        errs.append(np.linalg.norm(spot.pixel - truth[0]["pixel"]))
        plain.append(np.linalg.norm(spot.centroid_px - truth[0]["pixel"]))
        if place == "white square":
            assert spot.saturated_px > 0  # the spot saturates on white, as real ones do
        assert 0 < spot.sigma_px < 0.2
    assert max(errs) < 0.3, errs
    if "edge" in place:
        # the plain thresholded centroid is pulled towards the white side (a corner is symmetric)
        assert np.mean(plain) > 2 * np.mean(errs)


def test_no_spot_and_two_spots_are_reported() -> None:
    rng = np.random.default_rng(3)
    R, t, beam = _scene(rng, (2.5, 1.5))
    img, _ = render_view(CAM, BOARD, View(R, t, (), seed=1))
    pose = board_pose(detect_corners(img, BOARD).corners_px, BOARD, CAM)  # type: ignore[union-attr]
    with pytest.raises(SpotError, match="no laser spot"):
        find_spot(img, BOARD, pose, CAM)
    hit2 = R @ np.array([6.5 * SQ, 3.5 * SQ, 0.0]) + t
    beam2 = Beam(2, beam.point_mm, hit2 - beam.point_mm)
    img, truth = render_view(CAM, BOARD, View(R, t, (beam, beam2), seed=2))
    with pytest.raises(SpotError, match="2 laser spots") as info:
        find_spot(img, BOARD, pose, CAM)
    import re

    pairs = re.findall(r"\((\d+), (\d+)\)", str(info.value))
    found = np.array([[float(x), float(y)] for x, y in pairs])
    for s in truth:  # both spots are named where they are
        assert np.min(np.linalg.norm(found - s["pixel"], axis=1)) < 3.0


def test_sixteen_bit_images_work_like_eight_bit() -> None:
    rng = np.random.default_rng(11)
    R, t, beam = _scene(rng, (3.0, 2.5))
    img, truth = render_view(CAM, BOARD, View(R, t, (beam,), seed=5))
    pose = board_pose(detect_corners(img, BOARD).corners_px, BOARD, CAM)  # type: ignore[union-attr]
    spot16 = find_spot(img.astype(np.uint16) * 257, BOARD, pose, CAM)
    assert np.linalg.norm(spot16.pixel - truth[0]["pixel"]) < 0.3


def test_spots_across_edges_are_found_as_well_as_inside_squares() -> None:
    """Spots placed on edges and corners of the print (as a lab cannot avoid) against spots
    inside squares, with the pose from the corners: about the same error, and the reported
    1-sigma about right for both."""
    from ldvtool.calibration.render import beam_poses

    rng = np.random.default_rng(21)
    errs: dict[str, list[float]] = {"squares": [], "edges": []}
    norm: dict[str, list[float]] = {"squares": [], "edges": []}
    for places in errs:
        for k in range(8):
            source = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), 0.0])
            beam = Beam(1, source, np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1]))
            depth = rng.uniform(1100.0, 1500.0)
            ((R, t),) = beam_poses(CAM, BOARD, beam, [depth], rng, places=places)
            img, truth = render_view(CAM, BOARD, View(R, t, (beam,), seed=300 + k))
            det = detect_corners(img, BOARD)
            assert det is not None
            spot = find_spot(img, BOARD, board_pose(det.corners_px, BOARD, CAM), CAM)
            e = float(np.linalg.norm(spot.pixel - truth[0]["pixel"]))
            errs[places].append(e)
            norm[places].append(e / np.sqrt(2.0) / spot.sigma_px)
    rms = {p: float(np.sqrt(np.mean(np.square(v)))) for p, v in errs.items()}
    assert rms["edges"] < 1.6 * rms["squares"] + 0.01, rms
    assert max(errs["edges"]) < 0.2, errs
    for p, v in norm.items():
        assert 0.4 < float(np.sqrt(np.mean(np.square(v)))) < 2.0, (p, v)
