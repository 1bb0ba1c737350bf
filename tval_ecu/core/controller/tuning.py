"""Tuning of the TVAL controller: one TOML data file, checked on load.

The file has the tables ``dcee``, ``energy``, ``blend``, ``stability`` and ``limits``
(see ``tval_ecu/data/tval_tuning.toml``). Every key is required, unknown tables or keys
are refused, and every value is range-checked; an error names the key and the allowed
range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from tval_ecu.tomlfile import read_toml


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


# (table, key in the file, field name, kind)
_LAYOUT: tuple[tuple[str, str, str, str], ...] = (
    ("dcee", "increments_nm", "increments_nm", "list"),
    ("dcee", "particles", "dcee_particles", "int"),
    ("dcee", "substeps", "dcee_substeps", "int"),
    ("dcee", "horizon_s_per_m_s", "horizon_s_per_m_s", "float"),
    ("dcee", "horizon_max_s", "horizon_max_s", "float"),
    ("dcee", "horizon_steps", "horizon_steps", "int"),
    ("energy", "k_s1", "k_s1", "float"),
    ("energy", "k_s2", "k_s2", "float"),
    ("energy", "release_s", "release_s", "float"),
    ("energy", "settle_window_s", "settle_window_s", "float"),
    ("energy", "settle_tol", "settle_tol", "float"),
    ("energy", "max_dwell_s", "max_dwell_s", "float"),
    ("blend", "delta_p_s", "delta_p_s", "float"),
    ("stability", "n", "pacejka_n", "float"),
    ("stability", "c1", "c1_per_rad", "float"),
    ("stability", "c2", "c2", "float"),
    ("stability", "fz0_n", "fz0_n", "float"),
    ("limits", "max_force_error_n", "max_force_error_n", "float"),
    ("limits", "max_rear_slip", "max_rear_slip", "float"),
    ("limits", "min_speed_m_s", "min_speed_m_s", "float"),
    ("limits", "front_anticipation", "front_anticipation", "float"),
)


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TuningError(f"{where} = {value!r} must be a number")
    if not math.isfinite(value):
        raise TuningError(f"{where} = {value!r} must be finite")
    return float(value)


def parse_tuning(data: Mapping[str, Any], where: str = "tuning") -> TvalTuning:
    """Build :class:`TvalTuning` from the parsed tables of a tuning file."""
    tables = {t for t, _, _, _ in _LAYOUT}
    for key in data:
        if key not in tables:
            raise TuningError(f"{where}: unknown table {key!r}; allowed: {sorted(tables)}")
    values: dict[str, Any] = {}
    for table in sorted(tables):
        section = data.get(table)
        if not isinstance(section, Mapping):
            raise TuningError(f"{where}: table [{table}] is missing")
        keys = [k for t, k, _, _ in _LAYOUT if t == table]
        for key in section:
            if key not in keys:
                raise TuningError(f"{where}: unknown key [{table}].{key}; allowed: {keys}")
    for table, key, name, kind in _LAYOUT:
        section = data[table]
        label = f"{where}: [{table}].{key}"
        if key not in section:
            raise TuningError(f"{label} is missing")
        value = section[key]
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise TuningError(f"{label} = {value!r} must be an integer")
            values[name] = value
        elif kind == "list":
            if not isinstance(value, list):
                raise TuningError(f"{label} = {value!r} must be a list of numbers")
            values[name] = tuple(_number(x, label) for x in value)
        else:
            values[name] = _number(value, label)
    try:
        return TvalTuning(**values)
    except TuningError as exc:
        raise TuningError(str(exc).replace("tuning:", f"{where}:", 1)) from exc


def default_tuning_path() -> Path:
    """Path of the built-in tuning file."""
    return Path(str(resources.files("tval_ecu") / "data" / "tval_tuning.toml"))


def load_tuning(path: str | Path | None = None) -> TvalTuning:
    """Load and check a tuning file (the built-in one when ``path`` is None)."""
    file = Path(path) if path is not None else default_tuning_path()
    return parse_tuning(read_toml(file, TuningError, "tuning file"), where=str(file))
