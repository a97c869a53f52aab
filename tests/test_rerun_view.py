"""The 3-D view (``[viz]``): what is logged to an ``.rrd`` file, read back with Rerun's own
reader (``rerun.chunk.RrdReader``), and the ``--rerun`` options of measure, replay, calibrate."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.estimators import make_estimator
from ldvtool.core.motion import make_motion
from ldvtool.core.se3 import quaternion_to_rotation
from ldvtool.core.simulate import AcquisitionConfig, Simulator
from ldvtool.core.solver import predicted_sigma
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.plots.rerun_view import DRAW_STEP_S
from tests.conftest import well_conditioned_rig

runner = CliRunner()
RIG = str(example_rig_path())


def rerun_needed() -> Any:
    return pytest.importorskip("rerun")


def read_rrd(path: Path) -> dict[str, dict[str, list[Any]]]:
    """Every entity's columns, its chunks concatenated in the order stored (times in s)."""
    rerun_needed()
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            col = batch.column(name)
            if pa.types.is_duration(col.type):
                values = [None if v is None else v * 1e-9 for v in col.cast(pa.int64()).to_pylist()]
            elif pa.types.is_timestamp(col.type) or name == "rerun.controls.RowId":
                continue
            else:
                values = col.to_pylist()
            cols.setdefault(name, []).extend(values)
    return out


def series(data: dict[str, dict[str, list[Any]]], entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(T,) times, s, and (T, K) scalars of a time series entity, sorted by time."""
    cols = data[entity]
    t = np.asarray(cols["time"], dtype=np.float64)
    v = np.asarray(cols["Scalars:scalars"], dtype=np.float64)
    order = np.argsort(t, kind="stable")
    return t[order], v[order].reshape(len(t), -1)


def _stream(rig: Any, motion: str, seed: int, dropout_hz: float = 0.0) -> list[Any]:
    cfg = AcquisitionConfig(slot_rate_hz=20_000.0, noise_mm_s=0.5, dropout_rate_hz=dropout_hz)
    mot = make_motion(motion, seed=seed, origin_mm=rig.origin_mm, speed_mm_s=150.0)
    sim = Simulator(rig, mot, cfg, seed=seed)
    return [sim.generate(k * 0.02, (k + 1) * 0.02) for k in range(25)]


def _log(tmp_path: Path, rig: Any, blocks: list[Any], **kwargs: Any) -> tuple[Path, Any]:
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

    path = tmp_path / "view.rrd"
    est = make_estimator("interp", rig, mode="time-division", rate_hz=20_000.0)
    with RerunLog(RerunTarget(save=path), rig, **kwargs) as log:
        for block in blocks:
            log.write_samples(block)
            log.write_twists(est.update(block))
        log.write_twists(est.finish())
    return path, log


@pytest.mark.parametrize(("motion", "seed"), [("translate-z", 1), ("rotate-z", 2), ("static", 3)])
def test_rrd_holds_the_rig_the_twists_their_band_the_pose_and_the_counters(
    tmp_path: Path, motion: str, seed: int
) -> None:
    rerun_needed()
    rig = well_conditioned_rig(np.random.default_rng(seed))
    blocks = _stream(rig, motion, seed, dropout_hz=3.0)
    path, log = _log(tmp_path, rig, blocks, beam_noise_mm_s=0.5)
    data = read_rrd(path)
    assert not list(tmp_path.glob(".view.rrd.*"))  # no temporary file left

    # the rig: one line per beam from its point along its direction, and c
    (strips,) = data["/world/rig/beams"]["LineStrips3D:strips"]
    ends = np.asarray(strips, dtype=np.float64)
    assert ends.shape == (rig.n_beams, 2, 3)
    np.testing.assert_allclose(ends[:, 0], rig.points_mm, atol=1e-3)
    along = ends[:, 1] - ends[:, 0]
    np.testing.assert_allclose(
        along / np.linalg.norm(along, axis=1)[:, None], rig.directions, atol=1e-6
    )
    (origin,) = data["/world/rig/origin"]["Points3D:positions"]
    np.testing.assert_allclose(origin, [rig.origin_mm], atol=1e-3)

    # the twists: each DOF with its band, the predicted sigma of 0.5 mm/s beams
    truth = {"translate-z": [0, 0, 0, 0, 0, 150.0], "rotate-z": [0, 0, 90.0, 0, 0, 0]}
    expected = np.array(truth.get(motion, [0.0] * 6))
    sigma = predicted_sigma(rig.matrix(), 0.5) * np.array([180 / math.pi] * 3 + [1.0] * 3)
    names = ["w_x_deg_s", "w_y_deg_s", "w_z_deg_s", "v_x_mm_s", "v_y_mm_s", "v_z_mm_s"]
    for k, name in enumerate(names):
        t, v = series(data, f"/twist/{name}")
        assert v.shape[1] == 3 and len(t) >= 0.45 / DRAW_STEP_S
        good = np.isfinite(v[:, 0])
        assert good.mean() > 0.9
        np.testing.assert_allclose(v[good, 2] - v[good, 0], sigma[k], rtol=1e-6)
        np.testing.assert_allclose(v[good, 0] - v[good, 1], sigma[k], rtol=1e-6)
        # the mean of ~100 estimates per bin is within a few of its sigma of the truth
        assert np.median(np.abs(v[good, 0] - expected[k])) < 2 * sigma[k]
        assert np.all(np.diff(t) > 0)

    # the beams: one line per beam, the valid fraction showing the dropouts
    _, vel = series(data, "/beams/velocity_mm_s")
    _, valid = series(data, "/beams/valid_fraction")
    assert vel.shape[1] == valid.shape[1] == rig.n_beams
    frac = valid[np.isfinite(valid)]
    assert np.all((frac >= 0) & (frac <= 1))
    n_invalid = sum(int((~b.valid).sum()) for b in blocks)
    assert n_invalid > 0 and frac.min() < 1.0

    # the counters, last values: every sample and estimate counted
    for name, value in (
        ("samples", sum(len(b) for b in blocks)),
        ("invalid_samples", n_invalid),
        ("estimates", log.estimates),
    ):
        _, c = series(data, f"/counters/{name}")
        assert c[-1, 0] == value

    # the body: its frame starts at c; translate-z moves it along z, rotate-z turns it about z
    cols = data["/world/body"]
    t = np.asarray(cols["time"])
    p = np.asarray(cols["Transform3D:translation"], dtype=np.float64).reshape(-1, 3)
    q = np.asarray(cols["Transform3D:quaternion"], dtype=np.float64).reshape(-1, 4)
    order = np.argsort(t)
    t, p, q = t[order], p[order], q[order]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    span = t[-1] - t[0]
    moved = p[-1] - p[0]
    if motion == "translate-z":
        np.testing.assert_allclose(moved, [0, 0, 150.0 * span], atol=0.05 * 150 * span)
    else:
        np.testing.assert_allclose(moved, 0.0, atol=0.5)
    # (x, y, z, w): a turn about z is (0, 0, sin(a/2), cos(a/2))
    R = quaternion_to_rotation(q)
    angle = math.degrees(math.atan2(R[-1][1, 0], R[-1][0, 0]) - math.atan2(R[0][1, 0], R[0][0, 0]))
    assert angle == pytest.approx(90.0 * span if motion == "rotate-z" else 0.0, abs=1.0)


def test_drawing_is_decimated_and_the_band_comes_from_the_covariance(tmp_path: Path) -> None:
    rerun_needed()
    rig = load_calibration(example_rig_path()).rig
    blocks = _stream(rig, "static", 5)
    from ldvtool.core.estimators import EstimatorSpec, build_estimator

    spec = EstimatorSpec("kalman", 0.5, 0.5, "ca", math.inf, covariance=True)
    est = build_estimator(spec, rig, "time-division", 20_000.0, np.full(6, 0.5), None)
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

    path = tmp_path / "k.rrd"
    with RerunLog(RerunTarget(save=path), rig) as log:
        kept = []
        for block in blocks:
            log.write_samples(block)
            out = est.update(block)
            kept.append(out)
            log.write_twists(out)
    data = read_rrd(path)
    t, v = series(data, "/twist/v_x_mm_s")
    n_est = sum(len(s) for s in kept)
    duration = blocks[-1].t_s[-1] - blocks[0].t_s[0]
    assert n_est > 5 * len(t)  # decimated: one point per bin
    assert len(t) <= duration / DRAW_STEP_S + 3
    cov = np.concatenate([s.covariance for s in kept])
    sig = np.sqrt(cov[:, 3, 3])
    band = v[:, 2] - v[:, 0]
    assert np.all(band[np.isfinite(band)] >= np.nanmin(sig) * 0.999)
    assert np.all(band[np.isfinite(band)] <= np.nanmax(sig) * 1.001)
    assert np.isfinite(band).mean() > 0.9
    assert log.estimates == n_est


def test_a_fast_stream_is_thinned_for_drawing_and_counted_whole(tmp_path: Path) -> None:
    """At more than drawn_per_s rows a second every k-th sample and estimate (k prime to the
    beams, so that each beam is drawn) is averaged; the counters count every one."""
    rerun_needed()
    rig = well_conditioned_rig(np.random.default_rng(11))
    blocks = _stream(rig, "translate-z", 11, dropout_hz=3.0)
    (tmp_path / "all").mkdir()
    (tmp_path / "thin").mkdir()
    every, _ = _log(tmp_path / "all", rig, blocks, beam_noise_mm_s=0.5)
    thin, log = _log(tmp_path / "thin", rig, blocks, beam_noise_mm_s=0.5, drawn_per_s=4000.0)
    a, b = read_rrd(every), read_rrd(thin)
    assert log._thin_samples.k == 5  # 20,000 samples/s / 4,000, prime to the 6 beams
    for name, value in (("samples", sum(len(x) for x in blocks)), ("estimates", log.estimates)):
        _, c = series(b, f"/counters/{name}")
        assert c[-1, 0] == value
    t_a, v_a = series(a, "/twist/v_z_mm_s")
    t_b, v_b = series(b, "/twist/v_z_mm_s")
    assert len(t_b) == len(t_a)
    np.testing.assert_allclose(t_b, t_a, atol=DRAW_STEP_S)
    # the mean of a fifth of a bin's estimates is within a few of its sigma of the mean of all
    good = np.isfinite(v_a[:, 0]) & np.isfinite(v_b[:, 0])
    sigma = v_a[good, 2] - v_a[good, 0]
    assert np.median(np.abs(v_b[good, 0] - v_a[good, 0])) < sigma[0]
    _, vel = series(b, "/beams/velocity_mm_s")
    assert np.isfinite(vel).any(axis=0).all()  # every beam drawn


def test_a_failed_run_leaves_no_file_and_an_existing_one_untouched(tmp_path: Path) -> None:
    rerun_needed()
    from ldvtool.plots.rerun_view import RerunLog, RerunTarget

    rig = load_calibration(example_rig_path()).rig
    blocks = _stream(rig, "static", 7)
    path = tmp_path / "view.rrd"
    with pytest.raises(RuntimeError), RerunLog(RerunTarget(save=path), rig) as log:
        log.write_samples(blocks[0])
        raise RuntimeError("the source failed")
    assert list(tmp_path.iterdir()) == []
    path.write_text("mine")
    with pytest.raises(RuntimeError), RerunLog(RerunTarget(save=path), rig) as log:
        log.write_samples(blocks[0])
        raise RuntimeError("the source failed")
    assert path.read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == ["view.rrd"]


def test_measure_rerun_save_and_force(tmp_path: Path) -> None:
    rerun_needed()
    out = tmp_path / "m.rrd"
    # paced (not --fast), so that the rates of the last second are known
    args = ["measure", "--duration", "0.8", "--quiet", "--rerun-save", str(out)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    data = read_rrd(out)
    for entity in ("/world/rig/beams", "/world/body", "/twist/v_z_mm_s", "/beams/velocity_mm_s"):
        assert entity in data
    # the live counters of measure: rates, delay and latency
    for name in ("input_rate_hz", "delay_p99_ms", "latency_ms", "samples", "not_estimated"):
        assert f"/counters/{name}" in data, name
    _, samples = series(data, "/counters/samples")
    _, rate = series(data, "/counters/input_rate_hz")
    assert samples[-1, 0] > 0
    assert rate[-1, 0] > 0  # known once the run has lasted 0.2 s of wall-clock time
    before = out.read_bytes()
    res = runner.invoke(app, args)
    assert res.exit_code == 1
    assert res.stderr == f"error: {out}: exists; give --force to replace it\n"
    assert out.read_bytes() == before
    res = runner.invoke(app, [*args, "--force"])
    assert res.exit_code == 0, res.output


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_measure_with_nobody_at_the_address_warns_and_goes_on(tmp_path: Path) -> None:
    rerun_needed()
    port = _closed_port()
    out = tmp_path / "twist.csv"
    res = runner.invoke(
        app,
        ["measure", "--fast", "--duration", "0.3", "--quiet", "-o", str(out),
         "--rerun-addr", f"127.0.0.1:{port}"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    (line,) = res.stderr.splitlines()
    assert line.startswith(f"warning: --rerun-addr 127.0.0.1:{port}: no viewer listens there")
    assert "going on without the 3-D view" in line
    assert out.stat().st_size > 0


def test_a_viewer_that_cannot_be_spawned_is_a_warning(tmp_path: Path, monkeypatch: Any) -> None:
    rr = rerun_needed()

    def no_viewer(*args: Any, **kwargs: Any) -> None:
        raise RuntimeError("no rerun executable")

    monkeypatch.setattr(rr, "spawn", no_viewer)
    out = tmp_path / "m.rrd"
    res = runner.invoke(
        app, ["measure", "--fast", "--duration", "0.3", "-q", "--rerun", "--rerun-save", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert res.stderr.splitlines() == [
        "warning: --rerun: the viewer could not be started (no rerun executable); going on "
        "without it"
    ]
    assert "/twist/w_x_deg_s" in read_rrd(out)


def test_measure_names_the_view_it_saved(tmp_path: Path) -> None:
    rerun_needed()
    out = tmp_path / "run.rrd"
    res = runner.invoke(app, ["measure", "--fast", "--duration", "0.3", "--rerun-save", str(out)])
    assert res.exit_code == 0, res.output
    assert f"3-D view: {out}" in res.stdout.splitlines()
    assert out.is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--rerun-save", "view.csv"], "--rerun-save must end in .rrd, got view.csv"),
        (["--rerun-addr", "localhost"], "--rerun-addr must be HOST:PORT"),
        (["--rerun-addr", "host:99999"], "--rerun-addr must be HOST:PORT"),
    ],
)
def test_bad_rerun_options_are_one_line(args: list[str], message: str) -> None:
    rerun_needed()
    res = runner.invoke(app, ["measure", "--fast", "--duration", "0.1", "-q", *args])
    assert res.exit_code == 1
    (line,) = res.stderr.splitlines()
    assert line.startswith(f"error: {message}")


def test_replay_rerun_save_holds_the_replayed_twists(tmp_path: Path) -> None:
    rerun_needed()
    from ldvtool.io.results import read_twist_table

    rec, tw, view = tmp_path / "rec.csv", tmp_path / "tw.csv", tmp_path / "r.rrd"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-o", str(rec), "-c", RIG, "-d", "2", "--seed", "4",
         "--dropout-rate", "2", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, ["replay", str(rec), "-c", RIG, "-o", str(tw), "--rerun-save", str(view), "-q"]
    )
    assert res.exit_code == 0, res.output
    table, _ = read_twist_table(tw)
    data = read_rrd(view)
    t, v = series(data, "/twist/v_y_mm_s")
    # each drawn point is the mean of the estimates of its bin
    b = np.floor(table.t_s / DRAW_STEP_S).astype(int)
    ok = table.ok
    for k in (3, len(t) // 2, len(t) - 2):
        in_bin = (b == math.floor(t[k] / DRAW_STEP_S)) & ok
        assert v[k, 0] == pytest.approx(table.twist[in_bin, 4].mean(), rel=1e-9, abs=1e-9)
    _, n = series(data, "/counters/estimates")
    assert n[-1, 0] == len(table.t_s)
    # replay with the view alone is something to do; a failed replay leaves no file
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--rerun-save", str(view), "-q"])
    assert res.exit_code == 1 and "exists; give --force" in res.stderr
    # a bad row late in the file: the replay fails after the view has opened
    lines = rec.read_text().splitlines()
    fields = lines[-20].split(",")
    lines[-20] = ",".join([fields[0], fields[1], "abc", *fields[3:]])
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    view_b = tmp_path / "b.rrd"
    res = runner.invoke(
        app, ["replay", str(bad), "-c", RIG, "--rerun-save", str(view_b), "--chunk-rows", "200"]
    )
    assert res.exit_code == 1
    assert res.stderr.startswith(f"error: {bad}: ")
    assert not (tmp_path / "b.rrd").exists()
    assert not list(tmp_path.glob(".b.rrd.*"))


def _fake_calibration_run() -> tuple[Any, Any]:
    """A calibration run as :func:`log_calibration` reads it: two beams of four spots, one
    rejected, and their board poses."""
    from ldvtool.calibration.board import Board

    rig = load_calibration(example_rig_path()).rig
    board = Board(9, 6, 25.0)
    beams, images = {}, []
    for bid in (1, 2):
        beam = rig.beams[rig.index_of(bid)]
        z = np.array([600.0, 900.0, 1200.0, 1500.0])
        pts = np.array([beam.point_at_z(zz) for zz in z])
        pts[2] += [8.0, 0.0, 0.0]
        inliers = np.array([True, True, False, True])
        names = [f"beam_{bid}/img_{k:03d}.png" for k in range(4)]

        def point_at_z(zz: float, b: Any = beam) -> np.ndarray:
            return b.point_at_z(zz)

        fit = SimpleNamespace(
            inliers=inliers,
            distances_mm=np.where(inliers, 0.1, 8.0),
            z_range_mm=np.array([600.0, 1500.0]),
            point_at_z=point_at_z,
        )
        beams[bid] = SimpleNamespace(points_mm=pts, images=names, fit=fit)
        for k, name in enumerate(names):
            pose = SimpleNamespace(
                R_cam_board=np.eye(3), t_cam_board_mm=np.array([0, 0, z[k]]), rms_px=0.2 + k
            )
            images.append(SimpleNamespace(path=f"/d/{name}", name=name, beam=bid, pose=pose))
    run = SimpleNamespace(
        layout=SimpleNamespace(root="/d"),
        camera=SimpleNamespace(matrix=np.diag([800.0, 800.0, 1.0]), image_size=(640, 512)),
        beams=beams,
        beam_images=images,
        board=board,
        problems=lambda: [("beam_2/img_009.png", "no chessboard found")],
        rig=lambda base=None: rig,
    )
    return run, rig


def test_log_calibration_marks_the_rejected_spots(tmp_path: Path) -> None:
    rerun_needed()
    from ldvtool.plots.rerun_view import RerunTarget, log_calibration

    run, rig = _fake_calibration_run()
    path = tmp_path / "cal.rrd"
    log_calibration(RerunTarget(save=path), run, None)
    data = read_rrd(path)
    for bid in (1, 2):
        base = f"/calibration/beam_{bid}"
        (used,) = data[f"{base}/spots"]["Points3D:positions"]
        (rejected,) = data[f"{base}/rejected"]["Points3D:positions"]
        (labels,) = data[f"{base}/rejected"]["Points3D:labels"]
        assert len(used) == 3 and len(rejected) == 1
        np.testing.assert_allclose(rejected[0], run.beams[bid].points_mm[2], atol=1e-3)
        assert labels == [f"rejected: beam_{bid}/img_002.png (8.00 mm off)"]
        (rays,) = data[f"{base}/rays"]["LineStrips3D:strips"]
        assert len(rays) == 4 and np.allclose(np.asarray(rays)[:, 0], 0.0)
        for k in range(4):
            (outline,) = data[f"/calibration/boards/beam_{bid}/img_{k:03d}"]["LineStrips3D:strips"]
            (strip,) = outline
            assert np.asarray(strip).shape == (5, 3)  # closed
            assert np.allclose(np.asarray(strip)[:, 2], 600.0 + 300.0 * k)
    (doc,) = data["/calibration/skipped_images"]["TextDocument:text"]
    assert doc == ["- beam_2/img_009.png: no chessboard found"]
    assert "/world/camera/image" in data
    (strips,) = data["/world/rig/beams"]["LineStrips3D:strips"]
    np.testing.assert_allclose(np.asarray(strips)[:, 0], rig.points_mm, atol=1e-3)


def test_calibrate_rerun_options_are_checked_before_the_work(tmp_path: Path) -> None:
    rerun_needed()
    (tmp_path / "ds").mkdir()
    view = tmp_path / "cal.rrd"
    view.write_text("mine")
    base = ["calibrate", str(tmp_path / "ds"), "--board", "9x6", "--square", "25"]
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "rig.yaml"), "--rerun-save", str(view)])
    assert res.exit_code == 1
    assert res.stderr == f"error: {view}: exists; give --force to replace it\n"
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "cam.yaml"), "--camera-only", "--rerun"])
    assert res.exit_code == 1
    assert res.stderr == "error: --rerun is not used with --camera-only (it writes -o alone)\n"
    assert view.read_text() == "mine"


def test_a_missing_extra_is_one_line_naming_it(tmp_path: Path) -> None:
    """rerun-sdk not installed (its import fails): one error line naming the extra, nothing
    written; without the options nothing needs it."""
    code = (
        "import sys; sys.modules['rerun'] = None\n"
        "from ldvtool.cli.main import main\n"
        "sys.argv = ['ldvtool', *sys.argv[1:]]\n"
        "main()\n"
    )
    out = tmp_path / "m.rrd"
    for args in (["measure", "--fast", "--duration", "0.1", "--rerun-save", str(out)],
                 ["measure", "--fast", "--duration", "0.1", "--rerun"]):  # fmt: skip
        res = subprocess.run(
            [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120
        )
        assert res.returncode == 1, res.stderr
        assert res.stderr == (
            'error: the 3-D view needs the optional package rerun-sdk: pip install "ldvtool[viz]"\n'
        )
    assert list(tmp_path.iterdir()) == []
    res = subprocess.run(
        [sys.executable, "-c", code, "measure", "--fast", "--duration", "0.1", "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr


def test_rerun_is_imported_only_by_the_view() -> None:
    """Importing the commands that take --rerun, the live loop, replay and the package's
    other modules does not import rerun; ``measure --help`` does not either."""
    code = (
        "import sys\n"
        "import ldvtool.cli.measure_cmd, ldvtool.cli.replay_cmd, ldvtool.cli.calibrate_cmd\n"
        "import ldvtool.cli.viz_options, ldvtool.acquisition.run, ldvtool.core.replay\n"
        "import ldvtool.plots.rerun_view\n"
        "from ldvtool.cli.main import main\n"
        "sys.argv = ['ldvtool', 'measure', '--help']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print(','.join(m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')),"
        " file=sys.stderr)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == ""
    assert "--rerun-save" in res.stdout
