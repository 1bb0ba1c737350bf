"""The controller's tuning file: read here, at the edge, into the core's :class:`TvalTuning`.

The file has the tables ``dcee``, ``energy``, ``blend``, ``stability`` and ``limits``
(see ``tval_ecu/data/tval_tuning.toml``). Every key is required, unknown tables or keys
are refused, and every value is range-checked (:meth:`TvalTuning.validate`); an error
names the file, the key and the allowed range.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from tval_ecu.core.controller.tuning import TuningError, TvalTuning
from tval_ecu.tomlfile import parse_number, read_toml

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


def parse_tuning(data: Mapping[str, Any], where: str = "tuning") -> TvalTuning:
    """Build :class:`TvalTuning` from the parsed tables of a tuning file.

    Parameters
    ----------
    data
        The parsed TOML document.
    where
        The file, for the messages.

    Returns
    -------
    TvalTuning
        The checked tuning.

    Raises
    ------
    TuningError
        An unknown or missing table or key, a value of the wrong type, or one out of
        its range; the message names ``where`` and ``[table].key``.
    """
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
            values[name] = tuple(parse_number(x, label, TuningError) for x in value)
        else:
            values[name] = parse_number(value, label, TuningError)
    try:
        return TvalTuning(**values)
    except TuningError as exc:
        raise TuningError(str(exc).replace("tuning:", f"{where}:", 1)) from exc


def default_tuning_path() -> Path:
    """Path of the built-in tuning file."""
    return Path(str(resources.files("tval_ecu") / "data" / "tval_tuning.toml"))


def load_tuning(path: str | Path | None = None) -> TvalTuning:
    """Load and check a tuning file (the built-in one when ``path`` is None).

    Parameters
    ----------
    path
        The tuning file; None for the built-in one.

    Returns
    -------
    TvalTuning
        The checked tuning.

    Raises
    ------
    TuningError
        A missing, unreadable or bad file (:func:`parse_tuning`).
    """
    file = Path(path) if path is not None else default_tuning_path()
    return parse_tuning(read_toml(file, TuningError, "tuning file"), where=str(file))
