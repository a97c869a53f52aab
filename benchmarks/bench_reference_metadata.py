"""The cost of the reference's alignment in a replay's twist table, against a replay without it.

A replay with ``--reference`` knows the alignment (clock offset, the tracker's ``T_R_W`` and
their sigmas) only once every twist is written. A CSV table keeps room for it in its header
(:data:`ldvtool.io.results.LATE_METADATA_BYTES`, a comment line of spaces) and, when the table
is complete, only those bytes are rewritten; HDF5 takes it as attributes. This measures, on a
table of an hour of the example rig's 1500-Hz slots (5.4 M rows, about 1 GB of CSV):

1. ``replay_recording`` writing the table as ``replay`` does without a reference, against the
   same with the room kept and the alignment added at the end (the reference's own alignment
   is not timed: the cost here is the metadata's), interleaved, best of 3 of each, wall and
   CPU time (the development machine is shared);
2. the filling itself (the rewrite of the kept bytes), timed alone inside those runs.

Usage: ``python benchmarks/bench_reference_metadata.py [--quick]`` (``--quick``: 540 k rows).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_replay import write_h5

from ldvtool.core.estimators import EstimatorSpec
from ldvtool.core.frame_align import FrameAlignment
from ldvtool.core.replay import replay_recording
from ldvtool.io import tables
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recording import RecordingReader
from ldvtool.io.results import TwistTableWriter


def alignment() -> dict:
    """The ``reference`` metadata of a tracker's alignment, numbers at full precision."""
    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    if np.linalg.det(T[:3, :3]) < 0:
        T[:3, 0] *= -1
    T[:3, 3] = rng.normal(0, 1000, 3)
    frame = FrameAlignment(
        T, rng.random(3) * 1e-4, rng.random(3), 0.0120001, 1.7e-5, np.eye(7), rng.random(6), 468,
        0.99973597,
    )  # fmt: skip
    return {
        "reference": {
            "offset_s": frame.offset_s,
            "offset_sigma_s": frame.offset_sigma_s,
            "correlation": frame.correlation,
            "filter": None,
            "frame": frame.to_dict(),
        }
    }


class _TimedWriter(TwistTableWriter):
    """The table's writer with its completion (the filling of the kept bytes) timed."""

    filled_s = 0.0

    def _finish(self) -> None:
        t0 = time.perf_counter()
        super()._finish()
        _TimedWriter.filled_s = time.perf_counter() - t0


def replay_once(rec: Path, rig, out: Path, late: bool, extra: dict) -> tuple[float, float]:
    """Wall and CPU time (s) of one replay of ``rec`` to ``out`` (``late``: the room kept and
    ``extra`` added at the end, as a replay with a reference does)."""

    @contextlib.contextmanager
    def open_output(meta: dict):
        with _TimedWriter(out, rig.origin_mm, meta, late_metadata=late) as w:
            yield w
            if late:
                w.add_metadata(extra)

    reader = RecordingReader(rec, rig.ids, 1 << 18)
    t0, c0 = time.perf_counter(), time.process_time()
    spec = EstimatorSpec("interp", 0.1, 0.5, "ca", float("inf"), False)
    replay_recording(reader, rig, spec, open_output=open_output)
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="540 k rows instead of 5.4 M")
    args = ap.parse_args()
    n = 540_000 if args.quick else 5_400_000
    rig = load_calibration(example_rig_path()).rig
    extra = alignment()
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        d = Path(tmp)
        rec = d / "rec.h5"
        write_h5(rec, rig, n)
        for suffix in (".csv", ".h5"):
            out = d / f"twist{suffix}"
            runs: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
            filled = []
            replay_once(rec, rig, out, False, extra)  # warm the kernels and the file cache
            for _ in range(3):
                for late in (False, True):
                    runs[late].append(replay_once(rec, rig, out, late, extra))
                    if late:
                        filled.append(_TimedWriter.filled_s)
                        md: dict = {}
                        if suffix == ".csv":
                            with tables.open_csv(out) as fh:
                                tables.read_csv_header(out, fh, md)
                        else:
                            import h5py

                            with h5py.File(out, "r") as f:
                                md = tables.h5_read_attrs(out, f.attrs)
                        assert md["reference"] == extra["reference"]
            plain = min(w for w, _ in runs[False]), min(c for _, c in runs[False])
            late = min(w for w, _ in runs[True]), min(c for _, c in runs[True])
            size = out.stat().st_size / 1e6
            print(
                f"[{suffix}] replay of {n:,} samples to a {size:.0f} MB table: without the "
                f"alignment {plain[0]:.2f} s wall / {plain[1]:.2f} s CPU; with it (room kept, "
                f"filled at the end) {late[0]:.2f} s / {late[1]:.2f} s: ratio "
                f"{late[0] / plain[0]:.3f} wall, {late[1] / plain[1]:.3f} CPU"
                + (
                    f"; the filling of the kept bytes {min(filled) * 1e3:.3f} ms (best of 3) = "
                    f"{min(filled) / plain[0]:.1e} of the replay"
                    if suffix == ".csv"
                    else "; the attributes are written with the rest"
                )
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
