"""`ldvtool optimize-origin` and `ldvtool design` through the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import make_random_rig, well_conditioned_rig
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.origin import kappa_at, variance_optimal_origin
from ldvtool.io.calibration import load_calibration, save_calibration
from ldvtool.io.examples import example_rig_path

runner = CliRunner()
FAST = ["--samples", "500", "--starts", "3"]


@pytest.fixture
def rig_copy(tmp_path: Path) -> Path:
    """A copy of the example rig with its origin reset to [0, 0, 0]."""
    cal = load_calibration(example_rig_path())
    path = tmp_path / "rig.yaml"
    save_calibration(path, cal.rig.with_origin(np.zeros(3)), cal.document, command="test")
    return path


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), stderr
    return lines[0]


def test_dry_run_reports_and_writes_nothing(rig_copy: Path) -> None:
    before = rig_copy.read_bytes()
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), "--dry-run", *FAST])
    assert res.exit_code == 0, res.output
    assert rig_copy.read_bytes() == before
    for text in ("stored origin", "kappa optimum", "variance optimum", "sigma vx (mm/s)"):
        assert text in res.stdout
    assert f"dry run: {rig_copy} not written" in res.stdout


def test_writes_origin_and_provenance_keeping_other_sections(rig_copy: Path) -> None:
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), "--json", *FAST])
    assert res.exit_code == 0, res.stderr
    data = json.loads(res.stdout)
    cal = load_calibration(rig_copy)
    np.testing.assert_allclose(cal.rig.origin_mm, data["origin_after_mm"], rtol=1e-9)
    kappa_new = float(kappa_at(cal.rig, cal.rig.origin_mm))
    assert kappa_new == pytest.approx(data["kappa_after"], rel=1e-6)
    # the example rig's origin was found by a multi-start search: the global method matches it
    assert kappa_new <= 465.8
    assert data["kappa_before"] > 10 * kappa_new
    details = cal.document["provenance"]["details"]
    assert details["objective"] == "condition" and details["method"] == "global"
    assert details["kappa_before"] == pytest.approx(data["kappa_before"], rel=1e-3)
    assert details["kappa_after"] == pytest.approx(kappa_new, rel=1e-3)
    assert cal.document["acquisition"]["mode"] == "time-division"
    assert [b.extra.get("scan") for b in cal.rig.beams] == [
        b.extra.get("scan") for b in load_calibration(example_rig_path()).rig.beams
    ]
    assert data["evidence"]["starts_agreeing"] >= 2


def test_out_leaves_the_input_untouched(rig_copy: Path, tmp_path: Path) -> None:
    before = rig_copy.read_bytes()
    out = tmp_path / "optimised.yaml"
    res = runner.invoke(
        app, ["optimize-origin", "-c", str(rig_copy), "--out", str(out), "--method", "paper"]
    )
    assert res.exit_code == 0, res.output
    assert rig_copy.read_bytes() == before
    cal = load_calibration(out)
    assert cal.document["provenance"]["details"]["method"] == "paper"
    assert float(kappa_at(cal.rig, cal.rig.origin_mm)) < 1000


def test_variance_objective_writes_the_closed_form_origin(tmp_path: Path) -> None:
    rng = np.random.default_rng(21)
    for k in range(3):
        rig = well_conditioned_rig(rng)
        path = tmp_path / f"r{k}.yaml"
        save_calibration(path, rig)
        res = runner.invoke(
            app, ["optimize-origin", "-c", str(path), "--objective", "variance", "--json", *FAST]
        )
        assert res.exit_code == 0, res.stderr
        data = json.loads(res.stdout)
        expected = variance_optimal_origin(load_calibration(path).rig.with_origin(rig.origin_mm))
        np.testing.assert_allclose(
            load_calibration(path).rig.origin_mm, expected.origin_mm, rtol=1e-9, atol=1e-6
        )
        cands = data["candidates"]
        # the variance optimum has the smallest translational trace of the three origins,
        # the kappa optimum the smallest kappa; the rotational sigmas are the same for all
        assert cands[2]["trace_cov_v_mm2_s2"] <= min(c["trace_cov_v_mm2_s2"] for c in cands)
        assert cands[1]["kappa"] <= min(c["kappa"] for c in cands) * (1 + 1e-9)
        for name in ("wx_deg_s", "wy_deg_s", "wz_deg_s"):
            vals = [c["sigma"][name] for c in cands]
            assert vals == pytest.approx([vals[0]] * 3, rel=1e-6)
        assert load_calibration(path).document["provenance"]["details"]["objective"] == "variance"


def test_plot_writes_a_png(rig_copy: Path, tmp_path: Path) -> None:
    fig = tmp_path / "fig5.png"
    res = runner.invoke(
        app, ["optimize-origin", "-c", str(rig_copy), "--dry-run", "--plot", str(fig), *FAST]
    )
    assert res.exit_code == 0, res.output
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"dry run: {rig_copy} not written" in res.stdout
    assert "no file written" not in res.stdout


def test_rig_that_cannot_sense_6dof_is_refused_and_untouched(tmp_path: Path) -> None:
    rig = make_random_rig(np.random.default_rng(2), n_viewpoints=2, beams_per_viewpoint=3)
    path = tmp_path / "two_vp.yaml"
    save_calibration(path, rig)
    before = path.read_bytes()
    res = runner.invoke(app, ["optimize-origin", "-c", str(path)])
    assert res.exit_code == 1
    line = one_error_line(res.stderr)
    assert "cannot sense 6 DOF" in line and "cannot change the rank" in line
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--box-size", "0,1000,3000"], "--box-size"),
        (["--box-size", "1000,-5,3000"], "--box-size"),
        (["--box-size", "1000,1000"], "--box-size"),
        (["--box-centre", "0,0,inf"], "--box-centre"),
        (["--objective", "speed"], "--objective"),
        (["--method", "fast"], "--method"),
        (["--noise", "0"], "--noise"),
        (["--plot", "fig.gif"], ".png or .pdf"),
    ],
)
def test_bad_options_give_one_error_line_and_leave_the_file(
    rig_copy: Path, args: list[str], needle: str
) -> None:
    before = rig_copy.read_bytes()
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), *args])
    assert res.exit_code == 1, res.output
    assert needle in one_error_line(res.stderr)
    assert rig_copy.read_bytes() == before


def test_non_finite_origin_in_the_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "nan.yaml"
    shutil.copy(example_rig_path(), path)
    doc = yaml.safe_load(path.read_text())
    doc["origin"] = [0.0, float("nan"), 0.0]
    path.write_text(yaml.safe_dump(doc))
    before = path.read_bytes()
    res = runner.invoke(app, ["optimize-origin", "-c", str(path)])
    assert res.exit_code == 1
    assert "origin" in one_error_line(res.stderr)
    assert path.read_bytes() == before


def test_design_separation_json_and_plot(tmp_path: Path) -> None:
    fig = tmp_path / "sep.pdf"
    res = runner.invoke(
        app, ["design", "separation", "-d", "0,400,650", "--json", "--plot", str(fig)]
    )
    assert res.exit_code == 0, res.stderr
    data = json.loads(res.stdout)
    rows = data["rows"]
    assert [r["d_mm"] for r in rows] == [0.0, 400.0, 650.0]
    assert rows[0]["kappa"] is None  # rank < 6: infinite kappa becomes null in JSON
    assert rows[2]["kappa"] < rows[1]["kappa"] < rows[1]["kappa_frame_origin"]
    assert set(rows[2]["sigma"]) == {
        "wx_deg_s",
        "wy_deg_s",
        "wz_deg_s",
        "vx_mm_s",
        "vy_mm_s",
        "vz_mm_s",
    }
    assert fig.read_bytes()[:4] == b"%PDF"


def test_design_patterns_table_and_json() -> None:
    res = runner.invoke(app, ["design", "patterns", "-n", "300", "--points", "6,9"])
    assert res.exit_code == 0, res.output
    assert "< 500" in res.stdout and "(deg/s)" in res.stdout and "median" in res.stdout
    res = runner.invoke(
        app, ["design", "patterns", "-n", "300", "--points", "6:12:3", "--json", "--seed", "4"]
    )
    assert res.exit_code == 0, res.stderr
    data = json.loads(res.stdout)
    assert [r["points"] for r in data["rows"]] == [6, 9, 12]
    for r in data["rows"]:
        assert r["fractions_below"]["500"] <= r["fractions_below"]["1000"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["patterns", "--points", "5"], "--points"),
        (["patterns", "--points", "6.5"], "--points"),
        (["patterns", "--separation", "-1"], "--separation"),
        (["patterns", "--thresholds", "a,b"], "--thresholds"),
        (["separation", "-d", "-100,200"], "--separations"),
        (["separation", "-d", "100:50:10"], "--separations"),
        (["separation", "--pattern", "spiral"], "--pattern"),
        (["separation", "--distance", "0"], "--distance"),
    ],
)
def test_design_bad_options(args: list[str], needle: str) -> None:
    res = runner.invoke(app, ["design", *args])
    assert res.exit_code == 1, res.output
    assert needle in one_error_line(res.stderr)


@pytest.mark.parametrize(
    "args",
    [
        ["optimize-origin", "-c", str(example_rig_path()), "--seed", "-1", "--dry-run"],
        ["design", "patterns", "-n", "100", "--seed", "-1"],
        ["design", "separation", "-d", "650", "--pattern", "random", "--seed", "-1"],
    ],
)
def test_negative_seed_is_one_error_line(args: list[str]) -> None:
    res = runner.invoke(app, args)
    assert res.exit_code == 1, res.output
    assert one_error_line(res.stderr) == "error: --seed must be >= 0, got -1"


@pytest.mark.parametrize(
    "args,line",
    [
        (["--samples", "0"], "error: --samples must be >= 1, got 0"),
        (["--starts", "0"], "error: --starts must be >= 1, got 0"),
        (["--box-centre", "a,b,c"], "like 0,0,1500, got 'a,b,c'"),
        (["--box-size", "a,b,c"], "like 1000,1000,3000, got 'a,b,c'"),
    ],
)
def test_option_values_are_one_error_line(rig_copy: Path, args: list[str], line: str) -> None:
    before = rig_copy.read_bytes()
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), *args])
    assert res.exit_code == 1, res.output
    assert line in one_error_line(res.stderr)
    assert rig_copy.read_bytes() == before


def test_calibration_folder_is_one_error_line(tmp_path: Path) -> None:
    res = runner.invoke(app, ["optimize-origin", "-c", str(tmp_path), "--dry-run"])
    assert res.exit_code == 1
    assert one_error_line(res.stderr) == (
        f"error: {tmp_path}: is a folder; --calibration expects a file"
    )


@pytest.mark.parametrize("dry_run", [[], ["--dry-run"]])
def test_plot_in_a_missing_folder_fails_before_writing_the_origin(
    rig_copy: Path, tmp_path: Path, dry_run: list[str]
) -> None:
    before = rig_copy.read_bytes()
    plot = tmp_path / "missing" / "x.png"
    res = runner.invoke(
        app, ["optimize-origin", "-c", str(rig_copy), "--plot", str(plot), *FAST, *dry_run]
    )
    assert res.exit_code == 1
    assert one_error_line(res.stderr) == (
        f"error: {plot}: cannot write: folder {plot.parent} does not exist"
    )
    assert rig_copy.read_bytes() == before  # the origin was not written
    folder = tmp_path / "figdir.png"
    folder.mkdir()
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), "--plot", str(folder)])
    assert res.exit_code == 1
    assert one_error_line(res.stderr) == f"error: {folder}: is a folder; --plot expects a file"
    assert rig_copy.read_bytes() == before


@pytest.mark.parametrize("name", ["junk.png", "rig.txt", "rig"])
def test_out_must_be_a_yaml_file(rig_copy: Path, tmp_path: Path, name: str) -> None:
    before = rig_copy.read_bytes()
    out = tmp_path / name
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), "-o", str(out), *FAST])
    assert res.exit_code == 1
    assert one_error_line(res.stderr).startswith(
        f"error: {out}: --out is a calibration file, written as YAML: give it a .yaml or .yml name"
    )
    assert not out.exists() and rig_copy.read_bytes() == before
    missing = tmp_path / "missing" / "rig.yaml"
    res = runner.invoke(app, ["optimize-origin", "-c", str(rig_copy), "-o", str(missing)])
    assert res.exit_code == 1
    assert "does not exist" in one_error_line(res.stderr)


def test_method_help_describes_the_global_search() -> None:
    import re

    res = runner.invoke(app, ["optimize-origin", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    text = re.sub(r"[\s│]+", " ", res.output)
    assert "batched quasi-Newton descents on log kappa" in text
    assert "polished by Nelder-Mead" in text
    assert "multi-start Nelder-Mead" not in text


@pytest.mark.parametrize(
    "args,line",
    [
        (
            ["separation", "-d", "100:50:10"],
            "error: --separations '100:50:10': the stop (50) is below the start (100)",
        ),
        (
            ["separation", "-d", "100:500:0"],
            "error: --separations '100:500:0': the step must be > 0, got 0",
        ),
        (
            ["separation", "-d", "100:500:-5"],
            "error: --separations '100:500:-5': the step must be > 0, got -5",
        ),
        (
            ["patterns", "--thresholds", "abc"],
            "error: --thresholds expects numbers like 500,1000 or start:stop:step like "
            "500:2000:500, got 'abc'",
        ),
        (["patterns", "-n", "0"], "error: --patterns must be >= 1, got 0"),
    ],
)
def test_design_option_messages(args: list[str], line: str) -> None:
    res = runner.invoke(app, ["design", *args])
    assert res.exit_code == 1, res.output
    assert one_error_line(res.stderr) == line


@pytest.mark.parametrize(
    "args",
    [
        ["separation", "-d", "650"],
        ["patterns", "-n", "100"],
    ],
)
def test_design_plot_in_a_missing_folder_fails_first(tmp_path: Path, args: list[str]) -> None:
    plot = tmp_path / "missing" / "a.png"
    res = runner.invoke(app, ["design", *args, "--plot", str(plot)])
    assert res.exit_code == 1
    assert one_error_line(res.stderr) == (
        f"error: {plot}: cannot write: folder {plot.parent} does not exist"
    )
    assert "kappa" not in res.stdout  # refused before the study ran
