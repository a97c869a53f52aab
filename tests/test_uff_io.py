"""UFF 58: the twist and the beam velocities written and read back with pyuff, and UFF files
of a simultaneous multi-LDV measurement read as recordings."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.errors import InputFileError, RecordingError

pytest.importorskip("pyuff")

from ldvtool.io import uff
from ldvtool.io.recording import ImportOptions, RecordingReader

#: ASCII UFF 58 prints 12 significant digits of every value (E20.12).
PRINTED = 1e-11


def _twists(rng: np.random.Generator, n: int, rate: float, t0: float) -> TwistSeries:
    t = t0 + np.arange(n) / rate
    twist = rng.normal(size=(n, 6)) * [0.1, 0.2, 0.3, 10.0, 20.0, 30.0]
    ok = rng.uniform(size=n) > 0.05
    return TwistSeries(t, np.where(ok[:, None], twist, np.nan), np.zeros(3), ok)


@pytest.mark.parametrize(("seed", "rate"), [(0, 1500.0), (1, 250.0), (2, 20000.0)])
def test_twist_records_read_back_with_pyuff(tmp_path: Path, seed: int, rate: float) -> None:
    import pyuff

    rng = np.random.default_rng(seed)
    series = _twists(rng, 777, rate, t0=rng.uniform(0, 5))
    path = tmp_path / "twist.uff"
    with uff.UffTwistWriter(path, [70.0, -70.0, 840.0], {"start_utc": "2026-01-02T03:04:05Z"}) as w:
        for lo in range(0, len(series), 100):
            w.write(
                TwistSeries(
                    series.t_s[lo : lo + 100], series.twist[lo : lo + 100],
                    series.origin_mm, series.ok[lo : lo + 100],
                )
            )  # fmt: skip
    sets = pyuff.UFF(str(path)).read_sets()
    assert [s["type"] for s in sets] == [58] * 6
    # ldvtool's order (wx, wy, wz, vx, vy, vz) -> UFF directions 4, 5, 6 (rotation), 1, 2, 3
    assert [s["rsp_dir"] for s in sets] == [4, 5, 6, 1, 2, 3]
    assert {s["rsp_node"] for s in sets} == {uff.TWIST_NODE}
    assert [s["ordinate_axis_units_lab"] for s in sets] == ["rad/s"] * 3 + ["m/s"] * 3
    assert [s["ordinate_len_unit_exp"] for s in sets] == [0, 0, 0, 1, 1, 1]
    assert {s["abscissa_axis_units_lab"] for s in sets} == {"s"}
    assert {s["func_type"] for s in sets} == {1}
    have = np.flatnonzero(series.ok)
    rows = slice(have[0], have[-1] + 1)
    want = np.where(series.ok[:, None], series.twist, 0.0)[rows] * [1, 1, 1, 1e-3, 1e-3, 1e-3]
    t_want = series.t_s[rows]
    missing = int(np.count_nonzero(~series.ok[rows]))
    for k, s in enumerate(sets):
        assert s["id3"].strip() == f"rows not estimated, written as 0: {missing}"
        np.testing.assert_allclose(s["data"], want[:, k], rtol=PRINTED, atol=1e-300)
        # the header's axis to its printed 6 digits, the exact one on the id line
        np.testing.assert_allclose(s["x"], t_want, rtol=1e-5)
        t0, dt = uff._record_axis(s)
        np.testing.assert_allclose(t0 + dt * np.arange(len(t_want)), t_want, rtol=1e-14)
        assert s["id4"].strip() == "start_utc=2026-01-02T03:04:05Z"


def _simultaneous(rng: np.random.Generator, n: int, ids: list[int], rate: float) -> BeamSamples:
    t = np.repeat(np.arange(n) / rate, len(ids))
    beam = np.tile(ids, n)
    return BeamSamples(t, beam, rng.normal(size=t.size) * 40.0)


class _Rec:
    def __init__(self, samples: BeamSamples) -> None:
        self.metadata = {"start_utc": "2026-01-02T03:04:05.5Z"}
        self.samples = samples

    def chunks(self) -> Any:
        for lo in range(0, len(self.samples), 300):
            yield self.samples.slice(lo, lo + 300)


@pytest.mark.parametrize("seed", [3, 4])
def test_beam_records_read_back_as_a_recording(tmp_path: Path, seed: int) -> None:
    """--beams-uff of a simultaneous recording, read back by pyuff and by ldvtool's recording
    reader: the same samples to the printed precision, the beam ids from the nodes."""
    import pyuff

    rng = np.random.default_rng(seed)
    ids = [3, 1, 2, 6, 5, 4]
    samples = _simultaneous(rng, 400, ids, 2000.0)
    path = tmp_path / "beams.uff"
    beams = uff.UffBeamsWriter(path, _Rec(samples), sorted(ids))
    assert sum(len(c) for c in beams.chunks()) == len(samples)
    beams.close()
    sets = pyuff.UFF(str(path)).read_sets()
    assert [s["rsp_node"] for s in sets] == sorted(ids)
    for s in sets:
        mine = samples.beam == s["rsp_node"]
        np.testing.assert_allclose(s["data"], samples.velocity_mm_s[mine] / 1000, rtol=PRINTED)
    reader = RecordingReader(path, known_ids=ids, chunk_rows=500)
    assert reader.metadata["mode"] == "simultaneous"
    assert reader.metadata["sample_rate_hz"] == pytest.approx(2000.0, rel=1e-12)
    assert reader.metadata["start_utc"] == "2026-01-02T03:04:05.5Z"
    got = reader.read_all()
    order = np.lexsort((samples.beam, samples.t_s))
    np.testing.assert_allclose(got.t_s, samples.t_s[order], rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(got.beam, samples.beam[order])
    np.testing.assert_allclose(got.velocity_mm_s, samples.velocity_mm_s[order], rtol=PRINTED)
    # the beam ids given in record order instead of the nodes
    renamed = RecordingReader(path, imported=ImportOptions(uff_beams=(11, 12, 13, 14, 15, 16)))
    assert sorted(set(renamed.read_all().beam.tolist())) == [11, 12, 13, 14, 15, 16]
    with pytest.raises(RecordingError, match="--uff-beams gives 2 beam ids for 6"):
        RecordingReader(path, imported=ImportOptions(uff_beams=(1, 2)))


def test_bad_uff_files_are_one_error(tmp_path: Path) -> None:
    import pyuff

    bad = tmp_path / "bad.uff"
    bad.write_text("    -1\n    58\nthis is not a record\n    -1\n")
    with pytest.raises(InputFileError, match=r"bad\.uff: not a readable UFF"):
        RecordingReader(bad)
    with pytest.raises(InputFileError, match="no such file"):
        RecordingReader(tmp_path / "none.uff")
    # a data set of a type ldvtool does not read (2414: analysis data) is named
    other = tmp_path / "other.uff"
    rec = uff._record(
        node=1, direction=3, t0_s=0.0, dt_s=1e-3, values=np.zeros(10), name="x", unit="m/s",
        length_exp=1, description="x", start_utc=None,
    )  # fmt: skip
    units = {"type": 164, "units_code": 1, "units_description": "SI", "temp_mode": 1,
             "length": 1.0, "force": 1.0, "temp": 1.0, "temp_offset": 273.15}  # fmt: skip
    pyuff.UFF(str(other)).write_sets([units, rec], mode="overwrite")
    assert len(RecordingReader(other).read_all()) == 10  # units (164) are skipped
    frf = dict(rec, func_type=4)
    pyuff.UFF(str(other)).write_sets([frf], mode="overwrite")
    with pytest.raises(RecordingError, match="function type 4 is not a time response"):
        RecordingReader(other)
    nodes = {"type": 15, "node_nums": [1, 2], "def_cs": [0, 0], "disp_cs": [0, 0],
             "color": [1, 1], "x": [0.0, 1.0], "y": [0.0, 0.0], "z": [0.0, 0.0]}  # fmt: skip
    pyuff.UFF(str(other)).write_sets([nodes, rec], mode="overwrite")
    assert len(RecordingReader(other).read_all()) == 10
    monkey = dict(rec, ordinate_axis_units_lab="in/s")
    pyuff.UFF(str(other)).write_sets([monkey], mode="overwrite")
    with pytest.raises(RecordingError, match="velocity unit 'in/s'"):
        RecordingReader(other)


def test_unknown_data_set_type_is_named(tmp_path: Path, monkeypatch: Any) -> None:
    path = tmp_path / "x.uff"
    path.write_text("")
    monkeypatch.setattr(uff, "read_uff_sets", lambda p: [{"type": 2414}])
    with pytest.raises(RecordingError, match="data set 1: type 2414 is not read by ldvtool"):
        RecordingReader(path)


@pytest.mark.parametrize("keep", [0.3, 0.55, 0.9])
def test_a_file_cut_short_is_an_error_not_fewer_beams(tmp_path: Path, keep: float) -> None:
    """pyuff reads the data sets before the cut and drops the one cut: ldvtool names it."""
    rng = np.random.default_rng(4)
    path = tmp_path / "beams.uff"
    ids = [1, 2, 3, 4]
    beams = uff.UffBeamsWriter(path, _Rec(_simultaneous(rng, 50, ids, 500.0)), ids)
    list(beams.chunks())
    beams.close()
    text = path.read_text()
    assert len(RecordingReader(path).read_all()) == 200  # whole: every record read
    cut = tmp_path / "cut.uff"
    cut.write_text(text[: int(len(text) * keep)])
    n_closed = sum(1 for line in cut.read_text().splitlines() if line == "    -1") // 2
    with pytest.raises(InputFileError, match=rf"cut\.uff: data set {n_closed + 1}: not closed"):
        RecordingReader(cut)


def test_uneven_times_are_refused_for_uff(tmp_path: Path) -> None:
    from ldvtool.errors import LdvError

    t = np.array([0.0, 0.001, 0.002, 0.0035])
    s = TwistSeries(t, np.zeros((4, 6)), np.zeros(3))
    with pytest.raises(LdvError, match="evenly spaced times; row 4"):
        with uff.UffTwistWriter(tmp_path / "t.uff", [0, 0, 0], {}) as w:
            w.write(s)
    assert not (tmp_path / "t.uff").exists()
