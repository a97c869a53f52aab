"""The calibration error model through the CLI: inspect's calibration 1-sigma and budget, the
bad inputs, and replay's covariance parts and coverage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.calibration_error import error_model, expected_covariance, second_moment
from ldvtool.core.model import DOF_COLUMNS
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

runner = CliRunner()
KEYS = ["wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s"]


def _rig_file(tmp_path: Path, edit=None) -> Path:
    doc = yaml.safe_load(example_rig_path().read_text())
    if edit is not None:
        edit(doc)
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _covariance(deg: float, mm: float) -> list[list[float]]:
    # (point at z = 0, direction): x, y of the point and x, y of the direction
    return np.diag([mm**2, mm**2, 0.0, np.radians(deg) ** 2, np.radians(deg) ** 2, 0.0]).tolist()


def test_inspect_gives_the_calibration_sigma_and_budget(tmp_path: Path) -> None:
    res = runner.invoke(
        app, ["inspect", "-c", str(example_rig_path()), "--motion-scale", "0.3,40", "--json"]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert list(d["calibration_sigma"]) == list(d["sigma"]) == KEYS
    assert d["motion_scale"] == {"w_rms_rad_s": 0.3, "v_rms_mm_s": 40.0}
    want = expected_covariance(error_model(load_rig(example_rig_path())), second_moment(0.3, 40))
    np.testing.assert_allclose(
        [d["calibration_sigma"][k] for k in KEYS],
        [*np.degrees(want.sigma[:3]), *want.sigma[3:]],
        rtol=1e-12,
    )
    budget = d["calibration_budget"]
    assert sorted(budget) == ["1", "2", "3", "4", "5", "6"]
    for k in KEYS:
        assert sum(b[k] for b in budget.values()) == pytest.approx(1.0, abs=1e-12)
    assert set(d["calibration_sources"].values()) == {"default"}
    assert "beams 1, 2, 3, 4, 5, 6: no covariance" in res.stderr
    # the calibration part scales with the motion
    res2 = runner.invoke(
        app, ["inspect", "-c", str(example_rig_path()), "--motion-scale", "0.6,80", "--json"]
    )
    d2 = json.loads(res2.stdout)
    for k in KEYS:
        assert d2["calibration_sigma"][k] == pytest.approx(2 * d["calibration_sigma"][k])


def test_inspect_names_the_beam_to_calibrate_again(tmp_path: Path) -> None:
    def edit(doc):
        for b in doc["beams"]:
            bad = b["id"] == 3
            b["covariance"] = _covariance(0.25 if bad else 0.05, 2.5 if bad else 0.5)

    rig = _rig_file(tmp_path, edit)
    res = runner.invoke(app, ["inspect", "-c", str(rig), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert set(d["calibration_sources"].values()) == {"covariance"}
    assert "no covariance" not in res.stderr
    top = {
        k: max(d["calibration_budget"], key=lambda b: d["calibration_budget"][b][k]) for k in KEYS
    }
    assert "3" in top.values()
    human = runner.invoke(app, ["inspect", "-c", str(rig)])
    assert "take more calibration images of beam 3" in human.output
    assert "Share of each DOF's calibration variance" in human.output


@pytest.mark.parametrize("value", ["1", "0,3", "-1,2", "a,b", "1,2,3", "nan,1", "inf,2"])
def test_bad_motion_scale_is_one_error_line(value: str) -> None:
    res = runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--motion-scale", value])
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --motion-scale must be two positive")


@pytest.mark.parametrize(
    ("covariance", "words"),
    [
        ([[1.0, 2.0]], "6 x 6"),
        ([[float("nan")] * 6] * 6, "NaN"),
        (np.diag([1.0, -1.0, 0, 0, 0, 0]).tolist(), "negative variance"),
        ((np.eye(6) + np.eye(6, k=1)).tolist(), "not symmetric"),
        ((np.ones((6, 6)) - 2 * np.eye(6)).tolist(), "negative variance"),
        (
            (np.array([[1.0, 2, 0, 0, 0, 0], [2, 1, 0, 0, 0, 0]] + [[0.0] * 6] * 4)).tolist(),
            "positive semi-definite",
        ),
    ],
)
def test_bad_covariance_names_the_beam(tmp_path: Path, covariance, words: str) -> None:
    def edit(doc):
        doc["beams"][4]["covariance"] = covariance

    rig = _rig_file(tmp_path, edit)
    res = runner.invoke(app, ["inspect", "-c", str(rig)])
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    assert f"{rig}" in lines[0] and "beams[4].covariance: beam 5: " in lines[0]
    assert words in lines[0]


def test_bad_refined_sigma_names_the_beam(tmp_path: Path) -> None:
    def edit(doc):
        doc["beams"][1]["refined"] = {"direction_sigma_deg": -1.0, "position_sigma_mm": 0.3}

    rig = _rig_file(tmp_path, edit)
    res = runner.invoke(app, ["inspect", "-c", str(rig)])
    assert res.exit_code == 1
    assert "beams[1].refined.direction_sigma_deg: beam 2: expected a positive number" in (
        res.output
    )


def test_inspect_like_a_recording(tmp_path: Path) -> None:
    rec = tmp_path / "rec.csv"
    res = runner.invoke(
        app, ["simulate", "recording", "-o", str(rec), "-p", "random", "-d", "2", "--seed", "3"]
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, ["inspect", "-c", str(example_rig_path()), "--like", str(rec), "--json"]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["motion_scale"] == {"like": str(rec)}
    assert all(d["calibration_sigma"][k] > 0 for k in KEYS)
    both = runner.invoke(
        app,
        ["inspect", "-c", str(example_rig_path()), "--like", str(rec), "--motion-scale", "1,2"],
    )
    assert both.exit_code == 1 and "not both" in both.output


def _table(path: Path) -> dict[str, np.ndarray]:
    """The columns of a CSV twist table by name (empty fields NaN)."""
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    names = lines[0].split(",")
    rows = [[float(x) if x else np.nan for x in ln.split(",")] for ln in lines[1:]]
    data = np.array(rows).reshape(-1, len(names))
    return {n: data[:, k] for k, n in enumerate(names)}


def _simulate(tmp_path: Path, *extra: str) -> tuple[Path, Path]:
    rec, truth = tmp_path / "rec.csv", tmp_path / "truth.csv"
    args = ["simulate", "recording", "-o", str(rec), "--truth", str(truth), "-p", "random"]
    res = runner.invoke(app, [*args, "-d", "4", "--seed", "2", *extra])
    assert res.exit_code == 0, res.output
    return rec, truth


def test_replay_covariance_writes_the_noise_calibration_and_total_parts(tmp_path: Path) -> None:
    from ldvtool.core.calibration_error import calibration_variance
    from ldvtool.io.tables import TWIST_CAL_SIGMAS, TWIST_SIGMAS, TWIST_TOTAL_SIGMAS

    rec, _ = _simulate(tmp_path, "--noise", "0.5")
    out = tmp_path / "tw.csv"
    args = ["replay", str(rec), "-c", str(example_rig_path()), "--covariance", "-o", str(out)]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)["calibration_error"]
    assert d["pose_drift_sigma"]["after_s"] == pytest.approx(4.0, abs=0.01)
    assert all(x > 0 for x in d["pose_drift_sigma"]["rotation_deg"])
    tab = _table(out)
    ok = tab["ok"] == 1
    noise = np.column_stack([tab[c] for c in TWIST_SIGMAS])[ok]
    cal = np.column_stack([tab[c] for c in TWIST_CAL_SIGMAS])[ok]
    total = np.column_stack([tab[c] for c in TWIST_TOTAL_SIGMAS])[ok]
    np.testing.assert_allclose(total**2, noise**2 + cal**2, rtol=2e-5)
    X = np.column_stack([tab[c] for c in DOF_COLUMNS])
    model = error_model(load_rig(example_rig_path()))
    np.testing.assert_allclose(cal, np.sqrt(calibration_variance(model, X[ok])), rtol=1e-5)
    rms = np.sqrt(np.mean(cal**2, axis=0))
    got = [d["calibration_sigma_rms"][k] for k in KEYS]
    np.testing.assert_allclose(got, [*np.degrees(rms[:3]), *rms[3:]], rtol=1e-4)
    # without --covariance the table keeps its seven columns and two flags
    plain = tmp_path / "plain.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", str(example_rig_path()), "-o", str(plain)])
    assert res.exit_code == 0, res.output
    assert not any(c.startswith("sigma") for c in _table(plain))


def test_replay_truth_coverage_is_normal_when_the_calibration_is_exact(tmp_path: Path) -> None:
    # a calibration known to a millionth of a degree: the noise alone sets the bounds
    def edit(doc):
        for b in doc["beams"]:
            b["covariance"] = _covariance(1e-6, 1e-6)

    rig = _rig_file(tmp_path, edit)
    # simultaneous sampling: no beam is interpolated, the least squares' covariance is exact
    rec, truth = _simulate(tmp_path, "--noise", "0.5", "-c", str(rig), "--mode", "simultaneous")
    res = runner.invoke(
        app, ["replay", str(rec), "-c", str(rig), "--truth", str(truth), "--covariance", "--json"]
    )
    assert res.exit_code == 0, res.output
    cov = json.loads(res.stdout)["calibration_error"]["coverage"]
    assert cov["rows"] > 900
    for n, want in ((1, 0.683), (2, 0.954), (3, 0.997)):
        for k in KEYS:
            assert cov[f"within_{n}_sigma"][k] == pytest.approx(want, abs=0.04), (n, k)
    human = runner.invoke(app, ["replay", str(rec), "-c", str(rig), "--truth", str(truth)])
    assert "Rows within the predicted total's bounds" in human.output
    assert "pose drift from the calibration alone" in human.output


@pytest.mark.parametrize("where", ["current", "history"])
def test_the_camera_frame_rotation_calibrate_recorded_is_counted(
    tmp_path: Path, where: str
) -> None:
    def edit(doc):
        record = {"tool": "ldvtool", "details": {"calibrate": {"frame_rotation_sigma_deg": 0.05}}}
        if where == "current":
            doc["provenance"] = record
        else:
            doc["provenance"] = {"tool": "ldvtool", "command": "refine", "history": [record]}

    rig = _rig_file(tmp_path, edit)
    res = runner.invoke(app, ["inspect", "-c", str(rig), "--json"])
    assert res.exit_code == 0, res.output
    budget = json.loads(res.stdout)["calibration_budget"]
    assert "frame" in budget and budget["frame"]["wx_deg_s"] > 0
    for k in KEYS:
        assert sum(b[k] for b in budget.values()) == pytest.approx(1.0, abs=1e-12)
    plain = json.loads(
        runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--json"]).stdout
    )
    got = json.loads(res.stdout)["calibration_sigma"]
    assert all(got[k] >= plain["calibration_sigma"][k] for k in KEYS)
