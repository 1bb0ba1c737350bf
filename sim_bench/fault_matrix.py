"""The fault matrix: every fault kind, injected while TVAL learns and while the driver drives.

Each kind runs once on a short closed-loop run, injected in two windows; the figures say
what the ECU flagged and how fast it fell back and recovered.

``python -m sim_bench.fault_matrix [--particles N] [--json FILE]`` runs it and prints the
table (the test ``tests/sim_bench/test_fault_matrix.py`` asserts on the same figures). For each
injection window [a, b) the figures are, from the bench's time series (what the motor
controller received and applied):

- **detected**: from a to the first tick whose ``TVAL_STATUS`` carries the kind's flag
  (:data:`FLAG`; for the command lost at the motor controller, its own fallback flag; for
  a counter jump, which costs one rejected frame and is debounced, ``TVAL_DIAG``'s
  ``RX_FAULT_COUNT`` going up);
- **ramped out**: from a to the first tick from which, until b, the torques applied are
  the driver's own (within 1 N m per wheel), or zero where the fault takes the driver's
  demand away (:data:`NO_DEMAND`): 0 when TVAL was not acting;
- **recovered**: from b to the first tick with the flag clear and the ECU in a normal mode
  (driver only or TVAL);

plus, over the whole run: ECU step errors, cycles run, the largest torque and torque step
the ECU commanded, frames from the ECU that fail their own DBC check, and the D error at
the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can
import numpy as np
import numpy.typing as npt

from sim_bench.bus_link import BusOptions
from sim_bench.cycles import DriveCycle
from sim_bench.faults import FaultSpec, parse_fault
from sim_bench.runner import RunResult, run_on_bus
from sim_bench.scenario import Scenario, load_scenario
from tval_ecu.can.dbc import CanDatabase, FrameError, load_database
from tval_ecu.config import default_config, with_particles
from tval_ecu.core.messages import Mode

NS_PER_S = 1_000_000_000

#: Base scenario (its roads, seed and vehicle), held at its starting speed (6.2 m/s, above
#: TVAL's minimum) so that the driver's demand stays the same through every fault and
#: the hand-back times are comparable; run length, and the two injection windows (s):
#: the first while the start-up learning cycle has w1 = 1 (1.30-1.79 s at 1,000
#: particles), the second once it has ended.
BASE_SCENARIO: Final = "short-mixed"
DURATION_S: Final = 9.5
WINDOWS_S: Final = ((1.7, 2.7), (6.0, 7.0))
PHASES: Final = ("learning", "driver_only")

#: Each kind as the matrix injects it: its [[fault]] keys besides kind and timing.
CASES: Final[dict[str, dict[str, Any]]] = {
    "drop": {"target": "WHEEL_SPEEDS", "rate": 1.0},
    "delay": {"target": "WHEEL_SPEEDS", "delay_ms": 100.0},
    "stuck_counter": {"target": "WHEEL_SPEEDS"},
    "counter_jump": {"target": "DRIVER_DEMAND", "jump": 5},
    "bad_crc": {"target": "WHEEL_SPEEDS"},
    "intermittent_crc": {"target": "WHEEL_SPEEDS", "every": 2},
    "stale_pair": {"target": "DRIVER_DEMAND", "lag": 1, "offset": 5.0},
    "wrong_dlc": {"target": "DRIVER_DEMAND", "dlc": 4},
    "out_of_range": {"target": "GNSS_SPEED", "signal": "SPEED"},
    "stuck_value": {"target": "WHEEL_SPEEDS"},
    "noise_burst": {"target": "WHEEL_SPEEDS", "std": 5.0},
    "gnss_outage": {},
    "wheel_sensor_dead": {"wheel": "RL"},
    "implausible_wheel": {"wheel": "RL", "omega_rad_s": 190.0},
    "brake_pressed": {"accel_m_s2": 6.0},
    "rain_flapping": {"period_ms": 200.0, "state": "snow"},
    "foreign_flood": {"frames_per_tick": 40},
    "cmd_loss_at_mcu": {},
}

#: The time series key of the flag each kind must raise (None: none expected, see
#: :data:`UNFLAGGED`).
FLAG: Final[dict[str, str | None]] = {
    "drop": "ecu_fault_wheel_speeds",
    "delay": "ecu_fault_wheel_speeds",
    "stuck_counter": "ecu_fault_wheel_speeds",
    "counter_jump": "diag_rx_fault_count",
    "bad_crc": "ecu_fault_wheel_speeds",
    "intermittent_crc": "ecu_fault_wheel_speeds",
    "stale_pair": "ecu_fault_driver_demand",
    "wrong_dlc": "ecu_fault_driver_demand",
    "out_of_range": "ecu_fault_gnss",
    "stuck_value": "ecu_fault_wheel_speeds",
    "noise_burst": "ecu_est_meas_rejected",
    "gnss_outage": "ecu_fault_gnss",
    "wheel_sensor_dead": "ecu_fault_wheel_speeds",
    "implausible_wheel": "ecu_fault_wheel_speeds",
    "brake_pressed": "ecu_brake_override",
    "rain_flapping": "ecu_est_retro_reset",
    "foreign_flood": None,
    "cmd_loss_at_mcu": "mcu_fallback",
}

#: Kinds whose fault takes the driver's demand away, or forbids drive torque (the brake
#: pedal): the fallback is no drive torque.
NO_DEMAND: Final = frozenset({"wrong_dlc", "stale_pair", "brake_pressed"})

#: Why a kind raises no flag.
UNFLAGGED: Final = {
    "foreign_flood": "foreign IDs are counted and ignored; the ECU's inputs still arrive",
}

NORMAL_MODES: Final = frozenset(
    int(m)
    for m in (
        Mode.DRIVER_ONLY,
        Mode.TVAL_ACTIVE,
        Mode.TVAL_RAMP_UP,
        Mode.TVAL_RAMP_DOWN,
        Mode.TVAL_INHIBITED,
    )
)

FloatArray = npt.NDArray[np.float64]


def case_scenario(kind: str, base: Scenario | None = None) -> Scenario:
    """The base scenario held at its starting speed, with ``kind`` injected in both windows.

    The run lasts :data:`DURATION_S`; the roads, seed and vehicle are the base's.
    """
    base = base if base is not None else load_scenario(BASE_SCENARIO)
    speed = base.cycle.speed_at(0.0)
    steady = DriveCycle(
        f"{base.cycle.name} held at {speed:.2f} m/s", (0.0, DURATION_S), (speed, speed)
    )
    faults: list[FaultSpec] = []
    for i, (a, b) in enumerate(WINDOWS_S):
        entry = {"kind": kind, "start_s": a, "duration_s": b - a, **CASES[kind]}
        faults.append(parse_fault(entry, f"matrix[{kind}][{i}]"))
    return dataclasses.replace(base, cycle=steady, duration_s=DURATION_S, faults=tuple(faults))


def _first(mask: npt.NDArray[np.bool_], start: int) -> int | None:
    hits = np.flatnonzero(mask[start:])
    return None if hits.size == 0 else start + int(hits[0])


def _ms(t: FloatArray, k: int | None, t0_s: float) -> float | None:
    return None if k is None else max(0.0, 1e3 * (float(t[k]) - t0_s))


@dataclass(frozen=True, slots=True)
class _EcuFrames:
    """What the ECU put on the bus, from the log in one pass."""

    bad_frames: int
    """ECU frames that fail their own DBC check."""
    cmd_nm: FloatArray
    """(frames, 4) torques of every TVAL_TORQUE_CMD."""
    rx_fault_count: FloatArray
    """TVAL_DIAG.RX_FAULT_COUNT as received, held between frames, at each tick's end."""


def _ecu_frames(log: Path, db: CanDatabase, t_s: FloatArray) -> _EcuFrames:
    ecu_ids = db.ids_sent_by("TVAL_ECU")
    cmd_id = db["TVAL_TORQUE_CMD"].spec.frame_id
    diag_id = db["TVAL_DIAG"].spec.frame_id
    bad_frames = 0
    torques = []
    times, counts = [0.0], [0.0]
    with can.LogReader(str(log)) as reader:
        for msg in reader:
            if msg.arbitration_id not in ecu_ids:
                continue
            try:
                signals, _ = db.by_id[msg.arbitration_id].decode(msg.data)
            except FrameError:
                bad_frames += 1
                continue
            if msg.arbitration_id == cmd_id:
                torques.append([signals[f"TORQUE_{w}"] for w in ("FL", "FR", "RL", "RR")])
            elif msg.arbitration_id == diag_id:
                value = signals["RX_FAULT_COUNT"]
                if isinstance(value, float):
                    times.append(msg.timestamp)
                    counts.append(value)
    idx = np.searchsorted(np.array(times), t_s - 1e-9, side="right") - 1
    return _EcuFrames(
        bad_frames, np.array(torques, dtype=float), np.array(counts)[np.maximum(idx, 0)]
    )


def measure(kind: str, result: RunResult, log: Path) -> dict[str, Any]:
    """The figures of the module docstring for one run of :func:`case_scenario`."""
    ts = result.timeseries
    t = ts["t_s"] - (ts["t_s"][1] - ts["t_s"][0])  # the tick's start: when it was decided
    flag_key = FLAG[kind]
    db = load_database()
    ecu = _ecu_frames(log, db, ts["t_s"])
    rx_faults = ecu.rx_fault_count
    flag: npt.NDArray[np.bool_] | None = None
    if flag_key == "diag_rx_fault_count":
        flag = np.diff(rx_faults, prepend=rx_faults[0]) > 0
    elif flag_key is not None:
        flag = np.nan_to_num(ts[flag_key].astype(float)) > 0.5
    target = 0.0 if kind in NO_DEMAND else ts["torque_driver_nm"]
    driver_like = np.all(np.abs(ts["torque_nm"] - target) <= 1.0, axis=1)
    normal = np.isin(ts["ecu_mode"], list(NORMAL_MODES))
    w1 = np.nan_to_num(ts["ecu_blend_weight"], nan=0.0)
    rows = []
    for phase, (a, b) in zip(PHASES, WINDOWS_S, strict=True):
        ka = int(np.searchsorted(t, a - 1e-9))
        kb = int(np.searchsorted(t, b - 1e-9))
        detected = None if flag is None else _first(flag[: kb + 1], ka)
        # Ramped out: driver-like from then until the window's end.
        ramp = None
        for k in range(ka, kb):
            if driver_like[k:kb].all():
                ramp = k
                break
        recovered = _first(normal if flag is None else ~flag & normal, kb)
        rows.append(
            {
                "phase": phase,
                "w1_at_start": float(w1[max(ka - 1, 0)]),
                "detected_ms": _ms(t, detected, a),
                "ramped_out_ms": _ms(t, ramp, a),
                "recovered_ms": _ms(t, recovered, b),
            }
        )
    cmd_nm = ecu.cmd_nm
    step_nm = np.abs(np.diff(cmd_nm, axis=0)).max() if len(cmd_nm) > 1 else 0.0
    bus = result.summary["bus"]
    d_rel = ts["est_peak_mu"][-1] / ts["peak_mu"][-1] - 1.0
    return {
        "kind": kind,
        "target": result.summary["bus"]["faults"][0]["target"],
        "flag": flag_key,
        "windows": rows,
        "frames_affected": [f["frames_affected"] for f in bus["faults"]],
        "ecu_step_errors": bus["ecu_step_errors"],
        "ecu_cycles": bus["ecu_cycles"],
        "ecu_frames_failing_dbc": ecu.bad_frames,
        "ecu_frames_non_finite": int(np.count_nonzero(~np.isfinite(cmd_nm))),
        "cmd_abs_max_nm": float(np.max(np.abs(cmd_nm))) if cmd_nm.size else 0.0,
        "cmd_step_max_nm": float(step_nm),
        "applied_abs_max_nm": float(np.max(np.abs(ts["torque_nm"]))),
        "d_error_end_pct": None if not math.isfinite(d_rel) else 100.0 * float(d_rel),
        "frames_logged_equal_sent": bus.get("frames_lost") == 0,
    }


def run_case(kind: str, particles: int, out_dir: Path) -> dict[str, Any]:
    """Run one kind of the matrix (bus log under ``out_dir``) and measure it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log = out_dir / f"{kind}.log"
    scenario = case_scenario(kind)
    config = with_particles(default_config(scenario.vehicle), particles)
    result = run_on_bus(scenario, BusOptions(log_path=log, ecu_config=config))
    return measure(kind, result, log)


def _cell(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f}"


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown table: kind x phase -> detected, ramped out, recovered (ms)."""
    lines = [
        "| fault (target) | phase | w1 at start | detected (ms) | ramped out (ms) | "
        "recovered (ms) | D error at end (%) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for w in r["windows"]:
            d = r["d_error_end_pct"]
            lines.append(
                f"| {r['kind']} ({r['target']}) | {w['phase']} | {w['w1_at_start']:.2f} | "
                f"{_cell(w['detected_ms']) if r['flag'] else 'not flagged'} | "
                f"{_cell(w['ramped_out_ms'])} | {_cell(w['recovered_ms'])} | "
                f"{'-' if d is None else f'{d:+.1f}'} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the whole matrix and print its table (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m sim_bench.fault_matrix")
    parser.add_argument("--particles", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=Path("out/fault-matrix"))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--kinds", nargs="*", default=list(CASES), choices=list(CASES))
    args = parser.parse_args(argv)
    rows = [run_case(kind, args.particles, args.out) for kind in args.kinds]
    print(format_table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
