"""Start-up time of the command line against the framework's own import.

``ldvtool --help`` and ``ldvtool --version`` should cost at most 1.2 times a Python process that
only imports Typer (``import typer``; the help is Click's plain layout, so typer's rich help is
not imported, and neither is rich): the command modules, numpy and the rest are imported only
when a command runs. Each figure is the median wall-clock
time of ``--runs`` fresh processes, the three kinds interleaved so that a change in the load of
the machine touches all of them alike; the ratios are the result.

Usage: ``python benchmarks/bench_startup.py [--quick] [--runs N]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

TARGET_RATIO = 1.2

CASES = {
    "import typer": ["-c", "import typer"],
    "ldvtool --help": ["-m", "ldvtool", "--help"],
    "ldvtool --version": ["-m", "ldvtool", "--version"],
}


def _time_once(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer runs")
    parser.add_argument("--runs", type=int, default=None, help="processes per case")
    args = parser.parse_args()
    runs = args.runs or (7 if args.quick else 25)
    for case in CASES.values():  # warm the file cache and the .pyc files
        _time_once(case)
    times: dict[str, list[float]] = {name: [] for name in CASES}
    for _ in range(runs):
        for name, case in CASES.items():
            times[name].append(_time_once(case))
    median = {name: statistics.median(t) for name, t in times.items()}
    base_name = next(iter(CASES))
    base = median[base_name]
    print(f"median of {runs} processes each")
    print(f"  {base_name:<32} {base * 1e3:7.1f} ms  (baseline)")
    for name in list(CASES)[1:]:
        ratio = median[name] / base
        verdict = "ok" if ratio <= TARGET_RATIO else f"over the target of {TARGET_RATIO:g}"
        print(f"  {name:<32} {median[name] * 1e3:7.1f} ms  ratio {ratio:.2f}  {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
