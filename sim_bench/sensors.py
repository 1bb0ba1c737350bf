"""Sensor models: GNSS speed and four wheel speeds with white Gaussian noise, each at its own rate.

Measurement model (paper eq. sysmod): y = x + V, V ~ N(0, diag(0.2, 0.5, 0.5)), the
entries read as variances: (m/s)^2 for GNSS speed, (rad/s)^2 for each wheel speed. Each
sensor samples when the integer-nanosecond clock is a whole multiple of its period and
draws from its own seeded generator, so changing one sensor's rate does not change
another's noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

NS_PER_S = 1_000_000_000


def period_ns_from_rate(rate_hz: float, what: str) -> int:
    """Sample period (ns) of a rate, refused unless it is a whole number of nanoseconds."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"{what} = {rate_hz!r} Hz must be > 0")
    period = NS_PER_S / rate_hz
    if abs(period - round(period)) > 1e-6:
        raise ValueError(f"{what} = {rate_hz} Hz gives a period of {period} ns, not a whole number")
    return round(period)


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Rates and noise variances of the simulated sensors."""

    gnss_rate_hz: float = 10.0
    wheel_speed_rate_hz: float = 100.0
    gnss_variance_m2_s2: float = 0.2
    wheel_speed_variance_rad2_s2: float = 0.5

    def __post_init__(self) -> None:
        for name in ("gnss_variance_m2_s2", "wheel_speed_variance_rad2_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"sensors.{name} = {value!r} must be finite and >= 0")
        period_ns_from_rate(self.gnss_rate_hz, "sensors.gnss_rate_hz")
        period_ns_from_rate(self.wheel_speed_rate_hz, "sensors.wheel_speed_rate_hz")


class SensorModel:
    """GNSS speed and wheel-speed sensors.

    Parameters
    ----------
    config
        Rates and variances.
    rng_gnss, rng_wheels
        One seeded generator per sensor.
    """

    def __init__(
        self, config: SensorConfig, rng_gnss: np.random.Generator, rng_wheels: np.random.Generator
    ) -> None:
        self.config = config
        self.gnss_period_ns = period_ns_from_rate(config.gnss_rate_hz, "gnss_rate_hz")
        self.wheel_period_ns = period_ns_from_rate(
            config.wheel_speed_rate_hz, "wheel_speed_rate_hz"
        )
        self._rng_gnss = rng_gnss
        self._rng_wheels = rng_wheels
        self._sd_gnss = math.sqrt(config.gnss_variance_m2_s2)
        self._sd_wheel = math.sqrt(config.wheel_speed_variance_rad2_s2)

    def gnss_due(self, t_ns: int) -> bool:
        """Whether the GNSS receiver delivers a speed at ``t_ns``."""
        return t_ns % self.gnss_period_ns == 0

    def wheel_speeds_due(self, t_ns: int) -> bool:
        """Whether the wheel-speed sensors deliver at ``t_ns``."""
        return t_ns % self.wheel_period_ns == 0

    def gnss_speed(self, speed_m_s: float) -> float:
        """One GNSS speed measurement (m/s): y = U + N(0, sigma^2)."""
        return speed_m_s + self._sd_gnss * float(self._rng_gnss.standard_normal())

    def wheel_speeds(self, omega_rad_s: FloatArray) -> FloatArray:
        """One measurement of the four wheel speeds (rad/s): y = omega + N(0, sigma^2 I)."""
        return omega_rad_s + self._sd_wheel * self._rng_wheels.standard_normal(4)
