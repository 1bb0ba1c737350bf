r"""Sensor models: GNSS speed and four wheel speeds, each at its own rate.

Measurement model (paper eq. sysmod): y = x + V, V ~ N(0, diag(0.2, 0.5, 0.5)), the
entries read as variances: (m/s)^2 for GNSS speed, (rad/s)^2 for each wheel speed. Each
sensor samples when the integer-nanosecond clock is a whole multiple of its period and
draws from its own seeded generator, so changing one sensor's rate does not change
another's noise.

The scenario's ``[plant]`` table (:mod:`sim_bench.plant_config`) makes them sensors as
cars have them, each off by default:

- **Toothed wheel encoder** (``wheel_encoder_teeth`` N > 0, tooth angle
  :math:`\Delta = 2\pi/N`, sample period T). ``"count"`` counts the edges in the window,
  :math:`\omega_m = \Delta\,(\lfloor\theta_t/\Delta\rfloor -
  \lfloor\theta_{t-T}/\Delta\rfloor)/T`, a speed quantised in steps of :math:`2\pi/(N T)`.
  ``"edge_timing"`` times the edges, as ABS units do: the angle between the first and
  the last edge of the window over the time between them, the edge times on a 1 us
  timer, the angle between two samples taken as linear in time. With fewer than two
  edges in the window (a slow wheel: below :math:`\Delta / T`, 13 rad/s with 48 teeth
  at 100 Hz) it is one tooth over the time since the edge before the window's edge;
  with none, it holds its last value but never more than one tooth over the time since
  the last edge (a wheel that stops reads a falling speed), and 0 before any edge.
- **Bias per wheel** (``wheel_speed_bias_pct``): a fixed scale error
  :math:`\omega_m (1 + b_j)`, :math:`b_j \sim N(0, (pct/100)^2)` drawn once (unequal
  rolling radii from wear and pressure).
- **Coloured noise** (``wheel_speed_noise_corr_s``, ``gnss_noise_corr_s``
  :math:`\tau > 0`): first-order Gauss-Markov noise of the same variance,
  :math:`n_k = a\,n_{k-1} + \sqrt{1 - a^2}\,\sigma w_k`, :math:`a = e^{-T/\tau}`
  (:func:`tval_ecu.jit.exp_normal`: no libm, the same bits on any CPU).
- **GNSS latency** (``gnss_latency_ms``): the speed reported at t is that of t - latency
  (a whole number of bench ticks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from sim_bench.plant_config import PlantConfig
from tval_ecu import jit

FloatArray = npt.NDArray[np.float64]

NS_PER_S = 1_000_000_000

T = TypeVar("T", float, "npt.NDArray[np.float64]")


def period_ns_from_rate(rate_hz: float, what: str) -> int:
    """Sample period (ns) of a rate, refused unless it is a whole number of nanoseconds."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"{what} = {rate_hz!r} Hz must be > 0")
    period = NS_PER_S / rate_hz
    if not (math.isfinite(period) and period >= 1.0):
        raise ValueError(
            f"{what} = {rate_hz!r} Hz gives a period of {period} ns, not between 1 ns and "
            "a finite time"
        )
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
    plant
        The scenario's ``[plant]`` table (encoder, bias, coloured noise, latency).
    rng_bias
        Generator of the wheels' bias (needed when ``plant`` has one).
    """

    def __init__(
        self,
        config: SensorConfig,
        rng_gnss: np.random.Generator,
        rng_wheels: np.random.Generator,
        plant: PlantConfig | None = None,
        rng_bias: np.random.Generator | None = None,
    ) -> None:
        self.config = config
        self.plant = plant if plant is not None else PlantConfig()
        self.gnss_period_ns = period_ns_from_rate(config.gnss_rate_hz, "gnss_rate_hz")
        self.wheel_period_ns = period_ns_from_rate(
            config.wheel_speed_rate_hz, "wheel_speed_rate_hz"
        )
        self._rng_gnss = rng_gnss
        self._rng_wheels = rng_wheels
        self._sd_gnss = math.sqrt(config.gnss_variance_m2_s2)
        self._sd_wheel = math.sqrt(config.wheel_speed_variance_rad2_s2)
        pc = self.plant
        self._a_gnss = _markov_coefficient(self.gnss_period_ns, pc.gnss_noise_corr_s)
        self._a_wheel = _markov_coefficient(self.wheel_period_ns, pc.wheel_speed_noise_corr_s)
        self._n_gnss: float | None = None
        self._n_wheel: FloatArray | None = None
        self._bias: FloatArray | None = None
        if pc.wheel_speed_bias_pct > 0.0:
            if rng_bias is None:
                raise ValueError("a wheel-speed bias needs its generator (rng_bias)")
            self._bias = 1.0 + 0.01 * pc.wheel_speed_bias_pct * rng_bias.standard_normal(4)
        self._teeth_rad = 2.0 * math.pi / pc.wheel_encoder_teeth if pc.wheel_encoder_teeth else 0.0
        self._prev_angle_rad: FloatArray | None = None
        # Edge timing: the last two edges' times (ns, -1: none yet) and the last reading.
        self._edge_ns = np.full((4, 2), -1, dtype=np.int64)
        self._reading = np.zeros(4)
        self._latency_ticks = 0
        self._speed_history: list[float] = []

    @property
    def wheel_bias(self) -> FloatArray:
        """The wheels' scale errors 1 + b_j (ones without a bias)."""
        return np.ones(4) if self._bias is None else self._bias.copy()

    def use_tick(self, tick_ns: int) -> None:
        """Tell the model the bench tick; the GNSS latency must be a whole number of them.

        Raises
        ------
        ValueError
            ``gnss_latency_ms`` is not a multiple of the tick.
        """
        latency_ns = round(self.plant.gnss_latency_ms * 1e6)
        ticks, rem = divmod(latency_ns, tick_ns)
        if rem:
            raise ValueError(
                f"plant.gnss_latency_ms = {self.plant.gnss_latency_ms:g} is not a whole number "
                f"of bench ticks ({tick_ns / 1e6:g} ms)"
            )
        self._latency_ticks = ticks

    def observe_speed(self, speed_m_s: float) -> None:
        """Record the body speed at a tick's start (the GNSS latency's memory)."""
        if self._latency_ticks:
            self._speed_history.append(speed_m_s)
            del self._speed_history[: -self._latency_ticks - 1]

    def gnss_due(self, t_ns: int) -> bool:
        """Whether the GNSS receiver delivers a speed at ``t_ns``."""
        return t_ns % self.gnss_period_ns == 0

    def wheel_speeds_due(self, t_ns: int) -> bool:
        """Whether the wheel-speed sensors deliver at ``t_ns``."""
        return t_ns % self.wheel_period_ns == 0

    def gnss_speed(self, speed_m_s: float) -> float:
        """One GNSS speed measurement (m/s): y = U(t - latency) + noise."""
        if self._latency_ticks:
            speed_m_s = self._speed_history[0]
        w = float(self._rng_gnss.standard_normal())
        if self._a_gnss == 0.0:
            return speed_m_s + self._sd_gnss * w
        self._n_gnss = _markov(self._n_gnss, self._a_gnss, self._sd_gnss, w)
        return speed_m_s + self._n_gnss

    def wheel_speeds(
        self,
        omega_rad_s: FloatArray,
        wheel_angle_rad: FloatArray | None = None,
        t_ns: int | None = None,
    ) -> FloatArray:
        """One measurement of the four wheel speeds (rad/s): encoder, bias, then noise.

        ``wheel_angle_rad`` (the plant's wheel angles) and the sample time ``t_ns`` are
        needed with an encoder.
        """
        measured = omega_rad_s
        if self._teeth_rad > 0.0:
            if wheel_angle_rad is None or t_ns is None:
                raise ValueError("an encoder needs the wheel angles and the sample time")
            measured = self._encoder(omega_rad_s, wheel_angle_rad, t_ns)
        if self._bias is not None:
            measured = measured * self._bias
        w = self._rng_wheels.standard_normal(4)
        if self._a_wheel == 0.0:
            return measured + self._sd_wheel * w
        self._n_wheel = _markov(self._n_wheel, self._a_wheel, self._sd_wheel, w)
        return measured + self._n_wheel

    def _encoder(self, omega_rad_s: FloatArray, angle_rad: FloatArray, t_ns: int) -> FloatArray:
        # The window's counted or timed teeth (module docstring); the first sample has no
        # window yet and takes the angle one period back from the spin.
        period_ns = self.wheel_period_ns
        prev = self._prev_angle_rad
        if prev is None:
            prev = angle_rad - omega_rad_s * (period_ns / NS_PER_S)
        self._prev_angle_rad = angle_rad.copy()
        d = self._teeth_rad
        first = np.floor(prev / d)
        last = np.floor(angle_rad / d)
        if self.plant.wheel_encoder_method == "count":
            return np.asarray((last - first) * d / (period_ns / NS_PER_S))
        t0 = t_ns - period_ns
        for j in range(4):
            n = int(last[j] - first[j])
            if n > 0:
                span = float(angle_rad[j] - prev[j])

                # Edge k at angle k d, by linear interpolation, on a 1 us timer.
                def edge_ns(k: float, j: int = j, span: float = span) -> int:
                    frac = (k * d - prev[j]) / span
                    return int(t0 + 1000 * round(frac * period_ns / 1000))

                t_last = edge_ns(last[j])
                t_before = edge_ns(last[j] - 1) if n >= 2 else int(self._edge_ns[j, 1])
                self._edge_ns[j] = (t_before, t_last)
                if n >= 2:
                    t_first = edge_ns(first[j] + 1)
                    self._reading[j] = (n - 1) * d * NS_PER_S / max(t_last - t_first, 1)
                elif t_before >= 0:
                    self._reading[j] = d * NS_PER_S / max(t_last - t_before, 1)
            elif self._edge_ns[j, 1] >= 0:
                bound = d * NS_PER_S / max(t_ns - int(self._edge_ns[j, 1]), 1)
                self._reading[j] = min(self._reading[j], bound)
        return self._reading.copy()


def _markov_coefficient(period_ns: int, corr_s: float) -> float:
    """The coefficient a = exp(-T / tau) of first-order Gauss-Markov noise (0: white)."""
    return 0.0 if corr_s == 0.0 else jit.exp_normal(-period_ns / NS_PER_S / corr_s)


def _markov(previous: T | None, a: float, sd: float, w: T) -> T:
    """One Gauss-Markov step, n_k = a n_(k-1) + sqrt(1 - a^2) sd w_k (first: sd w_0)."""
    if previous is None:
        return sd * w
    return a * previous + math.sqrt(1.0 - a * a) * sd * w
