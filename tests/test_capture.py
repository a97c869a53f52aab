"""``ldvtool capture`` against a simulated camera, with the galvo parked through the fake of the
nidaqmx API that the ``nidaqmx`` source is tested with.

The simulated camera renders the board where a scripted user holds it and the spot of the beam
the fake galvo points at (found from the AO voltages last written to the fake task), so a
wrong or missing parking shows up as a wrong or missing spot.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from test_acquisition_nidaqmx import FakeDriver
from typer.testing import CliRunner

from ldvtool.acquisition.galvo import GalvoParker
from ldvtool.calibration.board import Board
from ldvtool.calibration.capture import (
    DEPTH_STEP_MM,
    LOG_NAME,
    edge_blur_px,
    quick_corners,
    view_params,
)
from ldvtool.calibration.capture_camera import (
    CameraSource,
    FrameFiles,
    Move,
    OpenCVCamera,
    ScriptedUser,
    SimulatedCamera,
)
from ldvtool.calibration.capture_session import CapturePlan, CaptureSession, CaptureView
from ldvtool.calibration.geometry import angle_between_deg
from ldvtool.calibration.pipeline import (
    MAX_DIRECTION_SIGMA_DEG,
    MIN_SPAN_MM,
    calibrate_dataset,
)
from ldvtool.calibration.render import default_camera
from ldvtool.cli.main import app
from ldvtool.errors import OptionError
from ldvtool.io.calibration import load_calibration
from ldvtool.io.daq_config import DaqConfig
from ldvtool.io.examples import example_rig_path

runner = CliRunner()
SIZE = (480, 384)
#: The full capture's frames: at 480 x 384 a pixel is 2.8 mm at 1.5 m, and the spots' errors
#: (a tenth of a pixel) reach the robust line fit's 0.2 mm floor for outliers.
FULL_SIZE = (640, 512)
BOARD = Board(9, 6, 30.0)
EXAMPLE = Path(example_rig_path()).parent / "example_dataset"
#: Beam 1's bad frames, and what each is rejected as.
BAD = {
    "same depth": "depth covered",
    "blurred": "blurred",
    "no board": "no board",
    "two spots": "two spots",
    "spot on an edge": "spot on an edge",
    "face-on": "face-on",
}


#: The AO channels of the galvo (and what else the nidaqmx configuration needs).
DAQ = {"device": "Dev1", "ai_channel": "ai0", "ao_channels": ["ao0", "ao1"], "clock_rate_hz": 3e4}


@pytest.fixture(scope="module")
def cal() -> Any:
    """The example rig with a daq section."""
    c = load_calibration(example_rig_path())
    c.document = {**c.document, "acquisition": {**c.document["acquisition"], "daq": DAQ}}
    return c


def _pointing(driver: FakeDriver, config: DaqConfig) -> Any:
    """The beam whose scan voltages the fake galvo task was last given (None: none, or 0 V)."""

    def beam() -> int | None:
        tasks = [t for t in driver.tasks if t.name == "ldvtool-galvo"]
        if not tasks or not tasks[-1].write.call_args_list:
            return None
        volts = np.atleast_1d(np.asarray(tasks[-1].write.call_args_list[-1].args[0], dtype=float))
        for bid, row in zip(config.beam_ids, config.scan_v, strict=True):
            if np.allclose(row, volts):
                return int(bid)
        return None

    return beam


def _session(
    cal: Any,
    root: Path,
    beams: list[int],
    script: dict[int | None, list[Move]] | None = None,
    *,
    resume: bool = False,
    camera: Any = None,
    views: int = 12,
    size: tuple[int, int] = SIZE,
) -> tuple[CaptureSession, FakeDriver, SimulatedCamera]:
    config = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    driver = FakeDriver(lambda first, n: np.zeros((1, n)))
    aim = GalvoParker(config, driver)
    truth = default_camera(size)
    # depths spread first, then between (more are there if a spot falls off the line)
    depths = (1300.0, 1500.0, 1700.0, 1400.0, 1600.0, 1350.0, 1450.0, 1550.0, 1650.0)
    user = ScriptedUser(depths_mm=depths, script=script)
    sim = SimulatedCamera(truth, BOARD, cal.rig, _pointing(driver, config), user, seed=3)
    known = truth if camera is None else (None if camera == "none" else camera)
    plan = CapturePlan(
        root, BOARD, cal.rig, beams, camera=known, camera_from="truth", resume=resume,
        intrinsics_views=views,
    )  # fmt: skip
    return CaptureSession(plan, sim, aim), driver, sim


def _galvo_writes(driver: FakeDriver) -> list[list[float]]:
    (task,) = [t for t in driver.tasks if t.name == "ldvtool-galvo"]
    return [list(np.atleast_1d(c.args[0])) for c in task.write.call_args_list]


def _released(driver: FakeDriver) -> bool:
    names = [(c[0], c.args) for c in driver.calls.mock_calls]
    return names[-2:] == [("stop", ("ldvtool-galvo",)), ("close", ("ldvtool-galvo",))]


@pytest.fixture(scope="module")
def captured(cal, tmp_path_factory) -> tuple[Path, CaptureSession, Any, FakeDriver, Any]:
    """A full capture of the example rig, beam 1 with one bad frame of each kind."""
    root = tmp_path_factory.mktemp("cap") / "ds"
    # a spot kept at 1300 mm, the same depth again, then each bad frame at a new depth
    script: dict[int | None, list[Move]] = {1: [Move("good", 1300.0), Move("same depth", 1300.0)]}
    script[1] += [Move(kind, 1400.0) for kind in BAD if kind != "same depth"]
    session, driver, sim = _session(cal, root, cal.rig.ids, script, size=FULL_SIZE)
    summary = session.run()
    return root, session, summary, driver, sim


@pytest.mark.slow
def test_full_capture_calibrates_within_calibrates_targets(captured, cal) -> None:
    root, _, summary, _, _ = captured
    assert summary.complete, summary.incomplete()
    run = calibrate_dataset(root, BOARD, workers=1)
    assert not run.errors, run.errors
    # none of calibrate's warnings about a short span or an uncertain direction
    assert not [w for w in run.warnings if "cover only" in w or "uncertain" in w], run.warnings
    judged = {b.id: b for b in summary.beams}
    for beam in cal.rig.beams:
        fit = run.beams[beam.id].fit
        # the capture's running fit is calibrate's, to the last digit
        assert judged[beam.id].sigma_deg == pytest.approx(fit.direction_sigma_deg, rel=1e-9)
        assert fit.span_mm >= MIN_SPAN_MM
        assert fit.direction_sigma_deg <= MAX_DIRECTION_SIGMA_DEG
        assert angle_between_deg(fit.direction, beam.direction) < 0.1
        # the line passes within a millimetre of the true one at the target depth
        assert np.linalg.norm(fit.point_at_z(1500.0) - beam.point_at_z(1500.0)) < 1.0


def test_each_bad_frame_is_rejected_for_its_reason(captured) -> None:
    root, _, summary, _, sim = captured
    log = yaml.safe_load((root / LOG_NAME).read_text())
    kinds = {r["frames"][0]: r["kind"] for r in log["rejected"]}
    shown = {k: kind for k, beam, kind in sim.shown if beam == 1}
    for frame, kind in shown.items():
        if kind in BAD:
            assert kinds.get(frame) == BAD[kind], (frame, kind, log["rejected"])
    # every rejected frame is logged with its reason, and none of them was kept
    assert sum(r["count"] for r in log["rejected"]) == sum(summary.rejected.values())
    assert all(r["reason"] for r in log["rejected"])
    reasons = {r["kind"]: r["reason"] for r in log["rejected"]}
    assert "depth already covered" in reasons["depth covered"]
    assert "blurred" in reasons["blurred"] and "px wide" in reasons["blurred"]
    assert "2 laser spots" in reasons["two spots"]
    assert "square's edge" in reasons["spot on an edge"]
    assert "face-on" in reasons["face-on"]
    kept = {img["file"] for b in log["beams"].values() for img in b["images"]}
    assert len(kept) == summary.kept == sum(len(b.files) for b in summary.beams)
    assert not (root / ".capture").exists()


def test_galvo_parked_at_each_beams_scan_and_released(captured, cal) -> None:
    _, session, _, driver, sim = captured
    config = session.aim.config
    writes = _galvo_writes(driver)
    expected = [list(row) for row in config.scan_v] + [[0.0, 0.0]]
    assert writes == expected
    assert _released(driver)
    # every frame of a beam stage showed the spot of the beam being captured
    order = [b for _, b, _ in sim.shown]
    assert order == sorted(order)
    (task,) = driver.tasks
    task.ao_channels.add_ao_voltage_chan.assert_called_once_with(
        "Dev1/ao0,Dev1/ao1", min_val=-10.0, max_val=10.0
    )


def test_log_has_times_camera_settings_and_voltages(captured, cal) -> None:
    root, *_ = captured
    log = yaml.safe_load((root / LOG_NAME).read_text())
    assert log["board"] == {"cols": 9, "rows": 6, "square_mm": 30.0}
    (run,) = log["runs"]
    assert run["camera"]["settings"]["width"] == FULL_SIZE[0]
    assert run["started_utc"] and run["ended_utc"]
    for beam in cal.rig.beams:
        entry = log["beams"][beam.id]
        assert entry["done"] and entry["span_mm"] >= MIN_SPAN_MM
        assert entry["aimed"][-1]["volts"] == pytest.approx(list(beam.extra["scan"]))
        assert entry["aimed"][-1]["aimed_utc"]
    # the kept spots are DEPTH_STEP_MM apart at least
    for entry in log["beams"].values():
        z = sorted(img["point_mm"][2] for img in entry["images"])
        assert min(np.diff(z)) >= DEPTH_STEP_MM


@pytest.mark.slow
def test_ctrl_c_releases_the_galvo_keeps_images_and_resume_finishes(cal, tmp_path) -> None:
    root = tmp_path / "ds"
    session, driver, sim = _session(cal, root, [1, 2])
    reads = {"n": 0}
    inner = sim.read

    def read() -> Any:
        if sim.pointing() == 2:
            reads["n"] += 1
            if reads["n"] == 3:
                raise KeyboardInterrupt
        return inner()

    sim.read = read  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        session.run()
    assert _released(driver) and _galvo_writes(driver)[-1] == [0.0, 0.0]
    kept = sorted(p.name for p in (root / "beam_1").iterdir())
    assert len(kept) >= 5
    assert all(cv2.imread(str(root / "beam_1" / n)) is not None for n in kept)
    assert len(list((root / "beam_2").iterdir())) == 2
    log = yaml.safe_load((root / LOG_NAME).read_text())
    assert log["beams"][1]["done"] and not log["beams"][2]["done"]
    assert not (root / ".capture").exists()

    again, driver2, sim2 = _session(cal, root, [1, 2], resume=True)
    restored: list[tuple[int, int]] = []

    class Progress(CaptureView):
        def restoring(self, session: CaptureSession, done: int, total: int) -> None:
            restored.append((done, total))

    again.view = Progress()
    summary = again.run()
    assert summary.complete
    # the kept images are judged again with progress: every one counted, from 0 to all
    n = len(kept) + 2
    assert restored == [(k, n) for k in range(n + 1)]
    assert sorted(p.name for p in (root / "beam_1").iterdir()) == kept
    assert {b for _, b, _ in sim2.shown} == {2}  # beam 1 was done: not parked again
    assert _galvo_writes(driver2) == [list(again.aim.config.scan_v[1]), [0.0, 0.0]]
    assert len(yaml.safe_load((root / LOG_NAME).read_text())["runs"]) == 2


class _Resized(CameraSource):
    """Frames of the simulated camera, the fourth one at half size."""

    def __init__(self, inner: SimulatedCamera) -> None:
        super().__init__("sized")
        self.inner = inner
        self.n = 0

    def read(self) -> Any:
        frame = self.inner.read()
        self.n += 1
        if frame is not None and self.n == 4:
            small = cv2.resize(frame.image, (SIZE[0] // 2, SIZE[1] // 2))  # 240x192
            return type(frame)(frame.index, frame.t_s, small)
        return frame


def test_frame_of_another_size_is_an_error_with_galvo_released(cal, tmp_path) -> None:
    root = tmp_path / "ds"
    session, driver, sim = _session(cal, root, [3])
    session.source = _Resized(sim)
    with pytest.raises(OptionError, match=r"frame 3 is 240x192 px but the intrinsics"):
        session.run()
    assert _released(driver)
    kept = sorted(f"beam_3/{p.name}" for p in (root / "beam_3").iterdir())
    logged = yaml.safe_load((root / LOG_NAME).read_text())["beams"][3]["images"]
    assert kept and kept == sorted(img["file"] for img in logged)


def test_intrinsics_stage_when_no_camera_is_known(cal, tmp_path) -> None:
    root = tmp_path / "ds"
    script: dict[int | None, list[Move]] = {
        None: [Move("good"), Move("same view"), Move("blurred"), Move("no board")],
        1: [Move("no board")] * 7,
    }
    session, _, sim = _session(cal, root, [1], script, camera="none", views=4)
    sim.user.limit = 7  # the intrinsics' frames; then beam 1's, with no board in view
    summary = session.run()
    st = summary.intrinsics
    assert st is not None and st.done and len(st.files) == 4
    assert sorted(p.name for p in (root / "intrinsics").iterdir()) == [
        f"view_{k:03d}.png" for k in range(4)
    ]
    assert summary.rejected["not new"] == 1 and summary.rejected["blurred"] == 1
    assert summary.rejected["no board"] == 1 + 7  # and beam 1's frames
    assert st.rms_px < 0.2 and st.camera is not None
    assert abs(st.camera.matrix[0, 0] - default_camera(SIZE).matrix[0, 0]) < 10
    assert not (root / "camera.yaml").exists()  # calibrate calibrates from intrinsics/


def test_quick_measures_on_rendered_frames(cal) -> None:
    from ldvtool.calibration.render import View, intrinsic_poses, render_view

    cam = default_camera(SIZE)
    rng = np.random.default_rng(5)
    for R, t in intrinsic_poses(cam, BOARD, 4, rng):
        img, _ = render_view(cam, BOARD, View(R, t, (), 1))
        corners = quick_corners(img, BOARD)
        assert corners is not None
        sharp = edge_blur_px(img, corners, BOARD)
        assert 0.5 < sharp < 1.3  # the renderer's 0.7 px blur and the pixels' own width
        blurred = cv2.GaussianBlur(img, (0, 0), 2.5)
        assert edge_blur_px(blurred, corners, BOARD) > 1.5
        p = view_params(corners, BOARD, SIZE)
        assert np.all((p >= 0) & (p <= 1))


def test_unattended_folder_of_images_judges_every_frame(tmp_path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    for k, p in enumerate(sorted((EXAMPLE / "beam_3").iterdir())):
        (frames / f"frame_{k:02d}.png").write_bytes(p.read_bytes())
    out = tmp_path / "ds"
    res = runner.invoke(
        app,
        ["capture", str(out), "-c", str(example_rig_path()), "--camera", str(frames),
         "--intrinsics", str(EXAMPLE / "camera.yaml"), "--beam", "3", "--board", "9x6",
         "--square", "30", "--json", "--seed", "3", "--intrinsics-views", "5"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["ended"] == "camera ended" and summary["beams"][0]["id"] == 3
    log = yaml.safe_load((out / LOG_NAME).read_text())
    n = len(list(frames.iterdir()))
    assert summary["frames_judged"] == n
    kept = log["beams"][3]["images"]
    assert len(kept) + sum(r["count"] for r in log["rejected"]) == n
    assert all(r["reason"] for r in log["rejected"])
    for img in kept:  # the kept images are the frames, byte for byte as decoded
        a = cv2.imread(str(out / img["file"]), cv2.IMREAD_GRAYSCALE)
        assert any(
            np.array_equal(a, cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for f in frames.iterdir()
        )
    assert "--resume continues it" in res.stderr  # three images do not make a beam
    # options given where they are not read are warned of
    assert "warning: --seed is not used: it seeds --camera simulate only" in res.stderr
    assert "warning: --intrinsics-views is not used: the intrinsics come from" in res.stderr
    assert (out / "camera.yaml").is_file()


def _one_error(res: Any) -> str:
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def _capture(*args: Any) -> Any:
    return runner.invoke(
        app, ["capture", *map(str, args), "--board", "9x6", "--square", "30", "-q"]
    )


def test_bad_inputs_are_one_error_line_and_keep_the_images(cal, tmp_path) -> None:
    rig = example_rig_path()
    cam = EXAMPLE / "camera.yaml"
    # a camera that cannot be opened names the backends tried
    line = _one_error(_capture(tmp_path / "a", "-c", rig, "--camera", "7"))
    assert "--camera 7: cannot open the camera (OpenCV's backends tried:" in line
    assert not (tmp_path / "a").exists()
    # a setting the simulated camera does not have
    line = _one_error(_capture(tmp_path / "s", "-c", rig, "--camera", "simulate", "--exposure", 0))
    assert line == "error: --exposure cannot be set for --camera simulate"
    # a beam the rig does not have
    line = _one_error(_capture(tmp_path / "b", "-c", rig, "--camera", "simulate", "--beam", "9"))
    assert "--beam 9: the rig" in line and "has no beam 9" in line
    # frames of another size than the intrinsics
    small = tmp_path / "small"
    small.mkdir()
    for k in range(2):
        cv2.imwrite(str(small / f"f_{k}.png"), np.full((256, 320), 128, np.uint8))
    line = _one_error(_capture(tmp_path / "c", "-c", rig, "--camera", small, "--intrinsics", cam))
    assert "is 320x256 px but the intrinsics" in line and "are for 640x512" in line
    # a folder's frames cannot be resized: no --size advised (it is refused for a folder)
    assert line.endswith("give frames of 640x512 px or the intrinsics of this size"), line
    # a scan voltage outside the AO range
    doc = copy.deepcopy(cal.document)
    doc["beams"][2]["scan"] = [12.0, 0.2]
    bad_rig = tmp_path / "rig.yaml"
    bad_rig.write_text(yaml.safe_dump(doc))
    line = _one_error(
        _capture(tmp_path / "d", "-c", bad_rig, "--camera", "simulate", "--source", "nidaqmx")
    )
    assert "beams[2].scan: [12.0, 0.2] V is outside the AO range +-10 V" in line
    # a dataset that holds another board: refused, its images untouched
    ds = tmp_path / "e"
    res = _capture(ds, "-c", rig, "--camera", EXAMPLE / "beam_1", "--intrinsics", cam,
                   "--beam", "1")  # fmt: skip
    assert res.exit_code == 0, res.output
    before = {p: p.read_bytes() for p in ds.rglob("*") if p.is_file()}
    res = runner.invoke(
        app,
        ["capture", str(ds), "-c", str(rig), "--camera", "simulate", "--board", "7x5",
         "--square", "30", "--resume"],
    )  # fmt: skip
    line = _one_error(res)
    assert "holds images of a 9x6 board of 30.0 mm squares" in line
    # without --resume a capture folder is not touched either
    assert "give --resume" in _one_error(_capture(ds, "-c", rig, "--camera", "simulate"))
    assert {p: p.read_bytes() for p in ds.rglob("*") if p.is_file()} == before


def test_resume_with_other_intrinsics_than_the_datasets_is_refused(tmp_path) -> None:
    """calibrate reads DATASET/camera.yaml: a resumed capture does not judge new images with
    other intrinsics, and touches nothing."""
    from ldvtool.calibration.camera import load_intrinsics, write_opencv_intrinsics

    rig, cam = example_rig_path(), EXAMPLE / "camera.yaml"
    ds = tmp_path / "ds"
    src = tmp_path / "frames"
    src.mkdir()
    for p in sorted((EXAMPLE / "beam_1").iterdir())[:2]:
        (src / p.name).write_bytes(p.read_bytes())
    res = _capture(ds, "-c", rig, "--camera", src, "--intrinsics", cam, "--beam", "1")
    assert res.exit_code == 0, res.output
    before = {p: p.read_bytes() for p in ds.rglob("*") if p.is_file()}
    given = load_intrinsics(cam)
    matrix = given.matrix.copy()
    matrix[0, 0] += 2.0  # fx, px
    other = dataclasses.replace(given, matrix=matrix)
    other_file = tmp_path / "other.yaml"
    write_opencv_intrinsics(other_file, other)
    line = _one_error(
        _capture(ds, "-c", rig, "--camera", src, "--intrinsics", other_file, "--resume")
    )
    assert line.startswith(f"error: {ds / 'camera.yaml'}: holds other intrinsics than {other_file}")
    assert f"resume with --intrinsics {ds / 'camera.yaml'}" in line
    assert {p: p.read_bytes() for p in ds.rglob("*") if p.is_file()} == before
    # the same intrinsics (the file's own, or none given) resume
    res = _capture(ds, "-c", rig, "--camera", src, "--intrinsics", ds / "camera.yaml", "--resume")
    assert res.exit_code == 0, res.output
    assert _capture(ds, "-c", rig, "--camera", src, "--resume").exit_code == 0


def test_capture_needs_a_daq_section_to_park_the_galvo(tmp_path) -> None:
    line = _one_error(
        _capture(tmp_path / "x", "-c", example_rig_path(), "--camera", "simulate", "--source",
                 "nidaqmx")
    )  # fmt: skip
    assert "acquisition.daq: missing" in line
    assert not (tmp_path / "x").exists()


def test_capture_without_nidaqmx_is_an_error_before_any_frame(cal, tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # not installed
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(cal.document))
    line = _one_error(
        _capture(tmp_path / "x", "-c", rig, "--camera", "simulate", "--source", "nidaqmx")
    )
    assert "pip install 'ldvtool[nidaqmx]'" in line
    assert not (tmp_path / "x").exists()  # not even the intrinsics views were captured


def test_frame_files_source_reads_a_folder_in_order(tmp_path) -> None:
    for k in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"f_{k}.png"), np.full((8, 10), 10 * k, np.uint8))
    src = FrameFiles(str(tmp_path))
    src.open()
    frames = [src.read() for _ in range(4)]
    assert [f.index for f in frames[:3]] == [0, 1, 2] and frames[3] is None  # type: ignore[union-attr]
    assert [int(f.image[0, 0]) for f in frames[:3]] == [0, 10, 20]  # type: ignore[union-attr]
    assert src.settings == {"width": 10, "height": 8} and not math.isnan(frames[0].t_s)  # type: ignore[union-attr]


class _FastCapture:
    """Stands in for ``cv2.VideoCapture``: ``n`` colour frames, faster than they are judged; it
    takes a frame size but not an exposure."""

    def __init__(self, n: int) -> None:
        self.n, self.k = n, 0
        self.props: dict[int, float] = {cv2.CAP_PROP_FPS: 200.0}

    def isOpened(self) -> bool:
        return True

    def getBackendName(self) -> str:
        return "FAKE"

    def set(self, prop: int, value: float) -> bool:
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, Any]:
        if self.k >= self.n:
            return False, None
        self.k += 1
        time.sleep(0.001)
        return True, np.full((6, 8, 3), self.k % 256, np.uint8)

    def release(self) -> None:
        pass


def test_live_camera_judges_the_newest_frame_and_skips_the_rest() -> None:
    src = OpenCVCamera("0", size=(8, 6), exposure=-5, opener=lambda target: (_FastCapture(300), ""))
    src.open()
    got = []
    while (frame := src.read()) is not None:
        got.append(frame.index)
        time.sleep(0.01)  # judging takes longer than a frame
    src.close()
    assert got == sorted(set(got)) and len(got) + src.skipped == 300
    assert src.skipped > len(got)  # skipped, not queued
    assert src.settings["width"] == 8 and src.backend == "FAKE"
    (line,) = src.warnings
    assert "did not take exposure -5" in line


def test_advice_says_where_to_put_the_board_next(cal) -> None:
    from ldvtool.calibration.capture import BeamStage, IntrinsicsStage, Look

    beam = cal.rig.beams[0]
    st = BeamStage(beam.id, beam.point_mm, beam.direction)
    assert "hold the board across beam 1" in st.advice()
    st.add("beam_1/img_000.png", beam.point_at_z(1300.0))
    # the board is at 1300 mm now: the next depth is 60 mm further, ~60 mm along the beam
    text = st.advice(Look(depth_mm=1300.0))
    assert "move the board ~60 mm further along the beam (away from the camera)" in text
    assert "to z ~1360 mm; 4 more image(s) needed" in text
    st.add("x.png", beam.point_at_z(1360.0))
    assert st.span_mm < MIN_SPAN_MM and st.next_depth_mm() == pytest.approx(1420.0)
    assert "back along the beam (towards the camera)" in st.advice(Look(depth_mm=1700.0))
    st.add("x.png", beam.point_at_z(1500.0))
    assert st.next_depth_mm() == pytest.approx(1430.0)  # the middle of a gap of 140 mm
    for z in (1430.0, 1560.0):
        st.add("y.png", beam.point_at_z(z))
    assert st.done and st.advice() == "beam 1 is complete"
    assert st.covering(1550.0, DEPTH_STEP_MM) == ("y.png", pytest.approx(1560.0))
    intr = IntrinsicsStage(3, image_size=SIZE)
    assert "new place" in intr.advice()
    grid = np.stack(np.meshgrid(np.arange(9) * 10.0, np.arange(6) * 10.0), -1).reshape(-1, 2)
    corners = grid + np.array([40.0, 40.0])
    params = view_params(corners, BOARD, SIZE)
    intr.add("intrinsics/view_000.png", corners, params, BOARD)
    assert "not new: the view is like intrinsics/view_000.png" in str(intr.not_new(corners, params))
    # the same board moved by a few pixels is not new; moved into other cells of the image it is,
    # although the pose measures barely differ
    assert intr.not_new(corners + 3.0, view_params(corners + 3.0, BOARD, SIZE)) is not None
    far = corners + np.array([250.0, 200.0])
    assert intr.not_new(far, params) is None and intr.new_cells(far) >= 2


def test_terminal_panel_shows_progress_verdict_and_next_step(captured) -> None:
    import io

    from rich.console import Console

    from ldvtool.calibration.capture import Verdict
    from ldvtool.cli.capture_view import TerminalView
    from ldvtool.cli.common import Output

    _, session, *_ = captured
    session.stage = session.beams[0]
    view = TerminalView(Output(), live=True, preview=False)
    view.times = [0.0, 0.1, 0.2]
    v = Verdict(12, 1.2, "beam 1", kind="blurred", reason="blurred: the board's edges ...")
    buf = io.StringIO()
    Console(file=buf, width=140).print(view._panel(session, v))
    text = buf.getvalue()
    assert "/5 images" in text and "blurred: the board's edges" in text
    assert "beam 1 is complete" in text and "(10.0/s)" in text


class _Keys:
    """A user at the keys: ``keys`` pressed one per frame, answers to the aiming prompt."""

    def __init__(self, keys: list[str | None], confirm: bool = True) -> None:
        from ldvtool.calibration.capture_session import CaptureView

        self.view = CaptureView()
        self.keys = list(keys)
        self.asked: list[int] = []
        self.view.poll = lambda: self.keys.pop(0) if self.keys else None  # type: ignore[method-assign]

        def confirm_aim(session: Any, beam: int) -> bool:
            self.asked.append(beam)
            return confirm

        self.view.confirm_aim = confirm_aim  # type: ignore[method-assign]


def test_keys_quit_skip_and_keep_anyway(cal, tmp_path) -> None:
    from ldvtool.acquisition.galvo import ManualAim

    # q before the first frame: nothing judged, the log written, resumable
    session, _, sim = _session(cal, tmp_path / "a", [1, 2])
    user = _Keys(["q"])
    session.view = user.view
    summary = session.run()
    assert summary.ended == "quit" and summary.frames == 0 and not sim.shown
    assert yaml.safe_load((tmp_path / "a" / LOG_NAME).read_text())["runs"][0]["ended_utc"]
    # a manual aim at the terminal is confirmed before each beam; n skips beam 1
    session, _, sim = _session(cal, tmp_path / "b", [1, 2])
    session.aim = ManualAim()
    sim.pointing = lambda: session.aim.beam
    session.plan.interactive = True
    user = _Keys(["n", None, None, "q"])
    session.view = user.view
    summary = session.run()
    assert user.asked == [1, 2] and summary.ended == "quit"
    assert [b for _, b, _ in sim.shown] == [2, 2]
    # a frame at a covered depth is kept with k (when it passes every other check)
    script: dict[int | None, list[Move]] = {3: [Move("good", 1300.0), Move("same depth", 1300.0)]}
    session, _, sim = _session(cal, tmp_path / "c", [3], script)
    user = _Keys([None, "k", "q"])
    session.view = user.view
    summary = session.run()
    assert summary.kept == 2 and summary.rejected == {}


def test_live_camera_judges_no_frame_taken_before_the_galvo_moved() -> None:
    from ldvtool.calibration.capture_camera import SETTLE_S

    src = OpenCVCamera("0", opener=lambda target: (_FastCapture(400), ""))
    src.open()
    first = src.read()
    src.settle()
    after = src.read()
    src.close()
    assert first is not None and after is not None
    assert after.t_s >= first.t_s + SETTLE_S and after.index > first.index + 1


@pytest.mark.slow
def test_ctrl_c_on_the_command_line_is_one_line_and_keeps_the_images(tmp_path) -> None:
    from test_calib_cli import interrupt_after_start

    out = tmp_path / "ds"
    _, err, status = interrupt_after_start(
        ["capture", str(out), "-c", str(example_rig_path()), "--camera", "simulate",
         "--intrinsics", str(EXAMPLE / "camera.yaml"), "--board", "9x6", "--square", "30", "-q"],
        started=lambda: len(list((out / "beam_1").glob("img_*.png"))) >= 2,
    )  # fmt: skip
    assert status == 130, err
    assert err.strip().splitlines() == ["error: interrupted"]
    log = yaml.safe_load((out / LOG_NAME).read_text())
    logged = sorted(img["file"] for img in log["beams"][1]["images"])
    on_disk = sorted(f"beam_1/{p.name}" for p in (out / "beam_1").iterdir())
    assert len(on_disk) >= 2 and logged == on_disk
    assert all(cv2.imread(str(out / f)) is not None for f in on_disk)
    assert log["runs"][0]["ended_utc"] and not (out / ".capture").exists()


def test_live_stream_through_opencv_skips_and_logs_its_settings(tmp_path) -> None:
    from ldvtool.calibration.render import View, intrinsic_poses, render_view

    cam = default_camera(SIZE)
    video = tmp_path / "views.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, SIZE, False)
    rng = np.random.default_rng(2)
    for k, (R, t) in enumerate(intrinsic_poses(cam, BOARD, 6, rng)):
        for _ in range(5):  # each view held for 5 frames
            writer.write(render_view(cam, BOARD, View(R, t, (), k))[0])
    writer.release()
    out = tmp_path / "ds"
    res = runner.invoke(
        app,
        ["capture", str(out), "-c", str(example_rig_path()), "--camera", f"file://{video}",
         "--exposure", "7", "--board", "9x6", "--square", "30", "--intrinsics-views", "3",
         "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "did not take exposure 7" in res.stderr
    summary = json.loads(res.stdout)
    assert summary["frames_judged"] + summary["frames_skipped"] == 30
    (run,) = yaml.safe_load((out / LOG_NAME).read_text())["runs"]
    assert run["camera"]["backend"] == "FFMPEG" and run["camera"]["settings"]["width"] == SIZE[0]


@pytest.mark.parametrize("panel", [True, False])
def test_resume_progress_on_a_terminal_with_and_without_the_live_panel(monkeypatch, panel):
    """On a terminal the resumed capture's progress shares the screen with the live panel
    (older rich releases allow one live display at a time): with the panel it is shown in the
    panel, without it as a bar, closed at the end."""
    import io

    from rich.console import Console

    import ldvtool.cli.progress as progress
    from ldvtool.cli.capture_view import TerminalView
    from ldvtool.cli.common import Output

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    if panel:  # older rich releases refuse a second live display (a bar) beside the panel
        monkeypatch.setattr(progress, "progress_bars", lambda out: pytest.fail("a second display"))
    out = Output(False, False)
    screen = io.StringIO()
    out.err = Console(file=screen, force_terminal=True, width=100)
    view = TerminalView(out, live=panel, preview=False)
    assert view.use_panel is panel
    with view.running():
        for done in range(4):
            view.restoring(None, done, 3)  # type: ignore[arg-type]
    assert "judging the kept images again" in screen.getvalue()
    assert view._restore_progress is None  # the bar, if any, is closed
