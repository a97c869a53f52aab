"""Every file reader, fuzzed briefly: mutated files give a valid result or one error line naming
the file, never a traceback (``benchmarks/fuzz_readers.py`` runs the long version)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_readers.py"


def _fuzz_script() -> ModuleType:
    """The benchmark script as a module (``benchmarks/`` is not a package)."""
    spec = importlib.util.spec_from_file_location("fuzz_readers", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_readers", module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


FUZZ = _fuzz_script()
FORMATS = [
    "calibration",
    "camera",
    "camera-opencv",
    "camera-opencv-xml",
    "camera-ros",
    "recording-csv",
    "recording-h5",
    "twist-csv",
    "twist-h5",
    "tum",
    "pose-csv",
    "motive",
    "pose-columns",
    "reference-frame",
    # recordings of other tools, when their extras are installed
    *(["recording-mcap"] if importlib.util.find_spec("rosbags") else []),
    *(["recording-uff"] if importlib.util.find_spec("pyuff") else []),
]


def test_every_format_is_fuzzed() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        assert sorted(FUZZ._seed_files(Path(tmp))) == sorted(FORMATS)


@pytest.mark.parametrize("fmt", FORMATS)
def test_mutated_files_give_a_result_or_one_error_line(fmt: str) -> None:
    out = FUZZ.fuzz(150, seed=17, only=[fmt])[fmt]
    assert sum(out.counts.values()) == 150
    assert out.counts["traceback"] == 0, out.examples.get("traceback")
    assert out.counts["bad error"] == 0, out.examples.get("bad error")
    assert out.counts["valid"] > 0 and out.counts["error"] > 0, out.counts
