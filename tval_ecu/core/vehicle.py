"""The car as the ECU and the bench model it: :class:`VehicleParams` and its checks.

The parameters come from a vehicle data file, which :mod:`tval_ecu.vehicle` (outside the
core) reads; this module only holds and checks them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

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
        self, overrides: Mapping[str, float], where: str = "[vehicle]"
    ) -> VehicleParams:
        """Return a copy with some fields replaced, checked like the data file.

        Parameters
        ----------
        overrides
            Field name -> value (SI units, as the field's name says). Values read from a
            file are checked as numbers first (:func:`tval_ecu.vehicle.override_vehicle`).
        where
            The table, for the messages (``"vehicle"``).

        Raises
        ------
        VehicleConfigError
            An unknown field (the message lists the allowed ones), or a value that
            :meth:`validate` refuses.
        """
        for key in overrides:
            if key not in NUMBER_FIELDS:
                raise VehicleConfigError(
                    f"{where}: unknown key {key!r}; allowed keys: "
                    f"{', '.join(sorted(NUMBER_FIELDS))}"
                )
        values: dict[str, Any] = dict(overrides)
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
        for name in NUMBER_FIELDS:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise VehicleConfigError(f"{where}.{name} = {value!r} must be a finite number")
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


#: The numeric fields of :class:`VehicleParams` (every field but ``label``), in order.
NUMBER_FIELDS: Final = tuple(f.name for f in dataclasses.fields(VehicleParams) if f.name != "label")
