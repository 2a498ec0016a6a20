"""Start-up cost of the command line and of the package, against a bare interpreter, in one run.

Each round runs the three commands in turn (interleaved, so a change in the machine's load hits
all three alike); the figures are medians over the rounds of the wall time of a fresh process:

    python benchmarks/startup.py --rounds 20

Targets (issue: lazy imports): ``vservo --help`` within 0.3 s and ``import vservo`` within 0.5 s of
``python -c pass``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "vservo --help": [sys.executable, "-m", "vservo", "--help"],
    "import vservo": [sys.executable, "-c", "import vservo"],
}
TARGETS_S = {"vservo --help": 0.3, "import vservo": 0.5}


def wall_time(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    for cmd in COMMANDS.values():  # warm the file cache and any bytecode compilation
        wall_time(cmd)
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.rounds):
        for name, cmd in COMMANDS.items():
            times[name].append(wall_time(cmd))
    base = statistics.median(times["python -c pass"])
    print(f"{'command':<16} {'median s':>9} {'over pass s':>12} {'target s':>9}  ({args.rounds} interleaved rounds)")
    ok = True
    for name, ts in times.items():
        med = statistics.median(ts)
        target = TARGETS_S.get(name)
        over = med - base
        mark = "" if target is None else ("ok" if over <= target else "OVER")
        ok &= target is None or over <= target
        print(f"{name:<16} {med:>9.3f} {over:>12.3f} {'' if target is None else f'{target:.1f}':>9}  {mark}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
