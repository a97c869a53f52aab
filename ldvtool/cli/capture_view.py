"""What ``ldvtool capture`` shows: a rich live panel on a terminal (the stage, its targets and
how far each is, the last frame's verdict, what to do next in words), plain lines off one, and
the optional ``--preview`` window with the detections drawn. Key presses on the terminal (or
in the window): ``k`` keep this frame even if it is not new, ``n`` next beam, ``q`` stop
(resumable)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

from ldvtool.calibration.capture import Verdict
from ldvtool.calibration.capture_camera import Frame
from ldvtool.calibration.capture_session import CaptureSession, CaptureView
from ldvtool.cli.common import Output

#: Frames judged per second are shown over this many last frames.
RATE_WINDOW = 20


class TerminalView(CaptureView):
    """The capture's view (see the module docstring)."""

    def __init__(self, out: Output, *, live: bool, preview: bool) -> None:
        self.out = out
        self.live_panel: Any = None
        self.use_panel = live and not out.quiet and out.err.is_terminal
        self.preview = preview
        self.times: list[float] = []
        self.last_kept = ""
        self.keys: list[str] = []
        self._restoring = contextlib.ExitStack()
        self._restore_progress: Any = None

    def warn(self, line: str) -> None:
        self.out.warn(line)

    def stage_started(self, session: CaptureSession, text: str) -> None:
        st = session.stage
        name = st.name if st is not None else ""
        self.out.print(f"{name}: {text}")

    def confirm_aim(self, session: CaptureSession, beam: int) -> bool:
        if self.live_panel is not None:
            self.live_panel.stop()
        self.out.err.print(
            f"aim beam {beam} at the board, then press Enter to start (q and Enter to stop)"
        )
        answer = sys.stdin.readline()
        if self.live_panel is not None:
            self.live_panel.start()
        return answer.strip().lower() != "q"

    def restoring(self, session: CaptureSession, done: int, total: int) -> None:
        from ldvtool.cli.progress import progress_callback

        label = "judging the kept images again"
        if self.live_panel is not None:  # the panel shows it: one live display at a time
            self.live_panel.update(f"{label}: {done}/{total} images")
            return
        if done == 0:
            self._restore_progress = self._restoring.enter_context(
                progress_callback(self.out, label, "images")
            )
        if self._restore_progress is not None:
            self._restore_progress(done, total)
        if done >= total:
            self._restoring.close()
            self._restore_progress = None

    def poll(self) -> str | None:
        if self.keys:
            return self.keys.pop(0)
        return _key_pressed()

    def show(self, session: CaptureSession, verdict: Verdict, frame: Frame) -> None:
        now = time.monotonic()
        self.times = [*self.times[-RATE_WINDOW:], now]
        if verdict.kept is not None:
            self.last_kept = verdict.kept
            if not self.use_panel:
                st = session.stage
                self.out.print(f"kept {verdict.kept}: {st.status() if st is not None else ''}")
        if self.preview:
            self._preview(frame, verdict, session.board.pattern_size)
        if self.live_panel is not None:
            self.live_panel.update(self._panel(session, verdict))

    def _panel(self, session: CaptureSession, v: Verdict) -> Any:
        from rich.panel import Panel
        from rich.table import Table

        st = session.stage
        rate = (len(self.times) - 1) / max(self.times[-1] - self.times[0], 1e-9)
        t = Table.grid(padding=(0, 1))
        t.add_row("stage", st.name if st is not None else "-")
        t.add_row("progress", st.status() if st is not None else "")
        t.add_row(
            "frame",
            f"{v.frame}: "
            + (f"[green]kept {v.kept}[/green]" if v.kept else f"[red]{v.kind}[/red]: {v.reason}"),
        )
        if st is not None:
            t.add_row("next", f"[bold]{st.advice(v.look)}[/bold]")
        t.add_row(
            "judged",
            f"{session.frames} frames ({rate:.1f}/s), {session.kept} kept, "
            f"{session.source.skipped} skipped while judging",
        )
        t.add_row("keys", "k keep this frame anyway  n next beam  q stop (--resume continues)")
        return Panel(t, title=f"ldvtool capture {session.root}")

    def _preview(self, frame: Frame, v: Verdict, pattern: tuple[int, int]) -> None:
        import cv2

        img = cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR)
        if v.look.corners_px is not None:
            cv2.drawChessboardCorners(img, pattern, v.look.corners_px.astype("float32"), True)
        if v.result is not None and v.result.spot_px is not None:
            x, y = (round(float(c)) for c in v.result.spot_px)
            cv2.circle(img, (x, y), 12, (0, 0, 255), 2)
        text = f"kept {v.kept}" if v.kept else f"{v.kind}"
        cv2.putText(img, text, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 255, 255), 2)
        try:
            cv2.imshow("ldvtool capture", img)
        except cv2.error as exc:  # a display is named but cannot be opened, or no GUI backend
            self.preview = False
            self.out.warn(f"--preview: no window can be opened ({exc.err}); going on without")
            return
        key = cv2.waitKey(1) & 0xFF
        if key in (ord("k"), ord(" "), ord("n"), ord("q")):
            self.keys.append("k" if key == ord(" ") else chr(key))

    @contextlib.contextmanager
    def running(self) -> Iterator[None]:
        """The live panel and the terminal's key mode for the length of the capture."""
        with contextlib.ExitStack() as stack:
            if self.use_panel:
                from rich.live import Live

                self.live_panel = stack.enter_context(
                    Live(console=self.out.err, refresh_per_second=8, transient=False)
                )
                stack.enter_context(_cbreak())
            try:
                yield
            finally:
                self.live_panel = None
                if self.preview:
                    import cv2

                    cv2.destroyAllWindows()


def display_available() -> bool:
    """A window can be opened (an X or Wayland display is named)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@contextlib.contextmanager
def _cbreak() -> Iterator[None]:
    """Single key presses from the terminal without Enter, restored at the end."""
    if not sys.stdin.isatty():
        yield
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def _key_pressed() -> str | None:
    if not sys.stdin.isatty():
        return None
    import select

    ready, _, _ = select.select([sys.stdin], [], [], 0)
    if not ready:
        return None
    ch = sys.stdin.read(1).lower()
    return "k" if ch == " " else ch
