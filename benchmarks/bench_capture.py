"""How fast ``ldvtool capture`` judges frames, on one core, as ratios measured in one run.

A live view of one beam at 1280 x 1024: the user holds the board still at a depth (10 frames),
moves it to the next depth (2 blurred frames), and so on over five depths, with the board out
of view now and then. Every frame is judged as ``capture`` judges it (:meth:`CaptureSession.judge`:
the quick look on a reduced image; the full detection and spot fit, as ``calibrate`` does them,
only for frames worth keeping), against the baseline of the full analysis of every frame
(``analyse_beam_image``, what judging would cost without the quick look).

Then the live camera's frame slot: frames arrive at 30 per second while the same stream is
judged; frames that arrive while one is judged replace it (skipped), and never more than one
waits.

Usage: ``python benchmarks/bench_capture.py [--quick]`` (``--quick``: 640 x 512). One core:
OpenCV and the BLAS libraries are held to one thread.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ldvtool.acquisition.galvo import ManualAim  # noqa: E402
from ldvtool.calibration.board import Board  # noqa: E402
from ldvtool.calibration.capture import BeamStage  # noqa: E402
from ldvtool.calibration.capture_camera import (  # noqa: E402
    CameraSource,
    Frame,
    OpenCVCamera,
    _tilted,
)
from ldvtool.calibration.capture_session import CapturePlan, CaptureSession  # noqa: E402
from ldvtool.calibration.dataset import analyse_beam_image  # noqa: E402
from ldvtool.calibration.render import View, default_camera, render_view  # noqa: E402
from ldvtool.io.calibration import load_calibration  # noqa: E402
from ldvtool.io.examples import example_rig_path  # noqa: E402

BOARD = Board(9, 6, 30.0)
DEPTHS_MM = (1300.0, 1400.0, 1500.0, 1600.0, 1700.0)
STILL = 10  # frames held at each depth
MOVING = 2  # blurred frames between depths
LIVE_FPS = 30.0


def stream(size: tuple[int, int]) -> tuple[list[np.ndarray], object, object]:
    """The frames (8-bit, in order), the camera and beam 1."""
    rig = load_calibration(example_rig_path()).rig
    cam = default_camera(size)
    beam = rig.beams[0]
    rng = np.random.default_rng(0)
    frames: list[np.ndarray] = []
    for k, z in enumerate(DEPTHS_MM):
        R = _tilted(rng, 20.0, 28.0)
        t = beam.point_at_z(z) - R @ np.array([3.5 * 30.0, 2.5 * 30.0, 0.0])
        img, _ = render_view(cam, BOARD, View(R, t, (beam,), k))
        moving = np.asarray(cv2.GaussianBlur(img, (0, 0), 4.0), dtype=np.uint8)
        frames += [moving] * MOVING + [img] * STILL
        if k % 2 == 1:  # the board out of view for a moment
            away, _ = render_view(cam, BOARD, View(np.eye(3), np.array([0, 0, -1e3]), (), k))
            frames.append(away)
    return frames, cam, beam


def session_for(root: Path, cam: object, beam: object) -> tuple[CaptureSession, BeamStage]:
    rig = load_calibration(example_rig_path()).rig
    plan = CapturePlan(root, BOARD, rig, [beam.id], camera=cam)  # type: ignore[attr-defined,arg-type]
    session = CaptureSession(plan, CameraSource("bench"), ManualAim())
    session._prepare()
    (root / ".capture").mkdir()
    return session, session.beams[0]


def judge_all(
    frames: list[np.ndarray], cam: object, beam: object
) -> tuple[np.ndarray, np.ndarray, int, dict[str, int]]:
    """Seconds (wall clock, CPU) to judge the stream, of them those of the frames that had the
    quick look alone, how many had it alone, and the verdicts by kind."""
    with tempfile.TemporaryDirectory() as tmp:
        session, st = session_for(Path(tmp) / "ds", cam, beam)
        kinds: dict[str, int] = {}
        total, quick = np.zeros(2), np.zeros(2)
        n_quick = 0
        for k, img in enumerate(frames):
            t0 = np.array([time.perf_counter(), time.process_time()])
            v = session.judge(st, Frame(k, k / LIVE_FPS, img))
            dt = np.array([time.perf_counter(), time.process_time()]) - t0
            total += dt
            if not v.full:
                quick += dt
                n_quick += 1
            key = "kept" if v.kept else str(v.kind)
            kinds[key] = kinds.get(key, 0) + 1
        return total, quick, n_quick, kinds


def baseline(frames: list[np.ndarray], cam: object, beam: object, n: int) -> float:
    """Seconds per frame of the full analysis (written as PNG and analysed as calibrate does)."""
    with tempfile.TemporaryDirectory() as tmp:
        picks = [frames[i] for i in np.linspace(0, len(frames) - 1, n).astype(int)]
        start = time.perf_counter()
        for k, img in enumerate(picks):
            p = Path(tmp) / f"f{k}.png"
            cv2.imwrite(str(p), img)
            analyse_beam_image(str(p), beam.id, BOARD, cam)  # type: ignore[attr-defined,arg-type]
        return (time.perf_counter() - start) / n


class _Replay:
    """Stands in for ``cv2.VideoCapture``: the stream's frames at :data:`LIVE_FPS`."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames = frames
        self.k = 0
        self.next_t = time.monotonic()

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.k >= len(self.frames):
            return False, None
        self.next_t += 1.0 / LIVE_FPS
        time.sleep(max(0.0, self.next_t - time.monotonic()))
        self.k += 1
        return True, self.frames[self.k - 1]

    def release(self) -> None:
        pass


def live(frames: list[np.ndarray], cam: object, beam: object) -> tuple[int, int, float]:
    """Frames judged and skipped when they arrive at LIVE_FPS, and the seconds it took."""
    src = OpenCVCamera("bench")
    src._cap = _Replay(frames)
    src._start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        session, st = session_for(Path(tmp) / "ds", cam, beam)
        src._thread = threading.Thread(target=src._grab, daemon=True)
        start = time.perf_counter()
        src._thread.start()
        judged = 0
        while (frame := src.read()) is not None:
            session.judge(st, frame)
            judged += 1
        elapsed = time.perf_counter() - start
    src.close()
    return judged, src.skipped, elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="640 x 512 instead of 1280 x 1024")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    size = (640, 512) if args.quick else (1280, 1024)
    frames, cam, beam = stream(size)
    judge_all(frames[:3], cam, beam)  # warm up (imports, the renderer's maps are done)
    t, t_quick, quick_only, kinds = judge_all(frames, cam, beam)
    n = len(frames)
    full = n - quick_only
    per_full = baseline(frames, cam, beam, 4)
    print(f"frames {size[0]}x{size[1]}, one core: {n} frames, verdicts {kinds}")
    print(f"  (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; wall clock, CPU)")
    print(
        f"  judged: {n / t[0]:.1f}, {n / t[1]:.1f} frames/s over the stream "
        f"({t[0]:.2f}, {t[1]:.2f} s; {full} judged in full)"
    )
    print(
        f"  the quick look alone: {quick_only / t_quick[0]:.1f}, {quick_only / t_quick[1]:.1f} "
        f"frames/s ({1e3 * t_quick[0] / quick_only:.0f}, {1e3 * t_quick[1] / quick_only:.0f} ms a "
        f"frame; target >= 10); a frame judged in full {1e3 * (t[0] - t_quick[0]) / full:.0f}, "
        f"{1e3 * (t[1] - t_quick[1]) / full:.0f} ms"
    )
    print(
        f"  baseline, the full analysis of every frame (wall clock): {1 / per_full:.2f} frames/s "
        f"({1e3 * per_full:.0f} ms a frame): capture judges the stream {n / t[0] * per_full:.1f} x "
        "faster"
    )
    judged, skipped, elapsed = live(frames, cam, beam)
    print(
        f"  live at {LIVE_FPS:g} frames/s: {judged} judged, {skipped} skipped while judging "
        f"(judged + skipped = {judged + skipped} of {n}; at most one frame waits), {elapsed:.1f} s"
    )


if __name__ == "__main__":
    main()
