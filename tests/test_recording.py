"""Recording, twist-table and pose files: round trips and one clear error per bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_random_rig

from ldvtool.core.model import DOF_COLUMNS as DOF
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.errors import RecordingError
from ldvtool.io.recording import RecordingReader, read_recording, write_recording
from ldvtool.io.results import read_twist_table, write_pose, write_twist_table

IDS = [1, 2, 3, 4, 5, 6]


def _samples(seed=0, duration=0.5):
    rng = np.random.default_rng(seed)
    rig = make_random_rig(rng)
    cfg = AcquisitionConfig(slot_rate_hz=3000.0, noise_mm_s=1.0, dropout_rate_hz=5.0)
    return simulate(
        rig, make_motion("random", seed=seed, origin_mm=rig.origin_mm), duration, cfg, seed=seed
    )


@pytest.mark.parametrize("ext", [".csv", ".h5"])
def test_round_trip_is_exact_and_chunking_does_not_matter(tmp_path, ext):
    for seed in range(3):
        sim = _samples(seed)
        path = tmp_path / f"rec{seed}{ext}"
        meta = {
            "mode": "time-division",
            "slot_rate_hz": 3000.0,
            "beam_ids": IDS,
            "provenance": {"tool": "ldvtool"},
        }
        write_recording(path, sim.samples, meta)
        back, md = read_recording(path, IDS)
        for name in ("t_s", "beam", "velocity_mm_s", "valid"):
            np.testing.assert_array_equal(getattr(back, name), getattr(sim.samples, name))
        assert md["slot_rate_hz"] == 3000.0 and md["beam_ids"] == IDS
        assert md["provenance"] == {"tool": "ldvtool"} and md["format"] == "ldvtool-recording"
        chunks = list(RecordingReader(path, IDS, chunk_rows=77).chunks())
        assert len(chunks) > 1
        np.testing.assert_array_equal(np.concatenate([c.t_s for c in chunks]), back.t_s)


HEADER = "t_s,beam,velocity_mm_s,valid\n"


@pytest.mark.parametrize(
    "text, problem",
    [
        ("", "empty file"),
        ("# only: 1\n", "empty file"),
        (HEADER, "no samples"),
        ("t_s,beam,valid\n0.1,1,1\n", "lacks column(s) velocity_mm_s"),
        (
            HEADER + "0.1,1,2.0,1\n0.2,2,abc,1\n",
            "row 2 (line 3): velocity_mm_s: 'abc' is not a number",
        ),
        (HEADER + "0.1,1,2.0,1\n0.2,2,nan,1\n", "row 2 (line 3): velocity_mm_s is nan"),
        (HEADER + "0.1,1,2.0,1\n0.05,2,1.0,1\n", "row 2 (line 3): t_s goes backwards"),
        (HEADER + "0.1,1,2.0,1\n0.2,9,1.0,1\n", "row 2 (line 3): beam 9 is not in the calibration"),
        (HEADER + "0.1,1,2.0,3\n", "row 1 (line 2): valid is 3"),
        (HEADER + "0.1,1,2.0\n", "row 1 (line 2): expected 4 comma-separated values, got 3"),
        ("# beam_ids: [1, 2, 3]\n" + HEADER + "0.1,1,2.0,1\n", "do not match the calibration"),
    ],
)
def test_bad_csv_gives_one_clear_error(tmp_path, text, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(RecordingError) as info:
        read_recording(path, IDS)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and problem in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "header, rows, problem",
    [
        # a decimal comma in row 5 of a three-column recording
        (
            "t_s,beam,velocity_mm_s",
            ["0.001,1,2.0"] * 4 + ["0.0028666666666666667,5,-41,677"] + ["0.003,1,2.0"],
            "row 5 (line 6): expected 3 comma-separated values, got 4",
        ),
        (
            "t_s,beam,velocity_mm_s",
            ["0.001,1,2.0", "0.002,2,1.0,99", "0.003,3,1.0"],
            "row 2 (line 3): expected 3 comma-separated values, got 4",
        ),
        (
            HEADER,
            ["0.001,1,2.0,1", "0.002,5,1,5,1"],
            "row 2 (line 3): expected 4 comma-separated values, got 5",
        ),
        # a column not read: a short row and a long one do not make up for each other
        (
            "t_s,beam,velocity_mm_s,note",
            ["0.001,1,2.0,a", "0.002,2,1.0", "0.003,3,1.0,b,c"],
            "row 2 (line 3): expected 4 comma-separated values, got 3",
        ),
    ],
)
@pytest.mark.parametrize("chunk_rows", [3, 100_000])
def test_every_csv_row_is_checked_for_extra_fields(tmp_path, header, rows, problem, chunk_rows):
    path = tmp_path / "extra.csv"
    path.write_text(header.strip() + "\n" + "\n".join(rows) + "\n")
    with pytest.raises(RecordingError) as info:
        RecordingReader(path, IDS, chunk_rows=chunk_rows).read_all()
    assert str(info.value) == f"{path}: {problem}"


def test_bad_h5_gives_one_clear_error(tmp_path):
    import h5py

    cases = {
        "missing": ({"t_s": [0.1], "beam": [1]}, "missing dataset(s) velocity_mm_s"),
        "empty": ({"t_s": [], "beam": [], "velocity_mm_s": []}, "empty recording"),
        "length": ({"t_s": [0.1, 0.2], "beam": [1], "velocity_mm_s": [1.0]}, "differ in length"),
        "back": (
            {"t_s": [0.2, 0.1], "beam": [1, 2], "velocity_mm_s": [1.0, 2.0]},
            "row 2: t_s goes backwards",
        ),
        "nan": (
            {"t_s": [0.1, 0.2], "beam": [1, 2], "velocity_mm_s": [1.0, np.nan]},
            "row 2: velocity_mm_s is nan",
        ),
        "id": (
            {"t_s": [0.1, 0.2], "beam": [1, 7], "velocity_mm_s": [1.0, 2.0]},
            "row 2: beam 7 is not in the calibration",
        ),
    }
    for name, (data, problem) in cases.items():
        path = tmp_path / f"{name}.h5"
        with h5py.File(path, "w") as f:
            for k, v in data.items():
                f.create_dataset(k, data=np.asarray(v, dtype=float))
        with pytest.raises(RecordingError, match=problem.replace("(", r"\(").replace(")", r"\)")):
            read_recording(path, IDS)
    path = tmp_path / "text.h5"
    path.write_text("not hdf5")
    with pytest.raises(RecordingError, match="not a readable HDF5"):
        read_recording(path, IDS)


@pytest.mark.parametrize("ext", [".csv", ".h5"])
def test_twist_table_round_trip_keeps_flagged_rows(tmp_path, ext):
    rng = np.random.default_rng(4)
    tw = rng.normal(size=(50, 6))
    tw[[3, 17]] = np.nan
    series = TwistSeries(np.arange(50) * 0.01, tw, np.array([1.0, 2.0, 3.0]))
    path = tmp_path / f"twist{ext}"
    write_twist_table(path, series, {"latency_slots": 5})
    back, md = read_twist_table(path)
    np.testing.assert_array_equal(back.twist, tw)
    np.testing.assert_array_equal(back.ok, series.ok)
    np.testing.assert_array_equal(back.origin_mm, [1.0, 2.0, 3.0])
    assert md["latency_slots"] == 5


def test_pose_files_tum_in_metres_csv_in_mm(tmp_path):
    from ldvtool.core.se3 import se3_exp

    t = np.linspace(0, 1, 5)
    G = se3_exp(np.tile([0.1, 0.2, -0.3, 100.0, -50.0, 20.0], (5, 1)), t)
    write_pose(tmp_path / "p.tum", t, G)
    write_pose(tmp_path / "p.csv", t, G)
    tum = np.loadtxt(tmp_path / "p.tum", comments="#")
    assert tum.shape == (5, 8)
    np.testing.assert_allclose(tum[:, 1:4], G[:, :3, 3] / 1000.0, atol=1e-9)
    csv = np.loadtxt(tmp_path / "p.csv", comments="#", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, 1:4], G[:, :3, 3], rtol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(csv[:, 4:], axis=1), 1.0, atol=1e-8)


@pytest.mark.parametrize("ext", [".csv", ".h5"])
def test_twist_table_written_in_blocks_with_early_writeback(tmp_path, ext, monkeypatch):
    import ldvtool.io.results as results

    # start the disk writes after every block, write column-major twists in uneven blocks
    monkeypatch.setattr(results, "WRITEBACK_BYTES", 1)
    monkeypatch.setattr(results, "H5_CHUNK_ROWS", 64)
    rng = np.random.default_rng(5)
    n = 1000
    tw = rng.normal(size=(n, 6))
    tw[[3, 500]] = np.nan
    used = rng.integers(5, 7, n)
    path = tmp_path / f"twist{ext}"
    with results.TwistTableWriter(path, np.zeros(3)) as w:
        for a, b in ((0, 7), (7, 300), (300, 301), (301, n)):
            part = TwistSeries(
                np.arange(a, b) * 0.01, np.asfortranarray(tw[a:b]), np.zeros(3), n_used=used[a:b]
            )
            w.write(part)
    back, _ = read_twist_table(path)
    np.testing.assert_array_equal(back.twist, tw)
    np.testing.assert_array_equal(back.t_s, np.arange(n) * 0.01)
    if ext == ".h5":
        import h5py

        with h5py.File(path, "r") as f:
            np.testing.assert_array_equal(f["beams_used"][:], used)
            np.testing.assert_array_equal(f["ok"][:], np.all(np.isfinite(tw), axis=1))


@pytest.mark.parametrize(
    ("t", "before", "text"),
    [
        (0.1, 5.1850000000000005, "(0.1 s after 5.185 s)"),
        (1.0000000001, 1.0000000002, "(1.0000000001 s after 1.0000000002 s)"),
    ],
)
def test_times_going_backwards_are_shown_with_the_digits_that_tell_them_apart(
    t: float, before: float, text: str
) -> None:
    from ldvtool.io.tables import backwards_in_time

    assert backwards_in_time(t, before) == f"t_s goes backwards {text}"


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_twist_rows_marked_not_ok_read_back_as_not_estimated(tmp_path, ext) -> None:
    t = np.arange(6) * 0.01
    ok = np.array([True, False, True, True, False, True])
    X = np.random.default_rng(3).normal(size=(6, 6))  # values even where not ok
    path = tmp_path / f"tw.{ext}"
    write_twist_table(path, TwistSeries(t, X, np.zeros(3), ok))
    back, _ = read_twist_table(path)
    np.testing.assert_array_equal(back.ok, ok)
    np.testing.assert_array_equal(back.twist[ok], X[ok])
    assert np.isnan(back.twist[~ok]).all()
    if ext == "csv":
        # a hand-edited file: the ok column is what counts, and it must be 0 or 1
        lines = path.read_text().splitlines()
        row = lines[-1].split(",")
        row[7] = "0"
        path.write_text("\n".join([*lines[:-1], ",".join(row)]) + "\n")
        back, _ = read_twist_table(path)
        assert not back.ok[-1] and np.isnan(back.twist[-1]).all()
        for flag, fields, message in (
            ("2", None, "ok must be 0 or 1, got 2"),
            ("", None, "ok must be 0 or 1, got an empty field"),
            ("1", {2: ""}, "ok is 1 but wy_rad_s is not a number"),
        ):
            edited = list(row)
            edited[7] = flag
            for j, text in (fields or {}).items():
                edited[j] = text
            path.write_text("\n".join([*lines[:-1], ",".join(edited)]) + "\n")
            with pytest.raises(RecordingError, match=r"row 6 \(line \d+\): " + message):
                read_twist_table(path)


# -- bytes that are not UTF-8 text, spreadsheets' CSV, HDF5 datasets of the wrong kind ------
def _read_recording_csv(path):
    return read_recording(path, IDS)


def _read_twist_csv(path):
    return read_twist_table(path)


def _good_csv(tmp_path, which):
    """A valid recording or twist table in CSV; returns its path."""
    path = tmp_path / f"{which}.csv"
    sim = _samples(1, duration=0.05)
    if which == "recording":
        write_recording(path, sim.samples, {"mode": "time-division", "slot_rate_hz": 3000.0})
    else:
        write_twist_table(path, sim.truth, {"source": "test"})
    return path


PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x10\x00\x00\x00\x10\x08\x02\x00\x00\x00"


@pytest.mark.parametrize("which", ["recording", "twist"])
def test_csv_bytes_that_are_not_utf8_give_their_line_and_column(tmp_path, which):
    read = _read_recording_csv if which == "recording" else _read_twist_csv
    good = _good_csv(tmp_path, which)
    lines = good.read_bytes().split(b"\n")
    header = next(k for k, line in enumerate(lines) if line.startswith(b"t_s,"))
    path = tmp_path / "bad.csv"
    cases = []
    # one 0xff byte in a value, in the fifth row: line header + 6, after "0.00" (column 5)
    broken = list(lines)
    row = header + 5
    broken[row] = broken[row][:4] + b"\xff" + broken[row][4:]
    cases.append(
        (b"\n".join(broken), rf": line {row + 1}: not UTF-8 text \(byte 0xff at column 5\)$")
    )
    # a Latin-1 degree sign in a comment line
    cases.append(
        (b"# note: 20 \xb0C\n" + good.read_bytes(), r": line 1: not UTF-8 text \(byte 0xb0")
    )
    cases.append((PNG, r": line 1: not a text file \(byte 0x89 at column 1 is not UTF-8\)$"))
    text = good.read_text(encoding="utf-8")
    cases.append(
        (text.encode("utf-16"), r": line 1: UTF-16 text, not UTF-8: save the file as UTF-8$")
    )
    for content, message in cases:
        path.write_bytes(content)
        with pytest.raises(RecordingError, match=message) as info:
            read(path)
        assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_a_bad_byte_far_into_a_recording_gives_its_line(tmp_path):
    good = _good_csv(tmp_path, "recording")
    lines = good.read_bytes().split(b"\n")
    lines[150] = lines[150] + b"\xc3("
    path = tmp_path / "bad.csv"
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(RecordingError, match=r": line 151: not UTF-8 text \(byte 0xc3 at column"):
        list(RecordingReader(path, IDS, chunk_rows=40).chunks())


@pytest.mark.parametrize("which", ["recording", "twist"])
def test_spreadsheet_csv_utf8_with_a_byte_order_mark_and_crlf_is_read(tmp_path, which):
    read = _read_recording_csv if which == "recording" else _read_twist_csv
    good = _good_csv(tmp_path, which)
    want, want_md = read(good)
    for name, content in (
        ("bom.csv", b"\xef\xbb\xbf" + good.read_bytes()),
        ("crlf.csv", good.read_bytes().replace(b"\n", b"\r\n")),
        ("both.csv", b"\xef\xbb\xbf" + good.read_bytes().replace(b"\n", b"\r\n")),
    ):
        path = tmp_path / name
        path.write_bytes(content)
        got, md = read(path)
        assert md == want_md, name
        for field in ("t_s", "beam", "velocity_mm_s", "valid", "twist", "ok"):
            if hasattr(want, field):
                np.testing.assert_array_equal(getattr(got, field), getattr(want, field))


def _h5(path, data):
    import h5py

    with h5py.File(path, "w") as f:
        for name, value in data.items():
            if isinstance(value, str) and value == "group":
                f.create_group(name)
            else:
                f.create_dataset(name, data=value)


def test_h5_recording_datasets_of_the_wrong_kind_are_named(tmp_path):
    import h5py

    t, v = np.array([0.1, 0.2]), np.array([1.0, 2.0])
    words = np.array([b"one", b"two"])
    cases = {
        "strings": ({"t_s": t, "beam": words, "velocity_mm_s": v}, "beam: expected numbers"),
        "numeric strings": (
            {"t_s": t, "beam": np.array([b"1", b"2"]), "velocity_mm_s": v},
            "beam: expected numbers",
        ),
        "group": ({"t_s": t, "beam": "group", "velocity_mm_s": v}, "beam: expected a dataset"),
        "2-D": ({"t_s": t, "beam": [[1, 2]], "velocity_mm_s": v}, "beam: expected a 1-D dataset"),
        "valid": (
            {"t_s": t, "beam": [1, 2], "velocity_mm_s": v, "valid": words},
            "valid: expected",
        ),
        "complex": ({"t_s": t + 1j, "beam": [1, 2], "velocity_mm_s": v}, "t_s: expected numbers"),
    }
    for name, (data, problem) in cases.items():
        path = tmp_path / f"{name}.h5"
        _h5(path, data)
        with pytest.raises(RecordingError, match=problem) as info:
            read_recording(path, IDS)
        assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value), name
    path = tmp_path / "vlen.h5"
    with h5py.File(path, "w") as f:
        f["t_s"], f["velocity_mm_s"] = t, v
        f.create_dataset("beam", data=["1", "2"], dtype=h5py.string_dtype())
    with pytest.raises(RecordingError, match="beam: expected numbers"):
        read_recording(path, IDS)


def test_h5_twist_table_datasets_of_the_wrong_kind_are_named(tmp_path):
    n = 5
    good = {name: np.arange(n, dtype=float) for name in ("t_s", *DOF)}
    cases = {
        "group": ({**good, "wz_rad_s": "group"}, "wz_rad_s: expected a dataset"),
        "strings": ({**good, "vx_mm_s": np.array([b"a"] * n)}, "vx_mm_s: expected numbers"),
        "2-D": ({**good, "t_s": np.zeros((n, 2))}, "t_s: expected a 1-D dataset"),
        "length": ({**good, "vy_mm_s": np.zeros(n - 2)}, "datasets differ in length"),
        "ok": ({**good, "ok": np.array([b"x"] * n)}, "ok: expected numbers"),
        "scalar": ({**good, "vz_mm_s": 3.0}, "vz_mm_s: expected a 1-D dataset"),
    }
    for name, (data, problem) in cases.items():
        path = tmp_path / f"{name}.h5"
        _h5(path, data)
        with pytest.raises(RecordingError, match=problem) as info:
            read_twist_table(path)
        assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value), name


@pytest.mark.parametrize("option", ["recording", "--truth", "--reference"])
def test_bad_bytes_through_the_commands_give_one_error_line(tmp_path, option):
    from typer.testing import CliRunner

    from ldvtool.cli.main import app
    from ldvtool.io.examples import example_rig_path

    runner = CliRunner()
    rig = str(example_rig_path())
    rec, truth = tmp_path / "rec.csv", tmp_path / "truth.csv"
    res = runner.invoke(
        app,
        [
            "simulate",
            "recording",
            "-c",
            rig,
            "--duration",
            "0.5",
            "-o",
            str(rec),
            "--truth",
            str(truth),
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    bad = tmp_path / "bad.csv"
    target = truth if option != "recording" else rec
    bad.write_bytes(target.read_bytes().replace(b"\n", b"\xff\n", 3))
    if option == "--reference":
        args = ["refine", "-c", rig, "--recording", str(rec), "--reference", str(bad), "--dry-run"]
    elif option == "--truth":
        args = ["replay", str(rec), "-c", rig, "--truth", str(bad), "-o", str(tmp_path / "o.csv")]
    else:
        args = ["replay", str(bad), "-c", rig, "-o", str(tmp_path / "o.csv")]
    res = runner.invoke(app, args)
    assert res.exit_code == 1, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    column = len(target.read_bytes().split(b"\n")[0]) + 1
    assert errors == [f"error: {bad}: line 1: not UTF-8 text (byte 0xff at column {column})"]


@pytest.mark.parametrize(
    ("line", "problem"),
    [
        ("# slot_rate_hz: -5", "line 3: slot_rate_hz must be a positive number of Hz, got -5"),
        (
            "# slot_rate_hz: 3000 Hz",
            "line 3: slot_rate_hz must be a positive number of Hz, got '3000 Hz'",
        ),
        ("# sample_rate_hz: 0", "line 3: sample_rate_hz must be a positive number of Hz, got 0"),
        (
            '# mode: "simultanous"',
            "line 3: mode must be time-division or simultaneous, got 'simultanous' "
            "(did you mean `simultaneous`?)",
        ),
        ("# version: 7", "line 3: version 7 is newer than this ldvtool (1) reads"),
        ('# format: "ldvtool-twist"', "line 3: format must be 'ldvtool-recording'"),
        (
            "# slot_rate: 1500.0",
            "line 3: unknown metadata key `slot_rate` (did you mean `slot_rate_hz`?)",
        ),
        ('# Mode: "time-division"', "line 3: unknown metadata key `Mode` (did you mean `mode`?)"),
    ],
)
def test_bad_metadata_is_one_error_with_its_line(tmp_path, line, problem):
    path = tmp_path / "rec.csv"
    path.write_text(f'# format: "ldvtool-recording"\n# version: 1\n{line}\n{HEADER}0.1,1,2.0,1\n')
    with pytest.raises(RecordingError) as info:
        RecordingReader(path, IDS)
    assert str(info.value) == f"{path}: {problem}" or str(info.value).startswith(
        f"{path}: {problem}"
    ), str(info.value)


def test_bad_metadata_of_hdf5_names_the_attributes(tmp_path):
    import h5py

    path = tmp_path / "rec.h5"
    write_recording(path, _samples(duration=0.05).samples, {"mode": "time-division"})
    with h5py.File(path, "a") as f:
        f.attrs["slot_rate_hz"] = "3000 Hz"
    with pytest.raises(RecordingError) as info:
        RecordingReader(path, None)
    assert str(info.value) == (
        f"{path}: attributes: slot_rate_hz must be a positive number of Hz, got '3000 Hz'"
    )


@pytest.mark.parametrize("ext", [".csv", ".h5"])
def test_metadata_keys_not_read_are_warnings(tmp_path, ext):
    path = tmp_path / f"rec{ext}"
    meta = {"mode": "time-division", "slot_rate_hz": 3000.0, "operator": "A. B.", "sead": 3}
    write_recording(path, _samples(duration=0.05).samples, meta)
    reader = RecordingReader(path, None)
    place = {".csv": ("line 5", "line 6"), ".h5": ("attributes", "attributes")}[ext]
    assert reader.warnings == [
        f"{path}: {place[0]}: unknown metadata key `operator`, ignored",
        f"{path}: {place[1]}: unknown metadata key `sead` (did you mean `seed`?), ignored",
    ]
    # what ldvtool writes itself gives none
    clean = tmp_path / f"clean{ext}"
    sim = _samples(duration=0.05)
    write_recording(clean, sim.samples, sim.metadata)
    assert RecordingReader(clean, None).warnings == []
