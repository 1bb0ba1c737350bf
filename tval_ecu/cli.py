"""``tval-ecu``: run the torque-vectoring ECU on a CAN bus, or check its configuration.

``tval-ecu --interface socketcan --channel vcan0`` runs the ECU in real time on the
wall clock until Ctrl-C, SIGTERM or ``--duration``; ``tval-ecu params`` prints the vehicle
data it would use; ``tval-ecu timing`` times the real cycle per stage on a recorded trace.
Exit codes: 0 done, 2 bad input (configuration, DBC, trace, option values, output
paths: one line ``tval-ecu: error: ...`` naming it, before anything runs), 3 bus not
available, 141 stdout's reader went away (``tval-ecu params | head``: no traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from tval_ecu.can.bus import BusOpenError, add_bus_arguments
from tval_ecu.can.dbc import DbcError, load_database
from tval_ecu.can.trace import TraceError, add_max_gap_argument, read_trace, skipped_text
from tval_ecu.cli_args import (
    ArgumentError,
    add_policy_argument,
    check_output_file,
    quiet_broken_pipe,
    stop_on_signals,
)
from tval_ecu.config import (
    EcuConfigError,
    dbc_to_load,
    load_config,
    parse_policy,
    with_particles,
    with_policy,
    with_rate,
)
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.vehicle import VehicleConfigError
from tval_ecu.runtime.app import EcuSetupError, check_torque_limits
from tval_ecu.runtime.realtime import run_ecu_realtime
from tval_ecu.runtime.timing import (
    DEFAULT_WARMUP,
    TimingError,
    builtin_trace_path,
    format_report,
    run_timing,
    timing_report,
)
from tval_ecu.vehicle import load_vehicle
from tval_ecu.version import version_text

NS_PER_S = 1_000_000_000


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tval-ecu",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=version_text())
    add_bus_arguments(parser)
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="ECU configuration TOML (see tval_ecu/config.py; default: built-in values)",
    )
    parser.add_argument(
        "--dbc",
        type=Path,
        default=None,
        help="DBC file (default: the config's, then $TVAL_DBC, then the packaged tval.dbc)",
    )
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument(
        "--particles",
        type=int,
        default=None,
        help="particles of the estimator (default: the config's, 10000); fewer is faster",
    )
    add_policy_argument(parser)
    sub = parser.add_subparsers(dest="command", required=False)
    params = sub.add_parser(
        "params", help="load and check a vehicle data file; print it with derived figures as JSON"
    )
    params.add_argument(
        "--vehicle", type=Path, default=None, help="vehicle TOML (default: built-in sedan)"
    )
    timing = sub.add_parser(
        "timing",
        help="time the real ECU cycle per stage on recorded inputs (median, p99, p99.9, max)",
    )
    timing.add_argument(
        "--particles",
        dest="timing_particles",
        type=int,
        default=None,
        help="particles of the estimator (default: the config's, 10000)",
    )
    timing.add_argument(
        "--rate-hz", type=float, default=None, help="cycle rate (default: the config's, 100)"
    )
    timing.add_argument(
        "--trace",
        type=Path,
        default=None,
        help="CAN log whose ECU inputs drive the cycle (default: built-in eudc-mixed, 100 s)",
    )
    add_max_gap_argument(timing)
    timing.add_argument(
        "--cycles", type=int, default=None, help="cycles measured (default: the whole trace)"
    )
    timing.add_argument(
        "--warmup", type=int, default=DEFAULT_WARMUP, help="cycles run first, not measured"
    )
    timing.add_argument(
        "--realtime",
        action="store_true",
        help="run on the fixed-rate scheduler and the wall clock; report the start jitter",
    )
    timing.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="run the trace this many times; report all runs' cycles, each run's total "
        "and each cycle's shortest run (its cost without the machine's noise)",
    )
    timing.add_argument("--json", type=Path, default=None, help="also write the report here")
    return parser


def _timing(args: argparse.Namespace) -> int:
    particles = args.timing_particles if args.timing_particles is not None else args.particles
    try:
        if args.cycles is not None and args.cycles < 1:
            raise TimingError(f"--cycles {args.cycles} must be >= 1")
        if args.warmup < 0:
            raise TimingError(f"--warmup {args.warmup} must be >= 0")
        if args.repeat < 1:
            raise TimingError(f"--repeat {args.repeat} must be >= 1")
        if args.json is not None:
            check_output_file(args.json, "--json", parents_created=False)
        config = with_rate(with_particles(load_config(args.config), particles), args.rate_hz)
        if args.tval_policy is not None:
            config = with_policy(config, parse_policy(args.tval_policy, "--tval-policy"))
        db = load_database(dbc_to_load(args.dbc, config))
        trace_path = args.trace if args.trace is not None else builtin_trace_path()
        trace = read_trace(trace_path, db, max_gap_s=args.max_gap_s)
        if trace.skipped_lines:
            print(f"tval-ecu: warning: {skipped_text(trace)}", file=sys.stderr)
        results = [
            run_timing(db, config, trace, args.cycles, args.warmup, args.realtime)
            for _ in range(args.repeat)
        ]
    except (EcuConfigError, DbcError, TimingError, TraceError, EcuSetupError, ArgumentError) as exc:
        print(f"tval-ecu: error: {exc}", file=sys.stderr)
        return 2
    report = timing_report(results)
    report["trace"] = str(trace_path)
    report["trace_skipped_lines"] = trace.skipped_lines
    print(format_report(report))
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    return 0


def _params(vehicle_path: Path | None) -> int:
    try:
        vehicle = load_vehicle(vehicle_path)
    except VehicleConfigError as exc:
        print(f"tval-ecu: error: {exc}", file=sys.stderr)
        return 2
    front_n, rear_n = vehicle.static_axle_loads_n
    report = {
        "vehicle": dataclasses.asdict(vehicle),
        "derived": {
            "cog_to_rear_axle_m": vehicle.cog_to_rear_axle_m,
            "static_front_axle_load_n": front_n,
            "static_rear_axle_load_n": rear_n,
            "static_front_share": front_n / (front_n + rear_n),
        },
        "prior_box": dict(PRIOR_BOX),
    }
    print(json.dumps(report, indent=2))
    return 0


def check_duration(duration_s: float, period_ns: int) -> int:
    """``--duration`` in whole nanoseconds: finite, at least one ECU period.

    Parameters
    ----------
    duration_s
        The duration given (s).
    period_ns
        The ECU's period (ns); the ECU runs ``duration // period`` cycles.

    Returns
    -------
    int
        The duration (ns).

    Raises
    ------
    ArgumentError
        Not finite (inf, nan, or too large for the nanosecond clock), or shorter than one
        period (no cycle would run).
    """
    duration_ns = duration_s * NS_PER_S
    if not math.isfinite(duration_ns):
        raise ArgumentError(f"--duration {duration_s!r} must be a finite number of seconds")
    if duration_ns < period_ns:
        raise ArgumentError(
            f"--duration {duration_s!r} must be at least one ECU period "
            f"({period_ns / NS_PER_S:g} s): the ECU runs duration // period cycles"
        )
    return round(duration_ns)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (module docstring)."""
    try:
        return _main(argv)
    except BrokenPipeError:
        return quiet_broken_pipe()


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "params":
        return _params(args.vehicle)
    if args.command == "timing":
        return _timing(args)
    try:
        config = with_particles(load_config(args.config), args.particles)
        if args.tval_policy is not None:
            config = with_policy(config, parse_policy(args.tval_policy, "--tval-policy"))
        duration_ns = (
            None if args.duration is None else check_duration(args.duration, config.period_ns)
        )
        db = load_database(dbc_to_load(args.dbc, config))
        check_torque_limits(db, config)  # before the bus is opened
    except (EcuConfigError, DbcError, ArgumentError, EcuSetupError) as exc:
        print(f"tval-ecu: error: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def _running() -> None:
        # Once the bus is open and the ECU built: a bus that cannot be opened gives its one
        # error line only.
        print(
            f"tval-ecu: running on {args.interface}:{args.channel}, period "
            f"{config.period_ns / 1e6:g} ms (Ctrl-C to stop)",
            file=sys.stderr,
            flush=True,
        )

    try:
        with stop_on_signals(stop):
            result = run_ecu_realtime(
                db, config, args.interface, args.channel, stop, duration_ns, on_ready=_running
            )
    except BusOpenError as exc:
        print(f"tval-ecu: error: {exc}", file=sys.stderr)
        return 3
    except EcuSetupError as exc:
        print(f"tval-ecu: error: {exc}", file=sys.stderr)
        return 2
    c = result.counters
    print(
        json.dumps(
            {
                "cycles": result.loop.cycles,
                "overruns": result.loop.overruns,
                "missed_deadlines": result.loop.missed_deadlines,
                "run_s": (result.loop.stop_ns - result.loop.start_ns) / 1e9,
                "frames_received": c.frames_received,
                "frames_sent": c.frames_sent,
                "send_errors": c.send_errors,
                "rx_fault_count": result.rx_fault_count,
                "unknown_frames": result.unknown_frames,
                "cycle_wall_us_max": c.cycle_wall_ns_max / 1e3,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
