"""Wall time of `compo demo` from an empty folder, per stage, against `import torch`.

The demo is the README's first command; its time is recorded here. The anchor is
`python -c "import torch"` (median of 3) in the same run, so a loaded machine shows as a higher
anchor too. Each stage's row is printed as the demo finishes it (with the seconds the demo prints
itself), so a run cut short still shows the stages it finished.

Usage: python scripts/bench_demo.py
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date

_STAGE = re.compile(r"^done\s+(\w+)\s+([\d.]+) s")


def seconds(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - start


def row(what: str, value: float, anchor: float) -> str:
    return f"| {what:<32} | {value:8.1f} | {value / anchor:8.1f} |"


def main() -> None:
    py = sys.executable
    anchor = statistics.median(seconds([py, "-c", "import torch"]) for _ in range(3))
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    print(f"# bench_demo  {date.today()}  {machine}  python {platform.python_version()}  "
          f"load average {os.getloadavg()[0]:.1f} at the start")  # fmt: skip
    print(f"| {'what':<32} | {'seconds':>8} | {'× anchor':>8} |")
    print(f"|{'-' * 34}|{'-' * 10}|{'-' * 10}|")
    print(row("anchor: python -c 'import torch'", anchor, anchor), flush=True)
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        args = [py, "-m", "compo_offline", "demo", f"demo.out={out}"]
        with subprocess.Popen(args, cwd=out, stdout=subprocess.PIPE, text=True) as demo:
            assert demo.stdout is not None
            for line in demo.stdout:
                stage = _STAGE.match(line)
                if stage:
                    print(row(f"stage {stage[1]}", float(stage[2]), anchor), flush=True)
        total = time.perf_counter() - start
    if demo.returncode != 0:
        raise SystemExit(f"compo demo failed (exit {demo.returncode})")
    print(row("compo demo, total", total, anchor))
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
