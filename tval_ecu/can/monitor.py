"""Receive monitor: whole-frame checks, alive counters, timeouts and debounced validity.

All time is integer nanoseconds passed in by the caller; nothing here reads a clock.
Per message, in the order a frame meets them:

1. DLC, CRC, then each signal's DBC range (:meth:`MessageCodec.decode`): any failure
   rejects the whole frame.
2. Alive counter, as the AUTOSAR E2E check and state machine read it (the counter is
   4 bits, so "behind" and "ahead" are the halves of the circle around the last accepted
   counter c):

   - c+1 .. c+``max_counter_delta``: in sequence; a step above 1 counts the frames lost;
   - c itself: a repeat, never new data (rejected);
   - c-1 .. c-7: older than the last accepted (a stale or replayed frame): rejected;
   - any other counter (a jump ahead, c+``max_counter_delta``+1 .. c+8): rejected, and
     the start of a candidate sequence. ``resync_frames`` frames in a row, each
     1..``max_counter_delta`` after the one before and each still ahead of c,
     re-synchronise the monitor on the new sequence: the last of them is accepted. Any
     other frame (in sequence with c, a repeat, or behind c) drops the candidate, so
     frames older than the last accepted never take part in a re-synchronisation.

   A timeout forgets the reference counter (a sender that restarts is silent first);
   the first frame after it, as the first frame after start-up, is taken as the new
   reference.
3. Debounce: ``errors_to_invalid`` rejected frames in a row, or ``errors_in_window``
   rejected frames among the last ``error_window`` received (an intermittent fault that
   never gives two in a row), make the message invalid; it is valid again after
   ``frames_to_recover`` accepted frames in a row once the window holds fewer than
   ``errors_in_window`` rejected frames (and valid for the first time after start-up
   after ``frames_to_recover`` accepted frames).
4. Timeout: no accepted frame for ``timeout_periods`` of the message's DBC cycle time
   makes it invalid; recovery then needs ``frames_to_recover`` fresh frames.

Frames with an ID the DBC does not know, or error, remote, extended or FD frames, are
ignored and counted. Frames the DBC knows but this node does not receive are counted
apart (they are normal on a shared bus).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from tval_ecu.can.dbc import CanDatabase, DecodedValue, FrameError, FrameFault, MessageCodec
from tval_ecu.can.e2e import COUNTER_MODULO
from tval_ecu.core.messages import RxStatus

T = TypeVar("T")
SignalMap = Mapping[str, DecodedValue]

#: Counters c-1 .. c-BEHIND of the last accepted c are older frames (module docstring).
BEHIND = COUNTER_MODULO // 2 - 1
#: The largest accepted counter step: the counters ahead of c that are not behind it.
MAX_COUNTER_DELTA = COUNTER_MODULO - 1 - BEHIND
#: The longest error-rate window (frames).
MAX_ERROR_WINDOW = 64


@dataclass(frozen=True, slots=True)
class MonitorParams:
    """Debounce, counter and timeout settings of the receive monitor."""

    timeout_periods: int = 3
    max_counter_delta: int = 2
    errors_to_invalid: int = 2
    frames_to_recover: int = 3
    resync_frames: int = 3
    error_window: int = 10
    errors_in_window: int = 3

    def __post_init__(self) -> None:
        for name in (
            "timeout_periods",
            "errors_to_invalid",
            "frames_to_recover",
            "errors_in_window",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"monitor {name} = {getattr(self, name)} must be >= 1")
        if self.resync_frames < 2:
            raise ValueError(
                f"monitor resync_frames = {self.resync_frames} must be >= 2 (one frame that "
                "jumps is never taken as a new sequence on its own)"
            )
        if not 1 <= self.max_counter_delta <= MAX_COUNTER_DELTA:
            raise ValueError(
                f"monitor max_counter_delta = {self.max_counter_delta} must be in "
                f"1..{MAX_COUNTER_DELTA} (the half of the counter's circle ahead of the "
                "last accepted counter)"
            )
        if not self.errors_in_window <= self.error_window <= MAX_ERROR_WINDOW:
            raise ValueError(
                f"monitor error_window = {self.error_window} must be in "
                f"errors_in_window ({self.errors_in_window})..{MAX_ERROR_WINDOW}"
            )


@dataclass(slots=True)
class MessageStats:
    """Counts of one message since start."""

    accepted: int = 0
    lost: int = 0
    timeouts: int = 0
    rejected_total: int = 0
    rejected: dict[FrameFault, int] = field(default_factory=lambda: dict.fromkeys(FrameFault, 0))


class MessageMonitor:
    """Receive state of one message (module docstring for the rules)."""

    def __init__(self, codec: MessageCodec, params: MonitorParams) -> None:
        self.codec = codec
        self.params = params
        self.timeout_ns = params.timeout_periods * codec.spec.cycle_ns
        self.signals: dict[str, DecodedValue] | None = None
        self.last_accept_ns: int | None = None
        self.stats = MessageStats()
        self._last_counter: int | None = None
        self._sync: tuple[int, int] | None = None  # candidate sequence: last counter, length
        self._good_in_row = 0
        self._bad_in_row = 0
        self._history = 0  # the last error_window frames, a bit set per rejected one
        self._window_mask = (1 << params.error_window) - 1
        self._valid = False
        self._timed_out = False
        self._status = RxStatus.NEVER_RECEIVED
        self._accepted_at_update = 0
        self._fresh = False
        self._advance = 0  # the sender's counter steps over every accepted frame
        self._advance_at_update = 0
        self._steps = 0
        self._decoded: tuple[int, Callable[[SignalMap], Any], Any] | None = None

    def on_frame(self, data: bytes | bytearray, t_ns: int) -> FrameFault | None:
        """Check and take one frame; returns the fault that rejected it, or None."""
        try:
            signals, counter = self.codec.decode(data)
        except FrameError as exc:
            self._sync = None  # a candidate sequence needs its frames in a row
            self._reject(exc.fault)
            return exc.fault
        steps = 1 if counter is None else self._counter_steps(counter)
        if not steps:
            self._reject(FrameFault.COUNTER)
            return FrameFault.COUNTER
        self._advance += steps
        self._last_counter = counter
        self.signals = signals
        self.last_accept_ns = t_ns
        self.stats.accepted += 1
        self._history = (self._history << 1) & self._window_mask
        self._bad_in_row = 0
        self._good_in_row += 1
        self._timed_out = False
        if (
            not self._valid
            and self._good_in_row >= self.params.frames_to_recover
            and self._history.bit_count() < self.params.errors_in_window
        ):
            self._valid = True
        return None

    def _counter_steps(self, counter: int) -> int:
        """The alive-counter check (module docstring): 0 rejects the frame.

        Otherwise the sender's steps since the last accepted frame (1 after a
        re-synchronisation, or for the first frame).
        """
        ref = self._last_counter
        if ref is None:
            return 1
        step = self.params.max_counter_delta
        delta = (counter - ref) % COUNTER_MODULO
        if 1 <= delta <= step:
            self.stats.lost += delta - 1
            self._sync = None
            return delta
        if delta == 0 or COUNTER_MODULO - delta <= BEHIND:
            self._sync = None  # a repeat is never new data, an older frame never resyncs
            return 0
        sync = self._sync
        continues = sync is not None and 1 <= (counter - sync[0]) % COUNTER_MODULO <= step
        length = sync[1] + 1 if continues and sync is not None else 1
        if length >= self.params.resync_frames:
            self._sync = None
            return 1
        self._sync = (counter, length)
        return 0

    def _reject(self, fault: FrameFault) -> None:
        self.stats.rejected[fault] += 1
        self.stats.rejected_total += 1
        self._good_in_row = 0
        self._bad_in_row += 1
        self._history = ((self._history << 1) | 1) & self._window_mask
        if (
            self._bad_in_row >= self.params.errors_to_invalid
            or self._history.bit_count() >= self.params.errors_in_window
        ):
            self._valid = False

    def update(self, t_ns: int) -> RxStatus:
        """Apply the timeout at ``t_ns`` and return the message's status."""
        self._fresh = self.stats.accepted != self._accepted_at_update
        self._accepted_at_update = self.stats.accepted
        self._steps = self._advance - self._advance_at_update
        self._advance_at_update = self._advance
        last = self.last_accept_ns
        if last is None:
            self._status = (
                RxStatus.FRAME_ERRORS if self.stats.rejected_total else RxStatus.NEVER_RECEIVED
            )
            return self._status
        if t_ns - last >= self.timeout_ns:
            if not self._timed_out:
                self._timed_out = True
                self.stats.timeouts += 1
                self._last_counter = None  # the next frame starts a new sequence
                self._sync = None
            self._valid = False
            self._good_in_row = 0
            self._status = RxStatus.TIMEOUT
        elif self._valid:
            self._status = RxStatus.OK
        elif self._bad_in_row:
            self._status = RxStatus.FRAME_ERRORS
        else:
            self._status = RxStatus.RECOVERING
        return self._status

    @property
    def fresh(self) -> bool:
        """Whether a frame was accepted between the last two :meth:`update` calls."""
        return self._fresh

    @property
    def steps(self) -> int:
        """Sender periods between the newest frames at the last two :meth:`update` calls.

        The alive counter's advance over the frames accepted between them (0: none).
        """
        return self._steps

    def decoded(self, decoder: Callable[[SignalMap], T]) -> T | None:
        """The last accepted frame as a typed message, converted once per accepted frame."""
        if self.signals is None:
            return None
        cached = self._decoded
        if cached is None or cached[0] != self.stats.accepted or cached[1] is not decoder:
            cached = (self.stats.accepted, decoder, decoder(self.signals))
            self._decoded = cached
        value: T = cached[2]
        return value

    @property
    def status(self) -> RxStatus:
        """Status at the last :meth:`update`."""
        return self._status


class ReceiveMonitor:
    """The monitors of every message a node receives, fed with raw frames.

    Parameters
    ----------
    db
        The compiled DBC.
    node
        The receiving node (DBC ``BU_`` name); it monitors the messages that list it as
        a receiver.
    params
        Monitor settings.
    """

    def __init__(self, db: CanDatabase, node: str, params: MonitorParams) -> None:
        self.node = node
        self.monitors = {c.spec.frame_id: MessageMonitor(c, params) for c in db.specs_for(node)}
        self.by_name = {m.codec.spec.name: m for m in self.monitors.values()}
        self._known = frozenset(db.by_id)
        self.unknown_frames = 0
        self.foreign_frames = 0

    def on_frame(
        self,
        frame_id: int,
        data: bytes | bytearray,
        t_ns: int,
        *,
        is_extended: bool = False,
        is_special: bool = False,
    ) -> FrameFault | None:
        """Route one frame to its message monitor (``is_special``: error/remote/FD)."""
        if is_extended or is_special or frame_id not in self._known:
            self.unknown_frames += 1
            return None
        monitor = self.monitors.get(frame_id)
        if monitor is None:
            self.foreign_frames += 1
            return None
        return monitor.on_frame(data, t_ns)

    def update(self, t_ns: int) -> None:
        """Apply timeouts to every message at ``t_ns``."""
        for m in self.monitors.values():
            m.update(t_ns)

    @property
    def fault_count(self) -> int:
        """Rejected frames plus timeout events, over all messages, since start."""
        return sum(m.stats.rejected_total + m.stats.timeouts for m in self.monitors.values())
