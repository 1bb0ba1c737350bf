"""Fault injection on the bus: frames of a node that never reach the bus.

:class:`DroppingBus` wraps a node's python-can bus and swallows the frames of given
messages while a time window is open (the window is checked against the frame's
timestamp, which in lock-step is the simulated time). Dropped frames are counted; they are
not sent, so they are not on the bus and not in the log.
"""

from __future__ import annotations

from dataclasses import dataclass

import can

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class DropWindow:
    """Drop every frame with ``frame_id`` stamped in [start_ns, end_ns)."""

    frame_id: int
    start_ns: int
    end_ns: int

    def covers(self, frame_id: int, t_ns: int) -> bool:
        """Whether a frame with this ID and time is dropped."""
        return frame_id == self.frame_id and self.start_ns <= t_ns < self.end_ns


class DroppingBus(can.BusABC):
    """A bus that forwards to ``inner`` except frames inside a :class:`DropWindow`."""

    def __init__(self, inner: can.BusABC, windows: tuple[DropWindow, ...]) -> None:
        self._inner = inner
        self.windows = windows
        self.dropped = 0
        super().__init__(channel=getattr(inner, "channel_info", "dropping"))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` unless a window drops it."""
        t_ns = round(msg.timestamp * NS_PER_S)
        if any(w.covers(msg.arbitration_id, t_ns) for w in self.windows):
            self.dropped += 1
            return
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        """Shut the wrapped bus down."""
        super().shutdown()
        self._inner.shutdown()
