"""The vcan tier: tval frames on a real SocketCAN vcan0, in a QEMU guest when the host has
no CAN (``scripts/vcan-qemu``). Skipped, with the reason, where QEMU is not installed.

Not yet in CI and not yet the whole tier of issue 7: under emulation the ECU and the
bench cannot hold the DBC's 10 ms cycles (measured: 182 of 397 ECU cycles overran with 100
particles), so the closed-loop check inside the guest needs a slower configuration first.
"""

import shutil
import subprocess
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from tval_ecu.can.dbc import DEFAULT_DBC_PATH, load_database

REPO = Path(__file__).resolve().parents[1]
DB = load_database()

pytestmark = pytest.mark.skipif(
    shutil.which("qemu-system-x86_64") is None or shutil.which("busybox") is None,
    reason="QEMU or busybox not installed (apt-get install qemu-system-x86 busybox-static)",
)


def test_every_tval_frame_crosses_a_real_vcan0_and_decodes(tmp_path):
    out = tmp_path / "guest"
    cmd = [str(REPO / "scripts" / "vcan-qemu"), "--timeout", "240", "--out", str(out), "--"]
    cmd += [str(REPO / ".venv" / "bin" / "python"), "tests/vcan/roundtrip.py"]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"{len(DB.specs)} frames through vcan0" in result.stdout
    dbc: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)
    with can.LogReader(str(out / "python-can.log")) as reader:
        frames = list(reader)
    assert [m.arbitration_id for m in frames] == [s.frame_id for s in DB.specs]
    for m in frames:
        assert m.channel == "vcan0"
        dbc.decode_message(m.arbitration_id, m.data)
        DB.by_id[m.arbitration_id].decode(m.data)  # CRC and ranges intact
