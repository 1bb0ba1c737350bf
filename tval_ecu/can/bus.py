"""Bus access through python-can, so any python-can interface works.

``open_bus`` is the one place a bus is created. The ECU and the bench receive without
blocking (``recv(timeout=0.0)``) inside their cycles; ``drain`` takes what has arrived,
up to a per-cycle limit so a flooded bus cannot stretch a cycle without bound.
"""

from __future__ import annotations

import argparse
from typing import Any

import can

from tval_ecu.can.dbc import FrameFault
from tval_ecu.can.monitor import ReceiveMonitor

#: Interface and channel of the embedded default bus: python-can's in-process virtual bus.
DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "tval"


def add_bus_arguments(parser: argparse.ArgumentParser, note: str = "") -> None:
    """Add the ``--interface`` and ``--channel`` options every tval command shares."""
    parser.add_argument(
        "--interface",
        default=DEFAULT_INTERFACE,
        help=f"python-can interface, e.g. socketcan or virtual (default: {DEFAULT_INTERFACE}"
        f"{note})",
    )
    parser.add_argument(
        "--channel",
        default=DEFAULT_CHANNEL,
        help=f"python-can channel, e.g. vcan0 (default: {DEFAULT_CHANNEL})",
    )


class BusOpenError(RuntimeError):
    """The bus could not be opened (interface missing, channel down, bad arguments)."""


def open_bus(
    interface: str = DEFAULT_INTERFACE,
    channel: str = DEFAULT_CHANNEL,
    *,
    receive_own_messages: bool = False,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus (``can.Bus(interface=..., channel=...)``).

    On the virtual interface, timestamps set by the sender are preserved, so frames
    carry the sender's (possibly simulated) clock.

    Raises
    ------
    BusOpenError
        python-can could not open the bus; the message names interface and channel.
    """
    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", True)
    try:
        return can.Bus(
            interface=interface,
            channel=channel,
            receive_own_messages=receive_own_messages,
            **kwargs,
        )
    except (can.CanError, OSError, ImportError, ValueError, NotImplementedError) as exc:
        raise BusOpenError(
            f"cannot open CAN bus interface={interface!r} channel={channel!r}: {exc}"
        ) from exc


class _DataFrame(can.Message):
    """A ``can.Message`` whose deep copy is a plain ``can.Message`` built directly.

    python-can's virtual bus deep-copies every frame once per receiver; the generic
    ``Message.__deepcopy__`` copies the payload through the ``copy`` protocol (4.5 us a
    frame on the ECU's machine against 1.5 us here). The copy has the same fields.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=self.channel,
            dlc=self.dlc,
            data=bytearray(self.data),
            is_fd=self.is_fd,
            is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
        )


def data_frame(frame_id: int, data: bytes, t_ns: int) -> can.Message:
    """A classic CAN data frame with an 11-bit ID, stamped with ``t_ns`` (in seconds)."""
    return _DataFrame(
        timestamp=t_ns / 1e9, arbitration_id=frame_id, is_extended_id=False, data=data
    )


def drain(bus: can.BusABC, max_frames: int) -> tuple[list[can.Message], bool]:
    """Frames received so far, without blocking; and whether ``max_frames`` cut it short."""
    frames: list[can.Message] = []
    while len(frames) < max_frames:
        msg = bus.recv(timeout=0.0)
        if msg is None:
            return frames, False
        frames.append(msg)
    return frames, True


def is_special(msg: can.Message) -> bool:
    """Error, remote and CAN FD frames: not part of tval's classic-CAN data traffic."""
    return bool(msg.is_error_frame or msg.is_remote_frame or msg.is_fd)


def feed(monitor: ReceiveMonitor, msg: can.Message, t_ns: int) -> FrameFault | None:
    """Hand one python-can frame to a receive monitor (see ``ReceiveMonitor.on_frame``)."""
    return monitor.on_frame(
        msg.arbitration_id,
        msg.data,
        t_ns,
        is_extended=msg.is_extended_id,
        is_special=is_special(msg),
    )
