"""Inside the vcan guest: tval frames through a real SocketCAN vcan0, as python-can sees it.

Encodes one frame of every message the DBC defines with tval's codec, sends each on
vcan0 from one socket and receives it on another, and writes what it received as a
candump-format log to ``$TVAL_VCAN_OUT/python-can.log`` for the host to check.
"""

import os
import sys
from pathlib import Path

import can

from tval_ecu.can.dbc import load_database

db = load_database()
out = Path(os.environ["TVAL_VCAN_OUT"])
tx = can.Bus(interface="socketcan", channel="vcan0")
rx = can.Bus(interface="socketcan", channel="vcan0")
received = []
for counter, codec in enumerate(db.by_name.values()):
    values = {s.name: s.minimum for s in codec.spec.data_signals}
    data = codec.encode(values, counter % 16)
    tx.send(can.Message(arbitration_id=codec.spec.frame_id, data=data, is_extended_id=False))
    msg = rx.recv(5.0)
    if msg is None:
        sys.exit(f"no frame back for {codec.spec.name}")
    received.append(msg)
tx.shutdown()
rx.shutdown()
with can.Logger(str(out / "python-can.log")) as log:
    for msg in received:
        log.on_message_received(msg)
print(f"{len(received)} frames through vcan0")
