"""Fuzz every file reader: mutated files give a valid result or one clear error, never a traceback.

Valid files of every format the tool reads are written from seeded synthetic data: the
calibration file, ``camera.yaml`` in its three forms (ldvtool's, OpenCV FileStorage in YAML
and in XML, ROS camera_info), recordings (CSV and HDF5; with their extras installed, a bare
MCAP file of a ROS 2 bag and UFF 58 records) and twist tables (CSV and HDF5; the
``--truth`` file is a twist table), and a tracker's poses (``--reference``: TUM, ldvtool's pose
CSV, a Motive CSV export, a CSV of named columns). Each is mutated many times by byte
flips, truncation, inserted and deleted bytes, encoding changes (UTF-16, Latin-1, a byte-order
mark, a stray 0xff, CRLF line ends), type changes (a number made a word, a list made a number,
a dataset stored as strings, a group where a dataset should be) and key typos, and read back
with the reader the commands use. Every outcome is counted:

- ``valid``: the reader returned a result;
- ``error``: it raised :class:`ldvtool.errors.LdvError` with one line that names the file
  (what the command line prints as ``error: ...`` with exit status 1);
- ``bad error``: an ``LdvError`` whose message does not name the file or spans lines;
- ``traceback``: any other exception (a bug).

Usage: ``python benchmarks/fuzz_readers.py [--mutants N] [--seed S] [--only FORMAT ...]``
(default 10,000 mutants per format). Exit status 1 when any traceback or bad error was seen,
with the first few of each printed so that they can be reproduced (format, seed, mutation).
A reader that crashes the process (as OpenCV's FileStorage parser did) ends the whole run:
fuzz the formats one at a time with ``--only`` to find which. ``tests/test_fuzz_readers.py``
runs a short seeded version of :func:`fuzz`.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ldvtool.errors import LdvError

Reader = Callable[[Path], Any]


@dataclass
class Outcomes:
    """Counts of one format's outcomes and the first examples of each failure."""

    counts: Counter[str] = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, outcome: str, example: str | None = None, keep: int = 5) -> None:
        self.counts[outcome] += 1
        if example is not None:
            shown = self.examples.setdefault(outcome, [])
            if len(shown) < keep:
                shown.append(example)


# -- valid seed files ------------------------------------------------------------------------
def _seed_files(folder: Path) -> dict[str, Path]:
    """Write one valid file of every format into ``folder``; returns {format: path}."""
    from ldvtool.calibration.camera import CameraModel, write_opencv_intrinsics
    from ldvtool.core.motion import make_motion
    from ldvtool.core.simulate import AcquisitionConfig, simulate
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path
    from ldvtool.io.recording import write_recording
    from ldvtool.io.results import write_twist_table

    files: dict[str, Path] = {}
    rig_text = example_rig_path().read_text(encoding="utf-8")
    files["calibration"] = folder / "rig.yaml"
    files["calibration"].write_text(rig_text, encoding="utf-8")
    rig = load_calibration(files["calibration"]).rig

    K = np.array([[704.0, 0.0, 322.6], [0.0, 704.4, 254.5], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.09, 0.001, -0.0005, 0.0])
    files["camera"] = folder / "camera.yaml"
    files["camera"].write_text(
        f"image_size: [640, 512]\nmatrix: {K.tolist()}\ndistortion: {dist.tolist()}\n",
        encoding="utf-8",
    )
    files["camera-opencv"] = folder / "camera_cv.yaml"
    write_opencv_intrinsics(files["camera-opencv"], CameraModel(K, dist, (640, 512), rms_px=0.3))
    files["camera-opencv-xml"] = folder / "camera_cv.xml"
    _write_filestorage_xml(files["camera-opencv-xml"], K, dist)
    files["camera-ros"] = folder / "camera_ros.yaml"
    files["camera-ros"].write_text(
        "image_width: 640\nimage_height: 512\ncamera_name: cam\n"
        "camera_matrix: {rows: 3, cols: 3, data: " + str(K.reshape(-1).tolist()) + "}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: " + str(dist.tolist()) + "}\n",
        encoding="utf-8",
    )

    motion = make_motion("random", seed=3, origin_mm=rig.origin_mm)
    config = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0)
    sim = simulate(rig, motion, 0.04, config, seed=3)
    for ext in ("csv", "h5"):
        path = folder / f"recording.{ext}"
        write_recording(path, sim.samples, {"mode": "time-division", "slot_rate_hz": 1500.0})
        files[f"recording-{ext}"] = path
        table = folder / f"twist.{ext}"
        write_twist_table(table, sim.truth, {"source": "fuzz"})
        files[f"twist-{ext}"] = table
    _seed_poses(folder, motion, rig.origin_mm, files)
    _seed_imported(folder, files, sim.samples)
    files["reference-frame"] = folder / "frame.yaml"
    files["reference-frame"].write_text(
        "format: ldvtool-reference-frame\nversion: 1\n"
        "rotation_matrix: [[0.8105683, -0.2293473, -0.5388681], [0.0510725, 0.9443058, "
        "-0.3250817], [0.5834129, 0.2359796, 0.7771377]]\ntranslation_mm: [1149.39, "
        "-1532.52, 574.70]\n",
        encoding="utf-8",
    )
    return files


def _seed_poses(folder: Path, motion: Any, origin_mm: Any, files: dict[str, Path]) -> None:
    """A tracker's poses (0.3 s at 240 Hz) as TUM, ldvtool's pose CSV, a Motive CSV export
    and a CSV of named columns."""
    from ldvtool.core.se3 import rotation_to_quaternion
    from ldvtool.core.trajectory import SimulatedTracker, simulated_trajectory
    from ldvtool.io.results import write_pose

    rng = np.random.default_rng(3)
    traj = simulated_trajectory(motion, origin_mm, 0.3, SimulatedTracker(), rng)
    for name, ext in (("tum", "tum"), ("pose-csv", "csv")):
        files[name] = folder / f"poses.{ext}"
        write_pose(files[name], traj.t_s, traj.T_W_M, {"source": "fuzz"})
    q = rotation_to_quaternion(traj.T_W_M[:, :3, :3])
    p_m = traj.T_W_M[:, :3, 3] / 1000.0
    rows = [f"{k},{t:.6f}," + ",".join(f"{v:.6f}" for v in (*q[k], *p_m[k])) + ",0.0001"
            for k, t in enumerate(traj.t_s)]  # fmt: skip
    files["motive"] = folder / "take.csv"
    files["motive"].write_text(
        "Format Version,1.23,Take Name,Take 1,Rotation Type,Quaternion,Length Units,Meters\n\n"
        ",Type" + ",Rigid Body" * 8 + "\n,Name" + ",board" * 8 + "\n,ID" + ",1" * 8 + "\n"
        ",," + "Rotation," * 4 + "Position," * 3 + "Mean Marker Error\n"
        "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,\n" + "\n".join(rows) + "\n",
        encoding="utf-8",
    )
    files["pose-columns"] = folder / "robot.csv"
    files["pose-columns"].write_text(
        "stamp,px,py,pz,qw,qx,qy,qz\n"
        + "".join(
            f"{t * 1e3:.4f},{p[0]:.7f},{p[1]:.7f},{p[2]:.7f},{r[3]:.9f},{r[0]:.9f},{r[1]:.9f},"
            f"{r[2]:.9f}\n"
            for t, p, r in zip(traj.t_s, p_m, q, strict=True)
        ),
        encoding="utf-8",
    )


def _seed_imported(folder: Path, files: dict[str, Path], samples: Any) -> None:
    """Recordings in other tools' formats, when their extras are installed: a bare MCAP file
    of a bag as ``replay --bag`` writes it, and UFF 58 records of each beam of a simultaneous
    measurement (as ``--beams-uff`` writes them)."""
    import importlib.util

    if importlib.util.find_spec("rosbags") is not None:
        from ldvtool.io.rosbag import BagWriter

        with BagWriter(folder / "bag", origin_mm=[0, 0, 0], calibration_text="x", start_ns=0) as b:
            for lo in range(0, len(samples), 16):
                b.write_samples(samples.slice(lo, lo + 16))
        files["recording-mcap"] = folder / "recording.mcap"
        (folder / "bag" / "bag.mcap").rename(files["recording-mcap"])
    if importlib.util.find_spec("pyuff") is not None:
        from ldvtool.core.samples import BeamSamples
        from ldvtool.io.uff import beam_records, write_uff

        n, ids = 60, [1, 2, 3, 4, 5, 6]
        t = np.repeat(np.arange(n) / 2000.0, len(ids))
        both = BeamSamples(t, np.tile(ids, n), np.resize(samples.velocity_mm_s, t.size))
        files["recording-uff"] = folder / "recording.uff"
        write_uff(files["recording-uff"], beam_records(files["recording-uff"], both, ids))


def _write_filestorage_xml(path: Path, K: np.ndarray, dist: np.ndarray) -> None:
    """OpenCV FileStorage XML as OpenCV's calibration sample writes it."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_XML)
    try:
        fs.write("calibration_time", "Thu Dec 17 01:00:00 2026")
        fs.write("image_width", 640)
        fs.write("image_height", 512)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", dist.reshape(-1, 1))
        fs.write("avg_reprojection_error", 0.3)
    finally:
        fs.release()


def _readers() -> dict[str, Reader]:
    """The reader each format goes through in the commands."""
    from ldvtool.calibration.camera import load_intrinsics
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.recording import read_recording
    from ldvtool.io.reference_frame import load_reference_frame
    from ldvtool.io.results import read_twist_table

    def recording(p: Path) -> Any:
        return read_recording(p)

    def poses(fmt: str, **how: Any) -> Reader:
        from ldvtool.io.poses import ColumnSpec, read_reference

        if fmt == "columns":
            how["columns"] = ColumnSpec.parse(
                "t=stamp,xyz=px:py:pz,unit=m,qwxyz=qw:qx:qy:qz,time_unit=ms"
            )
        return lambda p: read_reference(p, fmt, **how)

    return {
        "tum": poses("tum"),
        "pose-csv": poses("pose-csv"),
        "motive": poses("motive"),
        "pose-columns": poses("columns"),
        "calibration": load_calibration,
        "camera": load_intrinsics,
        "camera-opencv": load_intrinsics,
        "camera-opencv-xml": load_intrinsics,
        "camera-ros": load_intrinsics,
        "recording-csv": recording,
        "recording-h5": recording,
        "twist-csv": read_twist_table,
        "twist-h5": read_twist_table,
        "recording-mcap": recording,
        "recording-uff": recording,
        "reference-frame": load_reference_frame,
    }


# -- mutations of bytes (every format) -------------------------------------------------------
def _flip(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        if b:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return bytes(b)


def _set_byte(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    if b:
        b[rng.randrange(len(b))] = rng.choice([0x00, 0xFF, 0x80, 0xC3, ord(","), ord("\n")])
    return bytes(b)


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data) + 1)]


def _insert(data: bytes, rng: random.Random) -> bytes:
    k = rng.randrange(len(data) + 1)
    junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    return data[:k] + junk + data[k:]


def _delete(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    k = rng.randrange(len(data))
    return data[:k] + data[k + rng.randint(1, 16) :]


def _duplicate_line(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    k = rng.randrange(len(lines))
    lines.insert(k, lines[k])
    return b"\n".join(lines)


def _swap_lines(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    if len(lines) > 2:
        i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines)


def _encoding(data: bytes, rng: random.Random) -> bytes:
    text = data.decode("utf-8", errors="replace")
    choice = rng.randrange(5)
    if choice == 0:
        return text.encode("utf-16")
    if choice == 1:
        return b"\xef\xbb\xbf" + data  # "CSV UTF-8" from a spreadsheet
    if choice == 2:
        return text.replace("0", "\u00b0", 1).encode("latin-1", errors="replace")
    if choice == 3:
        k = rng.randrange(len(data) + 1)
        return data[:k] + b"\xff" + data[k:]
    return data.replace(b"\n", b"\r\n")


_WORDS = ["nan", "inf", "-inf", "x", "", "1e999", "true", "[1, 2]", "{a: 1}", "null", "-0", "1,5"]


def _type_change(data: bytes, rng: random.Random) -> bytes:
    """Replace one number, or one bracketed list, by another kind of value."""
    import re

    text = data.decode("utf-8", errors="replace")
    numbers = [m.span() for m in re.finditer(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]
    lists = [m.span() for m in re.finditer(r"\[[^\[\]\n]*\]", text)]
    pool = numbers if (rng.random() < 0.7 or not lists) else lists
    if not pool:
        return data
    a, b = rng.choice(pool)
    return (text[:a] + rng.choice([*_WORDS, "1.5", "7", "0"]) + text[b:]).encode("utf-8")


def _key_typo(data: bytes, rng: random.Random) -> bytes:
    """Misspell one key (YAML ``key:``, a CSV header column or a ``# key: value`` line)."""
    import re

    text = data.decode("utf-8", errors="replace")
    keys = [m.span(1) for m in re.finditer(r"([A-Za-z_][A-Za-z0-9_]*)\s*[:=]", text)]
    header = re.search(r"^t_s,[^\n]*$", text, re.MULTILINE)
    if header:
        start = header.start()
        keys += [
            (start + m.start(), start + m.end())
            for m in re.finditer(r"[A-Za-z_][A-Za-z0-9_]*", header.group(0))
        ]
    if not keys:
        return data
    a, b = rng.choice(keys)
    word = list(text[a:b])
    op = rng.randrange(3)
    k = rng.randrange(len(word))
    if op == 0:
        del word[k]
    elif op == 1:
        word.insert(k, rng.choice("aeiosx_"))
    elif len(word) > 1:
        j = min(k + 1, len(word) - 1)
        word[k], word[j] = word[j], word[k]
    return (text[:a] + "".join(word) + text[b:]).encode("utf-8")


BYTE_MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": _flip,
    "set-byte": _set_byte,
    "truncate": _truncate,
    "insert": _insert,
    "delete": _delete,
    "duplicate-line": _duplicate_line,
    "swap-lines": _swap_lines,
    "encoding": _encoding,
    "type": _type_change,
    "key-typo": _key_typo,
}
#: HDF5 files are binary: only the byte-level mutations apply to their bytes.
H5_BYTE_MUTATIONS = ("flip", "set-byte", "truncate", "insert", "delete")


# -- mutations of HDF5 structure -------------------------------------------------------------
def _h5_structural(src: Path, dst: Path, rng: random.Random) -> str:
    """Copy ``src`` to ``dst`` with one dataset or attribute changed; returns what was done."""
    import h5py

    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        names = list(fin.keys())
        attrs = dict(fin.attrs)
        target = rng.choice(names) if names else None
        op = rng.randrange(11)
        what = f"{op}:{target}"
        for name in names:
            data = fin[name][()]
            if name != target:
                fout.create_dataset(name, data=data)
                continue
            if op == 0:
                continue  # dataset missing
            if op == 1:
                fout.create_dataset(name, data=np.array([str(x) for x in data], dtype="S"))
            elif op == 2:
                fout.create_dataset(name, data=data[: rng.randrange(len(data) + 1)])
            elif op == 3:
                fout.create_dataset(name, data=np.asarray(data).reshape(-1, 1)[:, [0, 0]])
            elif op == 4:
                bad = np.array(data, dtype=np.float64)
                if len(bad):
                    bad[rng.randrange(len(bad))] = rng.choice([np.nan, np.inf, -1e300, 0.5])
                fout.create_dataset(name, data=bad)
            elif op == 5:
                fout.create_dataset(name, data=np.array(data, dtype=np.float32)[::-1])
            elif op == 6:
                fout.create_dataset(name, data=np.asarray(data).astype(np.int8))
            elif op == 7:
                fout.create_group(name)
            elif op == 8:  # words, not numbers, as variable-length text
                words = [rng.choice(["one", "", "x1", "1.5"]) for _ in range(len(data))]
                fout.create_dataset(name, data=words, dtype=h5py.string_dtype())
            elif op == 9:
                fout.create_dataset(name, data=float(np.asarray(data).ravel()[:1].sum()))
            else:
                fout.create_dataset(name, data=np.asarray(data, dtype=np.float64) + 1j)
        for key, value in attrs.items():
            if rng.random() < 0.2:
                value = rng.choice(["", "x", -5, np.nan, [1, 2, 3], "3000 Hz"])
            if rng.random() < 0.1:
                key = key[:-1] or "x"
            fout.attrs[key] = value
    return what


# -- the run ---------------------------------------------------------------------------------
def _classify(reader: Reader, path: Path, out: Outcomes, what: str) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader(path)
    except LdvError as exc:
        text = str(exc)
        if "\n" in text or str(path) not in text:
            out.add("bad error", f"{what}: {text[:200]!r}")
        else:
            out.add("error")
    except Exception as exc:  # a bug: the point of the script is to find these
        out.add("traceback", f"{what}: {type(exc).__name__}: {str(exc)[:200]}")
    else:
        out.add("valid")


def fuzz(
    n_mutants: int, seed: int, only: list[str] | None = None, progress: bool = False
) -> dict[str, Outcomes]:
    """Mutate every format's seed file ``n_mutants`` times; returns the outcomes per format."""
    results: dict[str, Outcomes] = {}
    with tempfile.TemporaryDirectory(prefix="ldvtool-fuzz-") as tmp:
        folder = Path(tmp)
        seeds = _seed_files(folder)
        readers = _readers()
        for fmt, src in seeds.items():
            if only and fmt not in only:
                continue
            rng = random.Random(f"{seed}:{fmt}")
            original = src.read_bytes()
            out = Outcomes()
            mutant = folder / f"mutant{src.suffix}"
            is_h5 = src.suffix == ".h5"
            names = list(H5_BYTE_MUTATIONS) if is_h5 else list(BYTE_MUTATIONS)
            t0 = time.perf_counter()
            for k in range(n_mutants):
                if is_h5 and k % 2 == 0:
                    what = "h5:" + _h5_structural(src, mutant, rng)
                else:
                    name = names[k % len(names)]
                    mutant.write_bytes(BYTE_MUTATIONS[name](original, rng))
                    what = name
                _classify(readers[fmt], mutant, out, f"{fmt} #{k} {what}")
                if progress and (k + 1) % 1000 == 0:
                    rate = (k + 1) / (time.perf_counter() - t0)
                    print(f"  {fmt}: {k + 1}/{n_mutants} ({rate:.0f}/s)", file=sys.stderr)
            results[fmt] = out
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", type=int, default=10_000, help="mutants per format")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="formats to fuzz (default: all)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    results = fuzz(args.mutants, args.seed, args.only, progress=True)
    print(f"{'format':<19}{'mutants':>9}{'valid':>9}{'error':>9}{'bad error':>11}{'traceback':>11}")
    bad = 0
    for fmt, out in results.items():
        c = out.counts
        print(
            f"{fmt:<19}{sum(c.values()):>9}{c['valid']:>9}{c['error']:>9}"
            f"{c['bad error']:>11}{c['traceback']:>11}"
        )
        bad += c["bad error"] + c["traceback"]
    for out in results.values():
        for kind, shown in out.examples.items():
            for line in shown:
                print(f"{kind}: {line}")
    print(f"{time.perf_counter() - t0:.1f} s; " + ("no traceback" if bad == 0 else f"{bad} bad"))
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
