"""The calibration dataset on disk, and the per-image work (run in a process pool).

Layout::

    DATASET/
      camera.yaml      optional: intrinsics (ldvtool, OpenCV FileStorage YAML/XML, ROS camera_info)
      intrinsics/      optional: chessboard-only images to calibrate the camera
      beam_<id>/       one folder per beam (<id> an integer): the board with that beam's spot

Other files and folders (``truth/`` of a simulated dataset, notes) are ignored. Inside the
image folders every file that is not hidden is an image to use; one that is not an image, or
cannot be decoded, is a problem of that image, which is then skipped.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import (
    Board,
    BoardPose,
    Detection,
    board_pose,
    detect_corners,
    probe_board_size,
    reduced_for_detection,
    square_px,
)
from ldvtool.calibration.camera import CameraModel, pixel_rays
from ldvtool.calibration.geometry import intersect_rays_with_board
from ldvtool.errors import InputFileError

R = TypeVar("R")

IMAGE_EXTENSIONS = (
    ".png",
    ".jpg",
    ".jpeg",
    ".tif",
    ".tiff",
    ".bmp",
    ".pgm",
    ".ppm",
    ".pnm",
    ".webp",
)
_BEAM_DIR = re.compile(r"beam_(-?\d+)$")


@dataclass
class Layout:
    """What a dataset folder holds.

    Attributes
    ----------
    root:
        The dataset folder.
    camera_file:
        ``camera.yaml`` (or ``camera.yml``/``camera.xml``) if present.
    intrinsics_images:
        Files of ``intrinsics/`` (sorted), empty when the folder is absent.
    beams:
        ``{beam id: [files]}`` (sorted by id, files sorted by name).
    """

    root: Path
    camera_file: Path | None
    intrinsics_images: list[Path]
    beams: dict[int, list[Path]]


def folder_files(folder: Path) -> list[Path]:
    """The files of ``folder`` that are not hidden, sorted by name."""
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def scan_dataset(root: str | Path) -> Layout:
    """Read the folder structure; :class:`InputFileError` when it is not a usable dataset."""
    r = Path(root)
    if not r.exists():
        raise InputFileError(r, "no such folder")
    if not r.is_dir():
        raise InputFileError(
            r, "is a file; expected a dataset folder (camera.yaml, intrinsics/, beam_<id>/)"
        )
    camera_file = None
    for name in ("camera.yaml", "camera.yml", "camera.xml"):
        if (r / name).is_file():
            camera_file = r / name
            break
    intr = r / "intrinsics"
    intrinsics = folder_files(intr) if intr.is_dir() else []
    beams: dict[int, list[Path]] = {}
    bad_names = []
    for d in sorted(r.iterdir()):
        if not d.is_dir() or not d.name.startswith("beam"):
            continue
        m = _BEAM_DIR.match(d.name)
        if not m:
            bad_names.append(d.name)
            continue
        files = folder_files(d)
        if not files:
            raise InputFileError(
                d, "empty beam folder: no images of the board with this beam's spot"
            )
        beams[int(m.group(1))] = files
    if bad_names:
        raise InputFileError(
            r / bad_names[0],
            "beam folders must be named beam_<id> with an integer id (e.g. beam_3)",
        )
    if not beams:
        raise InputFileError(
            r,
            "no beam_<id> folders: a dataset holds one folder of images per beam "
            "(beam_1/, beam_2/, ...), and camera.yaml or intrinsics/",
        )
    return Layout(r, camera_file, intrinsics, dict(sorted(beams.items())))


def read_image(path: str | Path) -> tuple[NDArray[Any], NDArray[np.uint8], float]:
    """Read an image as grey: (the image at its bit depth, an 8-bit copy, the saturation level).

    Raises
    ------
    InputFileError
        Not an image file, unreadable, or corrupt.
    """
    import cv2

    p = Path(path)
    if p.suffix.lower() not in IMAGE_EXTENSIONS:
        raise InputFileError(p, f"not an image file ({p.suffix or 'no extension'}); skipped")
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as exc:
        raise InputFileError(p, f"cannot read: {exc.strerror or exc}") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputFileError(p, "cannot decode the image (corrupt, truncated or not an image)")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype == np.uint8:
        return img, img, 255.0  # type: ignore[return-value]
    if img.dtype == np.uint16:
        top = float(img.max()) if img.size else 1.0
        sat = 65535.0 if top > 4095 else (4095.0 if top > 1023 else 1023.0)
        g8 = np.clip(img.astype(np.float64) * (255.0 / sat), 0, 255).astype(np.uint8)
        return img, g8, sat
    f = img.astype(np.float64)
    top = float(f.max()) if f.size else 1.0
    g8 = np.clip(f * (255.0 / max(top, 1e-12)), 0, 255).astype(np.uint8)
    return f, g8, top


@dataclass
class ImageResult:
    """What one image gave.

    Attributes
    ----------
    path:
        The image file.
    beam:
        The beam id (None for an intrinsics image).
    problem:
        Why the image is skipped (None when usable).
    image_size:
        (width, height), px.
    method:
        Corner detector that found the board.
    corners_px:
        (cols * rows, 2) corners, px.
    pose:
        Board pose (beam images).
    spot:
        The spot (beam images), as :meth:`Spot.to_dict`.
    spot_px:
        (2,) spot centre, px.
    point_mm:
        (3,) the spot's 3-D point (Eq. 15), mm, camera frame.
    point_covariance_mm2:
        (3, 3) its covariance, mm^2, from the spot centre's and the board pose's
        (:func:`spot_point_covariance`); None when either is unknown.
    notes:
        Warnings that do not make the image unusable (ambiguous pose, corners left out).
    """

    path: str
    beam: int | None = None
    problem: str | None = None
    image_size: tuple[int, int] | None = None
    method: str = ""
    corners_px: FloatArray | None = None
    pose: BoardPose | None = None
    spot: dict[str, Any] | None = None
    spot_px: FloatArray | None = None
    point_mm: FloatArray | None = None
    point_covariance_mm2: FloatArray | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.problem is None

    @property
    def name(self) -> str:
        p = Path(self.path)
        return f"{p.parent.name}/{p.name}"


def _found_size(g8: NDArray[np.uint8], board: Board) -> tuple[int, int] | None:
    """The inner-corner count of the chessboard the image shows, when it is not ``board``'s and
    is known for sure, else None. The probe's answer is kept only when a board of that size is
    found and one a corner wider or taller is not: the detector also finds any smaller part of
    a board, so a probe that stopped early (a 4x3 part of a 9x6 board) is not reported."""
    other = probe_board_size(g8, board)
    if other is None:
        return None
    import cv2

    cols, rows = other
    small, _ = reduced_for_detection(g8)

    def found(c: int, r: int) -> bool:
        ok, _ = cv2.findChessboardCornersSB(small, (c, r), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        return bool(ok)

    if found(cols + 1, rows) or found(cols, rows + 1):
        return None
    return other


def _not_found_text(board: Board) -> str:
    return f"chessboard with {board} inner corners not found"


def _not_found(g8: NDArray[np.uint8], board: Board) -> str:
    other = _found_size(g8, board)
    msg = _not_found_text(board)
    if other is not None:
        msg += f" (the image shows a {other[0]}x{other[1]} board: check --board)"
    return msg


def _read_board(
    res: ImageResult, board: Board, camera: CameraModel | None = None
) -> tuple[NDArray[Any], float, Detection] | None:
    """Read the image ``res.path`` and find the board's corners in it, filling in ``res``'s
    image size, detector and corners. Returns the image at its bit depth, its saturation level
    and the detection; None, with ``res.problem`` said, when the image cannot be read, is not
    of ``camera``'s size or does not show the board."""
    try:
        img, g8, sat = read_image(res.path)
    except InputFileError as exc:
        res.problem = exc.detail
        return None
    res.image_size = (int(g8.shape[1]), int(g8.shape[0]))
    if camera is not None and res.image_size != tuple(camera.image_size):
        w, h = camera.image_size
        res.problem = (
            f"image is {res.image_size[0]}x{res.image_size[1]} px but the camera's intrinsics "
            f"are for {w}x{h}"
        )
        return None
    det = detect_corners(g8, board)
    if det is None:
        res.problem = _not_found(g8, board)
        return None
    res.method = det.method
    res.corners_px = det.corners_px
    return img, sat, det


def analyse_intrinsics_image(path: str, board: Board) -> ImageResult:
    """Detect the board's corners in a chessboard-only image."""
    res = ImageResult(path)
    _read_board(res, board)
    return res


def analyse_beam_image(path: str, beam: int, board: Board, camera: CameraModel) -> ImageResult:
    """Board corners and pose, spot centre and the spot's 3-D point for one beam image."""
    from ldvtool.calibration.spot import SpotError, find_spot

    res = ImageResult(path, beam)
    found = _read_board(res, board, camera)
    if found is None:
        return res
    img, sat, det = found
    try:
        pose = board_pose(det.corners_px, board, camera)
    except ValueError as exc:
        res.problem = str(exc)
        return res
    res.pose = pose
    if pose.ambiguous:
        res.notes.append(
            f"board pose ambiguous (the other planar solution fits with "
            f"{pose.alternative_rms_px:.3f} px "
            f"vs {pose.rms_px:.3f} px): tilt the board more"
        )
    try:
        spot = find_spot(img, board, pose, camera, saturation=sat)
    except SpotError as exc:
        res.problem = str(exc)
        return res
    # corners the spot's light moved are expected to be left out; others are worth a note
    far = np.linalg.norm(det.corners_px - spot.pixel, axis=1) > 1.5 * square_px(
        det.corners_px, board
    )
    left_out = int((~pose.corners_used & far).sum())
    if left_out:
        res.notes.append(f"{left_out} corner(s) away from the spot left out of the pose")
    res.spot = spot.to_dict()
    res.spot_px = spot.pixel
    ray = pixel_rays(spot.pixel.reshape(1, 2), camera)[0]
    point = intersect_rays_with_board(ray, pose.R_cam_board, pose.t_cam_board_mm)
    if not np.all(np.isfinite(point)):
        res.problem = "the spot's ray does not meet the board plane in front of the camera"
        return res
    res.point_mm = point
    res.point_covariance_mm2 = spot_point_covariance(spot.pixel, spot.covariance_px2, pose, camera)
    return res


def spot_point_covariance(
    pixel: FloatArray,
    pixel_covariance_px2: FloatArray | None,
    pose: BoardPose,
    camera: CameraModel,
) -> FloatArray | None:
    """(3, 3) covariance (mm^2, camera frame) of the point where the ray of ``pixel`` (2,) meets
    the board: the spot centre's (2, 2) covariance (px^2) and the pose's (6, 6) one
    (:attr:`BoardPose.covariance`), independent, propagated to first order (numerical
    Jacobian). None when either covariance is unknown."""
    import cv2

    if pixel_covariance_px2 is None or pose.covariance is None:
        return None
    x0 = np.concatenate([np.asarray(pixel, dtype=np.float64), pose.rvec, pose.t_cam_board_mm])

    def point(x: FloatArray) -> FloatArray:
        R, _ = cv2.Rodrigues(x[2:5])
        ray = pixel_rays(x[:2].reshape(1, 2), camera)[0]
        return intersect_rays_with_board(ray, np.asarray(R), x[5:8])

    steps = np.array([1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-3, 1e-3, 1e-3])
    J = np.zeros((3, 8))
    for k, h in enumerate(steps):
        dx = np.zeros(8)
        dx[k] = h
        J[:, k] = (point(x0 + dx) - point(x0 - dx)) / (2 * h)
    C = np.zeros((8, 8))
    C[:2, :2] = pixel_covariance_px2
    C[2:, 2:] = pose.covariance
    out = J @ C @ J.T
    if not np.all(np.isfinite(out)):
        return None
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Child processes started inside use one BLAS thread each (the pool is the parallelism;
    nested BLAS threads on a small machine make each small fit tens of times slower)."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def _pool_worker_init() -> None:
    """A worker of :func:`run_jobs`: one OpenCV thread, and Ctrl-C left to the parent, which
    ends the pool (a worker interrupted on its own would print its traceback)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init()


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """SIGINT blocked while the workers start: a started process inherits the signal mask, so
    Python in it never turns a Ctrl-C into a traceback, even before its initializer has run;
    and a Ctrl-C that comes meanwhile is held, not lost: it reaches this process (as
    ``KeyboardInterrupt``) as soon as the workers have been started."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _call(job: tuple[int, tuple[Callable[..., R], tuple[Any, ...]]]) -> tuple[int, R]:
    k, (fn, args) = job
    return k, fn(*args)


_SHOWN = re.compile(r"the image shows a (\d+x\d+) board")

#: Images whose board is not found, with none found yet, after which the work stops: a wrong
#: ``--board`` is reported after a few images instead of after all of them.
GIVE_UP_AFTER = 8


class BoardMisses:
    """Watches the images as they are done, and stops the work (:class:`InputFileError` naming
    ``root``) once :data:`GIVE_UP_AFTER` images from at least ``min_folders`` folders have
    been looked at without the board being found in any; the first image where it is found
    ends the watch. Images that cannot be read count neither way."""

    def __init__(
        self, root: Path, board: Board, min_folders: int = 1, after: int | None = None
    ) -> None:
        self.root = root
        self.board = board
        self.min_folders = min_folders
        self.after = after if after is not None else GIVE_UP_AFTER
        self.misses: list[ImageResult] = []
        self.found = False

    def __call__(self, res: ImageResult) -> None:
        if self.found:
            return
        if res.corners_px is not None:
            self.found = True
            return
        if not (res.problem or "").startswith(_not_found_text(self.board)):
            return
        self.misses.append(res)
        folders = {Path(r.path).parent.name for r in self.misses}
        if len(self.misses) < self.after or len(folders) < self.min_folders:
            return

        sizes = [m.group(1) for r in self.misses if (m := _SHOWN.search(r.problem or ""))]
        hint = ""
        if sizes:
            common = max(set(sizes), key=sizes.count)
            hint = f"; {sizes.count(common)} of them show a {common} board"
        raise InputFileError(
            self.root,
            f"the {self.board} board was not found in any of the first {len(self.misses)} "
            f"images looked at ({', '.join(sorted(folders))}){hint}; stopped there: check "
            "--board (it counts inner corners)",
        )


def run_jobs(
    jobs: Sequence[tuple[Callable[..., R], tuple[Any, ...]]],
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    watch: Callable[[R], None] | None = None,
) -> list[R]:
    """Run jobs (per image: detection, rendering), in a process pool when there are several
    workers; keeps the order.

    Parameters
    ----------
    jobs:
        ``(function, arguments)`` pairs; the function must be importable (a module-level one).
    workers:
        Processes (default: the number of CPUs); 1 runs everything in this process.
    progress:
        Called with (done, total) after each job.
    watch:
        Called with each result as it is done; an exception it raises stops the work and
        propagates (see :class:`BoardMisses`).

    Any exception here (one of a job, of ``watch``, Ctrl-C, SIGTERM) ends the pool at once:
    its workers are terminated, queued jobs are dropped, and no worker is left writing when
    the exception reaches the caller (which may then remove what they wrote).
    """
    n = len(jobs)
    if n == 0:
        return []
    nw = min(workers or os.cpu_count() or 1, n)
    out: list[Any] = [None] * n
    if nw <= 1:
        for k, (fn, args) in enumerate(jobs):
            out[k] = res = fn(*args)
            if watch:
                watch(res)
            if progress:
                progress(k + 1, n)
        return out
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    # spawn: forking a process that already runs OpenCV's threads can deadlock the children
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=nw, initializer=_pool_worker_init, mp_context=ctx)
    try:
        with single_threaded_children(), _sigint_held():
            for _ in range(nw):  # a worker starts with each submit until there are nw
                pool.submit(int)
        # a few jobs ahead of the workers, not all of them: little to drop when work stops
        queue = iter(enumerate(jobs))
        running: dict[Future[tuple[int, R]], int] = {}
        done = 0
        while True:
            for job in queue:
                running[pool.submit(_call, job)] = job[0]
                if len(running) >= 2 * nw:
                    break
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                del running[fut]
                k, res = fut.result()
                out[k] = res
                done += 1
                if watch:
                    watch(res)
                if progress:
                    progress(done, n)
    except BaseException:
        _end_pool(pool)
        raise
    pool.shutdown()
    return out


def _end_pool(pool: Any) -> None:
    """Stop a process pool now: queued jobs dropped, workers terminated and joined, so that none
    is still writing when the caller removes what they wrote."""
    processes = list(pool._processes.values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        proc.terminate()
    for proc in processes:
        proc.join(5)


def default_workers() -> int:
    """Processes to use for detection: the CPUs available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def depth_label(z_mm: float) -> str:
    return "?" if not math.isfinite(z_mm) else f"{z_mm:.0f}"
