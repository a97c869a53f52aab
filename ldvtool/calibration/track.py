"""Chessboard tracking in a frame sequence: the board's pose in every frame (reference motion).

The same detector and planar PnP as ``calibrate`` (:mod:`ldvtool.calibration.board`), in the
calibration camera's frame, so the poses are in the frame the beams are stored in. Frames come
from a folder of numbered images (sorted by the number in the name) or a video file; messages
name a folder's frames by their files.

A pose that jumps between consecutive frames faster than a hand moves a board
(:data:`MAX_BOARD_SPEED_MM_S` at the board's centre, or :data:`MAX_BOARD_RATE_RAD_S`) is
reported by :func:`pose_jumps`: frames of unrelated images, out of order or of two boards
would otherwise give a twist all the same.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import (
    Board,
    Detection,
    board_pose,
    detect_corners,
    detect_corners_near,
    in_order_of,
)
from ldvtool.calibration.camera import CameraModel
from ldvtool.calibration.dataset import IMAGE_EXTENSIONS, read_image
from ldvtool.errors import InputFileError

VIDEO_EXTENSIONS = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")


def _number_key(path: Path) -> tuple[int, str]:
    nums = re.findall(r"\d+", path.stem)
    return (int(nums[-1]) if nums else -1, path.name)


def frame_paths(folder: Path) -> list[Path]:
    """The image files of a frame folder, in frame order (the last number in each name)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=_number_key)


def numbered_frames(folder: Path) -> tuple[list[Path], list[int]]:
    """The image files of a frame folder in frame order, and each one's frame index: its
    number (the last in its name) less the first file's, so that a number missing from the
    folder is a missing frame, not a shift of every later one.

    Raises
    ------
    InputFileError
        A file has no number in its name, or two files have the same number.
    """
    paths = frame_paths(folder)
    numbers = [_number_key(p)[0] for p in paths]
    for p, n in zip(paths, numbers, strict=True):
        if n < 0:
            raise InputFileError(p, "has no frame number in its name (frames are told apart by it)")
    for a, b, n, m in zip(paths, paths[1:], numbers, numbers[1:], strict=False):
        if n == m:
            raise InputFileError(folder, f"two files have frame number {n}: {a.name}, {b.name}")
    first = numbers[0] if numbers else 0
    return paths, [n - first for n in numbers]


#: The reason given for a frame whose number no file in the folder has.
MISSING_FRAME = "no file with this frame number"
#: The start of the reason given for a frame that cannot be read.
UNREADABLE_FRAME = "cannot read the image"


def open_video(path: Path | int | str) -> tuple[Any, str]:
    """``cv2.VideoCapture`` of ``path`` (a file, a device index or path, a URL), and what the
    backends wrote to the standard error while opening it (one line; the decoders print their
    complaints there themselves, which would break the one-line error).

    The capture is of the process's file descriptor 2 for the moment of opening only.
    """
    import os
    import tempfile

    import cv2

    target = path if isinstance(path, int) else str(path)
    try:
        sys_err = os.dup(2)
    except OSError:
        return cv2.VideoCapture(target), ""
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 2)
            cap = cv2.VideoCapture(target)
        finally:
            os.dup2(sys_err, 2)
            os.close(sys_err)
        sink.seek(0)
        text = sink.read(4096).decode("utf-8", "replace")
    lines = [" ".join(line.split()) for line in text.splitlines() if line.strip()]
    # FFmpeg prefixes its messages with "[demuxer @ address]"
    said = [re.sub(r"^\[[^\]]*@ ?0x[0-9a-f]+\]\s*", "", line) for line in lines]
    said = ["".join(c if c.isprintable() else "?" for c in line) for line in said]
    return cap, "; ".join(dict.fromkeys(said))[:200]


def count_frames(source: str | Path) -> int:
    """How many frames ``source`` (a folder of images or a video) has, for progress bars."""
    p = Path(source)
    if p.is_dir():
        try:
            _, index = numbered_frames(p)
        except InputFileError:
            return 0
        return index[-1] + 1 if index else 0
    import cv2

    cap, _ = open_video(p)
    try:
        return max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
    finally:
        cap.release()


def iter_frames(source: str | Path) -> Iterator[tuple[int, NDArray[np.uint8] | None, str]]:
    """Yield ``(frame index, 8-bit grey image or None, problem)`` for every frame.

    A frame that cannot be read gives ``None`` and the reason (it is reported, not fatal); in a
    folder, so does every frame number between the first and the last that no file has
    (:data:`MISSING_FRAME`).

    Raises
    ------
    InputFileError
        ``source`` does not exist, is an empty folder, or is a video that cannot be opened.
    """
    p = Path(source)
    if not p.exists():
        raise InputFileError(p, "no such file or folder")
    if p.is_dir():
        paths, index = numbered_frames(p)
        if not paths:
            raise InputFileError(p, "no image files in the folder (.png, .jpg, .tif, .bmp, ...)")
        k = 0
        for i, path in zip(index, paths, strict=True):
            for missing in range(k, i):
                yield missing, None, MISSING_FRAME
            k = i + 1
            try:
                _, g8, _ = read_image(path)
            except InputFileError as exc:
                yield i, None, f"{UNREADABLE_FRAME} {path.name}: {exc.detail}"
                continue
            yield i, g8, ""
        return
    import cv2

    cap, said = open_video(p)
    if not cap.isOpened():
        cap.release()
        why = f": {said}" if said else " (unknown format, corrupt, or no codec)"
        raise InputFileError(p, f"cannot open the video{why}")
    try:
        k = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
            yield k, np.asarray(gray, dtype=np.uint8), ""
            k += 1
        if k == 0:
            raise InputFileError(p, "the video has no frame that can be decoded")
    finally:
        cap.release()


@dataclass
class TrackResult:
    """Board poses over a frame sequence.

    Attributes
    ----------
    poses:
        (K, 4, 4) board-to-camera poses, mm; NaN for frames without a board.
    rms_px:
        (K,) RMS reprojection error of each pose, px (NaN without a board).
    problems:
        ``(frame index, reason)`` for frames without a pose.
    ambiguous:
        Frames whose planar pose was ambiguous (the better of the two solutions is used).
    files:
        A folder's frame files by frame index (frame numbers no file has are left out);
        empty for a video.
    first_number:
        The frame number (in the file names) of frame index 0.
    """

    poses: FloatArray
    rms_px: FloatArray
    problems: list[tuple[int, str]] = field(default_factory=list)
    ambiguous: list[int] = field(default_factory=list)
    files: dict[int, str] = field(default_factory=dict)
    first_number: int = 0

    def name(self, k: int) -> str:
        """Frame ``k`` in a message: its file, or ``frame 12`` (a video's frame index, or a
        folder's frame number that no file has)."""
        return self.files.get(k) or f"frame {k + self.first_number}"

    def describe(self, frames: list[int], shown: int = 10) -> str:
        """``a_03.png, a_07.png to a_12.png ...``: frames by file, runs of consecutive frames
        collapsed, the first ``shown`` runs; frame numbers no file has by number, after the
        file before them (``10-14 (after a_09.png)``); a video's frames by index."""
        runs: list[list[int]] = []
        for k in frames:
            if runs and k == runs[-1][1] + 1 and (k in self.files) == (runs[-1][0] in self.files):
                runs[-1][1] = k
            else:
                runs.append([k, k])
        parts = []
        for a, b in runs[:shown]:
            if a in self.files:
                parts.append(self.files[a] if a == b else f"{self.files[a]} to {self.files[b]}")
                continue
            na, nb = a + self.first_number, b + self.first_number
            text = f"{na}" if a == b else f"{na}-{nb}"
            if a - 1 in self.files:
                text += f" (after {self.files[a - 1]})"
            parts.append(text)
        return ", ".join(parts) + (" ..." if len(runs) > shown else "")

    def frames_where(self, kind: str) -> list[int]:
        """The frames without a pose for one kind of reason: ``"missing"`` (no file with that
        number), ``"unreadable"`` or ``"no board"`` (read, but no board or no pose)."""

        def kind_of(why: str) -> str:
            if why == MISSING_FRAME:
                return "missing"
            return "unreadable" if why.startswith(UNREADABLE_FRAME) else "no board"

        return [k for k, why in self.problems if kind_of(why) == kind]


#: The reason given for a frame in which the board is not found.
NO_BOARD = "no chessboard found"
#: Frames read without finding the board, none with it, after which tracking stops.
GIVE_UP_FRAMES = 50


def frame_files(source: str | Path) -> tuple[dict[int, str], int]:
    """A folder's frame files by frame index (their names), and the first file's frame
    number; ``({}, 0)`` for a video."""
    p = Path(source)
    if not p.is_dir():
        return {}, 0
    paths, index = numbered_frames(p)
    first = _number_key(paths[0])[0] if paths else 0
    return {k: path.name for k, path in zip(index, paths, strict=True)}, first


def _sized(
    frames: Iterator[tuple[int, NDArray[np.uint8] | None, str]],
    source: str | Path,
    camera: CameraModel,
    files: dict[int, str],
) -> Iterator[tuple[int, NDArray[np.uint8] | None, str]]:
    """``frames``, each image checked against the intrinsics' image size (a folder's frame
    named by its file)."""
    for k, img, why in frames:
        if img is not None and (img.shape[1], img.shape[0]) != tuple(camera.image_size):
            w, h = camera.image_size
            where, which = (Path(source) / files[k], "") if k in files else (source, f"frame {k} ")
            raise InputFileError(
                where,
                f"{which}is {img.shape[1]}x{img.shape[0]} px, the intrinsics are for {w}x{h} "
                "px: give the intrinsics of the camera that took the frames",
            )
        yield k, img, why


#: Consecutive frames handed to a worker at once: each after the first is searched near the
#: corners of the one before.
RUN_FRAMES = 16


def _pose_of(
    gray: NDArray[np.uint8], board: Board, camera: CameraModel, prev: FloatArray | None
) -> tuple[tuple[Any, ...], FloatArray | None]:
    """The board's pose in one frame, and its corners; searched first near ``prev`` (the
    previous frame's corners), then in the whole image (in ``prev``'s order if given)."""
    det = detect_corners_near(gray, board, prev) if prev is not None else None
    if det is None:
        det = detect_corners(gray, board)
        if det is not None and prev is not None:
            ordered = in_order_of(det.corners_px, prev, board)
            if ordered is not None:
                det = Detection(ordered, det.method)
    if det is None:
        return (None, NO_BOARD), None
    try:
        pose = board_pose(det.corners_px, board, camera)
    except ValueError as exc:
        return (None, str(exc)), None
    G = np.eye(4)
    G[:3, :3] = pose.R_cam_board
    G[:3, 3] = pose.t_cam_board_mm
    return (G, pose.rms_px, pose.ambiguous), det.corners_px


def _poses_of_run(
    args: tuple[list[tuple[int, NDArray[np.uint8] | None, str]], Board, CameraModel],
) -> list[tuple[Any, ...]]:
    """:func:`_pose_of` for consecutive frames ``(k, image or None, why)``, each searched near
    the corners of the frame before."""
    run, board, camera = args
    prev: FloatArray | None = None
    out: list[tuple[Any, ...]] = []
    for _k, img, why in run:
        if img is None:
            out.append((None, why))
            prev = None
            continue
        res, prev = _pose_of(img, board, camera, prev)
        out.append(res)
    return out


def track_board(
    source: str | Path,
    board: Board,
    camera: CameraModel,
    workers: int = 1,
    progress: Any = None,
) -> TrackResult:
    """The board's pose in every frame of ``source`` (see the module docstring).

    Parameters
    ----------
    source:
        A folder of numbered images or a video file.
    board:
        The chessboard (inner corners, square size in mm).
    camera:
        The calibration camera's intrinsics.
    workers:
        Processes for detection (1: in this process).
    progress:
        Optional callable ``progress(frames_done)``.

    Raises
    ------
    InputFileError
        No frame can be read; a frame's size is not the intrinsics' image size; or the board
        is found in none of the first :data:`GIVE_UP_FRAMES` frames with an image (a wrong
        board size, most likely), which stops the work there.
    """
    files, first_number = frame_files(source) if Path(source).exists() else ({}, 0)
    frames = _sized(iter_frames(source), source, camera, files)
    poses: list[FloatArray] = []
    rms: list[float] = []
    problems: list[tuple[int, str]] = []
    ambiguous: list[int] = []

    def record(k: int, res: tuple[Any, ...]) -> None:
        if res[0] is None:
            poses.append(np.full((4, 4), np.nan))
            rms.append(np.nan)
            problems.append((k, str(res[1])))
            if len(problems) == len(poses):  # no pose yet: is the board the wrong one?
                misses = sum(why == NO_BOARD for _, why in problems)
                if misses >= GIVE_UP_FRAMES:
                    raise InputFileError(
                        source,
                        f"the {board} board was found in none of the first {misses} frames; "
                        "stopped there: check --board (it counts inner corners)",
                    )
        else:
            poses.append(res[0])
            rms.append(float(res[1]))
            if res[2]:
                ambiguous.append(k)

    if workers <= 1:
        prev: FloatArray | None = None
        for k, img, why in frames:
            if img is None:
                res: tuple[Any, ...] = (None, why)
                prev = None
            else:
                res, prev = _pose_of(img, board, camera, prev)
            record(k, res)
            if progress is not None:
                progress(k + 1)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from ldvtool.calibration.dataset import _worker_init

        # spawn: forking a process whose OpenCV threads already ran can deadlock the children
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers, initializer=_worker_init, mp_context=ctx
        ) as pool:
            batch: list[tuple[int, Any, str]] = []

            def flush() -> None:
                runs = [batch[i : i + RUN_FRAMES] for i in range(0, len(batch), RUN_FRAMES)]
                futs = [(run, pool.submit(_poses_of_run, (run, board, camera))) for run in runs]
                for run, fut in futs:
                    for (k, _, _), res in zip(run, fut.result(), strict=True):
                        record(k, res)
                        if progress is not None:
                            progress(k + 1)
                batch.clear()

            for item in frames:
                batch.append(item)
                if len(batch) >= 2 * RUN_FRAMES * workers:
                    flush()
            flush()
    if not poses:
        raise InputFileError(source, "no frames")
    return TrackResult(np.array(poses), np.array(rms), problems, ambiguous, files, first_number)


#: Faster than this, mm/s at the board's centre, no hand moves a board: a pose jump.
MAX_BOARD_SPEED_MM_S = 3000.0
#: Faster than this, rad/s (about 1150 deg/s), no hand turns a board: a pose jump.
MAX_BOARD_RATE_RAD_S = 20.0


@dataclass(frozen=True)
class PoseJump:
    """Two consecutive frames with a pose between which the board moved implausibly fast.

    :func:`pose_jumps` finds them (faster than :data:`MAX_BOARD_SPEED_MM_S` at the board's
    centre or :data:`MAX_BOARD_RATE_RAD_S`); ``track`` warns of them, since the twists across
    a jump are not the motion.

    Attributes
    ----------
    before, after:
        The two frames' indices (frames between them, if any, have no pose).
    speed_mm_s:
        Mean speed of the board's centre between them, mm/s.
    rate_rad_s:
        Mean rotation rate between them (the relative rotation's angle over the time), rad/s.
    """

    before: int
    after: int
    speed_mm_s: float
    rate_rad_s: float


def pose_jumps(
    t_s: Any,
    poses: Any,
    centre_board_mm: Any,
    max_speed_mm_s: float = MAX_BOARD_SPEED_MM_S,
    max_rate_rad_s: float = MAX_BOARD_RATE_RAD_S,
) -> list[PoseJump]:
    """The pairs of consecutive frames with a pose (``t_s`` (K,) s, ``poses`` (K, 4, 4)
    board-to-camera, mm, NaN without a pose) between which the board's centre
    (``centre_board_mm`` (3,), in the board's frame) moved faster than ``max_speed_mm_s`` or
    the board turned faster than ``max_rate_rad_s``.

    A hand moves a board at a few hundred mm/s and turns it at a few rad/s; consecutive frames
    of one motion at any usable frame rate stay far below the bounds, while unrelated images,
    frames out of order or a flipped planar pose exceed them many times over.
    """
    t = np.asarray(t_s, dtype=np.float64)
    G = np.asarray(poses, dtype=np.float64)
    have = np.flatnonzero(np.all(np.isfinite(G.reshape(len(G), -1)), axis=1))
    if len(have) < 2:
        return []
    a, b = have[:-1], have[1:]
    dt = t[b] - t[a]
    c = np.append(np.asarray(centre_board_mm, dtype=np.float64), 1.0)
    centres = G[have] @ c
    speed = np.linalg.norm(centres[1:, :3] - centres[:-1, :3], axis=1) / dt
    R = G[have, :3, :3]
    rel = np.einsum("kij,kjl->kil", R[1:], np.transpose(R[:-1], (0, 2, 1)))
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rate = np.arccos(cos) / dt
    bad = np.flatnonzero((speed > max_speed_mm_s) | (rate > max_rate_rad_s))
    return [PoseJump(int(a[k]), int(b[k]), float(speed[k]), float(rate[k])) for k in bad]


@dataclass(frozen=True)
class ReferenceTrack:
    """The reference motion of a frame sequence: the board's poses and their twist.

    Attributes
    ----------
    track:
        The board's pose in every frame, with the frames that have none.
    t_s:
        (K,) frame times, s.
    twist:
        (K, 6) spatial twist at the origin given, (rad/s, mm/s); NaN where ``ok`` is false.
    ok:
        (K,) frames that have a twist.
    jumps:
        Consecutive frames between which the pose jumps implausibly (:func:`pose_jumps`).
    """

    track: TrackResult
    t_s: FloatArray
    twist: FloatArray
    ok: NDArray[np.bool_]
    jumps: list[PoseJump] = field(default_factory=list)

    @property
    def n_found(self) -> int:
        """Frames with a board pose."""
        return len(self.t_s) - len(self.track.problems)


def track_reference(
    source: str | Path,
    board: Board,
    camera: CameraModel,
    *,
    origin_mm: Any,
    fps: float,
    window_s: float,
    polyorder: int,
    max_gap_frames: int,
    t0_s: float = 0.0,
    workers: int = 1,
    progress: Any = None,
) -> ReferenceTrack:
    """Track the board in every frame of ``source`` (:func:`track_board`) and differentiate
    its pose into the twist at ``origin_mm`` (3,) mm by a local polynomial fit of degree
    ``polyorder`` over ``window_s`` seconds (:func:`ldvtool.core.reference.twist_from_poses`),
    bridging gaps of up to ``max_gap_frames`` lost frames; frame k is at ``t0_s + k / fps``.

    Raises
    ------
    InputFileError
        As :func:`track_board`; the board is found in no frame; or no frame has enough
        neighbours with the board for a twist.
    """
    from ldvtool.core.reference import twist_from_poses

    res = track_board(source, board, camera, workers=workers, progress=progress)
    n = len(res.poses)
    found = n - len(res.problems)
    if found == 0:
        first = res.problems[0][1] if res.problems else "no frames"
        raise InputFileError(
            source, f"the {board} board was found in none of the {n} frames ({first})"
        )
    t = t0_s + np.arange(n) / fps
    twist, ok = twist_from_poses(
        t, res.poses, origin_mm, window_s, polyorder, max_gap_s=(max_gap_frames + 1) / fps
    )
    if not ok.any():
        raise InputFileError(
            source,
            f"too few consecutive frames with the board for a twist (found in {found} of {n} "
            f"frames; a --window of {window_s:g} s needs {polyorder + 2} or more around a "
            f"frame, with gaps of at most {max_gap_frames} frames: check --board and --window)",
        )
    centre = ((board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2, 0)
    return ReferenceTrack(res, t, twist, ok, pose_jumps(t, res.poses, centre))
