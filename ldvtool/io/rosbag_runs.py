"""The bag of a replay and of a live measurement (``replay --bag``, ``measure --bag``), on
:class:`ldvtool.io.rosbag.BagWriter`.

- :func:`replay_with_bag`: a replay's recording, twist writer and pose writer, teed into a bag
  that opens with the twist table and appears only when the replay succeeds;
- :class:`LiveBag`: a sink of :func:`ldvtool.acquisition.run.measure_live`, batching the
  blocks of a live source, the pose integrated live.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.io.rosbag import BagNames, BagWriter, require_rosbags, start_stamp_ns


@dataclasses.dataclass(frozen=True)
class BagTarget:
    """What ``--bag`` asks for: the folder, its storage, the names, and ``--force``."""

    path: Path
    storage: str = "mcap"
    names: BagNames = dataclasses.field(default_factory=BagNames)
    force: bool = False


def predicted_covariance(rig: Any, beam_noise_mm_s: Any) -> NDArray[np.float64]:
    """(6, 6) the twist covariance the rig predicts for the beam noise (N,) or scalar, mm/s,
    with all beams (:func:`ldvtool.core.solver.covariance`); NaN when it cannot be told."""
    from ldvtool.core.solver import covariance

    try:
        return covariance(rig.matrix(), np.asarray(beam_noise_mm_s, dtype=np.float64))
    except (ValueError, np.linalg.LinAlgError):
        return np.full((6, 6), np.nan)


class _ReplayBag:
    """The bag of a replay: the recording's samples as they are read, the twists as they are
    written, the pose when it is integrated (see :func:`replay_with_bag`)."""

    def __init__(
        self, target: BagTarget, reader: Any, rig: Any, calibration_text: str | None
    ) -> None:
        self.target = target
        self.inner = reader
        self.rig = rig
        self.calibration_text = calibration_text
        self.bag: BagWriter | None = None
        self.pending: list[Any] = []
        self.start_ns, warning = start_stamp_ns(reader.metadata)
        self.warnings = [] if warning is None else [warning]

    @property
    def metadata(self) -> Mapping[str, Any]:
        return self.inner.metadata  # type: ignore[no-any-return]

    def chunks(self) -> Iterator[Any]:
        for chunk in self.inner.chunks():
            if self.bag is None:
                self.pending.append(chunk)
            else:
                self.bag.write_samples(chunk)
            yield chunk

    def opener(self, open_output: Any) -> Any:
        @contextlib.contextmanager
        def open_both(meta: dict[str, Any]) -> Iterator[Any]:
            with contextlib.ExitStack() as stack:
                # the bag is entered first so that it is put in place last: a table that
                # fails as it is completed (a UFF file's uneven times) leaves no bag
                self.bag = stack.enter_context(
                    BagWriter(
                        self.target.path,
                        origin_mm=self.rig.origin_mm,
                        calibration_text=self.calibration_text,
                        start_ns=self.start_ns,
                        predicted_covariance=predicted_covariance(
                            self.rig, meta.get("beam_noise_mm_s", np.nan)
                        ),
                        names=self.target.names,
                        storage=self.target.storage,
                        force=self.target.force,
                        recording_metadata=dict(self.inner.metadata),
                    )
                )
                inner = stack.enter_context(open_output(meta)) if open_output else None
                for chunk in self.pending:
                    self.bag.write_samples(chunk)
                self.pending = []
                yield _Tee(inner, self.bag)  # the bag's write is write_twists

        return open_both

    def pose_writer(self, write_pose: Any) -> Any:
        def write_both(
            t_s: NDArray[np.float64], poses: NDArray[np.float64], extra: Mapping[str, Any]
        ) -> None:
            if write_pose is not None:
                write_pose(t_s, poses, extra)
            if self.bag is not None:
                self.bag.write_poses(t_s, poses)

        return write_both


class _Tee:
    """The twist writer of a replay into a bag: the table's writer (if any) and the bag's."""

    def __init__(self, *writers: Any) -> None:
        self.writers = [w for w in writers if w is not None]

    def write(self, series: Any) -> None:
        for writer in self.writers:
            writer.write(series)

    def add_metadata(self, extra: Mapping[str, Any]) -> None:
        """The metadata given at the end, to every writer that keeps metadata."""
        for writer in self.writers:
            if hasattr(writer, "add_metadata"):
                writer.add_metadata(extra)


def replay_with_bag(
    target: BagTarget | None,
    reader: Any,
    open_output: Any,
    write_pose: Any,
    rig: Any,
    calibration_text: str | None,
) -> tuple[Any, Any, Any, list[str]]:
    """``replay``'s recording, ``open_output`` and ``write_pose``, also writing the bag
    ``target`` (unchanged when it is None), and the warnings to show (a recording without
    ``start_utc``).

    The bag holds the recording's samples, its twists (every estimated row), the integrated
    pose (the one ``--pose-out`` writes, in metres), the calibration's text and the static
    transform to the origin frame, stamped with the recording's ``start_utc`` plus the sample
    times. It is opened with the twist table, so that an error anywhere leaves neither.
    """
    if target is None:
        return reader, open_output, write_pose, []
    require_rosbags()
    bag = _ReplayBag(target, reader, rig, calibration_text)
    return bag, bag.opener(open_output), bag.pose_writer(write_pose), bag.warnings


#: A live bag writes what it was given once it holds this many rows or this much data time.
LIVE_BATCH_ROWS = 1 << 13
LIVE_BATCH_S = 0.02


def _joined_series(parts: list[Any]) -> Any:
    """Consecutive :class:`~ldvtool.core.samples.TwistSeries` as one (with the covariance
    when every part has one)."""
    from ldvtool.core.samples import TwistSeries

    if len(parts) == 1:
        return parts[0]
    covs = [p.covariance for p in parts]
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        parts[0].origin_mm,
        np.concatenate([p.ok for p in parts]),
        None if any(c is None for c in covs) else np.concatenate(covs),
    )


class LiveBag:
    """``measure --bag``: a sink of :func:`ldvtool.acquisition.run.measure_live` writing the
    bag as the run goes (the blocks of samples, every estimated twist, the pose integrated
    live by :class:`ldvtool.core.se3.PoseIntegrator`, one every millisecond of data at most).

    The bag's start time is the recording metadata's ``start_utc`` (``measure`` states it for a
    source with its own clock: when the files open), else the UTC wall clock when the bag
    opens; its stamps are that plus the sample times. It appears when the run ends, also when it is
    stopped by Ctrl-C or the source fails (with what came before, as the recorders keep
    theirs); any other failure leaves none.

    Parameters
    ----------
    target:
        The ``--bag`` options.
    rig:
        The calibration's rig.
    calibration_text:
        The calibration file's text.
    beam_noise_mm_s:
        The beam noise the estimator assumes (the predicted covariance of estimates without
        one), mm/s.
    recording_metadata:
        Called on opening: the recording's metadata (as ``--record`` writes them).
    """

    def __init__(
        self,
        target: BagTarget,
        rig: Any,
        calibration_text: str | None,
        beam_noise_mm_s: Any,
        recording_metadata: Any = dict,
    ) -> None:
        self.target = target
        self.rig = rig
        self.calibration_text = calibration_text
        self.beam_noise_mm_s = beam_noise_mm_s
        self.recording_metadata = recording_metadata
        self.bag: BagWriter | None = None

    def __enter__(self) -> LiveBag:
        import time

        from ldvtool.core.se3 import PoseIntegrator
        from ldvtool.io.provenance import format_utc_ns, parse_utc_ns

        metadata = dict(self.recording_metadata())
        if "start_utc" in metadata:
            start_ns = parse_utc_ns(str(metadata["start_utc"]))
        else:
            start_ns = time.time_ns()
            metadata["start_utc"] = format_utc_ns(start_ns)
        bag = BagWriter(
            self.target.path,
            origin_mm=self.rig.origin_mm,
            calibration_text=self.calibration_text,
            start_ns=start_ns,
            predicted_covariance=predicted_covariance(self.rig, self.beam_noise_mm_s),
            names=self.target.names,
            storage=self.target.storage,
            force=self.target.force,
            recording_metadata=metadata,
        )
        self.bag = bag.__enter__()
        self.pose = PoseIntegrator()
        self._samples: list[Any] = []
        self._twists: list[Any] = []
        self._pending = 0
        self._since: float | None = None
        return self

    def write_samples(self, block: Any) -> None:
        self._samples.append(block)
        self._pending += len(block)
        self._flush_when_due(block.t_s)

    def write_twists(self, series: Any) -> None:
        self._twists.append(series)
        self._pending += len(series)
        self._flush_when_due(series.t_s)

    def _flush_when_due(self, t_s: NDArray[np.float64]) -> None:
        if not len(t_s):
            return
        if self._since is None:
            self._since = float(t_s[0])
        if self._pending >= LIVE_BATCH_ROWS or float(t_s[-1]) - self._since >= LIVE_BATCH_S:
            self.flush()

    def flush(self) -> None:
        """Write what was given since the last flush (one samples message, the twists and
        their poses): the blocks of a live source are batched, so that the cost of each call
        is shared by many of them."""
        from ldvtool.core.samples import BeamSamples

        assert self.bag is not None
        if self._samples:
            self.bag.write_samples(BeamSamples.concatenate(self._samples))
        if self._twists:
            series = _joined_series(self._twists)
            self.bag.write_twists(series)
            t_s, poses = self.pose.add(series)
            self.bag.write_poses(t_s, poses)
        self._samples, self._twists, self._pending, self._since = [], [], 0, None

    def __exit__(self, *exc_info: Any) -> None:
        from ldvtool.errors import SourceError

        if self.bag is None:
            return
        if exc_info[0] is None or issubclass(exc_info[0], SourceError):
            self.flush()
        if exc_info[0] is not None and issubclass(exc_info[0], SourceError):
            # the source failed: what it gave before is complete, and kept as the recorders
            # keep theirs
            self.bag.__exit__(None, None, None)
        else:
            self.bag.__exit__(*exc_info)

    def summary(self) -> str:
        """``bag: DIR (N samples, M twists, P poses)`` once written."""
        counts = {} if self.bag is None else self.bag.counts
        parts = ", ".join(f"{counts.get(k, 0)} {k}" for k in ("samples", "twists", "poses"))
        return f"bag: {self.target.path} ({parts})"
