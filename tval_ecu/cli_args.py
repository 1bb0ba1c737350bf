"""What the command lines of ``tval-ecu`` and ``tval-bench`` check and handle alike.

:func:`add_policy_argument` defines the ``--tval-policy`` option both have. The output
checks raise :class:`ArgumentError` with one line that names the option and the path;
both CLIs print it as ``PROG: error: MESSAGE`` and exit 2. They run before any long work
(a simulation, a replay, a timing run) starts, so that a path that cannot be written is
refused at once instead of after the work. :func:`quiet_broken_pipe` ends a CLI whose
reader went away (``tval-ecu params | head``) without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

from tval_ecu.core.controller.tval import POLICY_NAMES

#: The exit code when stdout's reader went away: 128 + SIGPIPE (13), what a shell reports
#: for a process that SIGPIPE ended (``yes | head``), so not 1 (``replay --check``'s
#: "differs") or 2 (bad input).
EXIT_BROKEN_PIPE = 141


class ArgumentError(ValueError):
    """A command-line value that cannot be used; the message names the option."""


def add_policy_argument(parser: argparse.ArgumentParser, whose: str = "") -> None:
    """Add the ``--tval-policy`` option (the ECU's controller policy, default: the config's).

    Parameters
    ----------
    parser
        The command's parser.
    whose
        Words the help text starts with, naming the ECU it configures.
    """
    parser.add_argument(
        "--tval-policy",
        choices=POLICY_NAMES,
        default=None,
        help=f"{whose}regulated (default: TVAL), always_on (torque vectoring without "
        "regulation) or passive (driver only, estimator running)",
    )


def named_value(where: str, value: object) -> str:
    """How an error names a value: ``--seed -1`` for an option, ``key = -1`` for an entry."""
    return f"{where} {value!r}" if where.startswith("--") else f"{where} = {value!r}"


def quiet_broken_pipe() -> int:
    """Silence a CLI whose stdout (or stderr) reader has gone; return its exit code.

    Python reports a closed pipe as :class:`BrokenPipeError` on the write, and again when
    it flushes the streams at exit; pointing both at ``/dev/null`` lets the process end
    quietly, as CLIs do.

    Returns
    -------
    int
        :data:`EXIT_BROKEN_PIPE`.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for stream in (sys.stdout, sys.stderr):
            # A stream without a file descriptor (a test's capture) has nothing to redirect.
            with contextlib.suppress(AttributeError, OSError, ValueError):
                os.dup2(devnull, stream.fileno())
    finally:
        os.close(devnull)
    return EXIT_BROKEN_PIPE


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (``.`` for a relative path)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_ancestors(folder: Path, option: str, given: Path) -> None:
    """``folder`` (or the nearest of its ancestors that exists) is a writable folder."""
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        raise ArgumentError(f"{option} {given}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ArgumentError(f"{option} {given}: folder {existing} is not writable")


def check_output_dir(path: Path, option: str) -> None:
    """Refuse an output folder that cannot be created or written (``--out``).

    Parameters
    ----------
    path
        The folder; it may exist (a folder) or not (created later, with its parents).
    option
        The option that named it, for the message.

    Raises
    ------
    ArgumentError
        ``path`` is a file (or another non-folder), lies under one, or its nearest
        existing folder is not writable.
    """
    try:
        if path.exists():
            if not path.is_dir():
                raise ArgumentError(f"{option} {path} is a file, not a folder")
            if not os.access(path, os.W_OK | os.X_OK):
                raise ArgumentError(f"{option} {path}: folder is not writable")
            return
        _check_ancestors(path, option, path)
    except OSError as exc:
        raise ArgumentError(f"{option} {path}: {exc.strerror or exc}") from exc


def check_output_file(path: Path, option: str, parents_created: bool = True) -> None:
    """Refuse an output file that cannot be written (``--log``, ``--json``, ``--update-ref``).

    Parameters
    ----------
    path
        The file; an existing file is overwritten.
    option
        The option that named it, for the message.
    parents_created
        Whether the writer creates missing parent folders; when not, the parent must exist.

    Raises
    ------
    ArgumentError
        ``path`` is a folder, its parent is missing (``parents_created`` false) or lies
        under a file, or the folder it goes in is not writable.
    """
    try:
        if path.is_dir():
            raise ArgumentError(f"{option} {path} is a folder, not a file")
        if path.exists() and not os.access(path, os.W_OK):
            raise ArgumentError(f"{option} {path}: file is not writable")
        parent = path.parent
        if not parents_created and not parent.exists():
            raise ArgumentError(f"{option} {path}: folder {parent} does not exist")
        _check_ancestors(parent, option, path)
    except OSError as exc:
        raise ArgumentError(f"{option} {path}: {exc.strerror or exc}") from exc


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` (instead of raising) while the block runs.

    The handlers installed before are put back after it.
    """
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for sig in previous:
        signal.signal(sig, _on_signal)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
