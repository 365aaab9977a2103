"""Start-up cost of the `compo` CLI, as a ratio against a bare Python interpreter start.

`compo --help` and `compo split` must stay light: they never import torch or mujoco. The anchor
is `python -c pass` in the same run; `python -c "import torch"` is shown for scale, as the cost
the lazy imports avoid.

Usage: python scripts/bench_cli.py [--repeats N]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path


def median_seconds(args: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(args, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    repeats = parser.parse_args().repeats
    py = sys.executable
    shipped = str(Path(__file__).resolve().parent.parent / "splits/compositional/split_0.json")
    with tempfile.TemporaryDirectory() as out:
        cases = {
            "anchor: python -c pass": [py, "-c", "pass"],
            "compo --help": [py, "-m", "compo_offline", "--help"],
            "compo split --check FILE": [py, "-m", "compo_offline", "split", "--check", shipped],
            "compo split sampling=uniform seed=0": [
                py, "-m", "compo_offline", "split", "sampling=uniform", "seed=0", f"out={out}",
            ],
            "compo split (all 340 lists)": [py, "-m", "compo_offline", "split", f"out={out}"],
            "for scale: python -c 'import torch'": [py, "-c", "import torch"],
        }  # fmt: skip
        results = {name: median_seconds(args, repeats) for name, args in cases.items()}
    anchor = results["anchor: python -c pass"]
    print(f"# bench_cli  {date.today()}  {platform.processor() or platform.machine()}  "
          f"python {platform.python_version()}  median of {repeats}")  # fmt: skip
    print(f"| {'command':<40} | {'seconds':>8} | {'× anchor':>8} |")
    print(f"|{'-' * 42}|{'-' * 10}|{'-' * 10}|")
    for name, seconds in results.items():
        print(f"| {name:<40} | {seconds:8.3f} | {seconds / anchor:8.1f} |")


if __name__ == "__main__":
    main()
