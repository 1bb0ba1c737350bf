"""The vcan tier (``pytest -m vcan``): tval on a real SocketCAN vcan0.

On a host with AF_CAN and a vcan0 (``scripts/vcan-up``) the tier runs directly. Where the
kernel has no CAN, ``scripts/vcan-qemu`` boots Debian's kernel under
QEMU (TCG) with this machine's root shared read-only and runs the tier's commands in it.
Without QEMU and busybox the tier skips with the reason, unless ``TVAL_REQUIRE_VCAN=1``
(``.ci/run``), where that is an error.

Under emulation Python runs 20 to 100 times slower (numpy's per-call overhead most), so
the closed loop in the guest runs a small configuration: 100 particles, the DCEE on 100 of
them with a one-step prediction, everything 5 times slower than the DBC (the ECU at 20 Hz,
a DBC with every cycle time x5, sensors to match), 8 s of scenario. Its wall-clock
timing is reported, not asserted: emulation's speed swings about 2x from run to run and
from machine to machine, more on a loaded host. What is asserted holds at any speed: the
ECU's deadlines, met or skipped, span the bench's run, and every cycle it ran sent its
command (the README has the figures of a run). The guest's processes load the kernels that
:func:`generic_kernels` compiled on the host.
"""

import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from tests.helpers import REPO
from tval_ecu.can.dbc import DEFAULT_DBC_PATH, load_database

DB = load_database()
SLOW = 5
PERIOD_S = 0.01 * SLOW

#: A host whose kernel has CAN and a vcan0 (a user's Linux laptop): run there directly.
DIRECT = hasattr(socket, "AF_CAN") and Path("/sys/class/net/vcan0").exists()
_missing = shutil.which("qemu-system-x86_64") is None or shutil.which("busybox") is None
if not DIRECT and _missing and os.environ.get("TVAL_REQUIRE_VCAN") == "1":
    raise RuntimeError("TVAL_REQUIRE_VCAN=1 but QEMU or busybox is not installed")
pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        not DIRECT and _missing,
        reason="no vcan0 here, and QEMU or busybox not installed for the guest (apt-get "
        "install qemu-system-x86 busybox-static)",
    ),
]


@pytest.fixture(scope="module")
def generic_kernels(tmp_path_factory):
    """A numba cache of every kernel the ECU and the bench run, compiled on this host for
    a generic x86-64 CPU (``NUMBA_CPU_NAME=generic``, no CPU features).

    The guest's emulated CPU is not the host's, so numba would compile every kernel
    again there, under emulation (minutes); code for the generic CPU is valid on both,
    and its results are the same bits (``tests/system/test_determinism.py``). A short bench
    run with its internal ECU calls every kernel with the types the guest's processes
    use. Returns the environment entries that point the guest at the cache.
    """
    if DIRECT:
        return {}
    env = {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": str(tmp_path_factory.mktemp("nb"))}
    cmd = [sys.executable, "-m", "sim_bench.cli", "run", "--scenario", "short-mixed"]
    cmd += ["--duration", "1", "--particles", "100", "--no-plots", "--quiet"]
    cmd += ["--out", str(tmp_path_factory.mktemp("warm"))]
    # Without the host's CPU settings (tval_ecu.jit sets NUMBA_CPU_FEATURES in this
    # process's environment on import): the guest's processes start without them.
    host = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CPU_")}
    done = subprocess.run(cmd, env={**host, **env}, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-2000:]
    return env


def _guest(tmp_path, *command, env=None, timeout=420):
    """Run ``command`` where vcan0 exists: on this host, or in the QEMU guest, with the
    environment entries ``env`` added."""
    out = tmp_path / "guest"
    out.mkdir()
    extra = dict(env or {})
    if DIRECT:
        full = {**os.environ, **extra, "TVAL_VCAN_OUT": str(out)}
        result = subprocess.run(
            command, cwd=REPO, env=full, capture_output=True, text=True, timeout=timeout
        )
        return result, out
    # No MF4 in the guest: python-can's import of asammdf costs tens of seconds there.
    extra.setdefault("PYTHONPATH", str(REPO / "tests" / "system" / "vcan" / "without_mf4"))
    cmd = [str(REPO / "scripts" / "vcan-qemu"), "--timeout", str(timeout), "--memory", "1024"]
    cmd += ["--out", str(out), "--", "env", *(f"{k}={v}" for k, v in extra.items()), *command]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout + 60)
    return result, out


def test_every_tval_frame_crosses_a_real_vcan0_and_decodes(tmp_path):
    result, out = _guest(tmp_path, sys.executable, "tests/system/vcan/roundtrip.py")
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


def _slow_setup(tmp_path):
    dbc: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)
    for m in dbc.messages:
        m.cycle_time *= SLOW
    slow_dbc = tmp_path / "tval_slow.dbc"
    cantools.database.dump_file(dbc, str(slow_dbc))
    # The DCEE on 100 particles with a one-step prediction: its cost is mostly numpy's
    # per-call overhead, which emulation multiplies most.
    tuning = tmp_path / "tuning.toml"
    text = (REPO / "tval_ecu" / "data" / "tval_tuning.toml").read_text()
    for old, new in (("particles = 1000", "particles = 100"), ("substeps = 4", "substeps = 1")):
        assert old in text
        text = text.replace(old, new)
    tuning.write_text(text.replace("horizon_steps = 3", "horizon_steps = 0"))
    config = tmp_path / "ecu.toml"
    config.write_text(
        f'tuning = "{tuning}"\n[cycle]\nperiod_ms = {10 * SLOW}\n[estimator]\nparticles = 100\n'
    )
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(
        'name = "vcan-slow"\nduration_s = 8.0\nseed = 7\n[cycle]\nname = "EUDC"\n'
        "speed_offset_m_s = 2.0\n[sensors]\n"
        f"gnss_rate_hz = {10 / SLOW}\nwheel_speed_rate_hz = {100 / SLOW}\n"
        '[[surface]]\nt_s = 0.0\nname = "dry"\n[[surface]]\nt_s = 4.0\nname = "snow"\n'
    )
    wheels = DB["WHEEL_SPEEDS"]
    good = bytearray(wheels.encode({f"WHEEL_SPEED_{w}": 6.0 for w in ["FL", "FR", "RL", "RR"]}, 0))
    good[0] ^= 0xFF  # the CRC inverted
    bad_crc = f"{wheels.spec.frame_id:03X}#{good.hex().upper()}"
    wrong_dlc = f"{wheels.spec.frame_id:03X}#00112233"
    return slow_dbc, config, scenario, bad_crc, wrong_dlc


def test_ecu_and_bench_in_two_processes_on_vcan0_with_candump_and_cansend(
    tmp_path, generic_kernels
):
    # The guest's processes load the kernels compiled on the host for a generic CPU.
    slow_dbc, config, scenario, bad_crc, wrong_dlc = _slow_setup(tmp_path)
    result, out = _guest(
        tmp_path,
        "sh",
        "tests/system/vcan/closed_loop.sh",
        sys.executable,
        str(slow_dbc),
        str(config),
        str(scenario),
        bad_crc,
        wrong_dlc,
        env=generic_kernels,
        timeout=900,
    )
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    ecu = json.loads((out / "ecu.json").read_text())
    summary = json.loads((out / "run" / "summary.json").read_text())
    with can.LogReader(str(out / "candump.log")) as reader:
        dumped = list(reader)
    with can.LogReader(str(out / "run" / "bus.log")) as reader:
        bench_log = list(reader)

    # The two malformed frames are on the bus, flagged by the ECU, which carried on.
    injected = [m for m in dumped if m.data.hex().upper() in (bad_crc[4:], wrong_dlc[4:])]
    assert len(injected) == 2
    assert ecu["rx_fault_count"] >= 2
    last_injected = max(m.timestamp for m in injected)
    cmd_id = DB["TVAL_TORQUE_CMD"].spec.frame_id
    assert any(m.arbitration_id == cmd_id and m.timestamp > last_injected + 1 for m in dumped)

    # Every other frame candump recorded decodes with cantools and with tval's own codec.
    dbc: Any = cantools.database.load_file(DEFAULT_DBC_PATH, strict=True)
    others = [m for m in dumped if m not in injected]
    assert len(others) > 500
    for m in others:
        dbc.decode_message(m.arbitration_id, m.data)
        DB.by_id[m.arbitration_id].decode(m.data)

    # The bench's own log is what candump saw while the bench ran, frame for frame: each
    # frame it logged is in candump's log, and candump has nothing more in that time (the
    # edges aside, where the two processes' start and stop differ by a frame or two).
    first, last = bench_log[0].timestamp, bench_log[-1].timestamp
    logged = Counter((m.arbitration_id, bytes(m.data)) for m in bench_log)
    seen = Counter((m.arbitration_id, bytes(m.data)) for m in dumped)
    assert not logged - seen
    inner = Counter(
        (m.arbitration_id, bytes(m.data))
        for m in dumped
        if first + 0.2 <= m.timestamp <= last - 0.2
    )
    assert not inner - logged

    # The ECU ran through the bench's run (it was on the bus before the bench started and
    # stopped 1 s after it), and its wall-clock deadlines were each met or skipped (an
    # overrunning cycle makes the scheduler skip the deadlines it overran, no burst of
    # catch-up cycles), however slow the guest.
    cmds = [m.timestamp for m in dumped if m.arbitration_id == cmd_id and first <= m.timestamp]
    cmds = [t for t in cmds if t <= last]
    gaps = [b - a for a, b in itertools.pairwise(cmds)]
    assert ecu["run_s"] >= last - first, ecu
    assert 1 <= ecu["cycles"] + ecu["missed_deadlines"] <= ecu["run_s"] / PERIOD_S + 1, ecu
    # Every cycle the ECU ran sent its command: none was lost on the way to candump, and
    # the motor controller took each one it received in the run.
    assert sum(1 for m in dumped if m.arbitration_id == cmd_id) == ecu["cycles"]
    assert summary["bus"]["mcu_commands_accepted"] >= len(cmds) - 2
    # Wall-clock figures, which depend on the host's speed and load: reported only.
    print(
        f"vcan closed loop: {len(dumped)} frames on vcan0, {len(cmds)} of "
        f"{(last - first) / PERIOD_S:.0f} deadlines answered in "
        f"{last - first:.1f} s, largest gap {max(gaps) * 1e3:.0f} ms, MCU fallback "
        f"{summary['bus']['mcu_fallback_s']:.2f} of {summary['sim_s']:.1f} s; ECU {ecu}"
    )
