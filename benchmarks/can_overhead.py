"""Benchmark: a lock-step bench run with the driver-only ECU, and the ECU cycle's CAN cost.

Prints (and with ``--json FILE`` writes):

1. wall time of ``tval-bench run --scenario S --particles N`` (lock-step, internal ECU with
   driver-only arbitration, bus log, no plots) and, in the same process, of the same
   scenario with ``--ecu none``;
2. the ECU's measured cost per cycle, split into bus I/O (python-can recv/send), codec
   and monitor (decode, E2E checks, encode), and the pure step;
3. the same cycle's decode + encode work done by tval's compiled codec and by cantools'
   generic ``Message.decode``/``encode`` (with its profile-2 CRC helper), on the frames
   the ECU really received and sent in that run.

Run: ``.venv/bin/python benchmarks/can_overhead.py [--scenario eudc-mixed]``. Figures
depend on the machine; compare only numbers printed by one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.autosar import compute_profile2_crc

from sim_bench.runner import run_offline
from sim_bench.scenario import load_scenario
from tval_ecu.can.dbc import DEFAULT_DBC_PATH, load_database
from tval_ecu.runtime.app import ECU_NODE

REPO = Path(__file__).resolve().parents[1]


def _cli_run(scenario: str, out: Path, particles: int) -> tuple[float, dict[str, Any]]:
    cmd = [
        str(REPO / ".venv" / "bin" / "tval-bench"),
        "run",
        "--scenario",
        scenario,
        "--out",
        str(out),
        "--no-plots",
        "--quiet",
        "--particles",
        str(particles),
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=REPO)
    wall = time.perf_counter() - t0
    return wall, json.loads((out / "summary.json").read_text())


def _codec_comparison(log: Path, cycles: int) -> dict[str, float]:
    db = load_database()
    ctdb: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    # Group by cycle (10 ms): what the ECU decoded (bench frames) and encoded (its own).
    ecu_tx = db.ids_sent_by(ECU_NODE)
    by_cycle: dict[int, tuple[list[can.Message], list[can.Message]]] = {}
    for m in frames:
        k = round(m.timestamp * 100)
        rx, tx = by_cycle.setdefault(k, ([], []))
        (tx if m.arbitration_id in ecu_tx else rx).append(m)
    sample = [by_cycle[k] for k in sorted(by_cycle)[:cycles]]

    def tval() -> None:
        for rx, tx in sample:
            for m in rx:
                codec = db.by_id[m.arbitration_id]
                codec.decode(m.data)
            for m in tx:
                codec = db.by_id[m.arbitration_id]
                values, counter = codec.decode(m.data)
                codec.encode(values, counter or 0)

    tx_values = [
        [
            (ctdb.get_message_by_frame_id(m.arbitration_id), db.by_id[m.arbitration_id], m)
            for m in tx
        ]
        for _, tx in sample
    ]

    def generic() -> None:
        for (rx, _), txs in zip(sample, tx_values, strict=True):
            for m in rx:
                msg = ctdb.get_message_by_frame_id(m.arbitration_id)
                msg.decode(m.data, decode_choices=False)
                compute_profile2_crc(bytes(m.data), db.by_id[m.arbitration_id].spec.data_id or 0)
            for msg, codec, m in txs:
                values = msg.decode(m.data, decode_choices=False)
                data = bytearray(msg.encode(values, strict=True))
                if codec.spec.data_id is not None:
                    crc = compute_profile2_crc(bytes(data), codec.spec.data_id)
                    data[0] = crc if crc is not None else 0

    # Encoding needs values: both sides decode the frame first, and that decode is
    # subtracted, so the figures are decode(rx) + encode(tx) per cycle.
    def tval_tx_decode_only() -> None:
        for _, tx in sample:
            for m in tx:
                db.by_id[m.arbitration_id].decode(m.data)

    def generic_tx_decode_only() -> None:
        for txs in tx_values:
            for msg, _, m in txs:
                msg.decode(m.data, decode_choices=False)

    def timed(fn: Any) -> float:
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter_ns()
            fn()
            best = min(best, time.perf_counter_ns() - t0)
        return best / len(sample) / 1e3

    t = timed(tval) - timed(tval_tx_decode_only)
    g = timed(generic) - timed(generic_tx_decode_only)
    n_rx = sum(len(rx) for rx, _ in sample) / len(sample)
    n_tx = sum(len(tx) for _, tx in sample) / len(sample)
    return {
        "cycles_sampled": len(sample),
        "rx_frames_per_cycle": n_rx,
        "tx_frames_per_cycle": n_tx,
        "tval_codec_us_per_cycle": t,
        "cantools_generic_us_per_cycle": g,
        "speedup": g / t,
    }


def main() -> int:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="eudc-mixed")
    parser.add_argument(
        "--particles", type=int, default=10_000, help="particles of the ECU's estimator"
    )
    parser.add_argument("--cycles", type=int, default=5000, help="cycles in the codec comparison")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        wall, summary = _cli_run(args.scenario, out, args.particles)
        offline = run_offline(load_scenario(args.scenario))
        codec = _codec_comparison(out / "bus.log", args.cycles)
    bus = summary["bus"]
    figures = {
        "scenario": args.scenario,
        "cli_wall_s": wall,
        "sim_loop_wall_s": summary["wall_s"],
        "sim_s": summary["sim_s"],
        "real_time_factor": summary["sim_s"] / summary["wall_s"],
        "offline_ecu_none_sim_loop_wall_s": offline.summary["wall_s"],
        "speed_error_max_kmh": summary["speed_error_max_kmh"],
        "ecu_cycles": bus["ecu_cycles"],
        "frames_logged": bus["frames_logged"],
        "ecu_bus_io_us_per_cycle": bus["ecu_bus_io_us_per_cycle"],
        "ecu_codec_us_per_cycle": bus["ecu_codec_us_per_cycle"],
        "ecu_step_us_per_cycle": bus["ecu_step_us_per_cycle"],
        "ecu_cycle_wall_us_max": bus["ecu_cycle_wall_us_max"],
        "codec_comparison": codec,
    }
    print(
        f"tval-bench run --scenario {args.scenario} --particles {args.particles} "
        "(lock-step, driver-only arbitration, bus log):"
    )
    print(
        f"  whole command {wall:.2f} s; simulation loop {summary['wall_s']:.2f} s "
        f"({figures['real_time_factor']:.1f}x real time)"
    )
    print(f"  same scenario with --ecu none, same process: {offline.summary['wall_s']:.2f} s")
    print(
        f"ECU cycle, mean over {bus['ecu_cycles']} cycles (us): bus I/O "
        f"{bus['ecu_bus_io_us_per_cycle']:.1f}, codec+monitor {bus['ecu_codec_us_per_cycle']:.1f}, "
        f"step {bus['ecu_step_us_per_cycle']:.1f}; worst cycle {bus['ecu_cycle_wall_us_max']:.0f}"
    )
    print(
        f"decode+encode per cycle ({codec['rx_frames_per_cycle']:.2f} rx, "
        f"{codec['tx_frames_per_cycle']:.2f} tx frames): tval compiled "
        f"{codec['tval_codec_us_per_cycle']:.1f} us, cantools generic "
        f"{codec['cantools_generic_us_per_cycle']:.1f} us ({codec['speedup']:.1f}x)"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
