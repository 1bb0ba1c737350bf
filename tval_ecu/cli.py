"""``tval-ecu``: the ECU's command line.

For now it checks and shows the configuration the ECU would run with; the CAN runtime
(``tval-ecu --interface ... --channel ...``) arrives with the CAN/runtime issue.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.vehicle import VehicleConfigError, load_vehicle


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tval-ecu", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    params = sub.add_parser(
        "params", help="load and check a vehicle data file; print it with derived figures as JSON"
    )
    params.add_argument(
        "--vehicle", type=Path, default=None, help="vehicle TOML (default: built-in sedan)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (2 for a bad configuration)."""
    args = _parser().parse_args(argv)
    try:
        vehicle = load_vehicle(args.vehicle)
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


if __name__ == "__main__":
    raise SystemExit(main())
