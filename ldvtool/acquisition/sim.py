"""The ``sim`` source: the simulator (:mod:`ldvtool.core.simulate`) delivering blocks as hardware.

Paced (the default), each block is delivered when the wall clock reaches the end of its time
span, so samples arrive at the rate a real rig would give them. Unpaced (``--fast``), blocks
are produced as fast as the simulator can, for tests and benchmarks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

from ldvtool.acquisition.base import STOP_POLL_S, Source
from ldvtool.core.model import Rig
from ldvtool.core.motion import Motion
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, Simulator


class SimSource(Source):
    """Simulated acquisition.

    Parameters
    ----------
    rig:
        The rig the samples are named after (beam ids, scan order, computation origin).
    motion:
        The body's motion.
    config:
        Acquisition settings (mode, rates, noise, dropouts).
    seed:
        Seed of the noise; the stream is the same whatever the block length.
    block_s:
        Time span of each block, s.
    fast:
        Deliver blocks as fast as possible instead of at the wall-clock rate.
    duration_s:
        End of the stream (time of the data, s), or ``None`` for no end.
    true_rig:
        Optional rig with the same ids that generates the measurements (calibration error).
    clock, sleep:
        Monotonic clock and sleep function (replaceable in tests).
    """

    name = "sim"

    def __init__(
        self,
        rig: Rig,
        motion: Motion,
        config: AcquisitionConfig,
        seed: int = 0,
        block_s: float = 0.01,
        fast: bool = False,
        duration_s: float | None = None,
        true_rig: Rig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__()
        if not block_s > 0:
            raise ValueError(f"block_s must be positive, got {block_s}")
        self.simulator = Simulator(rig, motion, config, seed, true_rig)
        self.config = config
        self.block_s = float(block_s)
        self.fast = bool(fast)
        self.duration_s = duration_s
        self.mode = config.mode
        n = rig.n_beams
        if config.mode == "time-division":
            self.rate_hz = config.slot_rate_hz
            self.nominal_rate_hz = config.slot_rate_hz
        else:
            self.rate_hz = config.sample_rate_hz
            self.nominal_rate_hz = config.sample_rate_hz * n
        self._ids = list(rig.ids)
        self._clock = clock
        self._sleep = sleep
        self.name = "sim (unpaced)" if fast else "sim"

    @property
    def beam_ids(self) -> list[int]:
        return list(self._ids)

    def blocks(self) -> Iterator[BeamSamples]:
        start = self._clock()
        k = 0
        while True:
            t_a = k * self.block_s
            t_b = (k + 1) * self.block_s
            if self.duration_s is not None:
                if t_a >= self.duration_s:
                    self.ended_by_duration = True
                    return
                t_b = min(t_b, self.duration_s)
            if not self.fast:
                # wait for the wall clock in steps, to notice a stop request while waiting
                wait = start + t_b - self._clock()
                while wait > 0 and not self.stop_requested:
                    self._sleep(min(wait, STOP_POLL_S))
                    wait = start + t_b - self._clock()
            if self.stop_requested:
                return
            block = self.simulator.generate(t_a, t_b)
            k += 1
            if len(block):
                yield self._count(block)
