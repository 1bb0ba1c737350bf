"""Vehicle parameters: the one data file both the bench and the ECU read.

The file is TOML with the tables ``mass``, ``geometry``, ``wheel``, ``suspension``,
``aero`` and ``motor`` (see ``tval_ecu/data/vehicle_sedan.toml``). Every entry is
required, every value must be a finite number, and unknown tables or keys are refused,
so a typo cannot silently leave a default in place.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from tval_ecu.tomlfile import read_toml

#: Gravitational acceleration (m/s^2).
GRAVITY_M_S2 = 9.81


class VehicleConfigError(ValueError):
    """A vehicle data file or override that cannot be used, with the offending field."""


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Physical parameters of the car (SI units, per wheel or per corner where stated)."""

    label: str
    mass_kg: float
    pitch_inertia_kg_m2: float
    wheelbase_m: float
    cog_to_front_axle_m: float
    cog_height_m: float
    radius_m: float
    inertia_kg_m2: float
    rolling_resistance_coeff: float
    spring_front_n_m: float
    spring_rear_n_m: float
    damper_front_n_s_m: float
    damper_rear_n_s_m: float
    anti_dive_front_frac: float
    anti_squat_rear_frac: float
    air_density_kg_m3: float
    drag_area_m2: float
    max_drive_torque_nm: float
    max_brake_torque_nm: float
    max_torque_rate_nm_s: float
    regen_efficiency: float

    @property
    def cog_to_rear_axle_m(self) -> float:
        """Distance b from the CoG to the rear axle (m), b = l - a."""
        return self.wheelbase_m - self.cog_to_front_axle_m

    @property
    def static_axle_loads_n(self) -> tuple[float, float]:
        """Static normal loads (front, rear) per axle (N): m g b / l and m g a / l."""
        w = self.mass_kg * GRAVITY_M_S2
        return (
            w * self.cog_to_rear_axle_m / self.wheelbase_m,
            w * self.cog_to_front_axle_m / self.wheelbase_m,
        )

    def with_overrides(
        self, overrides: Mapping[str, Any], where: str = "[vehicle]"
    ) -> VehicleParams:
        """Return a copy with some fields replaced, checked like the data file."""
        known = {f.name for f in dataclasses.fields(self)} - {"label"}
        values: dict[str, Any] = {}
        for key, value in overrides.items():
            if key not in known:
                raise VehicleConfigError(
                    f"{where}: unknown key {key!r}; allowed keys: {', '.join(sorted(known))}"
                )
            values[key] = _number(value, f"{where}.{key}")
        new = dataclasses.replace(self, **values)
        new.validate(where)
        return new

    def validate(self, where: str = "vehicle") -> None:
        """Check ranges that the physics needs; raise :class:`VehicleConfigError`."""
        positive = (
            "mass_kg",
            "pitch_inertia_kg_m2",
            "wheelbase_m",
            "cog_height_m",
            "radius_m",
            "inertia_kg_m2",
            "spring_front_n_m",
            "spring_rear_n_m",
            "max_drive_torque_nm",
            "max_brake_torque_nm",
            "max_torque_rate_nm_s",
        )
        non_negative = (
            "rolling_resistance_coeff",
            "damper_front_n_s_m",
            "damper_rear_n_s_m",
            "anti_dive_front_frac",
            "anti_squat_rear_frac",
            "air_density_kg_m3",
            "drag_area_m2",
        )
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "label" and not (isinstance(value, int | float) and math.isfinite(value)):
                raise VehicleConfigError(f"{where}.{f.name} = {value!r} must be a finite number")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise VehicleConfigError(f"{where}.{name} = {getattr(self, name)} must be > 0")
        for name in non_negative:
            if not getattr(self, name) >= 0.0:
                raise VehicleConfigError(f"{where}.{name} = {getattr(self, name)} must be >= 0")
        if not 0.0 < self.cog_to_front_axle_m < self.wheelbase_m:
            raise VehicleConfigError(
                f"{where}.cog_to_front_axle_m = {self.cog_to_front_axle_m} must lie inside "
                f"(0, wheelbase_m = {self.wheelbase_m})"
            )
        for name in ("anti_dive_front_frac", "anti_squat_rear_frac"):
            if getattr(self, name) > 1.0:
                raise VehicleConfigError(f"{where}.{name} = {getattr(self, name)} must be <= 1")
        if not 0.0 <= self.regen_efficiency <= 1.0:
            raise VehicleConfigError(
                f"{where}.regen_efficiency = {self.regen_efficiency} must lie in [0, 1]"
            )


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


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise VehicleConfigError(f"{where} = {value!r} must be a number")
    number = float(value)
    if not math.isfinite(number):
        raise VehicleConfigError(f"{where} = {value!r} must be finite")
    return number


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
            values[key] = _number(section[key], f"{where}: [{table}].{key}")
    params = VehicleParams(label=label, **values)
    params.validate(where)
    return params


def default_vehicle_path() -> Path:
    """Path of the built-in vehicle data file."""
    return Path(str(resources.files("tval_ecu") / "data" / "vehicle_sedan.toml"))


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Load and check a vehicle data file (the built-in sedan when ``path`` is None)."""
    file = Path(path) if path is not None else default_vehicle_path()
    data = read_toml(file, VehicleConfigError, "vehicle file")
    return parse_vehicle(data, where=str(file))
