"""No silent misconfiguration: unknown keys of camera files, warnings on the command line, and
stated rates that the samples contradict."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.motion import make_motion
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.timing import AcquisitionTiming, checked_timing, timing_mismatch
from ldvtool.errors import InputFileError
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recording import write_recording

runner = CliRunner()
RIG = str(example_rig_path())
K = [[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]]
K_DATA = [x for row in K for x in row]


def _load(path: Path) -> object:
    from ldvtool.calibration.camera import load_intrinsics

    return load_intrinsics(path)


# -- camera.yaml: each of the three forms ------------------------------------------------------
@pytest.mark.parametrize(
    ("doc", "problem"),
    [
        (
            {"image_size": [640, 480], "matrix": K, "distorsion": [0.1, 0, 0, 0, 0]},
            "distorsion: unknown key (did you mean `distortion`?)",
        ),
        (
            {"camera": {"image_size": [640, 480], "matrix": K, "rms_px": 0.2}},
            "camera.rms_px: unknown key",
        ),
        (
            {
                "image_width": 640,
                "image_height": 480,
                "camera_matrix": {"rows": 3, "cols": 3, "data": K_DATA},
                "distortion_modle": "plumb_bob",
                "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0, 0, 0, 0, 0]},
            },
            "distortion_modle: unknown key (did you mean `distortion_model`?)",
        ),
        (
            {
                "image_width": 640,
                "image_height": 480,
                "camera_matrix": {"rows": 3, "cols": 3, "dat": K_DATA},
            },
            "camera_matrix.dat: unknown key (did you mean `data`?)",
        ),
    ],
)
def test_unknown_keys_of_ldvtool_and_ros_intrinsics_are_errors(
    tmp_path: Path, doc: dict, problem: str
) -> None:
    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    with pytest.raises(InputFileError) as info:
        _load(path)
    assert str(info.value) == f"{path}: {problem}" or str(info.value).startswith(
        f"{path}: {problem}"
    ), str(info.value)


def test_misspelt_keys_of_filestorage_intrinsics_are_errors(tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "camera.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array(K))
    fs.write("distortion_coeficients", np.zeros((5, 1)))
    fs.write("calibration_time", "today")  # what OpenCV's sample adds: accepted
    fs.release()
    with pytest.raises(InputFileError) as info:
        _load(path)
    assert str(info.value) == (
        f"{path}: distortion_coeficients: unknown key (did you mean `distortion_coefficients`?)"
    )


# -- the command line prints the loaders' warnings ---------------------------------------------
def _recording(path: Path, *, slot_rate_hz: float, stated_hz: float, **extra: object) -> None:
    from ldvtool.io.calibration import load_rig

    rig = load_rig(example_rig_path())
    cfg = AcquisitionConfig(slot_rate_hz=slot_rate_hz, noise_mm_s=0.5)
    sim = simulate(rig, make_motion("wx", seed=1, origin_mm=rig.origin_mm), 0.4, cfg, seed=1)
    meta = {**sim.metadata, "slot_rate_hz": stated_hz, **extra}
    write_recording(path, sim.samples, meta)


def test_replay_warns_of_sections_and_metadata_it_does_not_read(tmp_path: Path) -> None:
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["lab_notes"] = {"operator": "A. B."}
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    rec = tmp_path / "rec.csv"
    _recording(rec, slot_rate_hz=1500.0, stated_hz=1500.0, operator="A. B.")
    res = runner.invoke(app, ["replay", str(rec), "-c", str(rig), "-o", str(tmp_path / "tw.csv")])
    assert res.exit_code == 0, res.output
    assert (
        f"warning: {rig}: lab_notes: unknown section, kept as it is (ldvtool does not read it)"
        in res.stderr
    )
    assert "unknown metadata key `operator`, ignored" in res.stderr


def test_a_misspelt_acquisition_key_stops_the_command(tmp_path: Path) -> None:
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["acquisition"]["setle_s"] = doc["acquisition"].pop("settle_s")
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    res = runner.invoke(app, ["inspect", "-c", str(rig)])
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        f"error: {rig}: acquisition.setle_s: unknown key (did you mean `settle_s`?)"
    )


# -- a stated rate the samples contradict --------------------------------------------------------
def test_timing_mismatch_is_found_and_the_samples_timing_used() -> None:
    from ldvtool.io.calibration import load_rig

    rig = load_rig(example_rig_path())
    cfg = AcquisitionConfig(slot_rate_hz=1500.0)
    sim = simulate(rig, make_motion("wx", seed=0, origin_mm=rig.origin_mm), 0.2, cfg, seed=0)
    td = AcquisitionTiming("time-division", 750.0)
    found = timing_mismatch(td, sim.samples, 6)
    assert found is not None and found.stated == td
    assert found.measured.mode == "time-division"
    assert found.measured.rate_hz == pytest.approx(1500.0, rel=1e-9)
    assert found.period_s == pytest.approx(6 / 1500.0, rel=1e-9)
    assert timing_mismatch(AcquisitionTiming("time-division", 1510.0), sim.samples, 6) is None
    timing, mismatch = checked_timing(
        {}, {"mode": "time-division", "slot_rate_hz": 750.0}, sim.samples, 6
    )
    assert timing == found.measured and mismatch is not None
    assert mismatch.message == (
        "the calibration states 750 Hz (time-division) but the samples of each beam are 4 ms "
        "apart: using 1500 Hz"
    )


def test_replay_warns_of_a_stated_rate_the_samples_contradict_and_uses_theirs(
    tmp_path: Path,
) -> None:
    good, bad = tmp_path / "good.csv", tmp_path / "bad.csv"
    _recording(good, slot_rate_hz=1500.0, stated_hz=1500.0)
    _recording(bad, slot_rate_hz=1500.0, stated_hz=750.0)
    outs = []
    for rec in (good, bad):
        out = tmp_path / f"tw_{rec.stem}.csv"
        res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out)])
        assert res.exit_code == 0, res.output
        outs.append((res, out))
    assert "warning" not in outs[0][0].stderr
    assert (
        f"warning: {bad}: the recording states 750 Hz (time-division) but the samples of each "
        "beam are 4 ms apart: using 1500 Hz"
    ) in outs[1][0].stderr
    rows = [[line for line in out.read_text().splitlines() if line[:1] != "#"] for _, out in outs]
    assert rows[0] == rows[1]


# -- a live source without a stated rate ---------------------------------------------------------
def test_stdin_without_a_stated_rate_gives_the_twists_replay_gives(tmp_path: Path) -> None:
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.results import read_twist_table

    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc.pop("acquisition")
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    rig = load_rig(rig_file)
    cfg = AcquisitionConfig(slot_rate_hz=1500.0, noise_mm_s=0.5, dropout_rate_hz=3.0)
    sim = simulate(rig, make_motion("random", seed=4, origin_mm=rig.origin_mm), 0.5, cfg, seed=4)
    s = sim.samples
    rec = tmp_path / "samples.csv"
    write_recording(rec, s, {})  # no mode, no rate: replay takes them from the samples
    lines = "".join(
        f"{t!r},{b},{v!r},{int(ok)}\n"
        for t, b, v, ok in zip(
            s.t_s.tolist(), s.beam.tolist(), s.velocity_mm_s.tolist(), s.valid.tolist(), strict=True
        )
    )
    live_out, replay_out = tmp_path / "live.csv", tmp_path / "replay.csv"
    res = runner.invoke(
        app,
        ["measure", "-c", str(rig_file), "--source", "stdin", "-q", "-o", str(live_out)],
        input=lines,
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["replay", str(rec), "-c", str(rig_file), "-o", str(replay_out)])
    assert res.exit_code == 0, res.output
    live, live_md = read_twist_table(live_out)
    batch, batch_md = read_twist_table(replay_out)
    assert live_md["slot_rate_hz"] == pytest.approx(1500.0, rel=1e-9)
    assert live_md["max_gap_s"] == pytest.approx(batch_md["max_gap_s"], rel=1e-12)
    np.testing.assert_array_equal(live.t_s, batch.t_s)
    np.testing.assert_array_equal(live.ok, batch.ok)
    np.testing.assert_array_equal(live.twist, batch.twist)


def test_inspect_names_the_sections_it_keeps_but_does_not_read(tmp_path: Path) -> None:
    import json

    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["lab_notes"] = {"operator": "A. B."}
    doc["mounting"] = "bench 3"
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    res = runner.invoke(app, ["inspect", "-c", str(rig)])
    assert res.exit_code == 0, res.output
    assert "unknown sections, kept as they are: lab_notes, mounting" in res.stdout
    assert f"warning: {rig}: mounting: unknown section" in res.stderr
    res = runner.invoke(app, ["inspect", "-c", str(rig), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["unknown_sections"] == ["lab_notes", "mounting"]
    res = runner.invoke(app, ["inspect", "-c", RIG, "--json"])
    assert json.loads(res.stdout)["unknown_sections"] == []
