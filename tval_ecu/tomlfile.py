"""Reading the TOML data files (vehicle, ECU configuration) with one kind of error."""

from __future__ import annotations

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
