"""Fault injection on the bench's bus, declared in scenario files (``[[fault]]``).

.. code-block:: toml

    [[fault]]
    kind = "bad_crc"          # one of FAULT_KINDS
    target = "WHEEL_SPEEDS"   # a message (or "bus" for foreign_flood); some kinds default it
    start_s = 5.0
    duration_s = 0.5
    # parameters of the kind, e.g. rate = 0.5 for drop

Kinds, by where they act (every one only in [start_s, start_s + duration_s)):

- on the values a sensor node encodes (its counter and CRC stay right, as a sensor that
  misbehaves would send them): ``stuck_value`` (the last values before the start are
  repeated), ``noise_burst`` (Gaussian noise of ``std`` in the signal's unit, saturated
  to the DBC range), ``gnss_outage`` (``SPEED_VALID`` = 0), ``wheel_sensor_dead`` (one
  ``wheel``'s signal SNA), ``implausible_wheel`` (one ``wheel`` reads ``omega_rad_s``,
  by default the signal's largest value), ``brake_pressed`` (``BRAKE_PEDAL_PRESSED`` = 1,
  and the request set to ``accel_m_s2`` where given), ``rain_flapping`` (the surface
  state alternates between the truth and ``state`` every ``period_ms``);
- on the E2E protection: ``stuck_counter`` (the alive counter stays), ``counter_jump``
  (the counter is offset by ``jump``), ``bad_crc`` (the CRC byte inverted),
  ``intermittent_crc`` (the CRC byte inverted in one frame of every ``every``: 2 is every
  other frame, never two in a row), ``stale_pair`` (after each frame with counter c, a
  frame with c - ``lag`` and one with c again, intact, their multi-bit values moved by
  ``offset`` in their unit and saturated to the DBC range: a faulty gateway's replay,
  or a forged takeover), ``wrong_dlc``
  (the frame cut or padded to ``dlc`` bytes), ``out_of_range`` (``signal`` set to the raw
  value ``raw``, by default the largest raw value outside its range that is not SNA,
  with the CRC recomputed so that only the range check can catch it);
- on the frames: ``drop`` (a fraction ``rate`` of them, 1 = all), ``delay`` (each sent
  ``delay_ms`` late, stamped when it is sent); ``foreign_flood`` (``frames_per_tick``
  frames of the ID ``frame_id``, not in the DBC, every bench tick: the default 40 per
  10 ms fills a 500 kbit/s bus, about 4,000 frames/s; the virtual bus has no arbitration,
  so more than that would queue the real inputs behind the flood); ``cmd_loss_at_mcu``
  (the motor controller does not receive ``TVAL_TORQUE_CMD``: a broken receive path; the
  frames are still on the bus and in the log).

``drop`` may also target one of the ECU's own messages (:data:`ECU_MESSAGES`): the
internal ECU's bus is then a :class:`DroppingBus`, which asks the same injector before each
send (tests of the motor controller's timeout).

Random choices (drops, noise) come from a generator seeded by the scenario's seed and the
fault's index, so a run stays reproducible.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import can
import numpy as np

from tval_ecu.can.bus import data_frame
from tval_ecu.can.dbc import CanDatabase, FrameError, MessageCodec, SignalValue
from tval_ecu.can.e2e import COUNTER_MODULO, apply_e2e, read_counter
from tval_ecu.can.monitor import BEHIND
from tval_ecu.core.messages import SURFACE_STATES
from tval_ecu.tomlfile import parse_number

NS_PER_S = 1_000_000_000

#: The longest run a scenario may ask for (s), and the latest a fault may start or end.
#: Every tick is recorded in memory until the end of the run (about 75 kB per simulated
#: second with ``--ecu none``: 14 MB more peak memory for 200 s than for 20 s, so some
#: 0.3 GB an hour, more with the ECU's figures), and the longest built-in cycle lasts 30
#: minutes, so a longer one is a typing error, refused before it allocates.
MAX_RUN_S: Final = 3600.0

SENSOR_MESSAGES: Final = ("WHEEL_SPEEDS", "GNSS_SPEED", "DRIVER_DEMAND", "RAIN_LIGHT")
#: The ECU's messages: ``drop`` may target them too (lock-step, internal ECU only).
ECU_MESSAGES: Final = (
    "TVAL_TORQUE_CMD",
    "TVAL_STATUS",
    "TVAL_ESTIMATE",
    "TVAL_SAFETY",
    "TVAL_DIAG",
    "TVAL_DIAG_EST",
    "TVAL_LEARNING",
    "TVAL_BOUNDS",
    "TVAL_DIAG_BELIEF",
)
WHEELS: Final = ("FL", "FR", "RL", "RR")


@dataclass(frozen=True, slots=True)
class _Param:
    kind: type
    lo: float | None = None
    hi: float | None = None
    default: Any = None
    choices: tuple[str, ...] = ()


#: kind -> (allowed targets, default target or None, parameters).
FAULT_KINDS: Final[dict[str, tuple[tuple[str, ...], str | None, dict[str, _Param]]]] = {
    "drop": (SENSOR_MESSAGES + ECU_MESSAGES, None, {"rate": _Param(float, 0.0, 1.0, 1.0)}),
    "delay": (SENSOR_MESSAGES, None, {"delay_ms": _Param(float, 1.0, 1000.0, 50.0)}),
    "stuck_counter": (SENSOR_MESSAGES, None, {}),
    "counter_jump": (SENSOR_MESSAGES, None, {"jump": _Param(int, 3, COUNTER_MODULO - 1, 5)}),
    "bad_crc": (SENSOR_MESSAGES, None, {}),
    "intermittent_crc": (SENSOR_MESSAGES, None, {"every": _Param(int, 2, 100, 2)}),
    "stale_pair": (
        SENSOR_MESSAGES,
        None,
        {
            "lag": _Param(int, 1, BEHIND, 1),
            "offset": _Param(float, -1000.0, 1000.0, 0.0),
        },
    ),
    "wrong_dlc": (SENSOR_MESSAGES, None, {"dlc": _Param(int, 0, 8, None)}),
    "out_of_range": (
        SENSOR_MESSAGES,
        None,
        {"signal": _Param(str, default=None), "raw": _Param(int, 0, 2**16 - 1, None)},
    ),
    "stuck_value": (SENSOR_MESSAGES, None, {}),
    "noise_burst": (("WHEEL_SPEEDS", "GNSS_SPEED"), None, {"std": _Param(float, 0.0, 50.0, 2.0)}),
    "gnss_outage": (("GNSS_SPEED",), "GNSS_SPEED", {}),
    "wheel_sensor_dead": (
        ("WHEEL_SPEEDS",),
        "WHEEL_SPEEDS",
        {"wheel": _Param(str, default="RL", choices=WHEELS)},
    ),
    "implausible_wheel": (
        ("WHEEL_SPEEDS",),
        "WHEEL_SPEEDS",
        {
            "wheel": _Param(str, default="RL", choices=WHEELS),
            "omega_rad_s": _Param(float, -10.0, 190.0, 190.0),
        },
    ),
    "brake_pressed": (
        ("DRIVER_DEMAND",),
        "DRIVER_DEMAND",
        {"accel_m_s2": _Param(float, -12.0, 6.0, None)},
    ),
    "rain_flapping": (
        ("RAIN_LIGHT",),
        "RAIN_LIGHT",
        {
            "period_ms": _Param(float, 100.0, 10_000.0, 200.0),
            "state": _Param(str, default="snow", choices=SURFACE_STATES),
        },
    ),
    "foreign_flood": (
        ("bus",),
        "bus",
        {
            "frames_per_tick": _Param(int, 1, 1000, 40),
            "frame_id": _Param(int, 0, 0x7FF, 0x7E0),
        },
    ),
    "cmd_loss_at_mcu": (("TVAL_TORQUE_CMD",), "TVAL_TORQUE_CMD", {}),
}


class FaultConfigError(ValueError):
    """A ``[[fault]]`` entry that cannot be run; the message names the key and the range."""


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One checked ``[[fault]]`` entry."""

    kind: str
    target: str
    start_ns: int
    end_ns: int
    params: Mapping[str, Any] = field(default_factory=dict)

    def active(self, t_ns: int) -> bool:
        """Whether the fault acts at ``t_ns``."""
        return self.start_ns <= t_ns < self.end_ns


def parse_fault(entry: object, where: str) -> FaultSpec:
    """Check one ``[[fault]]`` table (module docstring) and build its :class:`FaultSpec`."""
    if not isinstance(entry, Mapping):
        raise FaultConfigError(f"{where} must be a table [[fault]]")
    kind = entry.get("kind")
    if kind not in FAULT_KINDS:
        raise FaultConfigError(
            f"{where}.kind = {kind!r}: allowed kinds are {', '.join(sorted(FAULT_KINDS))}"
        )
    targets, default_target, spec = FAULT_KINDS[kind]
    allowed = ("kind", "target", "start_s", "duration_s", *spec)
    for key in entry:
        if key not in allowed:
            raise FaultConfigError(
                f"{where}: unknown key {key!r} for kind {kind!r}; allowed: {', '.join(allowed)}"
            )
    target = entry.get("target", default_target)
    if target not in targets:
        raise FaultConfigError(
            f"{where}.target = {target!r}: kind {kind!r} acts on {', '.join(targets)}"
        )
    for key in ("start_s", "duration_s"):
        if key not in entry:
            raise FaultConfigError(f"{where}.{key} is missing (seconds)")
    start_s = parse_number(entry["start_s"], f"{where}.start_s", FaultConfigError)
    duration_s = parse_number(entry["duration_s"], f"{where}.duration_s", FaultConfigError)
    if not 0.0 <= start_s <= MAX_RUN_S:
        raise FaultConfigError(f"{where}.start_s = {start_s} must be in 0..{MAX_RUN_S:g} s")
    if not 0.0 < duration_s <= MAX_RUN_S:
        raise FaultConfigError(f"{where}.duration_s = {duration_s} must be in (0, {MAX_RUN_S:g}] s")
    params: dict[str, Any] = {}
    for name, p in spec.items():
        value = entry.get(name, p.default)
        key = f"{where}.{name}"
        if value is None:
            if name == "signal":
                raise FaultConfigError(f"{key} is missing: the signal to set out of range")
            params[name] = None
            continue
        if p.kind is str:
            if not isinstance(value, str) or (p.choices and value not in p.choices):
                choices = f"one of {', '.join(p.choices)}" if p.choices else "a string"
                raise FaultConfigError(f"{key} = {value!r} must be {choices}")
        elif p.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise FaultConfigError(f"{key} = {value!r} must be an integer")
        else:
            value = parse_number(value, key, FaultConfigError)
        if p.lo is not None and p.hi is not None and not p.lo <= value <= p.hi:
            raise FaultConfigError(f"{key} = {value!r} must be in [{p.lo}, {p.hi}]")
        params[name] = value
    if kind == "drop" and params["rate"] <= 0.0:
        raise FaultConfigError(f"{where}.rate = 0 drops nothing: give (0, 1]")
    start_ns = round(start_s * NS_PER_S)
    return FaultSpec(kind, str(target), start_ns, start_ns + round(duration_s * NS_PER_S), params)


def _out_of_range_raw(codec: MessageCodec, signal: str, where: str) -> int:
    """The largest raw value of ``signal`` outside its range that is not a special value."""
    spec = next((s for s in codec.spec.data_signals if s.name == signal), None)
    if spec is None:
        names = ", ".join(s.name for s in codec.spec.data_signals)
        raise FaultConfigError(f"{where}.signal = {signal!r} is not in {codec.spec.name} ({names})")
    for raw in range((1 << spec.length) - 1, -1, -1):
        if raw in spec.choices:
            continue
        signed = raw - (1 << spec.length) if spec.is_signed and raw >> (spec.length - 1) else raw
        x = spec.offset + spec.scale * signed
        if not spec.minimum <= x <= spec.maximum:
            return raw
    raise FaultConfigError(
        f"{where}.signal = {signal!r}: every raw value of it is inside its DBC range"
    )


class FaultInjector:
    """Applies a scenario's faults to the bench's frames (module docstring).

    The bench calls :meth:`signals`, :meth:`counter` and :meth:`payload` while a node
    encodes a frame, :meth:`route` when it sends one, :meth:`extra` once per tick and
    :meth:`mcu_receives` for every frame the motor controller would take.
    """

    def __init__(self, faults: tuple[FaultSpec, ...], db: CanDatabase, seed: int) -> None:
        self.faults = faults
        self.affected = [0] * len(faults)
        self._rngs = [
            np.random.Generator(np.random.SFC64(np.random.SeedSequence([seed, 0xFA17, i])))
            for i in range(len(faults))
        ]
        self._held_signals: dict[int, dict[str, SignalValue]] = {}
        self._held_counter: dict[int, int] = {}
        self._last_signals: dict[str, dict[str, SignalValue]] = {}
        self._pending: list[tuple[int, can.Message]] = []
        self._raw: dict[int, int] = {}
        self._ranges: dict[str, dict[str, tuple[float, float]]] = {}
        self._ids = {s.name: s.frame_id for s in db.specs}
        self._codecs = {f.target: db[f.target] for f in faults if f.kind == "stale_pair"}
        self._seen = [0] * len(faults)  # frames of the target while active (intermittent)
        self._routed = [
            i for i, f in enumerate(faults) if f.kind in ("drop", "delay", "stale_pair")
        ]
        self._by_target: dict[str, list[int]] = {}
        for i, f in enumerate(faults):
            self._by_target.setdefault(f.target, []).append(i)
        ids = set(self._ids.values())
        for i, f in enumerate(faults):
            where = f"fault[{i}] ({f.kind})"
            if f.target in SENSOR_MESSAGES or f.target in ECU_MESSAGES:
                codec = db[f.target]
                self._ranges[f.target] = {
                    s.name: (s.minimum, s.maximum) for s in codec.spec.data_signals
                }
                if f.kind == "out_of_range":
                    default_raw = _out_of_range_raw(codec, f.params["signal"], where)
                    raw = f.params["raw"]
                    self._raw[i] = default_raw if raw is None else raw
                if f.kind == "wrong_dlc" and f.params["dlc"] == codec.spec.dlc:
                    raise FaultConfigError(
                        f"{where}.dlc = {codec.spec.dlc} is {f.target}'s own length"
                    )
            if f.kind == "foreign_flood" and f.params["frame_id"] in ids:
                raise FaultConfigError(
                    f"{where}.frame_id = {f.params['frame_id']:#x} is in the DBC: a flood "
                    "needs a foreign ID"
                )

    def _active(self, name: str, t_ns: int, kinds: tuple[str, ...]) -> list[int]:
        return [
            i
            for i in self._by_target.get(name, ())
            if self.faults[i].kind in kinds and self.faults[i].active(t_ns)
        ]

    def signals(
        self, name: str, values: dict[str, SignalValue], t_ns: int
    ) -> dict[str, SignalValue]:
        """The values a sensor node encodes, after the value faults."""
        out = dict(values)
        stuck = self._active(name, t_ns, ("stuck_value",))
        for i in stuck:
            held = self._held_signals.setdefault(i, self._last_signals.get(name, out))
            out = dict(held)
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("noise_burst",)):
            std = self.faults[i].params["std"]
            for key, value in out.items():
                if isinstance(value, float) and key != "SPEED_VALID":
                    lo, hi = self._ranges[name][key]
                    noisy = value + std * float(self._rngs[i].standard_normal())
                    out[key] = min(max(noisy, lo), hi)
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("gnss_outage",)):
            out["SPEED_VALID"] = 0
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("wheel_sensor_dead",)):
            out[f"WHEEL_SPEED_{self.faults[i].params['wheel']}"] = None
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("implausible_wheel",)):
            p = self.faults[i].params
            out[f"WHEEL_SPEED_{p['wheel']}"] = p["omega_rad_s"]
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("brake_pressed",)):
            out["BRAKE_PEDAL_PRESSED"] = 1
            accel = self.faults[i].params["accel_m_s2"]
            if accel is not None:
                out["ACCEL_REQUEST"] = accel
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("rain_flapping",)):
            f = self.faults[i]
            period_ns = round(f.params["period_ms"] * 1e6)
            if ((t_ns - f.start_ns) // period_ns) % 2 == 0:
                out["SURFACE_STATE"] = f.params["state"]
            self.affected[i] += 1
        if not stuck:
            self._last_signals[name] = dict(values)
        return out

    def counter(self, name: str, counter: int, t_ns: int) -> int:
        """The alive counter a node writes, after the counter faults."""
        for i in self._active(name, t_ns, ("stuck_counter",)):
            counter = self._held_counter.setdefault(i, counter)
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("counter_jump",)):
            counter = (counter + self.faults[i].params["jump"]) % COUNTER_MODULO
            self.affected[i] += 1
        return counter

    def payload(self, codec: MessageCodec, data: bytes, t_ns: int) -> bytes:
        """The encoded frame, after the CRC, length and raw-value faults."""
        name = codec.spec.name
        out = bytearray(data)
        for i in self._active(name, t_ns, ("out_of_range",)):
            sig = next(s for s in codec.spec.signals if s.name == self.faults[i].params["signal"])
            bits = int.from_bytes(out, "little")
            mask = ((1 << sig.length) - 1) << sig.start_bit
            bits = (bits & ~mask) | ((self._raw[i] << sig.start_bit) & mask)
            out = bytearray(bits.to_bytes(len(out), "little"))
            if codec.spec.data_id is not None:
                apply_e2e(out, read_counter(out), codec.spec.data_id)
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("bad_crc",)):
            out[0] ^= 0xFF
            self.affected[i] += 1
        for i in self._active(name, t_ns, ("intermittent_crc",)):
            if self._seen[i] % self.faults[i].params["every"] == 0:
                out[0] ^= 0xFF
                self.affected[i] += 1
            self._seen[i] += 1
        for i in self._active(name, t_ns, ("wrong_dlc",)):
            dlc = self.faults[i].params["dlc"]
            dlc = len(out) - 1 if dlc is None else dlc
            out = out[:dlc] + bytearray(max(0, dlc - len(out)))
            self.affected[i] += 1
        return bytes(out)

    def route(self, msg: can.Message, t_ns: int) -> list[can.Message]:
        """The frames to send now for ``msg``: none (dropped, delayed), ``msg``, or more."""
        for i in self._routed:
            f = self.faults[i]
            if not f.active(t_ns) or self._ids[f.target] != msg.arbitration_id:
                continue
            if f.kind == "stale_pair":
                self.affected[i] += 2
                return [msg, *self._stale_pair(f, msg, t_ns)]
            if f.kind == "drop" and float(self._rngs[i].random()) < f.params["rate"]:
                self.affected[i] += 1
                return []
            if f.kind == "delay":
                self.affected[i] += 1
                self._pending.append((t_ns + round(f.params["delay_ms"] * 1e6), msg))
                return []
        return [msg]

    def _stale_pair(self, f: FaultSpec, msg: can.Message, t_ns: int) -> list[can.Message]:
        """Frames with counters c - lag and c after ``msg`` (counter c), values offset."""
        codec = self._codecs[f.target]
        try:
            signals, counter = codec.decode(msg.data)
        except FrameError:
            return []  # another fault broke this frame: nothing intact to replay after it
        values: dict[str, SignalValue] = dict(signals)
        for s in codec.spec.data_signals:
            value = values[s.name]
            if s.length > 1 and isinstance(value, float):
                values[s.name] = min(max(value + f.params["offset"], s.minimum), s.maximum)
        c = 0 if counter is None else counter
        return [
            data_frame(msg.arbitration_id, codec.encode(values, k % COUNTER_MODULO), t_ns)
            for k in (c - f.params["lag"], c)
        ]

    def extra(self, t_ns: int) -> list[can.Message]:
        """Frames due now besides the nodes': delayed frames released, foreign floods."""
        out: list[can.Message] = []
        if self._pending:
            keep = []
            for due, msg in self._pending:
                if due <= t_ns:
                    msg.timestamp = t_ns / NS_PER_S
                    out.append(msg)
                else:
                    keep.append((due, msg))
            self._pending = keep
        for i, f in enumerate(self.faults):
            if f.kind == "foreign_flood" and f.active(t_ns):
                fid = f.params["frame_id"]
                for _ in range(f.params["frames_per_tick"]):
                    out.append(data_frame(fid, bytes(8), t_ns))
                self.affected[i] += f.params["frames_per_tick"]
        return out

    def mcu_receives(self, msg: can.Message, t_ns: int) -> bool:
        """Whether the motor controller takes ``msg`` (False while its command is lost)."""
        for i in self._active("TVAL_TORQUE_CMD", t_ns, ("cmd_loss_at_mcu",)):
            if msg.arbitration_id == self._ids["TVAL_TORQUE_CMD"]:
                self.affected[i] += 1
                return False
        return True

    @property
    def drops_ecu_frames(self) -> bool:
        """Whether a fault drops frames the ECU sends."""
        return any(f.target in ECU_MESSAGES and f.kind == "drop" for f in self.faults)

    def summary(self) -> list[dict[str, Any]]:
        """Each fault with the frames it touched, for ``summary.json``."""
        return [
            {
                "kind": f.kind,
                "target": f.target,
                "start_s": f.start_ns / NS_PER_S,
                "end_s": f.end_ns / NS_PER_S,
                **dict(f.params),
                "frames_affected": n,
            }
            for f, n in zip(self.faults, self.affected, strict=True)
        ]


class DroppingBus(can.BusABC):
    """The internal ECU's bus: forwards to ``inner`` what the injector's drops let through."""

    def __init__(self, inner: can.BusABC, injector: FaultInjector) -> None:
        self._inner = inner
        self.injector = injector
        self.dropped = 0
        super().__init__(channel=getattr(inner, "channel_info", "dropping"))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` unless a ``drop`` fault takes it (the frame's stamp is its time)."""
        if not self.injector.route(msg, round(msg.timestamp * NS_PER_S)):
            self.dropped += 1
            return
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        """Shut the wrapped bus down."""
        super().shutdown()
        self._inner.shutdown()
