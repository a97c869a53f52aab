"""`ldvtool inspect` through the CLI: tables, JSON, exit codes and error lines."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import make_random_rig
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.conditions import analyse_rig
from ldvtool.core.model import Rig
from ldvtool.io.calibration import build_document, load_rig, save_calibration
from ldvtool.io.examples import example_rig_path

runner = CliRunner()


def test_inspect_example_rig_table() -> None:
    res = runner.invoke(app, ["inspect", "-c", str(example_rig_path())])
    assert res.exit_code == 0, res.output
    for text in (
        "at least six non-overlapping beams",
        "Equivalent viewpoints",
        "kappa",
        "wx (deg/s)",
    ):
        assert text in res.output
    assert "465.8" in res.output


def test_inspect_json_keys_and_values() -> None:
    res = runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--noise", "2.5", "--json"])
    assert res.exit_code == 0
    data = json.loads(res.stdout)
    assert data["beams"] == 6 and data["viewpoints"] == 3 and data["rank"] == 6
    assert data["conditions"] == {
        "six_beams": True,
        "three_viewpoints": True,
        "non_collinear": True,
    }
    rig = load_rig(example_rig_path())
    rep = analyse_rig(rig, noise_mm_s=2.5)
    assert data["condition_number"] == pytest.approx(rep.condition_number)
    assert data["origin"] == pytest.approx(rig.origin_mm.tolist())
    assert data["sigma"]["wx_deg_s"] == pytest.approx(math.degrees(rep.sigma["wx"]))
    assert data["sigma"]["vz_mm_s"] == pytest.approx(rep.sigma["vz"])
    assert set(data["sigma"]) == {
        "wx_deg_s",
        "wy_deg_s",
        "wz_deg_s",
        "vx_mm_s",
        "vy_mm_s",
        "vz_mm_s",
    }
    # noise scales the sigmas linearly
    res1 = json.loads(
        runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--json"]).stdout
    )
    assert data["sigma"]["vx_mm_s"] == pytest.approx(2.5 * res1["sigma"]["vx_mm_s"])


def test_inspect_degenerate_rig_exits_1_with_reason(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    vp = np.array([50.0, 0, 0])
    spots = np.column_stack([rng.uniform(-100, 100, (6, 2)), np.full(6, 1500.0)])
    rig = Rig.from_arrays(np.tile(vp, (6, 1)), spots - vp)
    path = tmp_path / "one_vp.yaml"
    save_calibration(path, rig)
    res = runner.invoke(app, ["inspect", "-c", str(path), "--json"])
    assert res.exit_code == 1
    data = json.loads(res.stdout)
    assert data["rank"] == 3 and data["conditions"]["three_viewpoints"] is False
    assert data["condition_number"] is None  # inf is not JSON
    err_lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(err_lines) == 1
    assert "cannot sense 6 DOF" in err_lines[0] and "three_viewpoints" in err_lines[0]
    assert str(path) in err_lines[0]


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (None, "no such file"),
        ("beams: [\n", "line 2, column 1"),
        ("format: other\n", "format"),
        ("DIRECTION", "beams[3].direction: not a unit vector"),
        ("NAN", "beams[1].origin: contains NaN"),
        ("DUP", "duplicate id"),
        ("FIVE", "at least 6"),
    ],
)
def test_inspect_bad_files_give_one_error_line(
    tmp_path: Path, content: str | None, fragment: str
) -> None:
    path = tmp_path / "rig.yaml"
    doc = build_document(make_random_rig(np.random.default_rng(0)), command="t")
    if content == "DIRECTION":
        doc["beams"][3]["direction"] = [0, 0, 2]
    elif content == "NAN":
        doc["beams"][1]["origin"] = [0, float("nan"), 0]
    elif content == "DUP":
        doc["beams"][1]["id"] = doc["beams"][0]["id"]
    elif content == "FIVE":
        doc["beams"] = doc["beams"][:5]
    if content in ("DIRECTION", "NAN", "DUP", "FIVE"):
        path.write_text(yaml.safe_dump(doc))
    elif content is not None:
        path.write_text(content)
    res = runner.invoke(app, ["inspect", "-c", str(path)])
    assert res.exit_code == 1
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {path}: ")
    assert fragment in lines[0]
    assert "Traceback" not in res.output


def test_bad_option_values_are_errors_not_tracebacks() -> None:
    res = runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--noise", "-1"])
    assert res.exit_code == 1 and res.stderr.startswith("error: --noise")
    # a value typer cannot convert is a bad input like any other: one line, exit 1
    res = runner.invoke(app, ["inspect", "-c", str(example_rig_path()), "--noise", "abc"])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [
        "error: --noise: input should be a valid number, unable to parse string as a number, "
        "got 'abc'"
    ]
    # usage errors proper keep typer's usage message and status 2
    res = runner.invoke(app, ["inspect"])
    assert res.exit_code == 2
    assert "Missing option '--calibration'" in res.output


def test_folder_for_a_file_is_one_error_line(tmp_path: Path) -> None:
    res = runner.invoke(app, ["inspect", "-c", str(tmp_path)])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [
        f"error: {tmp_path}: is a folder; --calibration expects a file"
    ]
    assert "Traceback" not in res.output and "Usage" not in res.output


def test_unknown_option_and_help_stay_useful() -> None:
    res = runner.invoke(app, ["inspect", "--nosie", "1"])
    assert res.exit_code == 2
    assert "No such option" in res.output and "--noise" in res.output  # with a suggestion
    res = runner.invoke(app, ["inspect", "--help"])
    assert res.exit_code == 0 and "--viewpoint-tol" in res.output


def test_duplicate_key_is_a_problem_with_its_line(tmp_path: Path) -> None:
    text = example_rig_path().read_text(encoding="utf-8")
    path = tmp_path / "dup.yaml"
    path.write_text(text + "origin: [1.0, 2.0, 3.0]\n", encoding="utf-8")
    res = runner.invoke(app, ["inspect", "-c", str(path)])
    assert res.exit_code == 1
    (line,) = res.stderr.strip().splitlines()
    first = next(k for k, ln in enumerate(text.splitlines(), 1) if ln.startswith("origin:"))
    last = len(text.splitlines()) + 1
    assert line == (
        f"error: {path}: line {last}, column 1: duplicate key 'origin' (first at line {first})"
    )


def test_console_script_runs_and_help_is_fast() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ldvtool", "--help"], capture_output=True, text=True, check=True
    )
    assert "inspect" in out.stdout
    # --help must not import the heavy libraries
    code = (
        "import sys; from ldvtool.cli.main import app; "
        "print(','.join(m for m in ('cv2', 'scipy', 'matplotlib', 'h5py', 'rosbags', 'pyuff', "
        "'rerun') if m in sys.modules))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == ""


def test_help_imports_no_command_module() -> None:
    """The groups list their commands from the short helps they were registered with: neither
    ``ldvtool --help`` nor ``ldvtool --version`` imports a command's module, numpy or rich
    (the help is Click's plain layout)."""
    for flag in ("--help", "-h", "--version"):
        code = (
            f"import sys; from ldvtool.cli.main import main; sys.argv = ['ldvtool', {flag!r}]\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "loaded = [m for m in sys.modules if m.endswith('_cmd') or m in ('numpy', 'rich')]\n"
            "print(','.join(sorted(loaded)), file=sys.stderr)"
        )
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        assert res.stderr.strip() == "", res.stderr


def test_registered_short_helps_are_the_commands_own() -> None:
    """Each lazily registered command's short help is the first paragraph of its docstring,
    what typer would show in its group's --help."""
    import importlib
    import inspect

    from ldvtool.cli.main import DesignGroup, LdvGroup, SimulateGroup

    for group in (LdvGroup, DesignGroup, SimulateGroup):
        for name, spec in group.lazy.items():
            function = getattr(importlib.import_module(spec.module), spec.function)
            first = (inspect.getdoc(function) or "").split("\n\n")[0].replace("\n", " ")
            assert spec.short_help == first, name


def test_file_for_a_folder_is_one_error_line(tmp_path: Path) -> None:
    path = tmp_path / "afile"
    path.write_text("x")
    res = runner.invoke(app, ["simulate", "calibration", "-o", str(path)])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [
        f"error: {path}: is a file; --output expects a folder"
    ]


def _rig_with_unknown_keys(tmp_path: Path) -> Path:
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["lab_notes"] = "hello"
    doc["beams"][0]["comment"] = "spare"
    path = tmp_path / "k10.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    return path


def test_inspect_command_names_unknown_sections_and_keys(tmp_path: Path) -> None:
    path = _rig_with_unknown_keys(tmp_path)
    for extra in ([], ["--json"]):
        res = subprocess.run(
            [sys.executable, "-m", "ldvtool", "inspect", "-c", str(path), *extra],
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stderr
        warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
        # the beams without a covariance are named once (the calibration error's default)
        assert sum("no covariance in the calibration file" in ln for ln in warnings) == 1
        warnings = [ln for ln in warnings if "no covariance" not in ln]
        assert warnings == [
            f"warning: {path}: lab_notes: unknown section, kept as it is (ldvtool does not "
            "read it)",
            f"warning: {path}: beams[0].comment: unknown key, kept as it is (ldvtool does not "
            "read it)",
        ]
    assert json.loads(res.stdout)["unknown_sections"] == ["lab_notes"]
    res = runner.invoke(app, ["inspect", "-c", str(path)])
    assert "unknown sections, kept as they are: lab_notes" in res.stdout


def test_inspect_quiet_drops_the_tables_but_keeps_warnings(tmp_path: Path) -> None:
    path = _rig_with_unknown_keys(tmp_path)
    for flag in ("-q", "--quiet"):
        res = runner.invoke(app, ["inspect", "-c", str(path), flag])
        assert res.exit_code == 0, res.output
        assert res.stdout == ""
        assert f"warning: {path}: lab_notes: unknown section" in res.stderr
    res = runner.invoke(app, ["inspect", "-c", str(path), "-q", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["unknown_sections"] == ["lab_notes"]
    assert "condition number" not in res.stderr
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["beams"] = [dict(b) for b in doc["beams"][:2] * 3]
    for k, beam in enumerate(doc["beams"]):
        beam["id"] = k + 1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    res = runner.invoke(app, ["inspect", "-c", str(bad), "-q"])
    assert res.exit_code == 1
    assert res.stdout == ""
    assert "cannot sense 6 DOF" in res.stderr
