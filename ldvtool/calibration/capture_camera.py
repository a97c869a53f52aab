"""Where ``ldvtool capture`` takes its frames from: ``--camera SPEC``.

- an OpenCV device index or path or a stream URL (``0``, ``/dev/video2``, ``rtsp://...``):
  a *live* camera. A thread reads its frames and keeps only the newest one: a frame that
  arrives while the one before is still being judged replaces it (counted as skipped), so
  that the capture always judges what the camera sees now and never queues frames without
  bound. Frame size, exposure and gain are asked of the backend where it allows, and what it
  reports back is what the capture logs (one warning per setting it did not take);
- a video file or a folder of numbered images (as ``ldvtool track`` reads them): every frame
  is judged, in order, none skipped (the capture then runs unattended);
- ``simulate``: the board rendered by :mod:`ldvtool.calibration.render`, with the spot of the
  beam the galvo points at, moved by a scripted user (:class:`ScriptedUser`), for trying the
  workflow without a camera and for the tests.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import Board
from ldvtool.calibration.camera import CameraModel
from ldvtool.core.model import Beam, Rig
from ldvtool.errors import OptionError, SourceError

GrayImage = NDArray[np.uint8]

#: A live camera that gives no frame for this long is an error, s.
FRAME_TIMEOUT_S = 5.0
#: After the galvo moves, frames of a live camera taken within this time are not judged, s
#: (the mirrors settle in milliseconds; the frame may have been exposed before they moved).
SETTLE_S = 0.1


@dataclass(frozen=True)
class Frame:
    """One frame: its index in the camera's stream, its time (s since the camera opened) and
    the 8-bit grey image (H, W)."""

    index: int
    t_s: float
    image: GrayImage


class CameraSource:
    """A source of frames: :meth:`open`, :meth:`read` until None, :meth:`close`.

    Attributes
    ----------
    spec:
        The ``--camera`` value.
    live:
        Frames arrive by themselves (newer ones replace those not yet taken); False when every
        frame is judged in turn (a video file, a folder, the simulation).
    backend:
        What reads the frames (``V4L2``, ``FFMPEG``, ``folder``, ``simulated``).
    settings:
        Camera settings as the backend reports them (``width``, ``height``, ``exposure``, ...).
    skipped:
        Frames dropped because a newer one arrived before they were taken.
    warnings:
        Settings the backend did not take, one line each.
    """

    live = False
    backend = ""

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self.settings: dict[str, Any] = {}
        self.skipped = 0
        self.warnings: list[str] = []

    def open(self) -> None:
        """Open the device or file (:class:`~ldvtool.errors.SourceError` naming the backend)."""

    def read(self) -> Frame | None:
        """The next frame, or None at the end of the stream."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the device."""

    def settle(self) -> None:
        """The scene changed (the galvo moved to another beam): frames taken before now are
        not to be judged."""


class FrameFiles(CameraSource):
    """Every frame of a video file or of a folder of numbered images, in order."""

    def __init__(self, spec: str) -> None:
        super().__init__(spec)
        self.backend = "folder" if Path(spec).is_dir() else "video file (OpenCV)"
        self._frames: Iterator[tuple[int, GrayImage | None, str]] | None = None
        self.unreadable: list[tuple[int, str]] = []

    def open(self) -> None:
        from ldvtool.calibration.track import iter_frames

        self._frames = iter_frames(self.spec)

    def read(self) -> Frame | None:
        assert self._frames is not None, "open the source first"
        for k, img, problem in self._frames:
            if img is None:
                self.unreadable.append((k, problem))
                continue
            if not self.settings:
                self.settings = {"width": int(img.shape[1]), "height": int(img.shape[0])}
            return Frame(k, float(k), img)
        return None


def _camera_target(spec: str) -> int | str:
    """A device index as an int, anything else (device path, URL) as it is."""
    return int(spec) if spec.strip().isdigit() else spec


class OpenCVCamera(CameraSource):
    """A live camera or stream through ``cv2.VideoCapture`` (see the module docstring).

    Parameters
    ----------
    spec:
        Device index, device path or URL.
    size:
        (width, height) to ask for, px, or None for the camera's own.
    exposure, gain:
        Values for ``CAP_PROP_EXPOSURE`` and ``CAP_PROP_GAIN`` (the backend's units), or None.
    opener:
        Opens the device: ``(capture, what the backends said)`` for a target (default:
        :func:`ldvtool.calibration.track.open_video`; the tests give a stand-in).
    """

    live = True

    def __init__(
        self,
        spec: str,
        *,
        size: tuple[int, int] | None = None,
        exposure: float | None = None,
        gain: float | None = None,
        opener: Callable[[int | str], tuple[Any, str]] | None = None,
    ) -> None:
        super().__init__(spec)
        self.opener = opener
        self.size = size
        self.exposure = exposure
        self.gain = gain
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Condition()
        self._latest: Frame | None = None
        self._ended = False
        self._stop = False
        self._start = time.monotonic()
        self._not_before = -math.inf

    def open(self) -> None:
        import cv2

        names = [
            cv2.videoio_registry.getBackendName(b) for b in cv2.videoio_registry.getCameraBackends()
        ]
        from ldvtool.calibration.track import open_video

        target = _camera_target(self.spec)
        cap, said = (self.opener or open_video)(target)
        # OpenCV's own log lines: "[ WARN:0@0.02] global cap_v4l.cpp:915 open VIDEOIO(...): ..."
        said = re.sub(r"\[\s*WARN:[^\]]*\]\s*(global\s+\S+\s+)?", "", said)
        if not cap.isOpened():
            cap.release()
            tried = (
                ", ".join(names)
                if not isinstance(target, str) or "://" not in target
                else ("FFMPEG, GSTREAMER")
            )
            raise SourceError(
                f"--camera {self.spec}: cannot open the camera (OpenCV's backends tried: "
                f"{tried or 'none available'})" + (f": {said}" if said else "")
            )
        self._cap = cap
        self.backend = cap.getBackendName()
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        asked: dict[str, tuple[int, float]] = {}
        if self.size is not None:
            asked["width"] = (cv2.CAP_PROP_FRAME_WIDTH, float(self.size[0]))
            asked["height"] = (cv2.CAP_PROP_FRAME_HEIGHT, float(self.size[1]))
        if self.exposure is not None:
            asked["exposure"] = (cv2.CAP_PROP_EXPOSURE, float(self.exposure))
        if self.gain is not None:
            asked["gain"] = (cv2.CAP_PROP_GAIN, float(self.gain))
        for prop, value in asked.values():
            cap.set(prop, value)
        props = {
            "width": cv2.CAP_PROP_FRAME_WIDTH,
            "height": cv2.CAP_PROP_FRAME_HEIGHT,
            "fps": cv2.CAP_PROP_FPS,
            "exposure": cv2.CAP_PROP_EXPOSURE,
            "gain": cv2.CAP_PROP_GAIN,
        }
        self.settings = {k: float(cap.get(p)) for k, p in props.items()}
        for name, (_, value) in asked.items():
            got = self.settings.get(name, math.nan)
            if not (math.isfinite(got) and abs(got - value) <= 1e-6 * max(1.0, abs(value))):
                self.warnings.append(
                    f"--camera {self.spec}: the {self.backend} backend did not take {name} "
                    f"{value:g} (it reports {got:g})"
                )
        self._start = time.monotonic()
        self._thread = threading.Thread(target=self._grab, name="ldvtool-camera", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        import cv2

        k = 0
        while not self._stop:
            ok, img = self._cap.read()
            if not ok:
                break
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
            frame = Frame(k, time.monotonic() - self._start, np.asarray(gray, dtype=np.uint8))
            k += 1
            with self._lock:
                if self._latest is not None:
                    self.skipped += 1  # never judged: a newer frame came first
                self._latest = frame
                self._lock.notify()
        with self._lock:
            self._ended = True
            self._lock.notify()

    def settle(self) -> None:
        self._not_before = time.monotonic() - self._start + SETTLE_S

    def read(self) -> Frame | None:
        while True:
            with self._lock:
                waited = self._lock.wait_for(
                    lambda: self._latest is not None or self._ended, FRAME_TIMEOUT_S
                )
                if not waited:
                    raise SourceError(
                        f"--camera {self.spec}: no frame for {FRAME_TIMEOUT_S:g} s ({self.backend})"
                    )
                frame, self._latest = self._latest, None
            if frame is None or frame.t_s >= self._not_before:
                return frame
            self.skipped += 1  # taken before the galvo moved

    def close(self) -> None:
        self._stop = True
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# --- the simulated camera --------------------------------------------------------------------

#: What the scripted user may do with the board in a frame.
MOVES = (
    "good",
    "blurred",
    "no board",
    "two spots",
    "spot on an edge",
    "face-on",
    "same depth",
    "same view",
)


@dataclass(frozen=True)
class Move:
    """One frame of the scripted user: what it does (:data:`MOVES`) and, for a beam, at which
    depth along the beam (mm, z of the spot in the camera frame)."""

    kind: str = "good"
    depth_mm: float = math.nan


#: Where the scripted user holds the board for a beam (z, mm): spread first, then between.
DEPTHS_MM = (1300.0, 1500.0, 1700.0, 1400.0, 1600.0, 1350.0, 1450.0, 1550.0, 1650.0, 1250.0, 1750.0)


class ScriptedUser:
    """A user who holds the board for the simulated camera.

    For the camera's intrinsics (no beam lit) the board is shown close, tilted, all over the
    image; for a beam, at ``depths_mm`` in turn (again and again), tilted by 15 to 30 degrees,
    with the spot near the middle of a square. ``script`` maps a beam id (or None for the
    intrinsics) to the moves to make before the plain ones (the tests' bad frames); ``every``
    inserts ``bad`` moves among the plain ones (a clumsy user), and ``limit`` ends the stream
    after that many frames of one stage.
    """

    def __init__(
        self,
        depths_mm: tuple[float, ...] = DEPTHS_MM,
        *,
        script: dict[int | None, list[Move]] | None = None,
        bad: tuple[str, ...] = ("blurred", "no board", "same depth"),
        every: int = 0,
        limit: int = 60,
        seed: int = 0,
    ) -> None:
        self.depths_mm = depths_mm
        self.script = {k: list(v) for k, v in (script or {}).items()}
        self.bad = bad
        self.every = every
        self.limit = limit
        self.rng = np.random.default_rng(seed)
        self.count: dict[int | None, int] = {}
        self.last_depth: dict[int | None, float] = {}
        self.plain: dict[int | None, int] = {}
        self.fumbles = 0

    def next_move(self, beam: int | None) -> Move | None:
        """The next move for the stage of ``beam`` (None: the intrinsics), or None when the
        user gives up on it."""
        k = self.count.get(beam, 0)
        if k >= self.limit:
            return None
        self.count[beam] = k + 1
        queued = self.script.get(beam)
        if queued:
            return queued.pop(0)
        if self.every and k % self.every == self.every - 1:
            kind = self.bad[self.fumbles % len(self.bad)]
            self.fumbles += 1
            return Move(kind, self.last_depth.get(beam, self.depths_mm[0]))
        plain = self.plain.get(beam, 0)
        self.plain[beam] = plain + 1
        depth = self.depths_mm[plain % len(self.depths_mm)]
        self.last_depth[beam] = depth
        return Move("good", depth)


def _tilted(rng: np.random.Generator, lo_deg: float, hi_deg: float) -> FloatArray:
    """A board orientation tilted by ``lo_deg`` to ``hi_deg`` from facing the camera, in a
    random direction, spun by up to 15 degrees."""
    import cv2

    tilt = math.radians(rng.uniform(lo_deg, hi_deg))
    phi = rng.uniform(0, 2 * math.pi)
    spin = math.radians(rng.uniform(-15, 15))
    R_tilt, _ = cv2.Rodrigues(np.array([math.cos(phi), math.sin(phi), 0.0]) * tilt)
    R_spin, _ = cv2.Rodrigues(np.array([0.0, 0.0, spin]))
    # the board's normal points away from the camera (board z forward)
    return np.asarray(R_tilt @ R_spin, dtype=np.float64)


class SimulatedCamera(CameraSource):
    """Frames rendered from a known camera, board and rig; the spot is that of the beam the
    galvo points at (``pointing()``), the board where the scripted user holds it.

    Parameters
    ----------
    camera:
        The true camera (also its frame size).
    board:
        The chessboard.
    rig:
        The true beams.
    pointing:
        Called for each frame: the id of the beam lit now, or None (no beam: the intrinsics).
    user:
        The scripted user.
    seed:
        Seed of the images' noise.
    """

    backend = "simulated"

    def __init__(
        self,
        camera: CameraModel,
        board: Board,
        rig: Rig,
        pointing: Callable[[], int | None],
        user: ScriptedUser | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__("simulate")
        self.camera = camera
        self.board = board
        self.rig = rig
        self.pointing = pointing
        self.user = user or ScriptedUser()
        self.seed = seed
        self.index = 0
        self.rng = np.random.default_rng(seed + 1)
        w, h = camera.image_size
        self.settings = {"width": w, "height": h, "model": "rendered (ldvtool simulate)"}
        self._last: tuple[FloatArray, FloatArray, tuple[Beam, ...]] | None = None
        #: What each frame showed: (frame index, beam or None, move kind).
        self.shown: list[tuple[int, int | None, str]] = []

    def read(self) -> Frame | None:
        import cv2

        from ldvtool.calibration.render import RenderSettings, View, render_view

        beam_id = self.pointing()
        move = self.user.next_move(beam_id)
        if move is None:
            return None
        beam = self.rig.beams[self.rig.index_of(beam_id)] if beam_id is not None else None
        R, t, beams = self._pose(beam, move)
        seed = self.seed * 100_003 + self.index
        img, _ = render_view(self.camera, self.board, View(R, t, beams, seed), RenderSettings())
        if move.kind == "blurred":
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), 3.0), dtype=np.uint8)
        frame = Frame(self.index, self.index / 10.0, img)
        self.shown.append((self.index, beam_id, move.kind))
        self.index += 1
        return frame

    def _pose(
        self, beam: Beam | None, move: Move
    ) -> tuple[FloatArray, FloatArray, tuple[Beam, ...]]:
        if move.kind == "no board":
            return np.eye(3), np.array([0.0, 0.0, -1000.0]), ()
        if move.kind == "same view" and self._last is not None:
            return self._last
        pose = self._new_pose(beam, move)
        self._last = pose
        return pose

    def _new_pose(
        self, beam: Beam | None, move: Move
    ) -> tuple[FloatArray, FloatArray, tuple[Beam, ...]]:
        from ldvtool.calibration.render import RenderSettings, _fits_in_image, intrinsic_poses

        rng, board = self.rng, self.board
        if beam is None:
            R, t = intrinsic_poses(self.camera, board, 1, rng)[0]
            if move.kind == "face-on":
                R = np.eye(3)
            return R, t, ()
        sq = board.square_mm
        hit = beam.point_at_z(move.depth_mm)
        for _attempt in range(400):
            lo, hi = (0.0, 1.5) if move.kind == "face-on" else (15.0, 30.0)
            R = _tilted(rng, lo, hi)
            iu = rng.integers(1, board.cols - 1)
            iv = rng.integers(1, board.rows - 1)
            u = (iu + 0.5 + rng.uniform(-0.15, 0.15)) * sq
            v = (iv + 0.5 + rng.uniform(-0.15, 0.15)) * sq
            if move.kind == "spot on an edge":
                u = float(iu) * sq + rng.uniform(-0.02, 0.02) * sq
            t = hit - R @ np.array([u, v, 0.0])
            beams: tuple[Beam, ...] = (beam,)
            if move.kind == "two spots":
                # a second beam beside the first (a reflection, or a second laser left on)
                side = R @ np.array([2.0 * sq if iu < board.cols / 2 else -2.0 * sq, 0.0, 0.0])
                beams = (beam, Beam(-1, beam.point_mm + side, beam.direction))
            if _fits_in_image(self.camera, board, R, t, 8.0, RenderSettings()):
                return R, t, beams
        raise OptionError(
            f"the simulated user cannot hold the board around beam {beam.id} at "
            f"{move.depth_mm:.0f} mm inside the camera's view"
        )


def open_camera(
    spec: str,
    *,
    size: tuple[int, int] | None = None,
    exposure: float | None = None,
    gain: float | None = None,
) -> CameraSource:
    """The source ``--camera SPEC`` names (not yet opened); ``simulate`` is built by the
    capture itself (it needs the rig and the pointing), so it is refused here.

    Raises
    ------
    OptionError
        A path that does not exist and is no device or URL.
    """
    text = spec.strip()
    if not text:
        raise OptionError("--camera is empty: give a device index (0), a URL, a video or a folder")
    if text.isdigit() or "://" in text or text.startswith("/dev/"):
        return OpenCVCamera(text, size=size, exposure=exposure, gain=gain)
    p = Path(text)
    if not p.exists():
        raise OptionError(
            f"--camera {spec}: no such file or folder (nor a device index such as 0, a device "
            "such as /dev/video2, or a URL such as rtsp://host/stream)"
        )
    pairs = (("--size", size), ("--exposure", exposure), ("--gain", gain))
    given = [n for n, v in pairs if v is not None]
    if given:
        raise OptionError(
            f"{', '.join(given)} cannot be set for --camera {spec} (a video file or a folder "
            "of images: its frames are what they are)"
        )
    return FrameFiles(text)
