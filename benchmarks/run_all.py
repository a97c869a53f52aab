"""Run every benchmark in this folder (``bench_*.py``), one after the other.

Usage: ``python benchmarks/run_all.py [--quick]``. Each benchmark prints its own figures as
ratios against a baseline measured in the same run; ``--quick`` is passed on for smaller sizes.
``bench_startup.py`` (the cost of ``ldvtool --help`` and ``--version`` against importing Typer's
rich help, in fresh processes) runs first, while the file cache holds the least of the others.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def main() -> int:
    here = Path(__file__).resolve().parent
    extra = sys.argv[1:]
    status = 0
    scripts = sorted(here.glob("bench_*.py"), key=lambda p: (p.name != "bench_startup.py", p.name))
    for script in scripts:
        print(f"== {script.name}", flush=True)
        res = subprocess.run([sys.executable, str(script), *extra], check=False)
        status = status or res.returncode
    return status


if __name__ == "__main__":
    raise SystemExit(main())
