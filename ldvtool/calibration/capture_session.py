"""One run of ``ldvtool capture``: the plan, the session that goes through the stages, its
summary, and :func:`capture_dataset`, which builds them from the command's options.

What is judged and how is in :mod:`ldvtool.calibration.capture`; the camera sources are in
:mod:`ldvtool.calibration.capture_camera`, the pointing of the beam in
:mod:`ldvtool.acquisition.galvo`.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.acquisition.galvo import BeamAim
from ldvtool.calibration.board import Board, board_pose, square_px
from ldvtool.calibration.camera import CameraModel
from ldvtool.calibration.capture import (
    DEFAULT_INTRINSICS_VIEWS,
    DEPTH_STEP_MM,
    EDGE_CLEARANCE_SIGMAS,
    LOG_FORMAT,
    LOG_NAME,
    MAX_EDGE_BLUR_PX,
    MAX_EDGE_BLUR_SQUARES,
    MIN_TILT_DEG,
    QUICK_DEPTH_FRACTION,
    STAGING_NAME,
    BeamStage,
    CaptureLog,
    IntrinsicsStage,
    Verdict,
    board_tilt_deg,
    edge_blur_px,
    mm_per_px,
    plain,
    problem_kind,
    quick_corners,
    read_log,
    spot_edge_clearance,
    view_params,
)
from ldvtool.calibration.capture_camera import CameraSource, Frame
from ldvtool.calibration.dataset import (
    analyse_beam_image,
    analyse_intrinsics_image,
    folder_files,
)
from ldvtool.core.model import Rig
from ldvtool.errors import InputFileError, OptionError

# --- the capture --------------------------------------------------------------------------------


@dataclass
class CapturePlan:
    """What to capture.

    Attributes
    ----------
    dataset:
        The dataset folder to fill.
    board:
        The chessboard.
    rig:
        The rig's nominal beams (the calibration file), mm, camera frame.
    beams:
        The beam ids to capture, in order.
    camera:
        The intrinsics, when known (else the intrinsics stage runs first).
    camera_from:
        Where they come from (for the log).
    intrinsics_views:
        Views the intrinsics stage keeps.
    resume:
        Continue the capture in ``dataset``.
    calibration:
        The calibration file's path (for the log).
    interactive:
        A user is at the keys (confirmations, key presses); else unattended.
    """

    dataset: Path
    board: Board
    rig: Rig
    beams: list[int]
    camera: CameraModel | None = None
    camera_from: str = ""
    intrinsics_views: int = DEFAULT_INTRINSICS_VIEWS
    resume: bool = False
    calibration: str = ""
    interactive: bool = False


class CaptureView:
    """What the capture tells the user and asks of them; the default says and asks nothing
    (unattended). The command's terminal view overrides these."""

    def warn(self, line: str) -> None:
        """Something the user should know (a camera setting the backend did not take)."""

    def stage_started(self, session: CaptureSession, text: str) -> None:
        """A stage starts (``text`` says what to do)."""

    def confirm_aim(self, session: CaptureSession, beam: int) -> bool:
        """Ask the user to aim the beam at the board; False to stop the capture."""
        return True

    def restoring(self, session: CaptureSession, done: int, total: int) -> None:
        """A resumed capture has judged ``done`` of the ``total`` images it kept (again, as
        calibrate will); called once with ``done == total`` at the end."""

    def poll(self) -> str | None:
        """A key pressed since the last call (``k`` keep, ``n`` next stage, ``q`` quit)."""
        return None

    def show(self, session: CaptureSession, verdict: Verdict, frame: Frame) -> None:
        """A frame was judged."""


@dataclass
class CaptureSummary:
    """How a capture ended.

    Attributes
    ----------
    ended:
        ``complete``, ``camera ended`` (the frames ran out), ``quit`` (the user stopped it),
        ``incomplete`` (a beam skipped with ``n``).
    """

    dataset: Path
    ended: str
    intrinsics: IntrinsicsStage | None
    beams: list[BeamStage]
    frames: int
    kept: int
    rejected: dict[str, int]
    skipped: int
    elapsed_s: float

    @property
    def complete(self) -> bool:
        return self.ended == "complete"

    def incomplete(self) -> list[str]:
        out = []
        if self.intrinsics is not None and not self.intrinsics.done:
            out.append(f"intrinsics ({self.intrinsics.status()})")
        out += [f"beam {b.id} ({b.status()})" for b in self.beams if not b.done]
        return out

    def to_dict(self) -> dict[str, Any]:
        return plain(
            {
                "dataset": str(self.dataset),
                "ended": self.ended,
                "frames_judged": self.frames,
                "frames_skipped": self.skipped,
                "kept": self.kept,
                "rejected": self.rejected,
                "elapsed_s": self.elapsed_s,
                "intrinsics": None
                if self.intrinsics is None
                else {
                    "views": len(self.intrinsics.files),
                    "target": self.intrinsics.target,
                    "rms_px": self.intrinsics.rms_px,
                    "done": self.intrinsics.done,
                },
                "beams": [
                    {
                        "id": b.id,
                        "images": len(b.files),
                        "span_mm": b.span_mm,
                        "direction_sigma_deg": b.sigma_deg,
                        "done": b.done,
                    }
                    for b in self.beams
                ],
            }
        )


_NUMBERED = re.compile(r"(\d+)")


class CaptureSession:
    """One run of ``ldvtool capture``: :meth:`run` goes through the stages."""

    def __init__(
        self,
        plan: CapturePlan,
        source: CameraSource,
        aim: BeamAim,
        view: CaptureView | None = None,
    ) -> None:
        self.plan = plan
        self.source = source
        self.aim = aim
        self.view = view or CaptureView()
        self.board = plan.board
        self.root = plan.dataset
        self.camera = plan.camera
        self.intrinsics: IntrinsicsStage | None = None
        self.beams: list[BeamStage] = []
        self.frames = 0
        self.kept = 0
        self.rejected: dict[str, int] = {}
        self.size: tuple[int, int] | None = None
        self.stage: IntrinsicsStage | BeamStage | None = None
        self.started = time.monotonic()
        self.log: CaptureLog | None = None
        self._check_beams()

    # -- setting up ------------------------------------------------------------------------

    def _check_beams(self) -> None:
        ids = self.plan.rig.ids
        for b in self.plan.beams:
            if b not in ids:
                raise OptionError(
                    f"--beam {b}: the rig ({self.plan.calibration or 'calibration'}) has no beam "
                    f"{b} (its beams: {', '.join(map(str, ids))})"
                )

    def _prepare(self) -> None:
        """Check the dataset folder, read what a resumed capture kept, start the log."""
        from ldvtool.calibration.camera import load_intrinsics
        from ldvtool.io.provenance import provenance_entry, utc_now

        root = self.root
        log_path = root / LOG_NAME
        doc: dict[str, Any] | None = None
        if root.exists() and not root.is_dir():
            raise InputFileError(root, "exists and is not a folder")
        if root.is_dir() and any(p.name != STAGING_NAME for p in root.iterdir()):
            if not self.plan.resume:
                raise InputFileError(
                    root,
                    "exists and is not empty: give --resume to continue the capture in it, "
                    "or capture into a new folder",
                )
            if not log_path.is_file():
                raise InputFileError(
                    root, f"has no {LOG_NAME}: not a capture that --resume can continue"
                )
            doc = read_log(log_path, self.board)
            cam_file = root / "camera.yaml"
            if cam_file.is_file() and not _same_intrinsics(self.camera, load_intrinsics(cam_file)):
                # calibrate reads camera.yaml: images judged with other intrinsics would not fit
                raise InputFileError(
                    cam_file,
                    f"holds other intrinsics than {self.plan.camera_from or 'the ones given'}, "
                    f"with which new images would be judged: resume with --intrinsics {cam_file}"
                    ", or capture into a new folder",
                )
        if not root.parent.is_dir():
            raise InputFileError(root, f"cannot write: folder {root.parent} does not exist")
        root.mkdir(exist_ok=True)
        if doc is None:
            doc = {
                "format": LOG_FORMAT,
                "version": 1,
                "board": {
                    "cols": self.board.cols,
                    "rows": self.board.rows,
                    "square_mm": self.board.square_mm,
                },
                "calibration": self.plan.calibration,
                "started_utc": utc_now(),
                "runs": [],
                "intrinsics": {},
                "beams": {},
                "rejected": [],
            }
        doc["runs"].append(
            {
                "started_utc": utc_now(),
                "provenance": provenance_entry(),
                "camera": {
                    "spec": self.source.spec,
                    "backend": self.source.backend,
                    "settings": dict(self.source.settings),
                },
                "galvo": self.aim.describe()["source"],
                "interactive": self.plan.interactive,
            }
        )
        self.log = CaptureLog(log_path, doc)
        self._restore()
        self.log.save()

    def _restore(self) -> None:
        """The stages' state from the dataset's images (a resumed capture), judged again as
        calibrate judges them; the intrinsics from ``camera.yaml`` or ``intrinsics/``."""
        from ldvtool.calibration.camera import load_intrinsics

        root, board = self.root, self.board
        cam_file = root / "camera.yaml"
        if self.camera is None and cam_file.is_file():
            self.camera = load_intrinsics(cam_file)
            self.plan.camera_from = str(cam_file)
        views = _images(root / "intrinsics") if self.camera is None else []
        beam_images = {bid: _images(root / f"beam_{bid}") for bid in self.plan.beams}
        total = len(views) + sum(len(v) for v in beam_images.values())
        done = 0
        if total:
            self.view.restoring(self, done, total)
        if self.camera is None:
            st = IntrinsicsStage(self.plan.intrinsics_views)
            for p in views:
                res = analyse_intrinsics_image(str(p), board)
                if res.corners_px is not None and res.image_size is not None:
                    st.image_size = self.size = res.image_size
                    params = view_params(res.corners_px, board, res.image_size)
                    st.add(f"intrinsics/{p.name}", res.corners_px, params, board)
                done += 1
                self.view.restoring(self, done, total)
            self.intrinsics = st
            if st.done:
                self.camera = st.camera
        elif not cam_file.exists():
            from ldvtool.calibration.camera import write_opencv_intrinsics

            write_opencv_intrinsics(cam_file, self.camera)
        if self.camera is not None:
            self.size = self.camera.image_size
        rig = self.plan.rig
        for bid in self.plan.beams:
            beam = rig.beams[rig.index_of(bid)]
            st_b = BeamStage(bid, beam.point_mm, beam.direction)
            if self.camera is not None:
                for p in beam_images[bid]:
                    res = analyse_beam_image(str(p), bid, board, self.camera)
                    if res.ok and res.point_mm is not None:
                        st_b.add(f"beam_{bid}/{p.name}", res.point_mm, res.point_covariance_mm2)
                    done += 1
                    self.view.restoring(self, done, total)
            self.beams.append(st_b)
        if done < total:  # the beams' images wait for the intrinsics
            self.view.restoring(self, total, total)

    # -- running -----------------------------------------------------------------------------

    def run(self) -> CaptureSummary:
        """Go through the stages; the galvo is released and the log saved however it ends
        (Ctrl-C and errors included); the images kept stay."""
        ended = "complete"
        staging = self.root / STAGING_NAME
        try:
            self._prepare()
            staging.mkdir(exist_ok=True)
            if self.intrinsics is not None and not self.intrinsics.done:
                ended = self._run_stage(self.intrinsics)
                if self.intrinsics.done:
                    self.camera = self.intrinsics.camera
            for st in self.beams:
                if ended != "complete":
                    break
                if st.done:
                    continue
                if self.camera is None:  # pragma: no cover - the intrinsics stage ended early
                    break
                ended = self._run_beam(st)
        finally:
            self.aim.release()
            shutil.rmtree(staging, ignore_errors=True)
            if self.log is not None:
                run = self.log.doc["runs"][-1]
                from ldvtool.io.provenance import utc_now

                run["ended_utc"] = utc_now()
                run["frames_judged"] = self.frames
                run["frames_skipped"] = self.source.skipped
                run["kept"] = self.kept
                self._log_stages()
                with contextlib.suppress(Exception):
                    self.log.save()
        if ended == "complete" and any(not b.done for b in self.beams):
            ended = "incomplete"
        return CaptureSummary(
            self.root,
            ended,
            self.intrinsics,
            self.beams,
            self.frames,
            self.kept,
            dict(self.rejected),
            self.source.skipped,
            time.monotonic() - self.started,
        )

    def _run_beam(self, st: BeamStage) -> str:
        from ldvtool.io.provenance import utc_now

        self.aim.aim(st.id)
        st.aimed = {**self.aim.describe(), "aimed_utc": utc_now()}
        self._log_stages()
        assert self.log is not None
        self.log.save()
        if not self.aim.driven and self.plan.interactive:
            if not self.view.confirm_aim(self, st.id):
                return "quit"
        self.source.settle()  # no frame taken before the beam moved is judged for it
        return self._run_stage(st)

    def _run_stage(self, st: IntrinsicsStage | BeamStage) -> str:
        self.stage = st
        self.view.stage_started(self, st.advice())
        force = False
        while not st.done:
            key = self.view.poll()
            if key == "q":
                return "quit"
            if key == "n" and isinstance(st, BeamStage):
                st.skipped = True
                return "complete"
            force = force or key == "k"
            frame = self.source.read()
            if frame is None:
                return "camera ended"
            self._check_size(frame)
            verdict = self.judge(st, frame, force=force)
            force = False
            self._record(verdict)
            self.view.show(self, verdict, frame)
        return "complete"

    def _check_size(self, frame: Frame) -> None:
        size = (int(frame.image.shape[1]), int(frame.image.shape[0]))
        if self.size is None:
            self.size = size
            if self.intrinsics is not None:
                self.intrinsics.image_size = size
            return
        if size != self.size:
            w, h = self.size
            what = (
                f"the intrinsics ({self.plan.camera_from or 'calibrated here'}) are for"
                if self.camera is not None
                else "the frames before were"
            )
            fix = (
                f"use the camera at that size (--size {w}x{h}) or give its intrinsics"
                if self.source.live
                else f"give frames of {w}x{h} px"
                + (" or the intrinsics of this size" if self.camera is not None else "")
            )
            raise OptionError(
                f"--camera {self.source.spec}: frame {frame.index} is {size[0]}x{size[1]} px but "
                f"{what} {w}x{h}: {fix}"
            )

    def _record(self, v: Verdict) -> None:
        assert self.log is not None
        self.frames += 1
        if v.kept is not None:
            self.kept += 1
            self._log_stages()
            self.log.save()
            return
        kind = v.kind or "other"
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        self.log.reject(v)
        self.log.save(force=False)

    def _log_stages(self) -> None:
        assert self.log is not None
        doc = self.log.doc
        if self.intrinsics is not None:
            doc["intrinsics"] = {
                "views": list(self.intrinsics.files),
                "target": self.intrinsics.target,
                "rms_px": self.intrinsics.rms_px,
                "done": self.intrinsics.done,
            }
        else:
            doc["intrinsics"] = {"from": self.plan.camera_from}
        beams = doc.setdefault("beams", {})
        for st in self.beams:
            entry = beams.setdefault(st.id, {})
            entry.update(
                {
                    "images": [
                        {"file": f, "point_mm": [round(float(x), 3) for x in p]}
                        for f, p in zip(st.files, st.points_mm, strict=True)
                    ],
                    "span_mm": st.span_mm,
                    "direction_sigma_deg": st.sigma_deg,
                    "done": st.done,
                }
            )
            aimed = entry.setdefault("aimed", [])
            if st.aimed and (not aimed or aimed[-1] != st.aimed):
                aimed.append(dict(st.aimed))

    # -- judging ---------------------------------------------------------------------------

    def judge(
        self, st: IntrinsicsStage | BeamStage, frame: Frame, *, force: bool = False
    ) -> Verdict:
        """Judge one frame for stage ``st``: the quick look, then, for a frame worth keeping,
        the full analysis; keep it or say why not. ``force`` (a key press) keeps a frame that
        passes every check of its quality even when it is not new (a view like a kept one, a
        depth already covered)."""
        v = Verdict(frame.index, frame.t_s, st.name)
        gray = frame.image
        corners = quick_corners(gray, self.board)
        v.look.corners_px = corners
        if corners is None:
            return _rejected(
                v, "no board", f"the {self.board} chessboard is not in view (or not whole)"
            )
        blur = edge_blur_px(gray, corners, self.board)
        v.look.blur_px = blur
        limit = min(MAX_EDGE_BLUR_PX, MAX_EDGE_BLUR_SQUARES * square_px(corners, self.board))
        if math.isfinite(blur) and blur > limit:
            return _rejected(
                v,
                "blurred",
                f"blurred: the board's edges are {blur:.2f} px wide (Gaussian sigma; at most "
                f"{limit:.2f} here): hold the board still, or focus",
            )
        if isinstance(st, IntrinsicsStage):
            return self._judge_view(st, v, gray, force)
        return self._judge_spot(st, v, gray, force)

    def _judge_view(
        self, st: IntrinsicsStage, v: Verdict, gray: NDArray[np.uint8], force: bool
    ) -> Verdict:
        assert v.look.corners_px is not None and self.size is not None
        params = view_params(v.look.corners_px, self.board, self.size)
        v.look.params = params
        why = st.not_new(v.look.corners_px, params)
        if why is not None and not force:
            return _rejected(v, "not new", why)
        name = self._next_name(self.root / "intrinsics", "view")
        with self._candidate(gray) as tmp:
            res = analyse_intrinsics_image(str(tmp), self.board)
            v.full, v.result = True, res
            if res.problem or res.corners_px is None:
                why = res.problem or "board not found"
                return _rejected(v, problem_kind(why), why)
            params = view_params(res.corners_px, self.board, self.size)
            why = st.not_new(res.corners_px, params)
            if why is not None and not force:
                return _rejected(v, "not new", why)
            rel = self._keep(tmp, "intrinsics", name)
        st.add(rel, res.corners_px, params, self.board)
        v.kept = rel
        return v

    def _judge_spot(
        self, st: BeamStage, v: Verdict, gray: NDArray[np.uint8], force: bool
    ) -> Verdict:
        assert v.look.corners_px is not None and self.camera is not None
        try:
            pose = board_pose(v.look.corners_px, self.board, self.camera)
        except ValueError as exc:
            return _rejected(v, "no board", str(exc))
        v.look.pose = pose
        v.look.depth_mm = z = st.predicted_depth(pose)
        near = st.covering(z, QUICK_DEPTH_FRACTION * DEPTH_STEP_MM) if math.isfinite(z) else None
        if near is not None and not force:
            return _covered(v, near, z)
        folder = f"beam_{st.id}"
        name = self._next_name(self.root / folder, "img")
        with self._candidate(gray) as tmp:
            res = analyse_beam_image(str(tmp), st.id, self.board, self.camera)
            v.full, v.result = True, res
            if res.problem or res.point_mm is None or res.pose is None or res.spot is None:
                why = res.problem or "no spot"
                return _rejected(v, problem_kind(why), why)
            tilt = board_tilt_deg(res.pose, self.board)
            if res.pose.ambiguous or tilt < MIN_TILT_DEG:
                return _rejected(
                    v,
                    "face-on",
                    f"the board is seen face-on (tilted {tilt:.0f} deg from the line of sight, "
                    f"at least {MIN_TILT_DEG:g} needed): its tilt is ambiguous; tilt the board by "
                    "20 degrees or more",
                )
            clear_mm, _ = spot_edge_clearance(res.point_mm, res.pose, self.board)
            sigma_mm = float(res.spot["radius_px"]) * mm_per_px(res, self.board)
            if clear_mm < EDGE_CLEARANCE_SIGMAS * sigma_mm:
                return _rejected(
                    v,
                    "spot on an edge",
                    f"the spot is across a square's edge (its centre {clear_mm:.1f} mm from the "
                    f"edge, its radius {sigma_mm:.1f} mm; {EDGE_CLEARANCE_SIGMAS:g} radii "
                    "needed): move the board sideways a little, at the same depth",
                )
            z = float(res.point_mm[2])
            v.look.depth_mm = z
            near = st.covering(z, DEPTH_STEP_MM)
            if near is not None and not force:
                return _covered(v, near, z)
            rel = self._keep(tmp, folder, name)
        st.add(rel, res.point_mm, res.point_covariance_mm2)
        v.kept = rel
        return v

    # -- files -------------------------------------------------------------------------------

    def _next_name(self, folder: Path, stem: str) -> str:
        taken = [int(m.group(1)) for p in _images(folder) if (m := _NUMBERED.search(p.stem))]
        return f"{stem}_{(max(taken) + 1) if taken else 0:03d}.png"

    @contextlib.contextmanager
    def _candidate(self, gray: NDArray[np.uint8]) -> Iterator[Path]:
        """The frame as a PNG in the staging folder (removed unless :meth:`_keep` moved it)."""
        import cv2

        ok, buf = cv2.imencode(".png", gray)
        if not ok:  # pragma: no cover
            raise OSError("cannot encode the frame as PNG")
        tmp = self.root / STAGING_NAME / "candidate.png"
        with open(tmp, "wb") as fh:
            fh.write(buf.tobytes())
            fh.flush()
            os.fsync(fh.fileno())
        try:
            yield tmp
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _keep(self, tmp: Path, folder: str, name: str) -> str:
        """Move the judged candidate into the dataset (a rename: atomic, never over a file)."""
        target = self.root / folder / name
        target.parent.mkdir(exist_ok=True)
        if target.exists():  # pragma: no cover - names are chosen free
            raise InputFileError(target, "exists: refusing to replace a kept image")
        os.replace(tmp, target)
        return f"{folder}/{name}"


def _images(folder: Path) -> list[Path]:
    from ldvtool.calibration.dataset import IMAGE_EXTENSIONS

    if not folder.is_dir():
        return []
    return [p for p in folder_files(folder) if p.suffix.lower() in IMAGE_EXTENSIONS]


def _rejected(v: Verdict, kind: str, reason: str) -> Verdict:
    v.kind, v.reason = kind, reason
    return v


def _covered(v: Verdict, near: tuple[str, float], z: float) -> Verdict:
    return _rejected(
        v,
        "depth covered",
        f"depth already covered: the spot is at z ~{z:.0f} mm, within {DEPTH_STEP_MM:g} mm of "
        f"{near[0]} (z {near[1]:.0f} mm): move the board along the beam",
    )


# --- from the command's options to a session ---------------------------------------------------


@dataclass
class CaptureOptions:
    """The options of ``ldvtool capture`` (see :func:`capture_dataset`).

    Attributes
    ----------
    camera:
        ``--camera``: device index, device path, URL, video file, folder, or ``simulate``.
    source:
        ``--source``: ``nidaqmx`` parks the galvo; ``manual`` lets the user aim the beam.
    beams:
        ``--beam``: the beams to capture (default: all of the rig's).
    intrinsics_file:
        ``--intrinsics``.
    size, exposure, gain:
        Camera settings to ask of the backend.
    interactive:
        A user is at the terminal.
    intrinsics_views, seed:
        ``--intrinsics-views`` (default :data:`DEFAULT_INTRINSICS_VIEWS`) and the seed of the
        simulated camera (default 0); None when not given, so that one given where it is not
        read is a warning.
    """

    camera: str
    source: str = "manual"
    beams: list[int] = field(default_factory=list)
    intrinsics_file: Path | None = None
    intrinsics_views: int | None = None
    size: tuple[int, int] | None = None
    exposure: float | None = None
    gain: float | None = None
    resume: bool = False
    interactive: bool = False
    seed: int | None = None


def capture_dataset(
    dataset: Path, calibration: Any, board: Board, options: CaptureOptions,
    view: CaptureView | None = None, *, daq_driver: Any = None,
) -> CaptureSummary:  # fmt: skip
    """Capture a calibration dataset into ``dataset`` (see the module docstring).

    Parameters
    ----------
    calibration:
        The :class:`~ldvtool.io.calibration.Calibration` (``-c``): the nominal beams, their scan
        voltages, the AO channels, maybe the camera.
    view:
        What the user sees (default: nothing; unattended), and the warnings (settings a camera
        backend did not take).
    daq_driver:
        A :class:`~ldvtool.acquisition.daq.DaqDriver` for ``--source nidaqmx`` (default: the
        real one).

    Raises
    ------
    LdvError
        A bad option or input (one line); the images kept so far stay, the galvo is released.
    """
    from ldvtool.acquisition.galvo import GalvoParker, ManualAim
    from ldvtool.calibration.camera import load_intrinsics

    rig = calibration.rig
    cal_path = str(calibration.path) if calibration.path is not None else ""
    beams = list(options.beams) or list(rig.ids)
    camera, camera_from = None, ""
    if options.intrinsics_file is not None:
        camera, camera_from = load_intrinsics(options.intrinsics_file), str(options.intrinsics_file)
    elif calibration.camera is not None and calibration.path is not None:
        camera, camera_from = load_intrinsics(calibration.path), f"{cal_path} (camera section)"
    view = view or CaptureView()
    simulate = options.camera.strip().lower() == "simulate"
    if options.intrinsics_views is not None and camera is not None:
        view.warn(f"--intrinsics-views is not used: the intrinsics come from {camera_from}")
    if options.seed is not None and not simulate:
        view.warn("--seed is not used: it seeds --camera simulate only")
    aim: BeamAim
    if options.source == "nidaqmx":
        from ldvtool.io.daq_config import DaqConfig

        config = DaqConfig.from_calibration(calibration.acquisition, rig, calibration.path)
        aim = GalvoParker(config, daq_driver)
    else:
        aim = ManualAim()
    if simulate:
        source = _simulated(camera, board, rig, aim, options)
        interactive = False
    else:
        from ldvtool.calibration.capture_camera import open_camera

        source = open_camera(
            options.camera, size=options.size, exposure=options.exposure, gain=options.gain
        )
        interactive = options.interactive and source.live
    plan = CapturePlan(
        dataset,
        board,
        rig,
        beams,
        camera=camera,
        camera_from=camera_from,
        intrinsics_views=options.intrinsics_views or DEFAULT_INTRINSICS_VIEWS,
        resume=options.resume,
        calibration=cal_path,
        interactive=interactive,
    )
    session = CaptureSession(plan, source, aim, view)  # checks --beam before anything opens
    with contextlib.ExitStack() as stack:
        stack.callback(aim.release)  # also when the camera cannot be opened
        source.open()
        stack.callback(source.close)
        for line in source.warnings:
            session.view.warn(line)
        return session.run()


def _same_intrinsics(a: CameraModel | None, b: CameraModel) -> bool:
    """Whether two cameras have the same image size, matrix and distortion (to the digits a
    camera file keeps)."""
    if a is None:
        return True
    da, db = np.ravel(a.distortion), np.ravel(b.distortion)
    n = max(da.size, db.size)
    da, db = np.pad(da, (0, n - da.size)), np.pad(db, (0, n - db.size))
    return (
        tuple(a.image_size) == tuple(b.image_size)
        and bool(np.allclose(a.matrix, b.matrix, rtol=1e-9, atol=1e-9))
        and bool(np.allclose(da, db, rtol=1e-9, atol=1e-12))
    )


def _simulated(
    camera: CameraModel | None, board: Board, rig: Rig, aim: BeamAim, options: CaptureOptions
) -> CameraSource:
    """``--camera simulate``: the rig's beams are the truth, the camera the intrinsics given
    (else a default camera of ``--size``, 640x512 unless given), a scripted user who fumbles
    every fourth frame."""
    from ldvtool.calibration.capture_camera import ScriptedUser, SimulatedCamera
    from ldvtool.calibration.render import default_camera

    pairs = (("--exposure", options.exposure), ("--gain", options.gain))
    given = [n for n, v in pairs if v is not None]
    if given:
        raise OptionError(f"{', '.join(given)} cannot be set for --camera simulate")
    if camera is None:
        camera = default_camera(options.size or (640, 512))
    elif options.size is not None and tuple(options.size) != tuple(camera.image_size):
        w, h = camera.image_size
        raise OptionError(
            f"--size {options.size[0]}x{options.size[1]}: the intrinsics are for {w}x{h}"
        )
    seed = options.seed or 0
    user = ScriptedUser(every=4, seed=seed)
    return SimulatedCamera(camera, board, rig, lambda: aim.beam, user, seed=seed)
