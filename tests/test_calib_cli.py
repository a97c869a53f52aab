"""``ldvtool simulate calibration`` then ``ldvtool calibrate``: truth recovered, bad input
refused."""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ldvtool.calibration.geometry import angle_between_deg
from ldvtool.cli.main import app
from ldvtool.errors import InputFileError
from ldvtool.io.calibration import load_calibration

runner = CliRunner()


def _run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def _errors(result) -> list[str]:
    return [ln for ln in result.output.splitlines() if ln.startswith("error:")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "ds"
    r = _run(
        "simulate",
        "calibration",
        "-o",
        out,
        "--size",
        "640x512",
        "--poses",
        "4",
        "--intrinsic-views",
        "8",
        "--camera-file",
        "--seed",
        "3",
        "--workers",
        "1",
    )
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture
def small(dataset: Path, tmp_path: Path) -> Path:
    """Two beams and camera.yaml: quick to calibrate, for the bad-input cases."""
    d = tmp_path / "small"
    d.mkdir()
    shutil.copy(dataset / "camera.yaml", d / "camera.yaml")
    for b in ("beam_1", "beam_2"):
        shutil.copytree(dataset / b, d / b)
    return d


def test_simulated_dataset_layout(dataset: Path) -> None:
    assert sorted(p.name for p in dataset.iterdir()) == [
        "beam_1",
        "beam_2",
        "beam_3",
        "beam_4",
        "beam_5",
        "beam_6",
        "camera.yaml",
        "intrinsics",
        "truth",
    ]
    truth = load_calibration(dataset / "truth" / "rig.yaml")
    assert truth.rig.n_beams == 6 and truth.camera is not None
    images = yaml.safe_load((dataset / "truth" / "images.yaml").read_text())["images"]
    assert len(images) == 8 + 24
    assert all("spot_pixel" in i for i in images if "beam" in i)


def test_calibrate_recovers_the_true_beams(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "rig.yaml"
    report = tmp_path / "report.png"
    r = _run(
        "calibrate",
        dataset,
        "--board",
        "9x6",
        "--square",
        "30",
        "-o",
        out,
        "--report",
        report,
        "--json",
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    truth = load_calibration(dataset / "truth" / "rig.yaml").rig
    cal = load_calibration(out)
    assert report.stat().st_size > 10000
    assert cal.camera is not None and cal.camera["image_size"] == [640, 512]
    for entry in res["beams"]:
        t = truth.beams[truth.index_of(entry["id"])]
        for fit in ("robust", "paper"):
            f = entry[fit]
            ang = angle_between_deg(f["direction"], t.direction)
            assert ang < 5 * f["direction_sigma_deg"] + 0.02, (entry["id"], fit, ang)
            z = f["position_sigma_at_z_mm"]
            p_true = t.point_at_z(z)
            d = np.asarray(f["direction"])
            p_fit = np.asarray(f["origin_mm"]) + z / d[2] * d
            assert np.linalg.norm((p_fit - p_true)[:2]) < 5 * f["position_sigma_mm"] + 0.1
        b = cal.rig.beams[cal.rig.index_of(entry["id"])]
        assert b.extra["fit"]["method"] == "robust"
        assert b.extra["fit"]["points_used"] + b.extra["fit"]["points_rejected"] <= 4
        assert np.asarray(b.extra["covariance"]).shape == (6, 6)
    assert res["can_sense_6dof"] is True
    r2 = _run("inspect", "-c", out)
    assert r2.exit_code == 0, r2.output


def test_intrinsics_from_the_images_and_from_a_file(
    small: Path, dataset: Path, tmp_path: Path
) -> None:
    cam_file = tmp_path / "cam.yaml"
    shutil.move(small / "camera.yaml", cam_file)
    shutil.copytree(dataset / "intrinsics", small / "intrinsics")
    out = tmp_path / "rig.yaml"
    r = _run(
        "calibrate",
        small,
        "--board",
        "9x6",
        "--square",
        "30",
        "-o",
        out,
        "--json",
        "--workers",
        "1",
        "--partial",
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["intrinsics"]["views_used"] >= 7
    K = np.asarray(res["camera"]["matrix"])
    K_true = np.asarray(yaml.safe_load(cam_file.read_text())["matrix"])
    assert abs(K[0, 0] / K_true[0, 0] - 1) < 0.01
    shutil.rmtree(small / "intrinsics")
    r = _run(
        "calibrate",
        small,
        "--board",
        "9x6",
        "--square",
        "30",
        "-o",
        out,
        "--intrinsics",
        cam_file,
        "--workers",
        "1",
        "--partial",
        "--force",
    )
    assert r.exit_code == 0, r.output
    r = _run(
        "calibrate",
        small,
        "--board",
        "9x6",
        "--square",
        "30",
        "-o",
        tmp_path / "x.yaml",
        "--workers",
        "1",
    )
    assert r.exit_code == 1 and len(_errors(r)) == 1 and "no camera intrinsics" in r.output


def test_existing_file_keeps_its_other_sections(small: Path, dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "rig.yaml"
    doc = yaml.safe_load((dataset / "truth" / "rig.yaml").read_text())
    doc["origin"] = [10.0, -20.0, 900.0]
    doc["acquisition"] = {"mode": "time-division", "slot_rate_hz": 250.0}
    doc["beams"][0]["scan"] = [0.5, -0.25]
    doc["beams"][0]["refined"] = {"direction_change_deg": 0.2}  # of the old line
    doc["camera"] = {
        "image_size": [10, 10],
        "matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "distortion": [0, 0, 0, 0],
    }
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    r = _run(
        "calibrate", small, "--board", "9x6", "--square", "30", "-o", out, "--workers", "1",
        "--partial", "--force",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    cal = load_calibration(out, min_beams=1)
    assert cal.document["acquisition"] == doc["acquisition"]
    assert cal.document["origin"] == doc["origin"]
    assert cal.rig.ids == [1, 2]
    assert cal.rig.beams[0].extra["scan"] == [0.5, -0.25]
    assert "refined" not in cal.rig.beams[0].extra
    assert cal.camera is not None and cal.camera["image_size"] == [640, 512]
    assert cal.document["provenance"]["history"]
    assert "were in the old file but not in the dataset" in r.output


def _corrupt(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:300])


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("empty beam folder", "empty beam folder"),
        ("wrong board", "the image shows a 9x6 board: check --board"),
        ("too few images", "1 usable image(s) of 4, at least 2 needed"),
        ("unknown intrinsics", "unknown intrinsics file"),
        ("not a dataset", "no beam_<id> folders"),
        ("broken existing output", "not valid YAML"),
    ],
)
def test_bad_input_is_one_error_and_nothing_written(
    small: Path, tmp_path: Path, case: str, message: str
) -> None:
    out = tmp_path / "rig.yaml"
    args = ["--board", "9x6", "--square", "30", "-o", out, "--workers", "1"]
    dataset = small
    if case == "empty beam folder":
        (small / "beam_7").mkdir()
    elif case == "wrong board":
        args[1] = "8x6"
    elif case == "too few images":
        for name in ("img_000.png", "img_001.png", "img_002.png"):
            _corrupt(small / "beam_2" / name)
    elif case == "unknown intrinsics":
        (small / "camera.yaml").write_text("hello: world\n")
    elif case == "not a dataset":
        dataset = small / "beam_1"
    elif case == "broken existing output":
        out.write_text("format: [unclosed\n")
        args.append("--force")
    before = out.read_bytes() if out.exists() else None
    r = _run("calibrate", dataset, *args)
    assert r.exit_code == 1, r.output
    errs = _errors(r)
    assert len(errs) == 1 and message in errs[0], r.output
    assert "Traceback" not in r.output
    assert (out.read_bytes() if out.exists() else None) == before
    assert not list(tmp_path.glob(".rig.yaml.*"))


def test_bad_images_are_listed_and_skipped(small: Path, tmp_path: Path) -> None:
    _corrupt(small / "beam_1" / "img_003.png")
    (small / "beam_2" / "notes.txt").write_text("board moved by hand\n")
    out = tmp_path / "rig.yaml"
    r = _run(
        "calibrate",
        small,
        "--board",
        "9x6",
        "--square",
        "30",
        "-o",
        out,
        "--json",
        "--workers",
        "1",
        "--partial",
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    problems = {p["image"]: p["problem"] for p in res["problems"]}
    assert "cannot decode" in problems["beam_1/img_003.png"]
    assert "not an image file" in problems["beam_2/notes.txt"]
    assert [b["robust"]["points_used"] + b["robust"]["points_rejected"] for b in res["beams"]] == [
        3,
        4,
    ]
    assert "rank(A)" in r.output  # two beams cannot sense 6 DOF: with --partial, warned, written
    assert out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--board", "9by6", "--square", "30"], "--board must be COLSxROWS"),
        (["--board", "9x6", "--square", "-1"], "--square must be a positive"),
        (["--board", "9x6", "--square", "30", "--fit", "best"], "--fit must be one of"),
    ],
)
def test_bad_options(small: Path, tmp_path: Path, args: list[str], message: str) -> None:
    r = _run("calibrate", small, *args, "-o", tmp_path / "r.yaml")
    assert r.exit_code == 1 and message in _errors(r)[0]


def test_simulate_refuses_to_overwrite(dataset: Path) -> None:
    r = _run("simulate", "calibration", "-o", dataset, "--poses", "2")
    assert r.exit_code == 1 and "not empty" in _errors(r)[0]


def test_wrong_board_stops_the_work_after_a_few_images(small: Path, tmp_path: Path) -> None:
    out = tmp_path / "rig.yaml"
    r = _run("calibrate", small, "--board", "8x5", "--square", "30", "-o", out)
    assert r.exit_code == 1
    (err,) = _errors(r)
    assert err == (
        f"error: {small}: the 8x5 board was not found in any of the first 8 images looked at "
        "(beam_1, beam_2); 8 of them show a 9x6 board; stopped there: check --board (it counts "
        "inner corners)"
    )
    assert not out.exists()


def test_board_misses_wait_for_two_folders_and_end_at_a_found_board() -> None:
    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.dataset import BoardMisses, ImageResult

    board = parse_board("8x5", 30.0)
    miss = "chessboard with 8x5 inner corners not found"
    watch = BoardMisses(Path("ds"), board, min_folders=2, after=3)
    for k in range(5):  # one folder only: a badly lit beam, not yet a wrong board
        watch(ImageResult(f"ds/beam_1/img_{k}.png", problem=miss))
    watch(ImageResult("ds/beam_2/img_0.png", problem="cannot read the image"))  # neutral
    with pytest.raises(InputFileError, match=r"first 6 images looked at \(beam_1, beam_2\)"):
        watch(ImageResult("ds/beam_2/img_1.png", problem=miss))
    watch = BoardMisses(Path("ds"), board, after=2)
    watch(ImageResult("ds/beam_1/a.png", problem=miss))
    watch(ImageResult("ds/beam_1/b.png", corners_px=np.zeros((40, 2))))  # found: the watch ends
    for k in range(5):
        watch(ImageResult(f"ds/beam_2/{k}.png", problem=miss))


def test_wrong_board_is_one_short_line_and_a_table_of_every_image(
    small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With fewer images than the early stop needs, every image is looked at and listed."""
    from ldvtool.calibration import dataset as dataset_module

    monkeypatch.setattr(dataset_module, "GIVE_UP_AFTER", 100)
    out = tmp_path / "rig.yaml"
    r = _run("calibrate", small, "--board", "8x5", "--square", "30", "-o", out, "--workers", "1")
    assert r.exit_code == 1
    (err,) = _errors(r)
    images = sorted(p.relative_to(small).as_posix() for p in small.glob("beam_*/*.png"))
    assert err.startswith(
        f"error: {small}: 2 beams cannot be calibrated (beams 1, 2): {len(images)} image(s) skipped"
    )
    assert "chessboard with 8x5 inner corners not found" in err
    assert err.count("8x5") == 1 and len(err) < 300  # one reason, one example
    assert f"e.g. {images[0]}" in err
    for name in images:  # ... while the table names every image
        assert name in r.output
    # the hint says only what was found for sure: the board really is 9x6
    shown = set(re.findall(r"shows a (\d+x\d+) board", r.output))
    assert shown <= {"9x6"}
    assert not out.exists()


def test_only_image_files_count_as_a_beams_images(small: Path, tmp_path: Path) -> None:
    for p in sorted((small / "beam_2").glob("*.png"))[1:]:
        p.unlink()
    (small / "beam_2" / "notes.txt").write_text("board moved by hand\n")
    out = tmp_path / "rig.yaml"
    r = _run("calibrate", small, "--board", "9x6", "--square", "30", "-o", out, "--workers", "1")
    assert r.exit_code == 1
    (err,) = _errors(r)
    assert "beam 2: 1 usable image(s) of 1, at least 2 needed" in err
    assert "beam_2/notes.txt" in r.output  # still listed as skipped
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--report", "rep.jpg"],
            "rep.jpg: --report figures are written as .png or .pdf, got '.jpg'",
        ),
        (
            ["--report", "rep.txt"],
            "rep.txt: --report figures are written as .png or .pdf, got '.txt'",
        ),
        (["--report", "missing/rep.png"], "missing/rep.png: cannot write: folder"),
        (["-o", "junk.png"], "junk.png: --output is a calibration file, written as YAML"),
        (["-o", "missing/rig.yaml"], "missing/rig.yaml: cannot write: folder"),
    ],
)
def test_outputs_are_checked_before_the_work(
    small: Path, tmp_path: Path, args: list[str], message: str
) -> None:
    args = [str(tmp_path / a) if k % 2 else a for k, a in enumerate(args)]
    r = _run(
        "calibrate", small, "--board", "9x6", "--square", "30", "-o", tmp_path / "rig.yaml", *args
    )
    assert r.exit_code == 1
    (err,) = _errors(r)
    assert err.startswith(f"error: {tmp_path}/{message}")
    assert "camera:" not in r.output  # refused before the intrinsics were even read
    assert [p.name for p in tmp_path.iterdir()] == ["small"]  # nothing written


@pytest.mark.parametrize("image", ["beam_1/img_000.png", "beam_6/img_000.png"])
def test_board_size_hint_only_when_it_is_sure(image: str) -> None:
    from ldvtool.calibration.board import parse_board, probe_board_size
    from ldvtool.calibration.dataset import analyse_intrinsics_image, read_image

    path = Path(__file__).parent.parent / "calib_data" / "example_dataset" / image
    _, g8, _ = read_image(path)
    board = parse_board("8x5", 30)
    message = analyse_intrinsics_image(str(path), board).problem
    assert message is not None
    assert message.startswith("chessboard with 8x5 inner corners not found")
    hint = re.findall(r"shows a (\d+x\d+) board", message)
    assert hint in ([], ["9x6"])  # a 9x6 board: a hint, when given, is right
    if image == "beam_1/img_000.png":
        assert hint == ["9x6"]
    else:  # the quick probe stops at a 4x3 part of this board: no hint rather than a wrong one
        assert probe_board_size(g8, board) != (9, 6)
        assert hint == []


def _calibrate(dataset: Path, *args: object):
    return _run("calibrate", dataset, "--board", "9x6", "--square", "30", "--workers", "1", *args)


def test_a_square_in_metres_is_refused(small: Path, tmp_path: Path) -> None:
    out = tmp_path / "rig.yaml"
    r = _run("calibrate", small, "--board", "9x6", "--square", "0.03", "-o", out, "--workers", "1")
    assert r.exit_code == 1, r.output
    (err,) = _errors(r)
    m = re.fullmatch(
        r"error: --square 0\.03 mm puts the board ([0-9.]+) mm from the camera \(median of "
        r"(\d+) images\), nearer than 10 focal lengths \(([0-9.]+) mm: fx ([0-9.]+) px times "
        r"a pixel pitch of at least 1 µm\), where no camera lens but a macro one focuses: did "
        r"you give metres\? --square is in mm",
        err,
    )
    assert m, err
    # the true distance is about 1.5 m: 1000 times less for a square 1000 times too small
    assert 1.2 < float(m.group(1)) < 1.8 and int(m.group(2)) >= 5
    assert float(m.group(3)) == pytest.approx(10 * float(m.group(4)) * 1e-3, rel=0.01)
    assert not out.exists()
    # a square in cm puts the board 150 mm away: close, but a camera can take it
    r = _run("calibrate", small, "--board", "9x6", "--square", "3", "-o", out, "--partial")
    assert r.exit_code == 0, r.output


def test_a_rig_that_cannot_sense_6dof_is_written_only_with_partial(
    small: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rig.yaml"
    r = _calibrate(small, "-o", out)
    assert r.exit_code == 1, r.output
    (err,) = _errors(r)
    assert err.startswith(f"error: {small}: the calibrated beams cannot sense 6 DOF (rank(A) = ")
    assert "six_beams fails: 2 distinct beams (1, 2), at least 6 needed" in err
    assert "three_viewpoints fails" in err
    assert err.endswith(f"nothing written to {out} (--partial writes it with a warning)")
    assert not out.exists()
    r = _calibrate(small, "-o", out, "--partial")
    assert r.exit_code == 0, r.output
    assert "warning: the calibrated beams cannot sense 6 DOF" in r.output
    assert load_calibration(out, min_beams=1).rig.ids == [1, 2]


def test_partial_writes_the_beams_that_could_be_fitted(dataset: Path, tmp_path: Path) -> None:
    d = tmp_path / "ds"
    shutil.copytree(dataset, d, ignore=shutil.ignore_patterns("truth"))
    for p in sorted((d / "beam_3").glob("*.png"))[1:]:
        _corrupt(p)
    out = tmp_path / "rig.yaml"
    r = _calibrate(d, "-o", out)
    assert r.exit_code == 1 and "beam 3: 1 usable image(s) of 4" in _errors(r)[0]
    assert not out.exists()
    r = _calibrate(d, "-o", out, "--partial")
    assert r.exit_code == 0, r.output
    assert "warning: beam 3 is left out" in r.output
    assert load_calibration(out, min_beams=1).rig.ids == [1, 2, 4, 5, 6]


def _check_camera_file(path: Path) -> None:
    """ldvtool and OpenCV's FileStorage read the same intrinsics back."""
    import cv2

    from ldvtool.calibration.camera import load_intrinsics

    cam = load_intrinsics(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    assert np.array_equal(K, cam.matrix) and np.array_equal(D.ravel(), cam.distortion)
    assert (fs.getNode("image_width").real(), fs.getNode("image_height").real()) == (640, 512)
    fs.release()
    assert "ldvtool" in path.read_text()  # provenance, as a comment


def test_camera_only_from_intrinsics_beam_images_or_a_plain_folder(
    dataset: Path, tmp_path: Path
) -> None:
    truth = load_calibration(dataset / "truth" / "rig.yaml").camera
    assert truth is not None
    fx_true = truth["matrix"][0][0]
    plain = tmp_path / "plain"
    shutil.copytree(dataset / "intrinsics", plain)
    (plain / "notes.txt").write_text("taken on Monday\n")  # not an image: ignored here
    beams_only = tmp_path / "beams"
    shutil.copytree(dataset, beams_only, ignore=shutil.ignore_patterns("intrinsics", "truth"))
    for source, folder, views in [
        (dataset, f"views in {dataset}/intrinsics/)", 8),
        (beams_only, f"views in the beam images of {beams_only} (no intrinsics/ folder)", 24),
        (plain, f"views in {plain}/)", 8),
    ]:
        cam = tmp_path / f"cam_{views}_{source.name}.yaml"
        r = _calibrate(source, "--camera-only", "-o", cam, "--json")
        assert r.exit_code == 0, r.output
        res = json.loads(r.stdout)
        assert res["intrinsics"]["views_used"] >= views - 2
        assert len(res["intrinsics"]["views"]) == views
        assert abs(res["camera"]["matrix"][0][0] / fx_true - 1) < 0.01
        assert f"wrote {cam}: camera 640x512" in r.stderr
        assert folder in r.stderr
        _check_camera_file(cam)
    # the file serves calibrate --intrinsics ...
    small = tmp_path / "small"
    small.mkdir()
    for b in ("beam_1", "beam_2"):
        shutil.copytree(dataset / b, small / b)
    r = _calibrate(small, "--intrinsics", cam, "-o", tmp_path / "rig.yaml", "--partial")
    assert r.exit_code == 0, r.output
    # ... and track --intrinsics
    frames = tmp_path / "frames"
    r = _run("simulate", "frames", "-c", dataset / "truth" / "rig.yaml", "-o", frames, "-p", "wz",
             "--duration", "0.08", "--fps", "100", "--size", "640x512", "-q")  # fmt: skip
    assert r.exit_code == 0, r.output
    r = _run("track", frames, "--intrinsics", cam, "-c", dataset / "truth" / "rig.yaml", "--fps",
             "100", "--window", "0.04", "--polyorder", "1", "-o", tmp_path / "ref.csv",
             "--workers", "1", "-q")  # fmt: skip
    assert r.exit_code == 0, r.output
    # an existing camera file is not replaced without --force
    r = _calibrate(plain, "--camera-only", "-o", cam)
    assert r.exit_code == 1 and "exists" in _errors(r)[0]
    r = _calibrate(plain, "--camera-only", "-o", cam, "--force")
    assert r.exit_code == 0, r.output
    (tmp_path / "empty").mkdir()
    r = _calibrate(tmp_path / "empty", "--camera-only", "-o", tmp_path / "c.yaml")
    assert r.exit_code == 1
    assert _errors(r) == [f"error: {tmp_path / 'empty'}: no image files: expected chessboard "
                          "images, or a dataset"]  # fmt: skip


def test_camera_out_keeps_the_intrinsics_when_the_beams_fail(dataset: Path, tmp_path: Path) -> None:
    d = tmp_path / "ds"
    shutil.copytree(dataset / "intrinsics", d / "intrinsics")
    shutil.copytree(dataset / "beam_1", d / "beam_1")
    for p in sorted((d / "beam_1").glob("*.png"))[1:]:
        _corrupt(p)
    cam, out = tmp_path / "camera.yaml", tmp_path / "rig.yaml"
    r = _calibrate(d, "-o", out, "--camera-out", cam)
    assert r.exit_code == 1 and "beam 1: 1 usable image(s)" in _errors(r)[0]
    assert not out.exists()
    assert f"wrote {cam}: camera 640x512" in r.output
    _check_camera_file(cam)
    # --camera-out may not be one of the inputs or the other output
    r = _calibrate(d, "-o", out, "--camera-out", cam, "--intrinsics", cam)
    assert r.exit_code == 1 and "is also --intrinsics" in _errors(r)[0]
    r = _calibrate(d, "-o", out, "--camera-out", out)
    assert r.exit_code == 1 and "is also --output" in _errors(r)[0]


def interrupt_after_start(args: list[str], started: Callable[[], bool]) -> tuple[float, str, int]:
    """Run ``ldvtool ARGS`` in its own process group, wait until ``started()``, send SIGINT to
    the group as a terminal's Ctrl-C does; return (seconds to exit, stderr, exit status)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    def as_from_a_terminal() -> None:
        # a shell runs a command with Ctrl-C at its default; this test may itself run where
        # SIGINT is ignored (a background job of a non-interactive shell), which a child inherits
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_SETMASK, set())

    proc = subprocess.Popen(
        [sys.executable, "-m", "ldvtool", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=as_from_a_terminal,
    )
    try:
        deadline = time.monotonic() + 120
        while not started() and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        assert started(), "the work never started"
        time.sleep(0.3)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        return time.monotonic() - t0, err, proc.returncode
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_ctrl_c_stops_calibrate_at_once(dataset: Path, tmp_path: Path) -> None:
    d = tmp_path / "ds"
    shutil.copytree(dataset, d)
    for k in range(3):  # enough images that the work is far from done when Ctrl-C comes
        for b in d.glob("beam_*"):
            for p in list(b.glob("img_00?.png")):
                shutil.copy(p, b / f"copy{k}_{p.name}")
    out, cam = tmp_path / "rig.yaml", tmp_path / "camera.yaml"
    seconds, err, status = interrupt_after_start(
        ["calibrate", str(d), "--board", "9x6", "--square", "30", "-o", str(out),
         "--camera-out", str(cam), "--intrinsics", str(d / "camera.yaml"), "--workers", "2",
         "-q"],
        started=lambda: cam.exists(),
    )  # fmt: skip
    assert status == 130, err
    assert err.strip().splitlines() == ["error: interrupted"]
    assert seconds < 1.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera.yaml", "ds"]


@pytest.mark.parametrize(
    ("option", "name"),
    [
        ("--report", "beam_1/img_000.png"),
        ("--camera-out", "camera.yaml"),
        ("--output", "camera.yaml"),
        ("--report", "intrinsics/view_000.png"),
        ("--camera-only", "img_000.png"),  # -o cam.yaml, a hard link to img_000.png
    ],
)
def test_outputs_never_replace_the_datasets_files(
    small: Path, dataset: Path, tmp_path: Path, option: str, name: str
) -> None:
    shutil.copytree(dataset / "intrinsics", small / "intrinsics")
    out = small / name
    if option == "--camera-only":
        small = small / "beam_1"
        out = small / "cam.yaml"
        out.hardlink_to(small / name)
        args = ["--camera-only", "-o", out]
    else:
        args = ["-o", tmp_path / "r.yaml", option, small / name]
        if option == "--output":
            args = ["-o", small / name]
    before = {p: p.read_bytes() for p in small.rglob("*") if p.is_file()}
    r = _calibrate(small, *args, "--force")
    assert r.exit_code == 1 and len(_errors(r)) == 1, r.output
    assert _errors(r)[0] == (
        f"error: {out}: is also the dataset's {name}, read by this command: "
        "an output cannot replace it"
    )
    assert {p: p.read_bytes() for p in small.rglob("*") if p.is_file()} == before
