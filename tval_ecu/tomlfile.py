"""Reading the TOML data files (vehicle, tuning, ECU configuration, scenarios).

:func:`read_toml` turns every kind of bad file into one error of the caller's type;
:func:`parse_number` checks a number read from such a file (or a record) the same way
for every caller.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

#: Why a file whose tables or arrays nest deeper than the parser can follow is refused.
TOO_DEEP = "nested too deeply (tables or arrays inside one another beyond the parser's limit)"


def read_toml(path: Path, error: type[ValueError], what: str) -> dict[str, Any]:
    """Parse ``path``; a missing, unreadable or bad file raises ``error`` naming ``what``.

    Parameters
    ----------
    path
        The TOML file.
    error
        The exception raised for every kind of bad file, with a one-line message that
        names ``what`` and the file: not found, not readable (a folder, no permission),
        not UTF-8 text, not valid TOML, or nested too deeply to parse.
    what
        What the file is, for the message (``"vehicle file"``).

    Returns
    -------
    dict
        The parsed document.
    """
    where = f"{what} {str(path)!r}"
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise error(f"{where} not found") from exc
    except IsADirectoryError as exc:
        raise error(f"{where} is a folder, not a file") from exc
    except OSError as exc:
        raise error(f"{where} cannot be read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where} is not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise error(f"{where} is not UTF-8 text: {exc}") from exc
    except RecursionError as exc:
        raise error(f"{where} is not valid TOML: {TOO_DEEP}") from exc


def parse_number(value: object, where: str, error: type[ValueError]) -> float:
    """A finite number read from a file, as a float; anything else raises ``error``.

    Parameters
    ----------
    value
        The value as parsed (an int or a float; a bool, a string or a table is refused).
    where
        The entry, for the message (``"FILE: [cycle].start_s"``).
    error
        The exception raised, with the message ``"WHERE = VALUE must be a number"`` or
        ``"WHERE = VALUE must be finite"`` (inf, nan).

    Returns
    -------
    float
        ``value`` as a float.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise error(f"{where} = {value!r} must be a number")
    number = float(value)
    if not math.isfinite(number):
        raise error(f"{where} = {value!r} must be finite")
    return number
