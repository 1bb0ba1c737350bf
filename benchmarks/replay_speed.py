"""Benchmark: replay speed, simulated seconds per wall-clock second.

Replays the committed reference trace (``tests/data/reference.log.gz``) and any traces
given on the command line, each with ``--check``, and prints the speed and whether the
outputs were identical. A 400 s trace with 10,000 particles comes from
``tval-bench run --scenario eudc-mixed --out out/eudc-mixed`` (its ``bus.log``).

Run: ``.venv/bin/python benchmarks/replay_speed.py [out/eudc-mixed/bus.log ...]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sim_bench.replay import read_side_file, replay
from tval_ecu.can.dbc import load_database
from tval_ecu.can.trace import read_trace
from tval_ecu.config import default_config

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "data" / "reference.log.gz"


def main() -> int:
    """Replay each trace and print its speed."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("traces", nargs="*", type=Path)
    args = parser.parse_args()
    db = load_database()
    for path in [REFERENCE, *args.traces]:
        config = read_side_file(path) or default_config()
        t0 = time.perf_counter()
        trace = read_trace(path, db)
        t1 = time.perf_counter()
        result = replay(trace, db, config, check=True)
        t2 = time.perf_counter()
        s = result.summary
        sim_s = s["ecu_cycles"] * config.period_ns / 1e9
        print(
            f"{path.name}: {sim_s:.1f} s simulated, N = {s['particles']}: read {t1 - t0:.2f} s, "
            f"replay {t2 - t1:.2f} s = {sim_s / (t2 - t1):.1f} simulated s per wall s; "
            f"{'identical' if s['identical'] else 'DIFFERENT: ' + str(s['first_divergence'])}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
