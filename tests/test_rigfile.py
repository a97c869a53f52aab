"""The calibration file: round trip, validation with places, atomic writes, provenance."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import make_random_rig
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ldvtool.errors import CalibrationError, InputFileError, LdvError
from ldvtool.io.calibration import (
    build_document,
    dump_document,
    load_calibration,
    parse_calibration,
    save_calibration,
)
from ldvtool.io.examples import example_rig_path


def good_doc() -> dict:
    rig = make_random_rig(np.random.default_rng(0))
    return build_document(rig, command="test")


def problems_of(doc: object) -> list[tuple[str, str]]:
    with pytest.raises(CalibrationError) as info:
        parse_calibration(yaml.safe_dump(doc), "rig.yaml")
    return info.value.problems


def test_round_trip_keeps_lines_and_unknown_sections(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    rig = make_random_rig(rng)
    base = {"camera": {"image_size": [1280, 1024]}, "lab_notes": {"operator": "A. B.", "run": 3}}
    path = tmp_path / "rig.yaml"
    save_calibration(path, rig, base, command="ldvtool test")
    cal = load_calibration(path)
    np.testing.assert_allclose(cal.rig.origin_mm, rig.origin_mm, atol=1e-8)
    np.testing.assert_allclose(cal.rig.matrix(), rig.matrix(), rtol=1e-9, atol=1e-7)
    assert np.allclose(cal.rig.points_mm[:, 2], 0.0)  # stored at the z = 0 crossing
    assert cal.document["lab_notes"] == {"operator": "A. B.", "run": 3}
    assert cal.camera == {"image_size": [1280, 1024]}
    prov = cal.document["provenance"]
    assert prov["tool"] == "ldvtool" and prov["command"] == "ldvtool test"
    assert prov["written_utc"].endswith("Z")
    # a second write keeps the first in the history
    save_calibration(
        path, cal.rig.with_origin([1, 2, 3]), cal.document, command="second", details={"k": 1}
    )
    again = load_calibration(path)
    assert again.document["provenance"]["command"] == "second"
    assert again.document["provenance"]["details"] == {"k": 1}
    assert again.document["provenance"]["history"][-1]["command"] == "ldvtool test"
    assert again.document["lab_notes"]["run"] == 3
    assert again.rig.origin_mm.tolist() == [1.0, 2.0, 3.0]


def test_beam_extras_survive(tmp_path: Path) -> None:
    cal = load_calibration(example_rig_path())
    assert cal.rig.beams[0].extra["scan"] == [-1.2061, -0.3819]
    out = tmp_path / "copy.yaml"
    save_calibration(out, cal.rig, cal.document)
    assert load_calibration(out).rig.beams[0].extra["scan"] == [-1.2061, -0.3819]
    assert load_calibration(out).acquisition["mode"] == "time-division"


@pytest.mark.parametrize(
    ("mutate", "place", "text"),
    [
        (lambda d: d.update(format="something-else"), "format", "expected 'ldvtool-calibration'"),
        (lambda d: d.pop("format"), "format", "missing"),
        (lambda d: d.pop("origin"), "origin", "missing"),
        (lambda d: d.update(origin=[0, 0]), "origin", "expected 3 numbers"),
        (lambda d: d.update(origin=[0, float("nan"), 0]), "origin", "NaN"),
        (lambda d: d.update(origin=[0, float("inf"), 0]), "origin", "infinite"),
        (lambda d: d.update(units={"length": "m"}), "units.length", "expected 'mm'"),
        (
            lambda d: d["beams"][3].update(direction=[0.0, 0.0, 1.2]),
            "beams[3].direction",
            "not a unit vector",
        ),
        (
            lambda d: d["beams"][2].update(direction=[0.0, 0.0, 0.0]),
            "beams[2].direction",
            "zero vector",
        ),
        (lambda d: d["beams"][1].update(origin="here"), "beams[1].origin", "expected a list"),
        (
            lambda d: d["beams"][1].update(origin=[0, "x", 0]),
            "beams[1].origin[1]",
            "expected a number",
        ),
        (lambda d: d["beams"][0].pop("id"), "beams[0].id", "missing"),
        (lambda d: d["beams"][0].update(id="one"), "beams[0].id", "expected an integer"),
        (lambda d: d["beams"][0].update(id=True), "beams[0].id", "expected an integer"),
        (lambda d: d["beams"][4].update(id=d["beams"][1]["id"]), "beams[4].id", "duplicate id"),
        (lambda d: d.update(beams=d["beams"][:5]), "beams", "at least 6"),
        (lambda d: d.update(beams={"a": 1}), "beams", "expected a list"),
        (lambda d: d["beams"].__setitem__(2, 7), "beams[2]", "expected a mapping"),
        (lambda d: d.update(acquisition={"mode": "burst"}), "acquisition.mode", "time-division"),
        (lambda d: d.update(camera={"matrix": [[1, 0, 0]]}), "camera.matrix", "3 x 3"),
    ],
)
def test_each_problem_is_reported_with_its_place(mutate, place: str, text: str) -> None:
    doc = good_doc()
    mutate(doc)
    problems = problems_of(doc)
    assert any(p == place and text in m for p, m in problems), problems


def test_every_problem_is_reported_at_once() -> None:
    doc = good_doc()
    doc["beams"][0]["direction"] = [1, 1, 1]
    doc["beams"][2]["origin"] = [0, float("nan"), 0]
    doc["beams"][5]["id"] = doc["beams"][4]["id"]
    with pytest.raises(CalibrationError) as info:
        parse_calibration(yaml.safe_dump(doc), "lab/rig.yaml")
    msg = str(info.value)
    assert msg.startswith("lab/rig.yaml: 3 problems: ")
    assert "beams[0].direction" in msg and "beams[2].origin" in msg and "beams[5].id" in msg
    assert "\n" not in msg


def test_near_unit_directions_are_normalised() -> None:
    doc = good_doc()
    d = np.array(doc["beams"][0]["direction"]) * 1.0005
    doc["beams"][0]["direction"] = d.tolist()
    rig = parse_calibration(yaml.safe_dump(doc)).rig
    assert np.linalg.norm(rig.beams[0].direction) == pytest.approx(1.0, abs=1e-12)


def test_versions(tmp_path: Path) -> None:
    doc = good_doc()
    doc["version"] = 2
    with pytest.raises(CalibrationError, match="newer than this ldvtool"):
        parse_calibration(yaml.safe_dump(doc))
    for bad in (0, "one", None, 1.5):
        doc["version"] = bad
        with pytest.raises(CalibrationError, match="version"):
            parse_calibration(yaml.safe_dump(doc))


def test_not_yaml_reports_line_and_column(tmp_path: Path) -> None:
    p = tmp_path / "rig.yaml"
    p.write_text("format: ldvtool-calibration\nbeams: [1, 2\norigin: {\n")
    with pytest.raises(InputFileError) as info:
        load_calibration(p)
    assert str(info.value).startswith(f"{p}: line ")
    assert "column" in str(info.value)


@pytest.mark.parametrize(
    ("content", "text"),
    [
        (b"", "empty"),
        (b"- 1\n- 2\n", "mapping at the top level"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "not UTF-8"),
        (b"just some words", "mapping at the top level"),
    ],
)
def test_wrong_kinds_of_file(tmp_path: Path, content: bytes, text: str) -> None:
    p = tmp_path / "rig.yaml"
    p.write_bytes(content)
    with pytest.raises(InputFileError, match=text):
        load_calibration(p)


def test_missing_file_and_folder(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="no such file"):
        load_calibration(tmp_path / "nope.yaml")
    with pytest.raises(InputFileError, match="folder"):
        load_calibration(tmp_path)


def test_failed_write_leaves_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "rig.yaml"
    rig = make_random_rig(np.random.default_rng(2))
    save_calibration(path, rig)
    before = path.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("ldvtool.io.atomic.os.replace", boom)
    with pytest.raises(InputFileError, match="cannot write: No space left on device"):
        save_calibration(path, rig.with_origin([5, 5, 5]))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["rig.yaml"]  # no temporary file left


def test_invalid_rig_is_never_written(tmp_path: Path) -> None:
    path = tmp_path / "rig.yaml"
    rig = make_random_rig(np.random.default_rng(2))
    with pytest.raises(LdvError):
        save_calibration(path, rig.with_origin([np.nan, 0, 0]))
    assert not path.exists()


def test_dumped_text_is_readable_yaml() -> None:
    text = dump_document(good_doc())
    assert text.startswith("# ldvtool calibration file")
    assert "origin: [" in text  # short lists in flow style
    assert parse_calibration(text).rig.n_beams == 6


yaml_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
yaml_values = st.recursive(
    yaml_scalars,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=12,
)


#: Where a problem of a calibration file can be: a key of the format, down to an element
#: (``beams[2].direction``, ``origin[1]``, ``camera.matrix[0]``); an acquisition key, and an
#: unknown key of a beam or of the camera, is any text.
PLACE = (
    r"(format|version|units(\.length)?|origin(\[\d+\])?|provenance"
    r"|beams(\[\d+\](\.(id|origin|direction|scan)(\[\d+\])?|\..*)?)?"
    r"|camera(\.(image_size|matrix(\[\d+\](\[\d+\])?)?|distortion(\[\d+\])?)|\..*)?"
    r"|acquisition(\..*)?)"
)
#: The problems of the document as a whole, which have no place inside it.
WHOLE_FILE = ("the file is empty", "expected a mapping at the top level, got ")


def check_error_with_place_or_valid_rig(text: str, path: str) -> None:
    """Parsing ``text`` either fails with an :class:`LdvError` naming the file and the place of
    every problem, or gives a valid rig: finite numbers, unit directions, distinct ids, the
    values the file holds, and the same lines and origin once written back and read again."""
    import re

    try:
        cal = parse_calibration(text, path)
    except LdvError as exc:
        msg = str(exc)
        assert isinstance(exc, InputFileError), repr(exc)
        assert exc.path == path and msg.startswith(f"{path}: "), msg
        if not isinstance(exc, CalibrationError):  # not YAML: its line and column, one line
            assert re.match(r"line \d+, column \d+: \S", exc.detail) and "\n" not in msg, msg
            return
        assert exc.problems and "\n" not in msg, msg
        for place, problem in exc.problems:
            assert problem, msg
            if problem.startswith("unknown section"):  # a misspelt section: its own name
                assert f"{place}: {problem}" in msg
            elif place:
                assert re.fullmatch(PLACE, place, flags=re.DOTALL), (place, msg)
                assert f"{place}: {problem}" in msg
            else:
                assert problem.startswith(WHOLE_FILE), msg
        return
    rig = cal.rig
    ids = [b.id for b in rig.beams]
    assert rig.n_beams >= 6 and len(set(ids)) == len(ids)
    for arr in (rig.origin_mm, rig.points_mm, rig.directions):
        assert np.all(np.isfinite(arr))
    np.testing.assert_allclose(np.linalg.norm(rig.directions, axis=1), 1.0, rtol=0, atol=1e-12)
    doc = yaml.safe_load(text)
    assert ids == [b["id"] for b in doc["beams"]]
    assert rig.origin_mm.tolist() == [float(x) for x in doc["origin"]]
    for beam, entry in zip(rig.beams, doc["beams"], strict=True):
        assert beam.point_mm.tolist() == [float(x) for x in entry["origin"]]
        d = np.array(entry["direction"], dtype=np.float64)
        assert abs(np.linalg.norm(d) - 1.0) <= 1e-3  # the file's tolerance
        np.testing.assert_allclose(beam.direction, d / np.linalg.norm(d), rtol=0, atol=1e-15)
    again = parse_calibration(dump_document(build_document(rig, cal.document)), path).rig
    assert [b.id for b in again.beams] == ids
    np.testing.assert_allclose(again.origin_mm, rig.origin_mm, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(again.directions, rig.directions, rtol=0, atol=1e-11)
    for b1, b2 in zip(rig.beams, again.beams, strict=True):
        # the stored point moved along the line (to z = 0), not off it
        scale = 1.0 + float(np.linalg.norm(b1.point_mm) + np.linalg.norm(b2.point_mm))
        off = np.cross(b2.point_mm - b1.point_mm, b1.direction)
        assert np.linalg.norm(off) <= 1e-9 * scale, (b1.point_mm, b2.point_mm)


#: The fuzz tests draw the same examples on every run.
FUZZ = settings(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@settings(FUZZ, max_examples=200)
@given(garbage=yaml_values)
def test_garbage_documents_give_clean_errors(garbage: object) -> None:
    check_error_with_place_or_valid_rig(yaml.safe_dump(garbage), "g.yaml")


@settings(FUZZ, max_examples=200)
# always tried as well: a NaN origin and a direction of norm sqrt(2) (refused), no camera
# section and a beam along z (valid)
@example(
    key="origin", value=[0.0, float("nan"), 0.0], beam=2, beam_key="direction", beam_value=[1, 1, 0]
)
@example(key="camera", value=None, beam=4, beam_key="direction", beam_value=[0, 0, 1])
@given(
    key=st.sampled_from(
        ["origin", "beams", "units", "version", "camera", "acquisition", "provenance"]
    ),
    value=yaml_values,
    beam=st.integers(0, 5),
    beam_key=st.sampled_from(["id", "origin", "direction", "scan"]),
    beam_value=yaml_values,
)
def test_corrupted_good_documents_give_clean_errors(
    key: str, value: object, beam: int, beam_key: str, beam_value: object
) -> None:
    doc = good_doc()
    variant = copy.deepcopy(doc)
    variant[key] = value
    variant2 = copy.deepcopy(doc)
    variant2["beams"][beam][beam_key] = beam_value
    for d in (variant, variant2):
        check_error_with_place_or_valid_rig(yaml.safe_dump(d), "g.yaml")


@settings(FUZZ, max_examples=300)
@example(text=example_rig_path().read_text(encoding="utf-8"))  # a valid file
@given(text=st.text(max_size=200))
def test_garbage_text_gives_clean_errors(text: str) -> None:
    check_error_with_place_or_valid_rig(text, "t.yaml")


def test_written_files_get_ordinary_permissions(tmp_path: Path) -> None:
    import os

    path = tmp_path / "rig.yaml"
    save_calibration(path, make_random_rig(np.random.default_rng(0)))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    os.chmod(path, 0o640)
    save_calibration(path, make_random_rig(np.random.default_rng(1)))
    assert path.stat().st_mode & 0o777 == 0o640  # an update keeps the file's permissions


def test_duplicate_keys_are_refused_with_their_line() -> None:
    text = dump_document(good_doc())
    lines = text.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("version:"))
    top = "\n".join([*lines[: k + 1], "version: 1", *lines[k + 1 :]])
    with pytest.raises(InputFileError) as err:
        parse_calibration(top, "dup.yaml")
    assert str(err.value) == (
        f"dup.yaml: line {k + 2}, column 1: duplicate key 'version' (first at line {k + 1})"
    )
    # nested: a beam given its direction twice
    b = next(i for i, ln in enumerate(lines) if ln.strip().startswith("direction:"))
    nested = "\n".join([*lines[: b + 1], lines[b], *lines[b + 1 :]])
    with pytest.raises(InputFileError) as err:
        parse_calibration(nested, "dup.yaml")
    assert f"line {b + 2}, column" in str(err.value)
    assert f"duplicate key 'direction' (first at line {b + 1})" in str(err.value)


@pytest.mark.parametrize("name", ["junk.png", "rig", "rig.txt"])
def test_calibration_outputs_must_be_yaml(tmp_path: Path, name: str) -> None:
    from ldvtool.errors import OptionError
    from ldvtool.io.calibration import check_calibration_output

    with pytest.raises(OptionError, match=r"--out is a calibration file.*\.yaml or \.yml"):
        check_calibration_output(tmp_path / name, "--out")
    assert check_calibration_output(tmp_path / "rig.YML") == tmp_path / "rig.YML"
    with pytest.raises(InputFileError, match=r"folder .* does not exist"):
        check_calibration_output(tmp_path / "missing" / "rig.yaml")


@pytest.mark.parametrize(
    ("insert", "message"),
    [
        (b"\x1c", r"line 3, column 5: not valid YAML: control character #x001c is not allowed"),
        (b"\x00", r"line 3, column 5: not valid YAML: control character #x0000 is not allowed"),
        (b"\xff", r"line 3: not UTF-8 text \(byte 0xff at column 5\)"),
    ],
)
def test_characters_yaml_refuses_give_one_line_with_their_place(
    tmp_path: Path, insert: bytes, message: str
) -> None:
    lines = example_rig_path().read_bytes().split(b"\n")
    lines[2] = lines[2][:4] + insert + lines[2][4:]
    p = tmp_path / "rig.yaml"
    p.write_bytes(b"\n".join(lines))
    with pytest.raises(InputFileError, match=message) as info:
        load_calibration(p)
    assert str(info.value).startswith(f"{p}: ") and "\n" not in str(info.value)


def test_a_byte_order_mark_and_crlf_line_ends_are_accepted(tmp_path: Path) -> None:
    raw = example_rig_path().read_bytes()
    p = tmp_path / "rig.yaml"
    p.write_bytes(b"\xef\xbb\xbf" + raw.replace(b"\n", b"\r\n"))
    got, want = load_calibration(p).rig, load_calibration(example_rig_path()).rig
    np.testing.assert_array_equal(got.origin_mm, want.origin_mm)
    assert got.ids == want.ids


@pytest.mark.parametrize(
    ("mutate", "place", "text"),
    [
        (
            lambda d: d.update(acquisiton={"mode": "simultaneous"}),
            "acquisiton",
            "unknown section (did you mean `acquisition`?)",
        ),
        (lambda d: d.update(camra={}), "camra", "did you mean `camera`?"),
        (
            lambda d: d["acquisition"].update(slot_rate=3000.0),
            "acquisition.slot_rate",
            "unknown key (did you mean `slot_rate_hz`?)",
        ),
        (
            lambda d: d["acquisition"].update(setle_s=0.0002),
            "acquisition.setle_s",
            "did you mean `settle_s`?",
        ),
        (
            lambda d: d["acquisition"].update(daq={"device": "Dev1", "clock_rate": 3e4}),
            "acquisition.daq.clock_rate",
            "did you mean `clock_rate_hz`?",
        ),
        (
            lambda d: d["acquisition"].update(ldv={"scale_mm_s_per_volt": 100.0}),
            "acquisition.ldv.scale_mm_s_per_volt",
            "did you mean `scale_mm_s_per_v`?",
        ),
        (
            lambda d: d["acquisition"].update(slot_rate_hz=0),
            "acquisition.slot_rate_hz",
            "expected a positive number of Hz, got int 0",
        ),
        (
            lambda d: d["acquisition"].update(settle_s=-1e-4),
            "acquisition.settle_s",
            "expected a non-negative number of s",
        ),
        (
            lambda d: d["acquisition"].update(trigger="external"),
            "acquisition.trigger",
            "unknown key; expected one of mode, slot_rate_hz",
        ),
        (
            lambda d: d["beams"][2].update(scna=[1.0, 2.0]),
            "beams[2].scna",
            "did you mean `scan`?",
        ),
        (
            lambda d: d["beams"][1].update(ldv={"sing": -1}),
            "beams[1].ldv.sing",
            "did you mean `sign`?",
        ),
        (
            lambda d: d.update(camera={"image_size": [640, 480], "matrx": [[1, 0, 0]]}),
            "camera.matrx",
            "did you mean `matrix`?",
        ),
    ],
)
def test_unknown_keys_of_sections_read_are_errors_with_the_nearest_key(
    mutate, place: str, text: str
) -> None:
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    mutate(doc)
    problems = problems_of(doc)
    assert any(p == place and text in m for p, m in problems), problems


def test_sections_and_beam_keys_not_read_are_kept_with_a_warning(tmp_path: Path) -> None:
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["lab_notes"] = {"operator": "A. B."}
    doc["beams"][0]["label"] = "scanner A, mirror 1"
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    cal = load_calibration(path)
    assert cal.unknown_sections == ["lab_notes"]
    assert cal.warnings == [
        f"{path}: lab_notes: unknown section, kept as it is (ldvtool does not read it)",
        f"{path}: beams[0].label: unknown key, kept as it is (ldvtool does not read it)",
    ]
    # a clean file has none, and what is kept is written back
    assert load_calibration(example_rig_path()).warnings == []
    save_calibration(path, cal.rig, cal.document)
    again = load_calibration(path)
    assert again.document["lab_notes"] == {"operator": "A. B."}
    assert again.rig.beams[0].extra["label"] == "scanner A, mirror 1"


def test_odd_unknown_keys_keep_the_error_on_one_line() -> None:
    doc = good_doc()
    doc["camera"] = {"image_size": [640, 480], "matrix\nx": 1, "": 2}
    with pytest.raises(CalibrationError) as info:
        parse_calibration(yaml.safe_dump(doc), "rig.yaml")
    msg = str(info.value)
    assert "\n" not in msg and "camera.'matrix\\nx'" in msg and "camera.''" in msg
