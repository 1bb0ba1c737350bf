"""Tuning of the TVAL controller: :class:`TvalTuning`, range-checked when it is built.

The values come from a TOML data file (``tval_ecu/data/tval_tuning.toml``) that
:mod:`tval_ecu.tuning_file` reads, outside the core; an error names the file's key
(``[table].key``) and the allowed range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class TuningError(ValueError):
    """A tuning file or value that cannot be used, with the offending key."""


@dataclass(frozen=True, slots=True)
class TvalTuning:
    """The controller's tuning (defaults: the built-in data file's values)."""

    increments_nm: tuple[float, ...] = (0.0, 1.0, -1.0, 10.0, -10.0, 100.0, -100.0)
    dcee_particles: int = 1000
    dcee_substeps: int = 4
    horizon_s_per_m_s: float = 0.0033
    horizon_max_s: float = 0.1
    horizon_steps: int = 3
    k_s1: float = 1.25
    k_s2: float = 5.0
    release_s: float = 0.5
    settle_window_s: float = 0.1
    settle_tol: float = 0.005
    max_dwell_s: float = 2.0
    delta_p_s: float = 1.0
    pacejka_n: float = 6.0
    c1_per_rad: float = 16.0
    c2: float = 1.5
    fz0_n: float = 4000.0
    max_force_error_n: float = 340.0
    max_rear_slip: float = 0.35
    min_speed_m_s: float = 5.0
    front_anticipation: float = 0.75

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, where: str = "tuning") -> None:
        """Range checks; raise :class:`TuningError` naming the key."""
        inc = self.increments_nm
        if not inc or not all(math.isfinite(x) for x in inc):
            raise TuningError(f"{where}: [dcee].increments_nm must be finite numbers")
        if 0.0 not in inc:
            raise TuningError(f"{where}: [dcee].increments_nm must contain 0 (hold the torque)")
        if len(set(inc)) != len(inc):
            raise TuningError(f"{where}: [dcee].increments_nm has duplicates: {list(inc)}")
        if self.dcee_particles < 10:
            raise TuningError(f"{where}: [dcee].particles = {self.dcee_particles} must be >= 10")
        if not 1 <= self.dcee_substeps <= 50:
            raise TuningError(f"{where}: [dcee].substeps = {self.dcee_substeps} must be in 1..50")
        if not 0 <= self.horizon_steps <= 50:
            raise TuningError(
                f"{where}: [dcee].horizon_steps = {self.horizon_steps} must be in 0..50"
            )
        _check_in(where, "[dcee].horizon_s_per_m_s", self.horizon_s_per_m_s, 0.0, 0.1)
        _check_in(where, "[dcee].horizon_max_s", self.horizon_max_s, 0.001, 1.0)
        if not (1.0 <= self.k_s1 < self.k_s2 and math.isfinite(self.k_s2)):
            raise TuningError(
                f"{where}: [energy] needs 1 <= k_s1 < k_s2 < inf, got k_s1 = {self.k_s1}, "
                f"k_s2 = {self.k_s2}"
            )
        _check_in(where, "[energy].release_s", self.release_s, 0.0, 60.0)
        _check_in(where, "[energy].settle_window_s", self.settle_window_s, 0.001, 10.0)
        _check_in(where, "[energy].settle_tol", self.settle_tol, 0.0, 1.0)
        _check_in(where, "[energy].max_dwell_s", self.max_dwell_s, 0.0, 60.0)
        if not (math.isfinite(self.delta_p_s) and 0.0 < self.delta_p_s <= 60.0):
            raise TuningError(f"{where}: [blend].delta_p_s = {self.delta_p_s} must be in (0, 60]")
        _check_in(where, "[stability].n", self.pacejka_n, 2.0, 8.0)
        for key, value in (("c1", self.c1_per_rad), ("c2", self.c2), ("fz0_n", self.fz0_n)):
            if not (math.isfinite(value) and value > 0.0):
                raise TuningError(f"{where}: [stability].{key} = {value} must be > 0")
        _check_in(where, "[limits].max_rear_slip", self.max_rear_slip, 0.05, 2.0)
        _check_in(where, "[limits].min_speed_m_s", self.min_speed_m_s, 0.0, 50.0)
        if not (math.isfinite(self.max_force_error_n) and self.max_force_error_n > 0.0):
            raise TuningError(
                f"{where}: [limits].max_force_error_n = {self.max_force_error_n} must be > 0"
            )
        if not (math.isfinite(self.front_anticipation) and 0.0 < self.front_anticipation <= 1.0):
            raise TuningError(
                f"{where}: [limits].front_anticipation = {self.front_anticipation} "
                "must be in (0, 1]"
            )


def _check_in(where: str, key: str, value: float, lo: float, hi: float) -> None:
    """Raise :class:`TuningError` naming ``key`` unless ``lo <= value <= hi``."""
    if not (math.isfinite(value) and lo <= value <= hi):
        raise TuningError(f"{where}: {key} = {value} must be in [{lo:g}, {hi:g}]")
