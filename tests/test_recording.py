"""Recording, twist-table and pose files: round trips and one clear error per bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_random_rig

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
