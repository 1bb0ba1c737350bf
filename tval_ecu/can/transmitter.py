"""The sender's side of a message: its codec and its alive counter, in one object.

A node that sends a message keeps the message's alive counter and advances it by one per
frame, modulo :data:`~tval_ecu.can.e2e.COUNTER_MODULO` (the DBC's ``COUNTER`` width,
which :func:`~tval_ecu.can.dbc.load_database` checks). :class:`Transmitter` is the one
place that happens, for the ECU, the bench's nodes and the tests alike, as opendbc's
``CANPacker`` owns the counters of the messages it packs.
"""

from __future__ import annotations

from collections.abc import Mapping

import can

from tval_ecu.can.bus import data_frame
from tval_ecu.can.dbc import MessageCodec, SignalValue
from tval_ecu.can.e2e import COUNTER_MODULO


class Transmitter:
    """One message a node sends, and its alive counter.

    Parameters
    ----------
    codec
        The message's compiled codec.

    Attributes
    ----------
    codec
        The message's compiled codec.
    counter
        Alive counter of the next frame (0 at start). Unprotected messages carry none;
        theirs advances all the same.
    """

    def __init__(self, codec: MessageCodec) -> None:
        self.codec = codec
        self.counter = 0

    def encode(self, signals: Mapping[str, SignalValue], counter: int | None = None) -> bytes:
        """The next frame's payload (counter and CRC applied last); then advance the counter.

        Parameters
        ----------
        signals
            Physical value of every data signal (see :meth:`MessageCodec.encode`).
        counter
            Alive counter to put in this frame instead of :attr:`counter` (a fault
            injector's); :attr:`counter` advances all the same.

        Raises
        ------
        tval_ecu.can.dbc.EncodeError
            A value cannot be encoded; the counter does not advance (no frame goes out).
        """
        data = self.codec.encode(signals, self.counter if counter is None else counter)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return data

    def frame(self, signals: Mapping[str, SignalValue], t_ns: int) -> can.Message:
        """:meth:`encode` as a data frame stamped with ``t_ns``."""
        return data_frame(self.codec.spec.frame_id, self.encode(signals), t_ns)
