"""ECU configuration: one TOML file (``tval-ecu --config FILE``), every key optional.

Tables and keys (defaults in brackets)::

    vehicle = "path/to/vehicle.toml"    # [built-in sedan]; relative to this file
    dbc = "path/to/tval.dbc"            # [dbc/tval.dbc or $TVAL_DBC]; relative to this file
    tuning = "path/to/tuning.toml"      # [built-in tval_tuning.toml]; relative to this file

    [tval]
    policy = "regulated"                # regulated | always_on | passive (baselines)

    [cycle]
    period_ms = 10                      # base period; every DBC cycle time is a multiple
    max_rx_frames = 64                  # frames taken per cycle, the rest wait
    gc_slack_ms = 2                     # slack needed for a GC run after a cycle
    spin_us = 500                       # real time: busy-wait the last us before a cycle
    overrun_degrade_cycles = 3          # overruns in a row that degrade TVAL to the driver
    overrun_recover_cycles = 100        # clean cycles in a row that end the degraded mode

    [fallback]
    hold_ms = 50                        # hold time before the ramp to the driver
    ramp_nm_s = 2000                    # ramp rate of each wheel torque

    [monitor]
    timeout_periods = 3                 # timeout, in DBC cycle times of the message
    max_counter_delta = 2               # alive-counter step accepted (1 = no frame lost)
    errors_to_invalid = 2               # rejected frames in a row that invalidate
    frames_to_recover = 3               # accepted frames in a row that re-validate
    resync_frames = 3                   # frames in sequence that follow a counter jump
    error_window = 10                   # frames in the error-rate window
    errors_in_window = 3                # rejected frames in that window that invalidate

    [estimator]
    particles = 10000                   # N, 10..1000000 (--particles overrides)
    seed = 0                            # seed of the filter's numpy Generator
    resample_threshold = 0.5            # K_o: resample when N_eff < K_o N
    process_sd_v_m_s = 0.01             # process noise per step on v
    process_sd_omega_rad_s = 0.05       # process noise per step on each wheel spin
    gate_sigma = 6.0                    # measurement gate, predictive standard deviations
    reinit_after_steps = 50             # cycles with every measurement gated -> re-init

Unknown tables or keys and values of the wrong type are refused with the key's name.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tval_ecu.can.monitor import MonitorParams
from tval_ecu.cli_args import named_value
from tval_ecu.core.controller.tuning import TuningError, TvalTuning, load_tuning
from tval_ecu.core.controller.tval import TvalPolicy
from tval_ecu.core.estimator.filter import EstimatorParams
from tval_ecu.core.step import EcuParams
from tval_ecu.tomlfile import read_toml
from tval_ecu.vehicle import VehicleConfigError, VehicleParams, load_vehicle

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000

#: The fewest particles the filter runs with (:class:`EstimatorParams` refuses fewer).
MIN_PARTICLES = 10
#: The most particles a configuration may ask for: 100 times the default 10,000. The
#: filter's memory and cycle time grow in proportion to N (its (7, N) float64 state alone
#: is 56 MB at this size), so more is a typing error, not a setting: it is refused (in a
#: file, a ``LOG.ecu.json`` record or ``--particles``) before any array is allocated.
MAX_PARTICLES = 1_000_000


def check_particles(value: object, where: str) -> int:
    """A particle count within the estimator's range, else :class:`EcuConfigError`.

    Parameters
    ----------
    value
        The count as given (an int; anything else is refused).
    where
        The setting, for the message (``"--particles"``, ``"FILE: [estimator].particles"``).

    Returns
    -------
    int
        ``value``, checked to be in ``MIN_PARTICLES..MAX_PARTICLES``.
    """
    given = named_value(where, value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise EcuConfigError(f"{given} must be an integer")
    if not MIN_PARTICLES <= value <= MAX_PARTICLES:
        raise EcuConfigError(
            f"{given} must be in {MIN_PARTICLES}..{MAX_PARTICLES} (at most 100 times the "
            "default 10000: the filter's memory and cycle time grow with it)"
        )
    return value


class EcuConfigError(ValueError):
    """An ECU configuration that cannot be used, with the offending key."""


@dataclass(frozen=True, slots=True)
class EcuConfig:
    """Everything the ECU application runs with."""

    step: EcuParams
    monitor: MonitorParams = field(default_factory=MonitorParams)
    dbc_path: Path | None = None
    max_rx_frames: int = 64
    gc_slack_ns: int = 2_000_000
    spin_ns: int = 500_000
    source: str = "defaults"

    @property
    def period_ns(self) -> int:
        """Base period of the ECU cycle (ns)."""
        return self.step.period_ns


def default_config(vehicle: VehicleParams | None = None) -> EcuConfig:
    """The configuration used when no file is given (built-in vehicle and tuning)."""
    return EcuConfig(
        step=EcuParams(
            vehicle=vehicle if vehicle is not None else load_vehicle(), tuning=load_tuning()
        )
    )


_KEYS: dict[str, tuple[str, ...]] = {
    "tval": ("policy",),
    "cycle": (
        "period_ms",
        "max_rx_frames",
        "gc_slack_ms",
        "spin_us",
        "overrun_degrade_cycles",
        "overrun_recover_cycles",
    ),
    "fallback": ("hold_ms", "ramp_nm_s"),
    "monitor": (
        "timeout_periods",
        "max_counter_delta",
        "errors_to_invalid",
        "frames_to_recover",
        "resync_frames",
        "error_window",
        "errors_in_window",
    ),
    "estimator": (
        "particles",
        "seed",
        "resample_threshold",
        "process_sd_v_m_s",
        "process_sd_omega_rad_s",
        "gate_sigma",
        "reinit_after_steps",
    ),
}


def _int(value: object, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise EcuConfigError(f"{where} = {value!r} must be an integer")
    if value < minimum:
        raise EcuConfigError(f"{where} = {value} must be >= {minimum}")
    return value


def _positive(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise EcuConfigError(f"{where} = {value!r} must be a number")
    if not (math.isfinite(value) and value > 0):
        raise EcuConfigError(f"{where} = {value!r} must be finite and > 0")
    return float(value)


def parse_config(data: Mapping[str, Any], base_dir: Path, where: str) -> EcuConfig:
    """Build an :class:`EcuConfig` from parsed TOML (paths relative to ``base_dir``)."""
    allowed = {"vehicle", "dbc", "tuning", *_KEYS}
    for key in data:
        if key not in allowed:
            raise EcuConfigError(f"{where}: unknown entry {key!r}; allowed: {sorted(allowed)}")
    tables: dict[str, Mapping[str, Any]] = {}
    for table, keys in _KEYS.items():
        section = data.get(table, {})
        if not isinstance(section, Mapping):
            raise EcuConfigError(f"{where}: {table} must be a table")
        for key in section:
            if key not in keys:
                raise EcuConfigError(f"{where}: unknown key [{table}].{key}; allowed: {keys}")
        tables[table] = section

    paths: dict[str, Path | None] = {}
    for key in ("vehicle", "dbc", "tuning"):
        value = data.get(key)
        if value is not None and not isinstance(value, str):
            raise EcuConfigError(f"{where}: {key} must be a path string")
        paths[key] = None if value is None else base_dir / value
    try:
        vehicle = load_vehicle(paths["vehicle"])
    except VehicleConfigError as exc:
        raise EcuConfigError(f"{where}: vehicle: {exc}") from exc
    try:
        tuning = load_tuning(paths["tuning"])
    except TuningError as exc:
        raise EcuConfigError(f"{where}: tuning: {exc}") from exc
    policy = parse_policy(tables["tval"].get("policy", "regulated"), f"{where}: [tval].policy")

    cyc, fb, mon, est = tables["cycle"], tables["fallback"], tables["monitor"], tables["estimator"]
    period_ms = _int(cyc.get("period_ms", 10), f"{where}: [cycle].period_ms", 1)
    hold_ms = _int(fb.get("hold_ms", 50), f"{where}: [fallback].hold_ms", 0)
    monitor_values = {
        key: _int(mon[key], f"{where}: [monitor].{key}", 1)
        for key in _KEYS["monitor"]
        if key in mon
    }
    est_values: dict[str, Any] = {}
    for key in ("particles", "seed", "reinit_after_steps"):
        if key in est:
            est_values[key] = _int(est[key], f"{where}: [estimator].{key}", 0)
    if "particles" in est_values:
        check_particles(est_values["particles"], f"{where}: [estimator].particles")
    for key in ("resample_threshold", "process_sd_v_m_s", "process_sd_omega_rad_s", "gate_sigma"):
        if key in est:
            value = est[key]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise EcuConfigError(f"{where}: [estimator].{key} = {value!r} must be a number")
            est_values[key] = float(value)
    seed = est_values.pop("seed", 0)
    if "particles" in est_values:
        est_values["n_particles"] = est_values.pop("particles")
    try:
        monitor = MonitorParams(**monitor_values)
        estimator = EstimatorParams(**est_values)
        step = EcuParams(
            vehicle=vehicle,
            period_ns=period_ms * NS_PER_MS,
            fallback_hold_ns=hold_ms * NS_PER_MS,
            fallback_ramp_nm_s=_positive(
                fb.get("ramp_nm_s", 2000.0), f"{where}: [fallback].ramp_nm_s"
            ),
            estimator=estimator,
            estimator_seed=seed,
            tuning=tuning,
            policy=policy,
            overrun_degrade_cycles=_int(
                cyc.get("overrun_degrade_cycles", 3),
                f"{where}: [cycle].overrun_degrade_cycles",
                1,
            ),
            overrun_recover_cycles=_int(
                cyc.get("overrun_recover_cycles", 100),
                f"{where}: [cycle].overrun_recover_cycles",
                1,
            ),
        )
    except ValueError as exc:
        raise EcuConfigError(f"{where}: {exc}") from exc
    spin_ns = _int(cyc.get("spin_us", 500), f"{where}: [cycle].spin_us", 0) * 1000
    if spin_ns >= step.period_ns:
        raise EcuConfigError(
            f"{where}: [cycle].spin_us = {spin_ns // 1000} must be below the period "
            f"({step.period_ns // 1000} us)"
        )
    return EcuConfig(
        step=step,
        monitor=monitor,
        dbc_path=paths["dbc"],
        max_rx_frames=_int(cyc.get("max_rx_frames", 64), f"{where}: [cycle].max_rx_frames", 1),
        gc_slack_ns=_int(cyc.get("gc_slack_ms", 2), f"{where}: [cycle].gc_slack_ms", 0) * NS_PER_MS,
        spin_ns=spin_ns,
        source=where,
    )


def with_particles(config: EcuConfig, n_particles: int | None) -> EcuConfig:
    """``config`` with another particle count (``--particles``); unchanged for None."""
    if n_particles is None:
        return config
    check_particles(n_particles, "--particles")
    try:
        estimator = dataclasses.replace(config.step.estimator, n_particles=n_particles)
    except ValueError as exc:
        raise EcuConfigError(f"--particles {n_particles}: {exc}") from exc
    return dataclasses.replace(config, step=dataclasses.replace(config.step, estimator=estimator))


def with_rate(config: EcuConfig, rate_hz: float | None) -> EcuConfig:
    """``config`` with another cycle rate (``--rate-hz``); unchanged for None.

    The period must be a whole number of nanoseconds; whether the DBC's cycle times fit
    it is checked where the ECU starts (:class:`~tval_ecu.runtime.app.EcuApp`).
    """
    if rate_hz is None:
        return config
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise EcuConfigError(f"--rate-hz {rate_hz!r} must be a positive number")
    period_ns = round(NS_PER_S / rate_hz)
    if period_ns <= 0 or abs(period_ns * rate_hz - NS_PER_S) > 1e-3:
        raise EcuConfigError(f"--rate-hz {rate_hz:g}: 1/rate is not a whole number of ns")
    try:
        step = dataclasses.replace(config.step, period_ns=period_ns)
    except ValueError as exc:
        raise EcuConfigError(f"--rate-hz {rate_hz:g}: {exc}") from exc
    return dataclasses.replace(config, step=step)


def parse_policy(value: object, where: str) -> TvalPolicy:
    """A TVAL policy name (``regulated``, ``always_on``, ``passive``)."""
    names = [p.value for p in TvalPolicy]
    if not isinstance(value, str) or value not in names:
        raise EcuConfigError(f"{where} = {value!r} must be one of {names}")
    return TvalPolicy(value)


def with_policy(config: EcuConfig, policy: TvalPolicy | None) -> EcuConfig:
    """``config`` with another TVAL policy (``--tval-policy``); unchanged for None."""
    if policy is None:
        return config
    return dataclasses.replace(config, step=dataclasses.replace(config.step, policy=policy))


def load_config(path: str | Path | None) -> EcuConfig:
    """Load an ECU configuration file; defaults when ``path`` is None."""
    if path is None:
        return default_config()
    file = Path(path)
    data = read_toml(file, EcuConfigError, "ECU configuration")
    return parse_config(data, file.parent, str(file))


def config_to_dict(config: EcuConfig) -> dict[str, Any]:
    """Everything that decides the ECU's outputs, as plain JSON-able values.

    The bench writes it next to a bus log (``LOG.ecu.json``) so that a replay of the log
    runs the same ECU without flags.
    """
    step = config.step
    return {
        "vehicle": dataclasses.asdict(step.vehicle),
        "period_ns": step.period_ns,
        "fallback_hold_ns": step.fallback_hold_ns,
        "fallback_ramp_nm_s": step.fallback_ramp_nm_s,
        "estimator": dataclasses.asdict(step.estimator),
        "estimator_seed": step.estimator_seed,
        "tuning": dataclasses.asdict(step.tuning),
        "policy": step.policy.value,
        "overrun_degrade_cycles": step.overrun_degrade_cycles,
        "overrun_recover_cycles": step.overrun_recover_cycles,
        "monitor": dataclasses.asdict(config.monitor),
        "max_rx_frames": config.max_rx_frames,
        "gc_slack_ns": config.gc_slack_ns,
        "spin_ns": config.spin_ns,
    }


def config_from_dict(data: Mapping[str, Any], where: str) -> EcuConfig:
    """The inverse of :func:`config_to_dict`; a bad entry raises :class:`EcuConfigError`."""
    estimator_record = data.get("estimator") if isinstance(data, Mapping) else None
    if isinstance(estimator_record, Mapping) and "n_particles" in estimator_record:
        # Before the filter's arrays exist: a record's count is checked like a file's.
        check_particles(estimator_record["n_particles"], f"{where}: estimator.n_particles")
    try:
        step = EcuParams(
            vehicle=VehicleParams(**data["vehicle"]),
            period_ns=int(data["period_ns"]),
            fallback_hold_ns=int(data["fallback_hold_ns"]),
            fallback_ramp_nm_s=float(data["fallback_ramp_nm_s"]),
            estimator=EstimatorParams(**data["estimator"]),
            estimator_seed=int(data["estimator_seed"]),
            tuning=_tuning_from(data["tuning"]),
            policy=TvalPolicy(data["policy"]),
            overrun_degrade_cycles=int(data["overrun_degrade_cycles"]),
            overrun_recover_cycles=int(data["overrun_recover_cycles"]),
        )
        step.vehicle.validate(f"{where}: vehicle")
        return EcuConfig(
            step=step,
            monitor=MonitorParams(**data["monitor"]),
            max_rx_frames=int(data["max_rx_frames"]),
            gc_slack_ns=int(data["gc_slack_ns"]),
            spin_ns=int(data.get("spin_ns", 0)),
            source=where,
        )
    except VehicleConfigError as exc:  # names its key already
        raise EcuConfigError(str(exc)) from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise EcuConfigError(f"{where}: not an ECU configuration record: {exc!r}") from exc


def _tuning_from(data: Mapping[str, Any]) -> TvalTuning:
    values = dict(data)
    # A record without the key was written by an ECU that had no minimum speed.
    values.setdefault("min_speed_m_s", 0.0)
    # Nor, without these keys, one that waited for D to settle before releasing.
    values.setdefault("max_dwell_s", 0.0)
    # Nor, without this one, one whose front wheel answered all of a rear force change.
    values.setdefault("front_anticipation", 1.0)
    values["increments_nm"] = tuple(float(x) for x in values["increments_nm"])
    return TvalTuning(**values)
