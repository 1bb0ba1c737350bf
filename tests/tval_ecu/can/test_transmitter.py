"""The transmitter: the one place a sender's alive counter advances."""

import pytest

from tval_ecu.can import frames
from tval_ecu.can.dbc import EncodeError, load_database
from tval_ecu.can.e2e import COUNTER_MODULO, read_counter
from tval_ecu.can.transmitter import Transmitter
from tval_ecu.core.messages import GnssSpeed

DB = load_database()
GNSS = DB["GNSS_SPEED"]
SIGNALS = frames.gnss_signals(GnssSpeed(6.6, True))


def test_the_counter_advances_by_one_per_frame_and_wraps_at_the_dbc_width():
    tx = Transmitter(GNSS)
    sent = [tx.frame(SIGNALS, k * 100_000_000) for k in range(2 * COUNTER_MODULO + 3)]
    assert [read_counter(m.data) for m in sent] == [k % COUNTER_MODULO for k in range(len(sent))]
    # The same bytes as the codec with the counter given, and the frame's ID and time.
    assert [bytes(m.data) for m in sent] == [
        GNSS.encode(SIGNALS, k % COUNTER_MODULO) for k in range(len(sent))
    ]
    assert {m.arbitration_id for m in sent} == {GNSS.spec.frame_id}
    assert sent[3].timestamp == 0.3 and not sent[3].is_extended_id


def test_a_frame_that_fails_to_encode_leaves_the_counter_where_it_was():
    tx = Transmitter(GNSS)
    tx.encode(SIGNALS)
    with pytest.raises(EncodeError):
        tx.encode({**SIGNALS, "SPEED": 1e9})
    assert tx.counter == 1
    assert read_counter(tx.encode(SIGNALS)) == 1


def test_a_counter_given_for_one_frame_does_not_change_the_sequence():
    """A fault injector writes its own counter into a frame; the node's goes on."""
    tx = Transmitter(GNSS)
    assert read_counter(tx.encode(SIGNALS)) == 0
    assert read_counter(tx.encode(SIGNALS, counter=9)) == 9
    assert read_counter(tx.encode(SIGNALS)) == 2
