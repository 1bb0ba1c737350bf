"""The scenario's ``[plant]`` table: how the bench's car differs from what the ECU believes.

.. code-block:: toml

    [plant]
    mass_scale = 1.08          # the plant's value = the ECU vehicle file's value x scale
    inertia_scale = 1.1        # pitch and wheel inertias
    wheel_inertia_scale = 1.0  # the wheels' alone (default: inertia_scale)
    cog_height_scale = 1.1
    wheel_radius_scale = 1.004 # effective rolling radius
    tyre = "own"               # "own" (sim_bench.tyre) or "shared" (the ECU's formula)
    load_sensitivity = 0.15    # fractional change of D per unit relative Fz change
    stiffness_load_sensitivity = 0.16  # the same for the slip stiffness Kx / Fz
    relaxation_length_m = 0.4  # first-order slip relaxation (0: none)
    wheel_encoder_teeth = 48   # toothed wheel-speed encoder (0: ideal sensor)
    wheel_encoder_method = "count"  # or "edge_timing" (what ABS units do)
    wheel_speed_bias_pct = 0.3 # standard deviation of a fixed scale error per wheel
    wheel_speed_noise_corr_s = 0.0  # first-order Gauss-Markov noise (0: white)
    gnss_latency_ms = 100.0    # the GNSS speed is that of this long ago
    gnss_noise_corr_s = 0.0
    can_delay_ms = 2.0         # the ECU's command acts this long after its cycle
    can_jitter_ms = 2.0        # plus 0..jitter, drawn per cycle from the seed
    motor_max_power_kw = 75.0  # per motor, driving (absent: no limit)
    motor_time_constant_ms = 5.0  # first-order torque response (0: immediate)
    slip_limit = 0.2           # the motor controller's wheel-slip limiter (0: none)

Every key is optional; the defaults are the identity (the scales 1, the ECU's tyre, ideal
sensors, no delay, no limiter), so a table that sets nothing runs exactly as a scenario
without one: the paper's idealised case. The ECU learns nothing of this table; it keeps
reading its own vehicle file (and the scenario's ``[vehicle]`` overrides, which describe
the car both believe in).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Final

from tval_ecu.core.vehicle import GRAVITY_M_S2, VehicleParams

#: Tyre models of the plant.
TYRE_MODELS: Final = ("shared", "own")
#: How the wheel-speed encoder turns teeth into a speed.
ENCODER_METHODS: Final = ("count", "edge_timing")

#: Allowed range of each number (inclusive).
RANGES: Final[dict[str, tuple[float, float]]] = {
    "mass_scale": (0.7, 1.5),
    "inertia_scale": (0.5, 2.0),
    "wheel_inertia_scale": (0.5, 2.0),
    "cog_height_scale": (0.7, 1.5),
    "wheel_radius_scale": (0.95, 1.05),
    "load_sensitivity": (0.0, 0.5),
    "stiffness_load_sensitivity": (-0.5, 1.0),
    "relaxation_length_m": (0.0, 2.0),
    "wheel_encoder_teeth": (0, 500),
    "wheel_speed_bias_pct": (0.0, 5.0),
    "wheel_speed_noise_corr_s": (0.0, 60.0),
    "gnss_latency_ms": (0.0, 1000.0),
    "gnss_noise_corr_s": (0.0, 60.0),
    "can_delay_ms": (0.0, 100.0),
    "can_jitter_ms": (0.0, 100.0),
    "motor_max_power_kw": (1.0, 1000.0),
    "motor_time_constant_ms": (0.0, 200.0),
    "slip_limit": (0.0, 1.0),
}
#: Keys that only the plant's own tyre has.
_OWN_TYRE_KEYS: Final = ("load_sensitivity", "stiffness_load_sensitivity", "relaxation_length_m")


class PlantConfigError(ValueError):
    """A ``[plant]`` entry that cannot be used; the message names the key and its range."""


@dataclass(frozen=True, slots=True)
class PlantConfig:
    """The declared mismatch between the bench's car and the ECU's (module docstring)."""

    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    wheel_inertia_scale: float | None = None
    cog_height_scale: float = 1.0
    wheel_radius_scale: float = 1.0
    tyre: str = "shared"
    load_sensitivity: float = 0.0
    stiffness_load_sensitivity: float = 0.0
    relaxation_length_m: float = 0.0
    wheel_encoder_teeth: int = 0
    wheel_encoder_method: str = "count"
    wheel_speed_bias_pct: float = 0.0
    wheel_speed_noise_corr_s: float = 0.0
    gnss_latency_ms: float = 0.0
    gnss_noise_corr_s: float = 0.0
    can_delay_ms: float = 0.0
    can_jitter_ms: float = 0.0
    motor_max_power_kw: float | None = None
    motor_time_constant_ms: float = 0.0
    slip_limit: float = 0.0

    def __post_init__(self) -> None:
        for key, (lo, hi) in RANGES.items():
            value = getattr(self, key)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int | float)
            ):
                raise PlantConfigError(f"plant.{key} = {value!r} must be a number")
            if value is not None and not lo <= value <= hi:
                raise PlantConfigError(
                    f"plant.{key} = {value:g} is outside its range [{lo:g}, {hi:g}]"
                )
        for key, allowed in (("tyre", TYRE_MODELS), ("wheel_encoder_method", ENCODER_METHODS)):
            if getattr(self, key) not in allowed:
                raise PlantConfigError(
                    f"plant.{key} = {getattr(self, key)!r}; allowed: {', '.join(allowed)}"
                )
        if self.tyre == "shared":
            own = [k for k in _OWN_TYRE_KEYS if getattr(self, k) != 0.0]
            if own:
                raise PlantConfigError(
                    f'plant: {", ".join(own)} need tyre = "own" ("shared" is the ECU\'s '
                    "own formula, without load sensitivity or relaxation)"
                )
        if 0 < self.wheel_encoder_teeth < 4:
            raise PlantConfigError(
                f"plant.wheel_encoder_teeth = {self.wheel_encoder_teeth} must be 0 (an ideal "
                "sensor) or at least 4"
            )

    def vehicle(self, ecu_vehicle: VehicleParams) -> VehicleParams:
        """The plant's car: the ECU's vehicle with the scales applied.

        The payload sits at the CoG's fore-aft position (the axle shares stay); a higher
        CoG keeps the suspension's linkage: the anti-dive and anti-squat angles
        tan(beta) = fraction x h / l do not change, so the fractions scale by 1 / scale.
        """
        v = ecu_vehicle
        wheel_scale = (
            self.inertia_scale if self.wheel_inertia_scale is None else self.wheel_inertia_scale
        )
        scales = (self.mass_scale, self.inertia_scale, wheel_scale, self.cog_height_scale)
        if scales == (1.0, 1.0, 1.0, 1.0) and self.wheel_radius_scale == 1.0:
            return v
        h = self.cog_height_scale
        return dataclasses.replace(
            v,
            label=f"{v.label} (bench plant, scaled)",
            mass_kg=v.mass_kg * self.mass_scale,
            pitch_inertia_kg_m2=v.pitch_inertia_kg_m2 * self.inertia_scale,
            inertia_kg_m2=v.inertia_kg_m2 * wheel_scale,
            cog_height_m=v.cog_height_m * h,
            anti_dive_front_frac=min(v.anti_dive_front_frac / h, 1.0),
            anti_squat_rear_frac=min(v.anti_squat_rear_frac / h, 1.0),
            radius_m=v.radius_m * self.wheel_radius_scale,
        )

    def as_dict(self) -> dict[str, Any]:
        """The table as the summary records it."""
        return dataclasses.asdict(self)


def nominal_wheel_load_n(ecu_vehicle: VehicleParams) -> float:
    """The tyres' nominal load F_z0 (N): the ECU vehicle file's mean static wheel load.

    A tyre property: the surfaces' D is the peak at this load, and a heavier plant
    (``mass_scale`` > 1) loads its tyres beyond it.
    """
    return ecu_vehicle.mass_kg * GRAVITY_M_S2 / 4.0
