"""Data sources for ``ldvtool measure``: the simulator, NI DAQ devices, and a line protocol.

Every source implements :class:`~ldvtool.acquisition.base.Source`: a context manager that
yields blocks of :class:`~ldvtool.core.samples.BeamSamples` in time order. :func:`open_source`
(in :mod:`ldvtool.acquisition.factory`) is the one place where a source is chosen from a
command-line specification.
"""
