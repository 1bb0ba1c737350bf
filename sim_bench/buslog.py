"""The bus log: every frame on the bus, in the format its file suffix names, counted.

Formats are python-can's writers: ``.log`` (candump -L), ``.asc``, ``.blf``, ``.trc``
(PCAN), ``.csv``, and ``.mf4`` when asammdf is installed; a text format's name may end in
``.gz`` (``bus.log.gz``) for a gzip-compressed file. The file is opened on entry and
closed on exit of a ``with`` block, also when a Ctrl-C or SIGTERM unwinds the run, so it
is always complete and readable (BLF and MF4 write their headers and indexes at close).
``.log`` output is a pure function of the frames and their timestamps, so lock-step runs
give byte-identical files; ``.asc`` headers carry the wall-clock date and ``.blf`` files
their creation time.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import TracebackType

import can

#: Log formats by file suffix (the text ones may also end in .gz: gzip-compressed).
LOG_FORMATS = (".log", ".asc", ".blf", ".trc", ".csv", ".mf4")
TEXT_FORMATS = (".log", ".asc", ".trc", ".csv")


class LogFormatError(ValueError):
    """A log file name whose suffix tval cannot write (or whose writer is not installed)."""


class FrameLog:
    """Writes frames to ``path`` and counts them; use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix == ".gz":
            # python-can gzips its text formats when the name ends in .gz.
            inner = Path(self.path.stem).suffix.lower()
            if inner not in TEXT_FORMATS:
                raise LogFormatError(
                    f"log file {self.path}: .gz compresses the text formats {TEXT_FORMATS} only"
                )
            suffix = inner
        if suffix not in LOG_FORMATS:
            raise LogFormatError(
                f"log file {self.path}: unknown suffix {suffix!r}; use one of {LOG_FORMATS}"
            )
        if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
            raise LogFormatError(f"log file {self.path}: .mf4 needs asammdf (pip install asammdf)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer: can.Listener | None = can.Logger(self.path)
        self.frames = 0

    def write(self, msg: can.Message) -> None:
        """Append one frame."""
        if self._writer is None:
            raise RuntimeError(f"log {self.path} is closed")
        self._writer.on_message_received(msg)
        self.frames += 1

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.stop()

    def __enter__(self) -> FrameLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
