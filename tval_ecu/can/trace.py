"""Reading a logged CAN trace, defensively: the one reader of every offline command.

``tval-ecu timing --trace`` and ``tval-bench replay`` both read their trace with
:func:`read_trace`, which either returns a :class:`Trace` or raises :class:`TraceError`
with a one-line message that names the file, where in it and why.

Formats. The format comes from the suffix: python-can's readers for ``.log`` (candump
-L), ``.asc``, ``.trc``, ``.csv`` (each also gzip-compressed as ``.gz``), ``.blf`` and
``.mf4`` (needs asammdf, the ``tval[mf4]`` extra; neither is read as ``.gz``). Text files
are read as UTF-8 with undecodable bytes replaced, line by line through a wrapper that
counts the lines, refuses one longer than :data:`MAX_LINE_CHARS` and more than
:data:`MAX_LINES` lines, and:

* candump: every non-blank line must be a frame (its line number is reported otherwise);
  data with an odd number of hex digits is refused (python-can would drop the last one);
* ``.asc``, ``.trc``: lines that are neither a header, a comment, a trigger block marker
  nor a frame python-can reads are counted and their first line numbers kept
  (:attr:`Trace.skipped_lines`); python-can skips them without a word. An ``.asc`` without
  a header is read from its first line (python-can's header scan would swallow it);
* ``.csv``: a line that does not parse is refused with its line number;
* a ``.gz`` that is not gzip, is truncated or corrupt is refused as such.

BLF files are walked before python-can reads them (:func:`check_blf`), streaming: one
object at a time from the file, containers inflated in chunks of 1 MiB, no object
(compressed or inflated) larger than :data:`MAX_BLF_OBJECT_BYTES`, at most
:data:`MAX_BLF_INFLATED_BYTES` inflated in all and :data:`MAX_FRAMES` inner objects.
Refused: a bad signature, an object size below its header's (python-can loops forever on
size 0), a truncated file or object, a container that does not inflate, or an unknown
compression method (python-can skips it).

Time. Every timestamp must be finite and within 0 ... :data:`MAX_TIMESTAMP_S` (POSIX time
before 2100); it is kept as integer nanoseconds, rounded once, here
(:func:`timestamp_ns`): to the microsecond for MF4, whose reader returns times up to
1.1e-7 s off what was written (the bench logs microseconds), to the nanosecond otherwise.
Timestamps that go backwards are refused unless ``sort`` (a stable sort). The frames the
DBC knows set the cycles an offline run goes through, so between two consecutive ones no
more than ``max_gap_s`` (default :data:`DEFAULT_MAX_GAP_S`) may pass, and all of them
within :data:`MAX_DURATION_S`: an idle gap is refused with the frame numbers and times
on either side of it instead of costing a cycle every period through it.

Frames. IDs outside the DBC, extended, remote and error frames are counted
(:attr:`Trace.foreign`) and not kept, as are frames whose length differs from the DBC's
(:attr:`Trace.dlc_mismatch`, per ID). At most :data:`MAX_FRAMES` frames are read.

Memory. Frames are kept compactly (:class:`FrameTable`: time, ID, length, payload,
flags, channel and frame number in numpy columns, :data:`BYTES_PER_FRAME` bytes for the
8-byte payloads of tval's DBC), not as python-can messages (about 400 bytes each), and
frames not kept are never stored. The bound: :data:`MAX_FRAMES` kept frames take at most
0.54 GB, up to twice that while a column grows or a sort runs; BLF checking holds one
object and one inflated chunk at a time (a few tens of MiB).
"""

from __future__ import annotations

import argparse
import gzip
import importlib.util
import math
import re
import struct
import zlib
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

import can
import numpy as np
import numpy.typing as npt
from can.io.generic import MessageReader

from tval_ecu.can.dbc import CanDatabase

NS_PER_S: Final = 1_000_000_000

#: Formats read, by suffix.
TRACE_SUFFIXES: Final = (".log", ".asc", ".blf", ".trc", ".csv", ".mf4")
#: The text formats, also read gzip-compressed (``.log.gz``).
TEXT_SUFFIXES: Final = (".log", ".asc", ".trc", ".csv")

#: A trace of more frames than this is refused.
MAX_FRAMES: Final = 20_000_000
#: A text trace of more lines than this is refused (blank and skipped lines count).
MAX_LINES: Final = 2 * MAX_FRAMES
#: A text line longer than this (characters, without the newline) is refused.
MAX_LINE_CHARS: Final = 4096
#: The latest timestamp accepted: 2100-01-01T00:00:00Z as POSIX time.
MAX_TIMESTAMP_S: Final = 4_102_444_800.0
#: The longest time the DBC's frames of one trace may span (6 h).
MAX_DURATION_S: Final = 21_600.0
#: The longest time allowed between two consecutive DBC frames, unless raised.
DEFAULT_MAX_GAP_S: Final = 60.0
#: The largest BLF object, compressed or inflated (python-can holds one in memory).
MAX_BLF_OBJECT_BYTES: Final = 16 * 1024 * 1024
#: The most a BLF may inflate to in all (128 bytes per frame of :data:`MAX_FRAMES`).
MAX_BLF_INFLATED_BYTES: Final = 128 * MAX_FRAMES
#: Bytes per kept frame of an 8-byte payload (:class:`FrameTable`).
BYTES_PER_FRAME: Final = 8 + 4 + 1 + 1 + 1 + 4 + 8
#: Timestamp resolution (ns) per format where the reader's times need rounding.
RESOLUTION_NS: Final = {".mf4": 1_000}
#: How many skipped line numbers a trace keeps.
SKIPPED_KEPT: Final = 10

FLAG_RX: Final = 1
FLAG_FD: Final = 2
FLAG_BRS: Final = 4
FLAG_ESI: Final = 8

_CANDUMP_LINE = re.compile(
    r"^\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}#"
    r"(?P<data>R\d?|#[0-9A-Fa-f][0-9A-Fa-f]*|[0-9A-Fa-f]*)(\s+[RT])?$"
)
_ASC_HEADER = re.compile(r"^(date\s|base\s|//)", re.IGNORECASE)
_ASC_EVENTS = re.compile(r"^(no\s+)?internal\s+events\s+logged", re.IGNORECASE)
_ASC_NOT_A_FRAME = re.compile(
    r"^(//|date\s|base\s|(no\s+)?internal\s+events\s+logged|begin\s+triggerblock|"
    r"end\s+triggerblock|\d+\.\d+\s+start\s+of\s+measurement)",
    re.IGNORECASE,
)
#: Ends python-can's ASC header scan on a line of its own, so it does not take a frame.
_ASC_END_OF_HEADER = "no internal events logged\n"

_BLF_FILE_HEADER_SIZE = 144
_BLF_OBJ = struct.Struct("<4sHHII")
_BLF_LOG_CONTAINER = 10
_BLF_CONTAINER_HEADER_SIZE = 16
_BLF_NO_COMPRESSION = 0
_BLF_ZLIB = 2
_BLF_CHUNK_BYTES = 1024 * 1024


class TraceError(ValueError):
    """A trace that cannot be used; the message says which file, where and why."""


def add_max_gap_argument(parser: argparse.ArgumentParser) -> None:
    """Add the ``--max-gap-s`` option of every command that reads a trace."""
    parser.add_argument(
        "--max-gap-s",
        type=float,
        default=DEFAULT_MAX_GAP_S,
        help=f"longest time allowed between two frames of the trace (default: "
        f"{DEFAULT_MAX_GAP_S:g} s; a longer gap is refused, not cycled through)",
    )


def timestamp_ns(timestamp_s: float, resolution_ns: int = 1) -> int:
    """A reader's timestamp as integer nanoseconds, rounded to ``resolution_ns``."""
    if resolution_ns == 1:
        return round(timestamp_s * NS_PER_S)
    return round(timestamp_s * (NS_PER_S / resolution_ns)) * resolution_ns


@dataclass(frozen=True, slots=True)
class FrameTable:
    """Frames in numpy columns, row ``i`` one frame (module docstring, "Memory").

    ``payload`` is zero-padded to the widest frame; ``length`` says how much of it is the
    frame's. ``number`` is the frame's 1-based position among all frames of its file (0
    for frames that come from no file).
    """

    t_ns: npt.NDArray[np.int64]
    can_id: npt.NDArray[np.uint32]
    length: npt.NDArray[np.uint8]
    payload: npt.NDArray[np.uint8]  # (frames, width)
    flags: npt.NDArray[np.uint8]
    channel: npt.NDArray[np.uint8]
    number: npt.NDArray[np.uint32]
    channels: tuple[str | int | None, ...]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def data(self, i: int) -> bytes:
        """The payload of frame ``i``."""
        return self.payload[i, : int(self.length[i])].tobytes()

    def message(self, i: int) -> can.Message:
        """Frame ``i`` as a python-can message (a new object each call)."""
        flags = int(self.flags[i])
        return can.Message(
            timestamp=int(self.t_ns[i]) / NS_PER_S,
            arbitration_id=int(self.can_id[i]),
            is_extended_id=False,
            data=self.data(i),
            channel=self.channels[int(self.channel[i])],
            is_rx=bool(flags & FLAG_RX),
            is_fd=bool(flags & FLAG_FD),
            bitrate_switch=bool(flags & FLAG_BRS),
            error_state_indicator=bool(flags & FLAG_ESI),
        )

    def __iter__(self) -> Iterator[can.Message]:
        for i in range(len(self)):
            yield self.message(i)

    def take(self, index: npt.NDArray[np.intp]) -> FrameTable:
        """The frames at ``index`` (positions), in that order."""
        return FrameTable(
            self.t_ns[index],
            self.can_id[index],
            self.length[index],
            self.payload[index],
            self.flags[index],
            self.channel[index],
            self.number[index],
            self.channels,
        )


class FrameTableBuilder:
    """Collects frames into a :class:`FrameTable` (about :data:`BYTES_PER_FRAME` each)."""

    def __init__(self, width: int) -> None:
        self.width = width
        self._t = array("q")
        self._id = array("I")
        self._length = array("B")
        self._flags = array("B")
        self._channel = array("B")
        self._number = array("I")
        self._payload = bytearray()
        self._channels: dict[str | int | None, int] = {}

    def __len__(self) -> int:
        return len(self._t)

    def append(self, msg: can.Message, t_ns: int, number: int = 0) -> None:
        """Add one frame stamped ``t_ns`` (its ``number`` in its file, if any)."""
        data = bytes(msg.data)
        if len(data) > self.width:
            raise ValueError(f"a frame of {len(data)} bytes in a table {self.width} wide")
        channel = msg.channel
        key = channel if channel is None or isinstance(channel, int | str) else str(channel)
        code = self._channels.get(key)
        if code is None:
            if len(self._channels) == 256:
                raise TraceError(f"frame {number}: more than 256 different channels")
            code = self._channels[key] = len(self._channels)
        flags = (
            (FLAG_RX if msg.is_rx else 0)
            | (FLAG_FD if msg.is_fd else 0)
            | (FLAG_BRS if msg.bitrate_switch else 0)
            | (FLAG_ESI if msg.error_state_indicator else 0)
        )
        self._t.append(t_ns)
        self._id.append(msg.arbitration_id)
        self._length.append(len(data))
        self._flags.append(flags)
        self._channel.append(code)
        self._number.append(number)
        self._payload += data
        self._payload += bytes(self.width - len(data))

    def build(self) -> FrameTable:
        """The table of the frames added so far."""
        n = len(self._t)
        # The arrays share the builder's buffers (no copy): add nothing after this.
        return FrameTable(
            np.frombuffer(self._t, dtype=np.int64),
            np.frombuffer(self._id, dtype=np.uint32),
            np.frombuffer(self._length, dtype=np.uint8),
            np.frombuffer(self._payload, dtype=np.uint8).reshape(n, self.width),
            np.frombuffer(self._flags, dtype=np.uint8),
            np.frombuffer(self._channel, dtype=np.uint8),
            np.frombuffer(self._number, dtype=np.uint32),
            tuple(self._channels),
        )


@dataclass(frozen=True, slots=True)
class Trace:
    """The DBC's frames of a log, in order, with what was left out and why."""

    path: Path
    #: Frames whose ID and length are the DBC's, in time order.
    frames: FrameTable
    #: Every frame the reader returned.
    frames_read: int
    #: Frames not in the DBC (or extended, remote, error frames): not kept.
    foreign: int = 0
    #: Frames of a DBC ID with another length: not kept.
    dlc_mismatch: int = 0
    #: Whether timestamps went backwards and the frames were sorted.
    sorted_frames: bool = False
    dlc_mismatch_ids: dict[int, int] = field(default_factory=dict)
    #: Text lines that hold no frame python-can reads, nor a header or comment.
    skipped_lines: int = 0
    #: The first :data:`SKIPPED_KEPT` of them (line numbers, from 1).
    skipped_line_numbers: tuple[int, ...] = ()


def skipped_text(trace: Trace) -> str:
    """The lines of a trace that held no frame (:attr:`Trace.skipped_lines`), as a sentence."""
    numbers = ", ".join(map(str, trace.skipped_line_numbers))
    more = ", ..." if trace.skipped_lines > len(trace.skipped_line_numbers) else ""
    n = trace.skipped_lines
    lines = "1 line holds" if n == 1 else f"{n} lines hold"
    return (
        f"{trace.path}: {lines} no frame that can be read and "
        f"{'was' if n == 1 else 'were'} skipped (line{'' if n == 1 else 's'} {numbers}{more})"
    )


def real_suffix(path: Path) -> tuple[str, bool]:
    """The format suffix of a trace file and whether it is gzip-compressed (``.gz``)."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        return (suffixes[-2] if len(suffixes) > 1 else ""), True
    return (suffixes[-1] if suffixes else ""), False


class _Lines:
    """A text trace's lines for python-can's reader: bounded, counted and checked."""

    def __init__(self, path: Path, fh: IO[str], suffix: str) -> None:
        self.path = path
        self.number = 0
        self.skipped = 0
        self.skipped_numbers: list[int] = []
        self._fh = fh
        self._suffix = suffix
        self._asc_header = suffix == ".asc"
        self._stash: str | None = None
        self._pending = 0  # lines that should hold a frame, since the last frame
        self._pending_numbers: list[int] = []
        self._last_candidate = 0

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._stash is not None:
            line, self._stash = self._stash, None
            return self._account(line)
        line = self._fh.readline(MAX_LINE_CHARS + 2)
        if not line:
            raise StopIteration
        if len(line.rstrip("\r\n")) > MAX_LINE_CHARS:
            raise TraceError(
                f"{self.path}: line {self.number + 1} is longer than {MAX_LINE_CHARS} characters"
            )
        if self._asc_header:
            text = line.strip()
            if not text or _ASC_EVENTS.match(text):
                self._asc_header = False
            elif not _ASC_HEADER.match(text):
                self._asc_header = False
                self._stash = line
                return _ASC_END_OF_HEADER
        return self._account(line)

    def _account(self, line: str) -> str:
        self.number += 1
        if self.number > MAX_LINES:
            raise TraceError(f"{self.path}: more than {MAX_LINES} lines")
        text = line.strip()
        if not text:
            return line
        if self._suffix == ".log":
            self._check_candump(text)
        elif self._not_a_frame(text):
            return line
        self._pending += 1
        self._last_candidate = self.number
        if len(self._pending_numbers) < SKIPPED_KEPT + 1:
            self._pending_numbers.append(self.number)
        return line

    def _not_a_frame(self, text: str) -> bool:
        """A header, comment or marker line (of ``.asc``, ``.trc``; ``.csv``'s first)."""
        if self._suffix == ".asc":
            return _ASC_NOT_A_FRAME.match(text) is not None
        if self._suffix == ".trc":
            return text.startswith(";")
        return self._suffix == ".csv" and self.number == 1

    def _check_candump(self, text: str) -> None:
        match = _CANDUMP_LINE.match(text)
        if match is None:
            raise TraceError(f"{self.path}: line {self.number} is not a candump frame: {text!r}")
        data = match.group("data")
        digits = data[2:] if data.startswith("#") else "" if data[:1] in "Rr" else data
        if len(digits) % 2:
            raise TraceError(
                f"{self.path}: line {self.number}: odd number of hex digits in the data "
                f"{data!r} (whole bytes only): {text!r}"
            )

    def frame_read(self) -> None:
        """The reader returned a frame: the last line that should hold one did."""
        if self._pending <= 1:
            if self._pending:
                self._pending = 0
                self._pending_numbers.clear()
            return
        self._skip(
            self._pending - 1, [n for n in self._pending_numbers if n != self._last_candidate]
        )

    def finish(self) -> None:
        """End of the file: lines that should have held a frame since the last one did not."""
        self._skip(self._pending, self._pending_numbers)

    def _skip(self, count: int, numbers: list[int]) -> None:
        self.skipped += count
        room = SKIPPED_KEPT - len(self.skipped_numbers)
        self.skipped_numbers.extend(numbers[: max(room, 0)])
        self._pending = 0
        self._pending_numbers.clear()

    def close(self) -> None:
        """Close the file (python-can's reader calls this when it stops)."""
        self._fh.close()


class _BlfObjects:
    """Walks the objects inside a BLF's containers as python-can does, chunk by chunk."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.objects = 0
        self.inflated = 0
        self._buf = bytearray()

    def feed(self, chunk: bytes) -> None:
        self.inflated += len(chunk)
        if self.inflated > MAX_BLF_INFLATED_BYTES:
            raise TraceError(f"{self.path}: inflates to more than {MAX_BLF_INFLATED_BYTES} bytes")
        buf = self._buf
        buf += chunk
        pos = 0
        end = len(buf)
        while True:
            found = buf.find(b"LOBJ", pos, pos + 8)
            if found < 0:
                if pos + 8 > end:
                    break  # the next object starts in the next chunk
                raise TraceError(
                    f"{self.path}: corrupt log data: no object where one should start "
                    f"(inflated byte {self.inflated - end + pos})"
                )
            pos = found
            if pos + _BLF_OBJ.size > end:
                break
            _, header_size, _, obj_size, _ = _BLF_OBJ.unpack_from(buf, pos)
            if obj_size < max(header_size, _BLF_OBJ.size):
                raise TraceError(
                    f"{self.path}: corrupt inner object (size {obj_size}, header {header_size}) "
                    f"in the log data"
                )
            if obj_size > MAX_BLF_OBJECT_BYTES:
                raise TraceError(
                    f"{self.path}: inner object of {obj_size} bytes (at most "
                    f"{MAX_BLF_OBJECT_BYTES} are read)"
                )
            if pos + obj_size > end:
                break
            self.objects += 1
            if self.objects > MAX_FRAMES:
                raise TraceError(f"{self.path}: more than {MAX_FRAMES} objects")
            pos += obj_size
        del buf[:pos]

    def finish(self) -> None:
        if b"LOBJ" in self._buf:
            raise TraceError(f"{self.path}: truncated: the last object of the log data ends early")


def check_blf(path: Path) -> None:
    """Walk a BLF file's objects, streaming and bounded (module docstring); raise if bad."""
    size = path.stat().st_size
    inner = _BlfObjects(path)
    with path.open("rb") as fh:
        head = fh.read(_BLF_FILE_HEADER_SIZE)
        if len(head) < _BLF_FILE_HEADER_SIZE or head[:4] != b"LOGG":
            raise TraceError(f"{path}: not a BLF file (no LOGG header)")
        header_size = struct.unpack_from("<I", head, 4)[0]
        if not _BLF_FILE_HEADER_SIZE <= header_size <= size:
            raise TraceError(f"{path}: corrupt file header (header size {header_size})")
        fh.seek(header_size)
        pos = header_size
        while True:
            obj_header = fh.read(_BLF_OBJ.size)
            if not obj_header:
                break
            if len(obj_header) < _BLF_OBJ.size:
                raise TraceError(f"{path}: truncated object header at byte {pos}")
            signature, _, _, obj_size, obj_type = _BLF_OBJ.unpack(obj_header)
            if signature != b"LOBJ":
                raise TraceError(f"{path}: corrupt object at byte {pos} (signature {signature!r})")
            if obj_size < _BLF_OBJ.size:
                raise TraceError(f"{path}: corrupt object at byte {pos} (size {obj_size})")
            if pos + obj_size > size:
                raise TraceError(f"{path}: truncated: object at byte {pos} runs past the end")
            if obj_size > MAX_BLF_OBJECT_BYTES:
                raise TraceError(
                    f"{path}: object of {obj_size} bytes at byte {pos} (at most "
                    f"{MAX_BLF_OBJECT_BYTES} are read)"
                )
            body = fh.read(obj_size - _BLF_OBJ.size)
            fh.read(obj_size % 4)  # padding, as python-can reads it
            if obj_type == _BLF_LOG_CONTAINER:
                _inflate_container(path, pos, body, inner)
            pos += obj_size + obj_size % 4
    inner.finish()


def _inflate_container(path: Path, pos: int, body: bytes, inner: _BlfObjects) -> None:
    if len(body) < _BLF_CONTAINER_HEADER_SIZE:
        raise TraceError(f"{path}: corrupt container at byte {pos} (no container header)")
    method = struct.unpack_from("<H", body, 0)[0]
    data = body[_BLF_CONTAINER_HEADER_SIZE:]
    if method == _BLF_NO_COMPRESSION:
        inner.feed(data)
        return
    if method != _BLF_ZLIB:
        raise TraceError(f"{path}: container at byte {pos}: unknown compression method {method}")
    inflater = zlib.decompressobj()
    inflated = 0
    try:
        while data:
            chunk = inflater.decompress(data, _BLF_CHUNK_BYTES)
            data = inflater.unconsumed_tail
            inflated += len(chunk)
            if inflated > MAX_BLF_OBJECT_BYTES:
                raise TraceError(
                    f"{path}: container at byte {pos} inflates to more than "
                    f"{MAX_BLF_OBJECT_BYTES} bytes"
                )
            inner.feed(chunk)
            if inflater.eof:
                break
    except zlib.error as exc:
        raise TraceError(f"{path}: corrupt container at byte {pos}: {exc}") from exc
    if not inflater.eof:
        raise TraceError(f"{path}: corrupt container at byte {pos}: compressed data ends early")


def _open_reader(path: Path, suffix: str, compressed: bool) -> tuple[MessageReader, _Lines | None]:
    if suffix == ".blf":
        check_blf(path)
        return can.BLFReader(str(path)), None
    if suffix == ".mf4":
        if importlib.util.find_spec("asammdf") is None:
            raise TraceError(f"{path}: reading .mf4 needs asammdf (pip install 'tval[mf4]')")
        return can.MF4Reader(str(path)), None
    fh: IO[str]
    if compressed:
        fh = gzip.open(path, "rt", encoding="utf-8", errors="replace")  # noqa: SIM115
    else:
        fh = path.open(encoding="utf-8", errors="replace")
    lines = _Lines(path, fh, suffix)
    readers: dict[str, type[MessageReader]] = {
        ".log": can.CanutilsLogReader,
        ".asc": can.ASCReader,
        ".trc": can.TRCReader,
        ".csv": can.CSVReader,
    }
    try:
        return readers[suffix](lines), lines  # type: ignore[arg-type]
    except BaseException:
        fh.close()
        raise


def read_trace(
    path: Path, db: CanDatabase, sort: bool = False, max_gap_s: float = DEFAULT_MAX_GAP_S
) -> Trace:
    """Read and check a trace (module docstring); raise :class:`TraceError` when unusable.

    Parameters
    ----------
    path
        The trace file; its suffix names the format.
    db
        The DBC: which frames are kept (ID and length).
    sort
        Sort frames whose timestamps go backwards instead of refusing them.
    max_gap_s
        The longest time allowed between two consecutive kept frames.
    """
    if not (math.isfinite(max_gap_s) and 0 < max_gap_s <= MAX_DURATION_S):
        raise TraceError(f"--max-gap-s {max_gap_s!r} must be > 0 and <= {MAX_DURATION_S:g}")
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    suffix, compressed = real_suffix(path)
    if suffix not in TRACE_SUFFIXES:
        raise TraceError(
            f"{path}: unknown trace format {suffix or '(none)'!r}; readable: "
            f"{', '.join(TRACE_SUFFIXES)} (the text formats also .gz)"
        )
    if compressed and suffix not in TEXT_SUFFIXES:
        raise TraceError(f"{path}: {suffix} is compressed itself; {suffix}.gz is not read")
    resolution_ns = RESOLUTION_NS.get(suffix, 1)
    width = max(spec.dlc for spec in db.specs)
    kept = FrameTableBuilder(width)
    foreign = dlc_mismatch = backwards = read = 0
    first_backwards: tuple[int, int, int] | None = None
    mismatch_ids: dict[int, int] = {}
    previous_ns = -1
    lines: _Lines | None = None
    try:
        reader, lines = _open_reader(path, suffix, compressed)
        with reader:
            for msg in reader:
                if lines is not None:
                    lines.frame_read()
                read += 1
                if read > MAX_FRAMES:
                    raise TraceError(f"{path}: more than {MAX_FRAMES} frames")
                ts = msg.timestamp
                if not (math.isfinite(ts) and 0.0 <= ts <= MAX_TIMESTAMP_S):
                    where = f"frame {read}" + ("" if lines is None else f" (line {lines.number})")
                    raise TraceError(
                        f"{path}: {where}: timestamp {ts!r} s is not a time from 0 to "
                        f"{MAX_TIMESTAMP_S:.0f} s"
                    )
                t_ns = timestamp_ns(ts, resolution_ns)
                if t_ns < previous_ns:
                    backwards += 1
                    if first_backwards is None:
                        first_backwards = (read, t_ns, previous_ns)
                previous_ns = t_ns
                codec = db.by_id.get(msg.arbitration_id)
                if codec is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                    foreign += 1
                elif len(msg.data) != codec.spec.dlc:
                    dlc_mismatch += 1
                    mismatch_ids[msg.arbitration_id] = mismatch_ids.get(msg.arbitration_id, 0) + 1
                else:
                    kept.append(msg, t_ns, read)
        if lines is not None:
            lines.finish()
    except TraceError:
        raise
    except gzip.BadGzipFile as exc:
        raise TraceError(f"{path}: not a gzip file ({exc})") from exc
    except EOFError as exc:
        raise TraceError(f"{path}: truncated: the compressed data ends early") from exc
    except zlib.error as exc:
        raise TraceError(f"{path}: corrupt compressed data: {exc}") from exc
    except Exception as exc:  # python-can's readers raise many unrelated types
        where = "" if lines is None or not lines.number else f" (line {lines.number})"
        raise TraceError(
            f"{path}: cannot read as {suffix}{where}: {type(exc).__name__}: {exc}"
        ) from exc
    frames = kept.build()
    if first_backwards is not None:
        number, t_ns, before_ns = first_backwards
        if not sort:
            raise TraceError(
                f"{path}: timestamps go backwards at frame {number} ({t_ns / NS_PER_S:.6f} s "
                f"after {before_ns / NS_PER_S:.6f} s), {backwards} times; use --sort"
            )
        frames = frames.take(np.argsort(frames.t_ns, kind="stable"))
    _check_span(path, frames, max_gap_s)
    return Trace(
        path=path,
        frames=frames,
        frames_read=read,
        foreign=foreign,
        dlc_mismatch=dlc_mismatch,
        sorted_frames=first_backwards is not None,
        dlc_mismatch_ids=mismatch_ids,
        skipped_lines=0 if lines is None else lines.skipped,
        skipped_line_numbers=() if lines is None else tuple(lines.skipped_numbers),
    )


def _check_span(path: Path, frames: FrameTable, max_gap_s: float) -> None:
    """Refuse an idle gap over ``max_gap_s`` and a span over :data:`MAX_DURATION_S`."""
    if len(frames) < 2:
        return
    t = frames.t_ns
    gaps = np.diff(t)
    over = np.flatnonzero(gaps > round(max_gap_s * NS_PER_S))
    if over.size:
        i = int(over[0])
        more = "" if over.size == 1 else f", the first of {over.size} such gaps"
        raise TraceError(
            f"{path}: {gaps[i] / NS_PER_S:.6f} s without a frame between frame "
            f"{frames.number[i]} (t = {t[i] / NS_PER_S:.6f} s) and frame "
            f"{frames.number[i + 1]} (t = {t[i + 1] / NS_PER_S:.6f} s): more than the "
            f"{max_gap_s:g} s allowed{more} (--max-gap-s raises the limit)"
        )
    span_s = (int(t[-1]) - int(t[0])) / NS_PER_S
    if span_s > MAX_DURATION_S:
        raise TraceError(
            f"{path}: its frames span {span_s:.0f} s, more than the {MAX_DURATION_S:.0f} s "
            f"one trace may (split it)"
        )
