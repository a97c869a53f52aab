"""Chessboard tracking in a frame sequence: the board's pose in every frame (reference motion).

The same detector and planar PnP as ``calibrate`` (:mod:`ldvtool.calibration.board`), in the
calibration camera's frame, so the poses are in the frame the beams are stored in. Frames come
from a folder of numbered images (sorted by the number in the name) or a video file.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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

FloatArray = NDArray[np.float64]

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


def _open_video(path: Path) -> tuple[Any, str]:
    """``cv2.VideoCapture`` of ``path``, and what the decoder wrote to the standard error
    while opening it (one line; the decoders print their complaints there themselves, which
    would break the one-line error).

    The capture is of the process's file descriptor 2 for the moment of opening only.
    """
    import os
    import tempfile

    import cv2

    try:
        sys_err = os.dup(2)
    except OSError:
        return cv2.VideoCapture(str(path)), ""
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 2)
            cap = cv2.VideoCapture(str(path))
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

    cap, _ = _open_video(p)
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

    cap, said = _open_video(p)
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
    """

    poses: FloatArray
    rms_px: FloatArray
    problems: list[tuple[int, str]] = field(default_factory=list)
    ambiguous: list[int] = field(default_factory=list)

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


def _sized(
    frames: Iterator[tuple[int, NDArray[np.uint8] | None, str]],
    source: str | Path,
    camera: CameraModel,
) -> Iterator[tuple[int, NDArray[np.uint8] | None, str]]:
    """``frames``, each image checked against the intrinsics' image size."""
    for k, img, why in frames:
        if img is not None and (img.shape[1], img.shape[0]) != tuple(camera.image_size):
            w, h = camera.image_size
            raise InputFileError(
                source,
                f"frame {k} is {img.shape[1]}x{img.shape[0]} px, the intrinsics are for "
                f"{w}x{h} px: give the intrinsics of the camera that took the frames",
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
    frames = _sized(iter_frames(source), source, camera)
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
    return TrackResult(np.array(poses), np.array(rms), problems, ambiguous)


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
    """

    track: TrackResult
    t_s: FloatArray
    twist: FloatArray
    ok: NDArray[np.bool_]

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
    return ReferenceTrack(res, t, twist, ok)
