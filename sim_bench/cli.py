"""``tval-bench``: the bench's command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from sim_bench.cycles import CycleError
from sim_bench.report import write_run
from sim_bench.runner import run_offline
from sim_bench.scenario import ScenarioError, builtin_scenarios, load_scenario
from tval_ecu.vehicle import VehicleConfigError

#: ECU modes of ``tval-bench run``; the CAN-connected ones arrive with the ECU runtime.
ECU_MODES = ("none",)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tval-bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario on the bench and write its results")
    run.add_argument(
        "--scenario", required=True, help="built-in scenario name or path to a .toml file"
    )
    run.add_argument(
        "--ecu",
        choices=ECU_MODES,
        default="none",
        help="none: the driver's torques go straight to the plant (no ECU in the loop)",
    )
    run.add_argument("--out", type=Path, required=True, help="output folder")
    run.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    run.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    sub.add_parser("scenarios", help="list the built-in scenarios")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for bad input)."""
    args = _parser().parse_args(argv)
    if args.command == "scenarios":
        print("\n".join(builtin_scenarios()))
        return 0
    try:
        scenario = load_scenario(args.scenario)
    except (ScenarioError, CycleError, VehicleConfigError) as exc:
        print(f"tval-bench: error: {exc}", file=sys.stderr)
        return 2
    result = run_offline(scenario, progress=not args.quiet and sys.stderr.isatty())
    files = write_run(result, args.out, plots=not args.no_plots)
    if not args.quiet:
        s = result.summary
        print(
            f"{scenario.name}: {s['sim_s']:.1f} s simulated in {s['wall_s']:.2f} s "
            f"({s['real_time_factor']:.0f}x real time); speed error max "
            f"{s['speed_error_max_kmh']:.2f} km/h; mean power {s['mean_power_kw']:.2f} kW "
            f"({s['mean_power_regen_kw']:.2f} kW with regeneration)"
        )
        print(f"wrote {len(files)} files to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
