"""The vehicle data file: the one file both the bench and the ECU read the car from.

It is read here, at the edge; what it gives, :class:`~tval_ecu.core.vehicle.VehicleParams`,
lives in the core. The file is TOML with the tables ``mass``, ``geometry``, ``wheel``,
``suspension``, ``aero`` and ``motor`` (see ``tval_ecu/data/vehicle_sedan.toml``). Every
entry is required, every value must be a finite number, and unknown tables or keys are
refused, so a typo cannot silently leave a default in place.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from tval_ecu.core.vehicle import NUMBER_FIELDS, VehicleConfigError, VehicleParams
from tval_ecu.tomlfile import parse_number, read_toml

_TABLES: dict[str, tuple[str, ...]] = {
    "mass": ("mass_kg", "pitch_inertia_kg_m2"),
    "geometry": ("wheelbase_m", "cog_to_front_axle_m", "cog_height_m"),
    "wheel": ("radius_m", "inertia_kg_m2", "rolling_resistance_coeff"),
    "suspension": (
        "spring_front_n_m",
        "spring_rear_n_m",
        "damper_front_n_s_m",
        "damper_rear_n_s_m",
        "anti_dive_front_frac",
        "anti_squat_rear_frac",
    ),
    "aero": ("air_density_kg_m3", "drag_area_m2"),
    "motor": (
        "max_drive_torque_nm",
        "max_brake_torque_nm",
        "max_torque_rate_nm_s",
        "regen_efficiency",
    ),
}


def parse_vehicle(data: Mapping[str, Any], where: str = "vehicle") -> VehicleParams:
    """Build :class:`VehicleParams` from the parsed TOML tables of a vehicle file."""
    allowed_top = {"label", *_TABLES}
    for key in data:
        if key not in allowed_top:
            raise VehicleConfigError(
                f"{where}: unknown entry {key!r}; allowed: {', '.join(sorted(allowed_top))}"
            )
    label = data.get("label")
    if not isinstance(label, str) or not label:
        raise VehicleConfigError(f"{where}.label is missing or not a string")
    values: dict[str, float] = {}
    for table, keys in _TABLES.items():
        section = data.get(table)
        if not isinstance(section, Mapping):
            raise VehicleConfigError(f"{where}: table [{table}] is missing")
        for key in section:
            if key not in keys:
                raise VehicleConfigError(
                    f"{where}: unknown key [{table}].{key}; allowed: {', '.join(keys)}"
                )
        for key in keys:
            if key not in section:
                raise VehicleConfigError(f"{where}: [{table}].{key} is missing")
            values[key] = parse_number(
                section[key], f"{where}: [{table}].{key}", VehicleConfigError
            )
    params = VehicleParams(label=label, **values)
    params.validate(where)
    return params


def override_vehicle(
    vehicle: VehicleParams, overrides: Mapping[str, Any], where: str = "[vehicle]"
) -> VehicleParams:
    """``vehicle`` with the entries of a file's ``[vehicle]`` table replaced.

    Parameters
    ----------
    vehicle
        The car the overrides apply to.
    overrides
        The table as parsed: field name -> number (SI units, as the field's name says).
    where
        The table, for the messages (``"vehicle"``).

    Returns
    -------
    VehicleParams
        The new car, checked like the data file.

    Raises
    ------
    VehicleConfigError
        The first bad entry in the table's order: an unknown key (allowed ones listed),
        a value that is not a finite number, or a car that :meth:`VehicleParams.validate`
        refuses.
    """
    numbers: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in NUMBER_FIELDS:
            numbers[key] = value  # refused by with_overrides, after the keys before it
            break
        numbers[key] = parse_number(value, f"{where}.{key}", VehicleConfigError)
    return vehicle.with_overrides(numbers, where)


def default_vehicle_path() -> Path:
    """Path of the built-in vehicle data file."""
    return Path(str(resources.files("tval_ecu") / "data" / "vehicle_sedan.toml"))


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Load and check a vehicle data file (the built-in sedan when ``path`` is None)."""
    file = Path(path) if path is not None else default_vehicle_path()
    data = read_toml(file, VehicleConfigError, "vehicle file")
    return parse_vehicle(data, where=str(file))
