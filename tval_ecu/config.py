"""ECU configuration: one TOML file (``tval-ecu --config FILE``), every entry optional.

Each entry is one row of :data:`SETTINGS`: its table, key, kind, unit, range, meaning
and the field its value goes to. The parser (:func:`parse_config`), the record written
next to a bus log (:func:`config_to_dict`, :func:`config_from_dict`) and the table in
``docs/configuration.md`` (:func:`render_docs`) derive from it. The defaults are those
of the fields the values go to (:class:`~tval_ecu.core.step.EcuParams`,
:class:`~tval_ecu.can.monitor.MonitorParams`,
:class:`~tval_ecu.core.estimator.filter.EstimatorParams`, :class:`EcuConfig`), in the
file's units. Unknown tables or keys and values of the wrong type are refused with the
key's name.

Regenerate the documentation after a change with
``python -m tval_ecu.config > docs/configuration.md``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from tval_ecu.can.dbc import dbc_path
from tval_ecu.can.monitor import MonitorParams
from tval_ecu.cli_args import named_value
from tval_ecu.core.controller.tuning import TuningError, TvalTuning
from tval_ecu.core.controller.tval import TvalPolicy
from tval_ecu.core.estimator.filter import EstimatorParams
from tval_ecu.core.estimator.model import MAX_SUBSTEPS
from tval_ecu.core.step import EcuParams
from tval_ecu.core.vehicle import VehicleConfigError, VehicleParams
from tval_ecu.tomlfile import read_toml
from tval_ecu.tuning_file import load_tuning
from tval_ecu.vehicle import load_vehicle

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
NS_PER_US = 1_000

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


def check_substeps(value: object, where: str) -> int:
    """A prediction sub-step count in ``1..MAX_SUBSTEPS``, else :class:`EcuConfigError`."""
    given = named_value(where, value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise EcuConfigError(f"{given} must be an integer")
    if not 1 <= value <= MAX_SUBSTEPS:
        raise EcuConfigError(f"{given} must be in 1..{MAX_SUBSTEPS}")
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
    """The configuration used when no file is given (built-in vehicle and tuning).

    Parameters
    ----------
    vehicle
        The car; None for the built-in one.

    Returns
    -------
    EcuConfig
        Every other value at its field's default (the defaults of :data:`SETTINGS`).
    """
    return EcuConfig(
        step=EcuParams(
            vehicle=vehicle if vehicle is not None else load_vehicle(), tuning=load_tuning()
        )
    )


def dbc_to_load(option: str | Path | None, config: EcuConfig | None = None) -> Path:
    """The DBC file the ECU loads: the one place that decides it.

    Parameters
    ----------
    option
        The command line's ``--dbc``, or None.
    config
        The ECU configuration, whose ``dbc`` entry comes next; None: none.

    Returns
    -------
    Path
        ``option``, else the configuration's ``dbc``, else ``$TVAL_DBC``, else the
        packaged ``tval.dbc`` (:func:`tval_ecu.can.dbc.dbc_path`).
    """
    if option is None and config is not None:
        option = config.dbc_path
    return dbc_path(option)


#: What a :class:`Setting` holds: a file's path, a policy name, an integer, any number
#: (its field's class checks the range) or a finite number > 0.
Kind = Literal["path", "policy", "int", "number", "positive"]


@dataclass(frozen=True, slots=True)
class Setting:
    """One entry of the configuration file and where its value goes.

    Attributes
    ----------
    section
        The TOML table (``"cycle"``); ``""`` for a top-level entry (the paths).
    key
        The entry's name in its table.
    kind
        ``"path"`` (a file, relative to the configuration), ``"policy"`` (a
        :class:`TvalPolicy` name), ``"int"`` (an integer >= ``minimum``), ``"number"``
        (an int or a float, whose range the field's class checks) or ``"positive"`` (a
        finite number > 0).
    unit
        The value's unit in the file (``""``: none).
    doc
        What it sets, in one line.
    target
        ``"holder.field"``, the field the value goes to: holder ``step``
        (:class:`EcuParams`), ``monitor`` (:class:`MonitorParams`), ``estimator``
        (:class:`EstimatorParams`) or ``config`` (:class:`EcuConfig`). Its default is
        the entry's default.
    scale
        The field holds the file's value times ``scale`` (``NS_PER_MS``: ms to ns).
    minimum
        The least value of an ``"int"``.
    check
        A further check of an ``"int"``, after ``minimum``: ``check(value, where)``
        raises :class:`EcuConfigError`.
    range_text
        The range as the documentation gives it, where the kind and ``minimum`` do not
        say it all.
    absent
        For a path: what is used without the entry.
    record_default
        The field's value for a ``LOG.ecu.json`` record written before the field existed;
        None: a record must have it.
    """

    section: str
    key: str
    kind: Kind
    unit: str
    doc: str
    target: str
    scale: int = 1
    minimum: int = 0
    check: Callable[[object, str], object] | None = None
    range_text: str = ""
    absent: str = ""
    record_default: int | None = None

    @property
    def holder(self) -> str:
        """Which object the value goes to (``"step"``, ``"monitor"``, ...)."""
        return self.target.partition(".")[0]

    @property
    def field_name(self) -> str:
        """The field of :attr:`holder` the value goes to."""
        return self.target.partition(".")[2]

    @property
    def name(self) -> str:
        """How messages and the documentation name the entry (``[cycle].period_ms``)."""
        return f"[{self.section}].{self.key}" if self.section else self.key

    @property
    def default(self) -> object:
        """The value used without the entry, in the file's unit: the field's default."""
        if self.kind == "path":
            return self.absent
        value = _FIELD_DEFAULTS[self.holder][self.field_name]
        if isinstance(value, TvalPolicy):
            return value.value
        return value // self.scale if self.scale != 1 else value

    def parse(self, value: object, where: str) -> object:
        """The file's value, checked, in the field's unit.

        Parameters
        ----------
        value
            The value as parsed from the file.
        where
            The file and the entry, for the message (``"FILE: [cycle].period_ms"``).

        Returns
        -------
        object
            The value for :attr:`target` (a path entry is not parsed here).

        Raises
        ------
        EcuConfigError
            A value of the wrong type or out of range, named by ``where``.
        """
        if self.kind == "policy":
            return parse_policy(value, where)
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise EcuConfigError(f"{where} = {value!r} must be an integer")
            if value < self.minimum:
                raise EcuConfigError(f"{where} = {value} must be >= {self.minimum}")
            if self.check is not None:
                self.check(value, where)
            return value * self.scale
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise EcuConfigError(f"{where} = {value!r} must be a number")
        if self.kind == "positive" and not (math.isfinite(value) and value > 0):
            raise EcuConfigError(f"{where} = {value!r} must be finite and > 0")
        return float(value)


def _est(key: str, kind: Kind, unit: str, doc: str, **more: Any) -> Setting:
    """An ``[estimator]`` entry that sets the :class:`EstimatorParams` field of its name."""
    return Setting("estimator", key, kind, unit, doc, f"estimator.{key}", **more)


def _mon(key: str, unit: str, doc: str) -> Setting:
    """A ``[monitor]`` entry: an integer >= 1 for the :class:`MonitorParams` field."""
    return Setting("monitor", key, "int", unit, doc, f"monitor.{key}", minimum=1)


#: Every entry of the configuration file, in the order of the documentation.
# fmt: off
SETTINGS: Final[tuple[Setting, ...]] = (
    Setting(
        "", "vehicle", "path", "", "vehicle data file", "step.vehicle",
        absent="the built-in sedan (`tval_ecu/data/vehicle_sedan.toml`)",
    ),
    Setting(
        "", "dbc", "path", "", "`tval-ecu`'s DBC file (`--dbc` overrides it)", "config.dbc_path",
        absent="`$TVAL_DBC`, else the packaged `tval.dbc`",
    ),
    Setting(
        "", "tuning", "path", "", "controller tuning file", "step.tuning",
        absent="the built-in `tval_ecu/data/tval_tuning.toml`",
    ),
    Setting(
        "tval", "policy", "policy", "",
        "the controller: TVAL, or a baseline (`--tval-policy` overrides it)", "step.policy",
    ),
    Setting(
        "cycle", "period_ms", "int", "ms", "base period; every DBC cycle time is a multiple",
        "step.period_ns", scale=NS_PER_MS, minimum=1,
    ),
    Setting(
        "cycle", "max_rx_frames", "int", "frames", "frames taken per cycle, the rest wait",
        "config.max_rx_frames", minimum=1,
    ),
    Setting(
        "cycle", "gc_slack_ms", "int", "ms", "slack needed for a GC run after a cycle",
        "config.gc_slack_ns", scale=NS_PER_MS,
    ),
    Setting(
        "cycle", "spin_us", "int", "us", "real time: busy-wait this long before a cycle",
        "config.spin_ns", scale=NS_PER_US, range_text=">= 0, below the period",
        record_default=0,
    ),
    Setting(
        "cycle", "overrun_degrade_cycles", "int", "cycles",
        "overruns in a row that degrade TVAL to the driver", "step.overrun_degrade_cycles",
        minimum=1,
    ),
    Setting(
        "cycle", "overrun_recover_cycles", "int", "cycles",
        "clean cycles in a row that end the degraded mode", "step.overrun_recover_cycles",
        minimum=1,
    ),
    Setting(
        "fallback", "hold_ms", "int", "ms", "hold time before the ramp to the driver",
        "step.fallback_hold_ns", scale=NS_PER_MS,
    ),
    Setting(
        "fallback", "ramp_nm_s", "positive", "N m/s", "ramp rate of each wheel torque",
        "step.fallback_ramp_nm_s",
    ),
    _mon("timeout_periods", "periods", "timeout, in DBC cycle times of the message"),
    _mon("max_counter_delta", "counts", "alive-counter step accepted (1: no frame lost)"),
    _mon("errors_to_invalid", "frames", "rejected frames in a row that invalidate"),
    _mon("frames_to_recover", "frames", "accepted frames in a row that re-validate"),
    _mon("resync_frames", "frames", "frames in sequence that follow a counter jump"),
    _mon("error_window", "frames", "frames in the error-rate window"),
    _mon("errors_in_window", "frames", "rejected frames in that window that invalidate"),
    Setting(
        "estimator", "particles", "int", "", "N, the filter's particles (`--particles` "
        "overrides it)", "estimator.n_particles", check=check_particles,
        range_text=f"{MIN_PARTICLES}..{MAX_PARTICLES}",
    ),
    Setting(
        "estimator", "seed", "int", "", "seed of the filter's numpy Generator",
        "step.estimator_seed",
    ),
    _est("resample_threshold", "number", "", "K_o: resample when N_eff < K_o N"),
    _est("process_sd_v_m_s", "number", "m/s", "process noise per step on v"),
    _est("process_sd_omega_rad_s", "number", "rad/s", "process noise per step on each wheel spin"),
    _est("gate_sigma", "number", "sd", "measurement gate, in predictive standard deviations"),
    _est(
        "reinit_after_steps", "int", "cycles", "cycles with every measurement gated before a "
        "re-initialisation",
    ),
    _est(
        "diffusion_per_sqrt_s", "number", "1/sqrt(s)", "the parameters' random walk: relative "
        "for B, C, D, absolute for E",
    ),
    _est("change_drift", "number", "sd", "k, the change test's CUSUM drift"),
    _est("change_threshold", "number", "", "h, the change test's CUSUM threshold"),
    _est(
        "substeps", "int", "", "sub-steps of the filter's prediction per cycle",
        check=check_substeps, range_text=f"1..{MAX_SUBSTEPS}",
    ),
    _est(
        "substeps_tval", "int", "", "sub-steps of the filter's prediction in a cycle after one "
        "in which TVAL acted", check=check_substeps, range_text=f"1..{MAX_SUBSTEPS}",
    ),
)
# fmt: on

#: The classes the values go to, by :attr:`Setting.holder`.
_HOLDERS: Final[dict[str, type]] = {
    "step": EcuParams,
    "monitor": MonitorParams,
    "estimator": EstimatorParams,
    "config": EcuConfig,
}
#: Each holder's field defaults: the entries' defaults.
_FIELD_DEFAULTS: Final[dict[str, dict[str, Any]]] = {
    holder: {f.name: f.default for f in dataclasses.fields(cls)} for holder, cls in _HOLDERS.items()
}
_PATHS: Final = tuple(s for s in SETTINGS if s.kind == "path")
_VALUES: Final = tuple(s for s in SETTINGS if s.kind != "path")
#: Table -> its keys, in order.
_SECTIONS: Final[dict[str, tuple[str, ...]]] = {
    table: tuple(s.key for s in _VALUES if s.section == table)
    for table in dict.fromkeys(s.section for s in _VALUES)
}
#: The entries a record holds as plain values; the monitor and estimator settings are
#: recorded whole (with the fields no entry sets), as are the vehicle and the tuning.
_RECORDED: Final = tuple(s for s in _VALUES if s.holder in ("step", "config"))
_FROM_RECORD: Final[dict[str, Callable[[Any], object]]] = {
    "policy": TvalPolicy,
    "int": int,
    "number": float,
    "positive": float,
}


def parse_config(data: Mapping[str, Any], base_dir: Path, where: str) -> EcuConfig:
    """Build an :class:`EcuConfig` from a parsed configuration file (:data:`SETTINGS`).

    Parameters
    ----------
    data
        The parsed TOML document.
    base_dir
        The folder the file's paths are relative to (the file's).
    where
        The file, for the messages.

    Returns
    -------
    EcuConfig
        The configuration; entries the file leaves out keep their defaults.

    Raises
    ------
    EcuConfigError
        An unknown table or key, a value of the wrong type or range, or a vehicle or
        tuning file that cannot be used; the message names ``where`` and the entry.
    """
    tables = _tables(data, where)
    paths: dict[str, Path | None] = {}
    for setting in _PATHS:
        value = data.get(setting.key)
        if value is not None and not isinstance(value, str):
            raise EcuConfigError(f"{where}: {setting.key} must be a path string")
        paths[setting.key] = None if value is None else base_dir / value
    try:
        vehicle = load_vehicle(paths["vehicle"])
    except VehicleConfigError as exc:
        raise EcuConfigError(f"{where}: vehicle: {exc}") from exc
    try:
        tuning = load_tuning(paths["tuning"])
    except TuningError as exc:
        raise EcuConfigError(f"{where}: tuning: {exc}") from exc
    values: dict[str, dict[str, Any]] = {holder: {} for holder in _HOLDERS}
    for setting in _VALUES:
        table = tables[setting.section]
        if setting.key in table:
            value = setting.parse(table[setting.key], f"{where}: {setting.name}")
            values[setting.holder][setting.field_name] = value
    try:
        monitor = MonitorParams(**values["monitor"])
        estimator = EstimatorParams(**values["estimator"])
        step = EcuParams(vehicle=vehicle, estimator=estimator, tuning=tuning, **values["step"])
        config = EcuConfig(
            step=step, monitor=monitor, dbc_path=paths["dbc"], source=where, **values["config"]
        )
    except ValueError as exc:
        raise EcuConfigError(f"{where}: {exc}") from exc
    if config.spin_ns >= config.period_ns:
        raise EcuConfigError(
            f"{where}: [cycle].spin_us = {config.spin_ns // NS_PER_US} must be below the "
            f"period ({config.period_ns // NS_PER_US} us)"
        )
    return config


def _tables(data: Mapping[str, Any], where: str) -> dict[str, Mapping[str, Any]]:
    """The file's tables, each checked to hold only known keys (missing ones empty)."""
    allowed = {*(s.key for s in _PATHS), *_SECTIONS}
    for key in data:
        if key not in allowed:
            raise EcuConfigError(f"{where}: unknown entry {key!r}; allowed: {sorted(allowed)}")
    tables: dict[str, Mapping[str, Any]] = {}
    for table, keys in _SECTIONS.items():
        section = data.get(table, {})
        if not isinstance(section, Mapping):
            raise EcuConfigError(f"{where}: {table} must be a table")
        for key in section:
            if key not in keys:
                raise EcuConfigError(f"{where}: unknown key [{table}].{key}; allowed: {keys}")
        tables[table] = section
    return tables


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
    runs the same ECU without flags. The values are the fields' (ns, not ms); the
    vehicle, the tuning and the monitor's and estimator's settings are recorded whole.

    Parameters
    ----------
    config
        The configuration to record.

    Returns
    -------
    dict
        The record (:func:`config_from_dict` reads it back).
    """
    step = config.step
    holders = {"step": step, "config": config}
    record: dict[str, Any] = {
        "vehicle": dataclasses.asdict(step.vehicle),
        "tuning": dataclasses.asdict(step.tuning),
        "monitor": dataclasses.asdict(config.monitor),
        "estimator": dataclasses.asdict(step.estimator),
    }
    for setting in _RECORDED:
        value = getattr(holders[setting.holder], setting.field_name)
        record[setting.field_name] = value.value if isinstance(value, TvalPolicy) else value
    return record


def config_from_dict(data: Mapping[str, Any], where: str) -> EcuConfig:
    """The inverse of :func:`config_to_dict`; a bad entry raises :class:`EcuConfigError`.

    Parameters
    ----------
    data
        The record (parsed JSON); keys it does not know are ignored.
    where
        The record's file, for the messages.

    Returns
    -------
    EcuConfig
        The configuration recorded (no DBC: the replay's ``--dbc`` or the default).

    Raises
    ------
    EcuConfigError
        A missing or bad entry, or a particle count out of range (checked before the
        filter's arrays exist).
    """
    estimator_record = data.get("estimator") if isinstance(data, Mapping) else None
    if isinstance(estimator_record, Mapping) and "n_particles" in estimator_record:
        # Before the filter's arrays exist: a record's count is checked like a file's.
        check_particles(estimator_record["n_particles"], f"{where}: estimator.n_particles")
    try:
        step = EcuParams(
            vehicle=VehicleParams(**data["vehicle"]),
            estimator=EstimatorParams(**data["estimator"]),
            tuning=_tuning_from(data["tuning"]),
            **_recorded(data, "step"),
        )
        step.vehicle.validate(f"{where}: vehicle")
        return EcuConfig(
            step=step,
            monitor=MonitorParams(**data["monitor"]),
            source=where,
            **_recorded(data, "config"),
        )
    except VehicleConfigError as exc:  # names its key already
        raise EcuConfigError(str(exc)) from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise EcuConfigError(f"{where}: not an ECU configuration record: {exc!r}") from exc


def _recorded(data: Mapping[str, Any], holder: str) -> dict[str, Any]:
    """A record's plain values for ``holder`` (``KeyError`` for a missing one)."""
    values: dict[str, Any] = {}
    for setting in _RECORDED:
        if setting.holder == holder:
            name = setting.field_name
            if setting.record_default is not None and name not in data:
                raw: object = setting.record_default
            else:
                raw = data[name]
            values[name] = _FROM_RECORD[setting.kind](raw)
    return values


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


_DOCS_INTRO: Final = """\
# The ECU configuration file

<!-- Generated from SETTINGS in tval_ecu/config.py by
     `python -m tval_ecu.config > docs/configuration.md`: edit that, not this file. -->

`tval-ecu --config FILE` (and `tval-bench run --ecu-config FILE` for the bench's
internal ECU) reads a TOML file. Every entry is optional: one left out keeps its default.
Unknown tables or keys and values of the wrong type or out of range are refused with a
one-line message that names the file and the entry. Paths are relative to the file.

The Range column is what the file's parser checks; the receive monitor's and the
estimator's values are then checked again by `MonitorParams` and `EstimatorParams`
(`resync_frames` >= 2, for one), with messages that name the field. The last column is
the field the value goes to; the bench records those fields next to a run's bus log
(`LOG.ecu.json`, in the fields' units: ns, not ms), so that a replay needs no flags."""

_DOCS_KIND: Final = {
    "path": "path",
    "policy": "string",
    "int": "integer",
    "number": "number",
    "positive": "number",
}


def _toml(value: object) -> str:
    """``value`` as TOML writes it."""
    return f'"{value}"' if isinstance(value, str) else repr(value)


def _docs_range(setting: Setting) -> str:
    if setting.range_text:
        return setting.range_text
    if setting.kind == "policy":
        return ", ".join(p.value for p in TvalPolicy)
    if setting.kind == "int":
        return f">= {setting.minimum}"
    if setting.kind == "positive":
        return "> 0"
    if setting.kind == "number":
        return f"checked by `{_HOLDERS[setting.holder].__name__}`"
    return ""


def render_docs() -> str:
    """The text of ``docs/configuration.md``: every entry of :data:`SETTINGS`.

    Returns
    -------
    str
        Markdown: a table per TOML table (key, type, default, range, unit, meaning and
        the field the value goes to), then a file that sets every value to its default.
    """
    lines = [_DOCS_INTRO]
    for table in ("", *_SECTIONS):
        lines += [
            "",
            f"## `[{table}]`" if table else "## Top level",
            "",
            "| Key | Type | Default | Range | Unit | Meaning | Goes to |",
            "|---|---|---|---|---|---|---|",
        ]
        for s in SETTINGS:
            if s.section == table:
                default = s.absent if s.kind == "path" else f"`{_toml(s.default)}`"
                goes_to = f"`{_HOLDERS[s.holder].__name__}.{s.field_name}`"
                if s.scale != 1:
                    goes_to += f" (x {s.scale})"
                lines.append(
                    f"| `{s.key}` | {_DOCS_KIND[s.kind]} | {default} | {_docs_range(s)} | "
                    f"{s.unit} | {s.doc} | {goes_to} |"
                )
    lines += ["", "## Every value at its default", "", "```toml"]
    for table in _SECTIONS:
        lines += [f"[{table}]"]
        lines += [f"{s.key} = {_toml(s.default)}" for s in _VALUES if s.section == table]
        lines += [""]
    lines[-1] = "```"
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(render_docs())
