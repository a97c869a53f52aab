"""No command replaces an existing output unless --force, and none replaces one of its inputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.io.atomic import check_outputs
from ldvtool.io.examples import example_rig_path

runner = CliRunner()
RIG = str(example_rig_path())
KEEP = b"an older file that must survive\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A recording, its truth, a copy of the rig, an empty dataset folder."""
    d = tmp_path_factory.mktemp("inputs")
    rec, truth = d / "rec.csv", d / "truth.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "-o", str(rec), "--truth", str(truth),
         "--duration", "1", "-p", "wx", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    rig = d / "rig.yaml"
    shutil.copy(RIG, rig)
    (d / "empty").mkdir()
    return {"rec": rec, "truth": truth, "rig": rig, "empty": d / "empty"}


# each command with one output named {out}; {rec}, {truth}, {rig}, {empty}, {tmp} are the inputs
CASES = {
    "simulate -o": ("simulate recording -c {rig} -o {out}", ".csv"),
    "simulate --truth": ("simulate recording -c {rig} -o {tmp}/new.csv --truth {out}", ".csv"),
    "frames --truth": (
        "simulate frames -c {rig} -o {tmp}/frames --duration 0.04 --fps 50 --truth {out}",
        ".csv",
    ),
    "measure --record": ("measure --fast --duration 0.05 -q --record {out}", ".csv"),
    "measure -o": ("measure --fast --duration 0.05 -q -o {out}", ".csv"),
    "replay -o": ("replay {rec} -c {rig} -o {out}", ".csv"),
    "replay --pose-out": ("replay {rec} -c {rig} --pose-out {out}", ".tum"),
    "replay --plot": ("replay {rec} -c {rig} --plot {out}", ".png"),
    "track -o": ("track {empty} -c {rig} -o {out}", ".csv"),
    "track --pose-out": ("track {empty} -c {rig} -o {tmp}/ref.csv --pose-out {out}", ".tum"),
    "calibrate -o": ("calibrate {empty} --board 9x6 --square 30 -o {out}", ".yaml"),
    "calibrate --report": (
        "calibrate {empty} --board 9x6 --square 30 -o {tmp}/new.yaml --report {out}",
        ".png",
    ),
    "optimize --out": ("optimize-origin -c {rig} --out {out}", ".yaml"),
    "optimize --plot": ("optimize-origin -c {rig} --dry-run --plot {out}", ".png"),
    "design separation": ("design separation -d 0,400 --plot {out}", ".png"),
    "design patterns": ("design patterns -n 50 --plot {out}", ".png"),
    "refine -o": ("refine -c {rig} --recording {rec} --reference {truth} -o {out}", ".yaml"),
}


def _args(template: str, files: dict[str, Path], tmp: Path, out: Path) -> list[str]:
    names = {k: str(v) for k, v in files.items()}
    return template.format(out=out, tmp=tmp, **names).split()


@pytest.mark.parametrize("case", sorted(CASES))
def test_an_existing_output_is_refused_without_force(files, tmp_path, case):
    template, ext = CASES[case]
    out = tmp_path / f"old{ext}"
    out.write_bytes(KEEP)
    res = runner.invoke(app, _args(template, files, tmp_path, out))
    assert res.exit_code == 1, res.output
    assert res.stderr == f"error: {out}: exists; give --force to replace it\n"
    assert out.read_bytes() == KEEP
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # nothing else written


FAST = {
    "simulate -o", "simulate --truth", "measure --record", "measure -o", "replay -o",
    "replay --pose-out", "replay --plot", "optimize --out", "design separation",
    "design patterns", "frames --truth", "optimize --plot",
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_force_replaces_an_existing_output(files, tmp_path, case):
    template, ext = CASES[case]
    out = tmp_path / f"old{ext}"
    out.write_bytes(KEEP)
    res = runner.invoke(app, [*_args(template, files, tmp_path, out), "--force"])
    assert "exists; give --force" not in res.stderr
    if case in FAST:
        assert res.exit_code == 0, res.output
        assert out.read_bytes() != KEEP
    else:  # empty folders or too short a recording: refused later, for another reason
        assert res.exit_code == 1 and out.read_bytes() == KEEP, res.output


@pytest.mark.parametrize(
    ("template", "name"),
    [
        ("replay {rec} -c {rig} -o {rec}", "the recording"),
        ("replay {rec} -c {rig} --truth {truth} --pose-out {truth}", "--truth"),
        ("replay {rec} -c {rig} --reference {truth} -o {truth}", "--reference"),
        ("measure -c {rig} --fast --duration 0.05 --record {rig}", "the calibration"),
        ("refine -c {rig} --recording {rec} --reference {truth} -o {rig}", "the calibration"),
        ("track {empty} -c {rig} --intrinsics {truth} -o {truth}", "--intrinsics"),
        ("optimize-origin -c {rig} --out {rig}", "the calibration"),
    ],
)
def test_an_output_that_is_an_input_is_refused_even_with_force(files, tmp_path, template, name):
    args = template.format(tmp=tmp_path, **{k: str(v) for k, v in files.items()}).split()
    before = {k: p.read_bytes() for k, p in files.items() if p.is_file()}
    res = runner.invoke(app, [*args, "--force"])
    assert res.exit_code == 1, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and f"is also {name}" in lines[0]
    assert {k: p.read_bytes() for k, p in files.items() if p.is_file()} == before


def test_check_outputs_rules(tmp_path: Path) -> None:
    from ldvtool.errors import InputFileError

    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    a.write_text("x")
    check_outputs([None, b], inputs={"the recording": a})
    with pytest.raises(InputFileError, match="exists; give --force"):
        check_outputs([a])
    check_outputs([a], force=True)
    with pytest.raises(InputFileError, match="is also the recording"):
        check_outputs([b, a], force=True, inputs={"the recording": a})
    with pytest.raises(InputFileError, match="two outputs"):
        check_outputs([b, tmp_path / "." / "b.csv"])
    with pytest.raises(InputFileError, match="does not exist"):
        check_outputs([tmp_path / "nope" / "c.csv"], force=True)
