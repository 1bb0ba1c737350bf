"""Receive monitor: whole-frame checks, alive counters, timeouts and debounced validity.

All time is integer nanoseconds passed in by the caller; nothing here reads a clock.
Per message, in the order a frame meets them:

1. DLC, CRC, then each signal's DBC range (:meth:`MessageCodec.decode`): any failure
   rejects the whole frame.
2. Alive counter, with hysteresis: the counter must advance by 1..``max_counter_delta``
   (mod 16); a delta above 1 is accepted and counts the frames lost. A repeated counter
   (delta 0) is rejected as a stale frame. A larger jump is rejected too; the monitor
   follows the new sequence once the next frame continues it (1..``max_counter_delta``
   after the jumped value), and otherwise keeps its reference, so a single stale or
   replayed frame among the sender's does not disturb them.
3. Debounce: ``errors_to_invalid`` rejected frames in a row make the message invalid;
   ``frames_to_recover`` accepted frames in a row make it valid again (and valid for the
   first time after start-up).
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


@dataclass(frozen=True, slots=True)
class MonitorParams:
    """Debounce, counter and timeout settings of the receive monitor."""

    timeout_periods: int = 3
    max_counter_delta: int = 2
    errors_to_invalid: int = 2
    frames_to_recover: int = 3

    def __post_init__(self) -> None:
        for name in ("timeout_periods", "errors_to_invalid", "frames_to_recover"):
            if getattr(self, name) < 1:
                raise ValueError(f"monitor {name} = {getattr(self, name)} must be >= 1")
        if not 1 <= self.max_counter_delta < COUNTER_MODULO:
            raise ValueError(
                f"monitor max_counter_delta = {self.max_counter_delta} must be in "
                f"1..{COUNTER_MODULO - 1}"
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
        self._jump_counter: int | None = None
        self._good_in_row = 0
        self._bad_in_row = 0
        self._valid = False
        self._timed_out = False
        self._status = RxStatus.NEVER_RECEIVED
        self._accepted_at_update = 0
        self._fresh = False
        self._decoded: tuple[int, Callable[[SignalMap], Any], Any] | None = None

    def on_frame(self, data: bytes | bytearray, t_ns: int) -> FrameFault | None:
        """Check and take one frame; returns the fault that rejected it, or None."""
        try:
            signals, counter = self.codec.decode(data)
        except FrameError as exc:
            self._reject(exc.fault)
            return exc.fault
        if counter is not None and self._last_counter is not None:
            step = self.params.max_counter_delta
            delta = (counter - self._last_counter) % COUNTER_MODULO
            if not 1 <= delta <= step:
                jumped = self._jump_counter
                if jumped is None or not 1 <= (counter - jumped) % COUNTER_MODULO <= step:
                    if delta:  # a jump (not a repeat): a new sequence if the next follows it
                        self._jump_counter = counter
                    self._reject(FrameFault.COUNTER)
                    return FrameFault.COUNTER
                # The second frame of a new sequence confirms it: follow the sender.
            else:
                self.stats.lost += delta - 1
        self._jump_counter = None
        self._last_counter = counter
        self.signals = signals
        self.last_accept_ns = t_ns
        self.stats.accepted += 1
        self._bad_in_row = 0
        self._good_in_row += 1
        self._timed_out = False
        if not self._valid and self._good_in_row >= self.params.frames_to_recover:
            self._valid = True
        return None

    def _reject(self, fault: FrameFault) -> None:
        self.stats.rejected[fault] += 1
        self.stats.rejected_total += 1
        self._good_in_row = 0
        self._bad_in_row += 1
        if self._bad_in_row >= self.params.errors_to_invalid:
            self._valid = False

    def update(self, t_ns: int) -> RxStatus:
        """Apply the timeout at ``t_ns`` and return the message's status."""
        self._fresh = self.stats.accepted != self._accepted_at_update
        self._accepted_at_update = self.stats.accepted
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
