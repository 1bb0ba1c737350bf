"""Scenario files (TOML): the format users and tests write to describe a bench run.

.. code-block:: toml

    name = "eudc-mixed"
    duration_s = 400.0        # optional, default: the cycle's length; 0.1..3600 s
    seed = 1                  # optional, default 0; 0..2**63 - 1
    [vehicle]                 # optional overrides of the vehicle data file
    drag_area_m2 = 0.0
    [cycle]
    name = "EUDC"             # or file = "my_cycle.csv" (relative to the scenario file)
    speed_offset_m_s = 2.0    # optional, default 0
    start_s = 25.0            # optional, default 0: start this far into the cycle
    [sensors]                 # optional
    gnss_rate_hz = 10.0
    [driver]                  # optional
    kp = 0.01
    [plant]                   # optional: how the bench's car differs from the ECU's
    mass_scale = 1.08         # (every key: sim_bench/plant_config.py)
    tyre = "own"
    [[surface]]
    t_s = 0.0
    name = "dry"              # a built-in surface ...
    [[surface]]
    t_s = 120.0
    B = 9.0                   # ... or an explicit Magic Formula set
    C = 1.5
    D = 0.55
    E = 0.3
    rain_sensor = "rain"      # required with an explicit set: dry, rain or snow
    rain_sensor_delay_s = 0.5 # optional, default 0
    [[fault]]                 # optional: fault injection (sim_bench/faults.py)
    kind = "bad_crc"
    target = "WHEEL_SPEEDS"
    start_s = 5.0
    duration_s = 0.5

Every key is checked: unknown keys, missing fields, wrong types, B/C/D/E outside the
estimator prior box, times that do not increase and unknown cycles are refused with a
:class:`ScenarioError` that names the field and the allowed values. A surface entry may
set ``allow_outside_prior = true`` to run a truth the estimator cannot reach (ice).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Final

from sim_bench.cycles import BUILTIN_CYCLES, CycleError, DriveCycle, builtin_cycle, load_cycle_csv
from sim_bench.driver import DRIVER_PERIOD_NS, DriverGains
from sim_bench.faults import MAX_RUN_S, FaultConfigError, FaultSpec, parse_fault
from sim_bench.plant import DEFAULT_SUBSTEP_NS
from sim_bench.plant_config import PlantConfig, PlantConfigError
from sim_bench.sensors import NS_PER_S, SensorConfig, period_ns_from_rate
from sim_bench.surfaces import (
    BUILTIN_SURFACES,
    RAIN_SENSOR_STATES,
    Surface,
    SurfaceChange,
    SurfaceSchedule,
)
from tval_ecu.cli_args import named_value
from tval_ecu.core.prior import PRIOR_BOX, TYRE_PARAMETER_NAMES
from tval_ecu.core.tyre import MagicFormula
from tval_ecu.core.vehicle import VehicleConfigError, VehicleParams
from tval_ecu.tomlfile import TOO_DEEP, parse_number
from tval_ecu.vehicle import load_vehicle, override_vehicle

_TOP_KEYS: Final = (
    "name",
    "duration_s",
    "seed",
    "vehicle",
    "cycle",
    "sensors",
    "driver",
    "plant",
    "surface",
    "fault",
)
_CYCLE_KEYS: Final = ("name", "file", "speed_offset_m_s", "start_s")
_SURFACE_KEYS: Final = (
    "t_s",
    "name",
    *TYRE_PARAMETER_NAMES,
    "rain_sensor",
    "rain_sensor_delay_s",
    "allow_outside_prior",
)
_SENSOR_KEYS: Final = tuple(f.name for f in fields(SensorConfig))
_DRIVER_KEYS: Final = tuple(f.name for f in fields(DriverGains))


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the file, the field and what is allowed."""


#: The shortest run: ten 10 ms ticks (the driver's period and the ECU's default cycle),
#: so that every run has a few ECU cycles and its figures are defined.
MIN_DURATION_S: Final = 0.1
#: The longest run (:data:`sim_bench.faults.MAX_RUN_S`, one hour).
MAX_DURATION_S: Final = MAX_RUN_S
#: The largest seed: the campaign tables hold seeds as int64 (numpy takes any seed >= 0).
MAX_SEED: Final = 2**63 - 1


def check_duration_s(value: object, where: str) -> float:
    """A run's duration (s) in ``MIN_DURATION_S..MAX_DURATION_S``, else :class:`ScenarioError`.

    Parameters
    ----------
    value
        The duration as given (a number).
    where
        The setting, for the message (``"--duration"``, ``"FILE: duration_s"``).

    Returns
    -------
    float
        ``value`` as a float.
    """
    given = named_value(where, value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{given} must be a number of seconds")
    if not (math.isfinite(value) and MIN_DURATION_S <= value <= MAX_DURATION_S):
        raise ScenarioError(
            f"{given} must be a finite number of seconds in {MIN_DURATION_S:g}..{MAX_DURATION_S:g}"
            f" (at least ten 10 ms ticks, at most an hour)"
        )
    return float(value)


def check_seed(value: object, where: str) -> int:
    """A seed in ``0..MAX_SEED``, else :class:`ScenarioError`.

    Parameters
    ----------
    value
        The seed as given (an int).
    where
        The setting, for the message (``"--seed"``, ``"FILE: seed"``).

    Returns
    -------
    int
        ``value``.
    """
    given = named_value(where, value)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise ScenarioError(f"{given} must be an integer in 0..{MAX_SEED} (2**63 - 1)")
    return value


@dataclass(frozen=True, slots=True)
class Scenario:
    """A checked scenario, ready to run."""

    name: str
    source: str
    duration_s: float
    seed: int
    vehicle: VehicleParams
    cycle: DriveCycle
    surfaces: SurfaceSchedule
    sensors: SensorConfig
    driver: DriverGains
    faults: tuple[FaultSpec, ...] = ()
    plant: PlantConfig = field(default_factory=PlantConfig)

    @property
    def duration_ns(self) -> int:
        """Duration in integer nanoseconds."""
        return round(self.duration_s * NS_PER_S)


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``sim_bench/data/scenarios``."""
    folder = resources.files("sim_bench") / "data" / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def builtin_scenario_text(name: str) -> tuple[str, str, Path]:
    """A built-in scenario's TOML text, its source name and its folder (for relative paths)."""
    res = resources.files("sim_bench") / "data" / "scenarios" / f"{name}.toml"
    return res.read_text("utf-8"), f"{name}.toml", Path(str(res)).parent


def _check_keys(table: Mapping[str, Any], allowed: tuple[str, ...], where: str, src: str) -> None:
    for key in table:
        if key not in allowed:
            raise ScenarioError(
                f"{src}: unknown key {where}{key!r}; allowed keys: {', '.join(allowed)}"
            )


def _number(value: object, field: str, src: str) -> float:
    """``value`` as a finite float (:func:`~tval_ecu.tomlfile.parse_number`) or ScenarioError."""
    return parse_number(value, f"{src}: {field}", ScenarioError)


def _table(data: Mapping[str, Any], key: str, src: str) -> Mapping[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{src}: {key} must be a table [{key}]")
    return value


def _parse_cycle(data: Mapping[str, Any], base: Path, src: str) -> DriveCycle:
    if "cycle" not in data:
        raise ScenarioError(
            f"{src}: missing table [cycle] (with name = one of {BUILTIN_CYCLES} or file)"
        )
    table = _table(data, "cycle", src)
    _check_keys(table, _CYCLE_KEYS, "cycle.", src)
    has_name, has_file = "name" in table, "file" in table
    if has_name == has_file:
        raise ScenarioError(
            f"{src}: [cycle] needs exactly one of name (one of {', '.join(BUILTIN_CYCLES)}) or file"
        )
    try:
        if has_name:
            if not isinstance(table["name"], str):
                raise ScenarioError(f"{src}: cycle.name must be a string, one of {BUILTIN_CYCLES}")
            cycle = builtin_cycle(table["name"])
        else:
            if not isinstance(table["file"], str):
                raise ScenarioError(f"{src}: cycle.file must be a path string")
            cycle = load_cycle_csv(base / table["file"])
        offset = _number(table.get("speed_offset_m_s", 0.0), "cycle.speed_offset_m_s", src)
        start = _number(table.get("start_s", 0.0), "cycle.start_s", src)
        return cycle.with_offset(offset).from_time(start)
    except CycleError as exc:
        raise ScenarioError(f"{src}: cycle: {exc}") from None


def _parse_plant(data: Mapping[str, Any], src: str, tick_ns: int) -> PlantConfig:
    table = _table(data, "plant", src)
    allowed = tuple(f.name for f in fields(PlantConfig))
    _check_keys(table, allowed, "plant.", src)
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key in ("tyre", "wheel_encoder_method"):
            if not isinstance(value, str):
                raise ScenarioError(f"{src}: plant.{key} = {value!r} must be a string")
            values[key] = value
        elif key == "wheel_encoder_teeth":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ScenarioError(f"{src}: plant.{key} = {value!r} must be an integer")
            values[key] = value
        else:
            values[key] = _number(value, f"plant.{key}", src)
    try:
        config = PlantConfig(**values)
    except PlantConfigError as exc:
        raise ScenarioError(f"{src}: {exc}") from None
    if "wheel_encoder_method" in values and config.wheel_encoder_teeth == 0:
        raise ScenarioError(f"{src}: plant.wheel_encoder_method needs wheel_encoder_teeth > 0")
    for key, quantum_ns, what in (
        ("can_delay_ms", DEFAULT_SUBSTEP_NS, "plant steps"),
        ("can_jitter_ms", DEFAULT_SUBSTEP_NS, "plant steps"),
        ("gnss_latency_ms", tick_ns, "bench ticks"),
    ):
        ms = getattr(config, key)
        if round(ms * 1e6) % quantum_ns:
            raise ScenarioError(
                f"{src}: plant.{key} = {ms:g} is not a whole number of {what} "
                f"({quantum_ns / 1e6:g} ms)"
            )
    return config


def _parse_surface(entry: Mapping[str, Any], i: int, src: str) -> tuple[float, SurfaceChange]:
    where = f"surface[{i}]"
    if not isinstance(entry, Mapping):
        raise ScenarioError(f"{src}: {where} must be a table [[surface]]")
    _check_keys(entry, _SURFACE_KEYS, f"{where}.", src)
    if "t_s" not in entry:
        raise ScenarioError(f"{src}: {where}.t_s is missing")
    t_s = _number(entry["t_s"], f"{where}.t_s", src)
    explicit = [k for k in TYRE_PARAMETER_NAMES if k in entry]
    if "name" in entry:
        if explicit:
            raise ScenarioError(
                f"{src}: {where} gives both name and {', '.join(explicit)}; use a built-in "
                f"name or all of B, C, D, E"
            )
        name = entry["name"]
        if not isinstance(name, str) or name not in BUILTIN_SURFACES:
            raise ScenarioError(
                f"{src}: {where}.name = {name!r} is not a built-in surface; allowed: "
                f"{', '.join(BUILTIN_SURFACES)} (or give B, C, D, E)"
            )
        base = BUILTIN_SURFACES[name]
        rain = entry.get("rain_sensor", base.rain_sensor)
        tyre = base.tyre
    else:
        missing = [k for k in TYRE_PARAMETER_NAMES if k not in entry]
        if missing:
            raise ScenarioError(
                f"{src}: {where} needs name (one of {', '.join(BUILTIN_SURFACES)}) or all of "
                f"B, C, D, E; missing: {', '.join(missing)}"
            )
        if "rain_sensor" not in entry:
            raise ScenarioError(
                f"{src}: {where}.rain_sensor is missing; allowed: {', '.join(RAIN_SENSOR_STATES)}"
            )
        name = f"custom@{t_s:g}s"
        rain = entry["rain_sensor"]
        tyre = MagicFormula(*(_number(entry[k], f"{where}.{k}", src) for k in TYRE_PARAMETER_NAMES))
    if rain not in RAIN_SENSOR_STATES:
        raise ScenarioError(
            f"{src}: {where}.rain_sensor = {rain!r}; allowed: {', '.join(RAIN_SENSOR_STATES)}"
        )
    allow = entry.get("allow_outside_prior", False)
    if not isinstance(allow, bool):
        raise ScenarioError(f"{src}: {where}.allow_outside_prior must be true or false")
    if not allow:
        for key, value in zip(TYRE_PARAMETER_NAMES, tyre, strict=True):
            lo, hi = PRIOR_BOX[key]
            if not lo <= float(value) <= hi:
                raise ScenarioError(
                    f"{src}: {where}.{key} = {value} (surface {name!r}) is outside the estimator "
                    f"prior {key} in [{lo}, {hi}]; set allow_outside_prior = true to run it anyway"
                )
    delay_s = _number(entry.get("rain_sensor_delay_s", 0.0), f"{where}.rain_sensor_delay_s", src)
    if not 0.0 <= delay_s <= MAX_DURATION_S:
        raise ScenarioError(
            f"{src}: {where}.rain_sensor_delay_s = {delay_s} must be in 0..{MAX_DURATION_S:g} s"
        )
    change = SurfaceChange(
        round(t_s * NS_PER_S), Surface(name, tyre, str(rain)), round(delay_s * NS_PER_S)
    )
    return t_s, change


def parse_scenario(data: Mapping[str, Any], source: str, base_dir: Path) -> Scenario:
    """Check parsed TOML and build a :class:`Scenario`; raise :class:`ScenarioError`."""
    src = source
    _check_keys(data, _TOP_KEYS, "", src)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"{src}: name is missing (a non-empty string)")
    seed = check_seed(data.get("seed", 0), f"{src}: seed")

    overrides = _table(data, "vehicle", src)
    try:
        vehicle = override_vehicle(load_vehicle(), overrides, where="vehicle")
    except VehicleConfigError as exc:
        raise ScenarioError(f"{src}: {exc}") from None

    cycle = _parse_cycle(data, base_dir, src)
    duration_s = check_duration_s(data.get("duration_s", cycle.duration_s), f"{src}: duration_s")

    sensors_t = _table(data, "sensors", src)
    _check_keys(sensors_t, _SENSOR_KEYS, "sensors.", src)
    driver_t = _table(data, "driver", src)
    _check_keys(driver_t, _DRIVER_KEYS, "driver.", src)
    try:
        sensors = SensorConfig(**{k: _number(v, f"sensors.{k}", src) for k, v in sensors_t.items()})
    except ValueError as exc:
        raise ScenarioError(f"{src}: {exc}") from None
    driver = DriverGains(**{k: _number(v, f"driver.{k}", src) for k, v in driver_t.items()})
    if driver.accel_min_m_s2 >= 0.0 or driver.accel_max_m_s2 <= 0.0:
        raise ScenarioError(f"{src}: driver.accel_min_m_s2 must be < 0 < driver.accel_max_m_s2")

    tick_ns = math.gcd(
        DRIVER_PERIOD_NS,
        period_ns_from_rate(sensors.gnss_rate_hz, "sensors.gnss_rate_hz"),
        period_ns_from_rate(sensors.wheel_speed_rate_hz, "sensors.wheel_speed_rate_hz"),
    )
    plant = _parse_plant(data, src, tick_ns)

    entries = data.get("surface")
    if entries is None:
        raise ScenarioError(f"{src}: no [[surface]] entries; the first must have t_s = 0")
    if not isinstance(entries, list) or not entries:
        raise ScenarioError(f"{src}: surface must be a non-empty array of tables [[surface]]")
    changes: list[SurfaceChange] = []
    previous = -math.inf
    for i, entry in enumerate(entries):
        t_s, change = _parse_surface(entry, i, src)
        if i == 0 and t_s != 0.0:
            raise ScenarioError(f"{src}: surface[0].t_s = {t_s} must be 0")
        if t_s <= previous:
            raise ScenarioError(
                f"{src}: surface[{i}].t_s = {t_s} must be greater than surface[{i - 1}].t_s = "
                f"{previous} (times must increase)"
            )
        if t_s >= duration_s:
            raise ScenarioError(
                f"{src}: surface[{i}].t_s = {t_s} is not before the end (duration_s = {duration_s})"
            )
        previous = t_s
        changes.append(change)

    fault_entries = data.get("fault", [])
    if not isinstance(fault_entries, list):
        raise ScenarioError(f"{src}: fault must be an array of tables [[fault]]")
    faults = []
    for i, entry in enumerate(fault_entries):
        try:
            fault = parse_fault(entry, f"fault[{i}]")
        except FaultConfigError as exc:
            raise ScenarioError(f"{src}: {exc}") from None
        if fault.start_ns >= round(duration_s * NS_PER_S):
            raise ScenarioError(
                f"{src}: fault[{i}].start_s = {fault.start_ns / NS_PER_S} is not before the end "
                f"(duration_s = {duration_s})"
            )
        faults.append(fault)

    return Scenario(
        name=name,
        source=src,
        duration_s=duration_s,
        seed=seed,
        vehicle=vehicle,
        cycle=cycle,
        surfaces=SurfaceSchedule(changes),
        sensors=sensors,
        driver=driver,
        faults=tuple(faults),
        plant=plant,
    )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a scenario file by path."""
    text: str
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            text = path.read_text("utf-8")
        except FileNotFoundError:
            raise ScenarioError(f"scenario file {str(path)!r} not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"scenario file {str(path)!r} cannot be read: {exc}") from None
        source, base = str(path), path.parent
    else:
        names = builtin_scenarios()
        if str(name_or_path) not in names:
            raise ScenarioError(
                f"unknown scenario {str(name_or_path)!r}: not a file, and not a built-in "
                f"scenario ({', '.join(names)})"
            )
        text, source, base = builtin_scenario_text(str(name_or_path))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML: {TOO_DEEP}") from None
    return parse_scenario(data, source, base)
