r"""The bus definition: the DBC loaded once, checked, and compiled to per-message codecs.

The DBC (``dbc/tval.dbc``) is the one source of truth for every frame. It is parsed by
cantools in strict mode (overlapping or oversize signals are errors), then each message
is compiled to a :class:`MessageCodec` that packs and unpacks its signals with integer
shifts and masks, so a frame costs a few microseconds instead of cantools' generic path.
The compiled codecs are tested against cantools on every message.

Physical value and raw value (DBC linear conversion):

.. math::

    x = \mathrm{offset} + \mathrm{scale}\cdot r,\qquad
    r = \mathrm{round}\big((x - \mathrm{offset}) / \mathrm{scale}\big)

Encoding is strict: a value outside the signal's DBC [minimum, maximum], a NaN or a
missing signal raises :class:`EncodeError` naming the signal and the message (callers
apply their limits before encoding). ``None`` encodes a signal's "SNA" (signal not
available) raw value where the DBC defines one. Decoding checks, in this order: the DLC,
the CRC (E2E-protected messages), then every signal's range; any failure rejects the
whole frame with a :class:`FrameError`. The alive counter is checked by the receive
monitor, which holds the per-message history.
"""

from __future__ import annotations

import enum
import os
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import cantools
import cantools.database

from tval_ecu.can.e2e import COUNTER_BITS, COUNTER_START_BIT, apply_e2e, check_crc, read_counter

NS_PER_MS = 1_000_000

#: The DBC that travels in the package (``tval_ecu/data/tval.dbc``, a link to the
#: repository's ``dbc/tval.dbc``, which the wheel build copies in); ``TVAL_DBC`` in the
#: environment or ``--dbc`` overrides it.
DEFAULT_DBC_PATH = Path(str(resources.files("tval_ecu") / "data" / "tval.dbc"))

#: Name of the value-table entry that marks "signal not available".
SNA = "SNA"

SignalValue = float | int | str | None
"""What a caller may give the encoder: a physical value, a value-table name, or None (SNA)."""
DecodedValue = float | str | None
"""What the decoder returns: a physical value, a special value-table name, or None (SNA)."""


class DbcError(ValueError):
    """The DBC cannot be loaded or breaks one of tval's rules (message says which)."""


class EncodeError(ValueError):
    """A value cannot be encoded (out of range, NaN, missing); names signal and message."""


class FrameFault(enum.Enum):
    """Why a received frame was rejected whole."""

    DLC = "dlc"
    CRC = "crc"
    COUNTER = "counter"
    RANGE = "range"


class FrameError(ValueError):
    """A received frame failed a check; ``fault`` says which."""

    def __init__(self, fault: FrameFault, message: str) -> None:
        super().__init__(message)
        self.fault = fault


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One signal of a message, as the DBC defines it (Intel byte order)."""

    name: str
    start_bit: int
    length: int
    is_signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    choices: Mapping[int, str]
    sna_raw: int | None

    @property
    def special_raws(self) -> dict[int, str]:
        """Value-table entries outside the valid range (SNA, UNLIMITED, ...), by raw value."""
        return {
            raw: name
            for raw, name in self.choices.items()
            if not self.minimum <= self.offset + self.scale * raw <= self.maximum
        }


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One message: identity, timing, nodes, E2E data ID (None: unprotected), signals."""

    name: str
    frame_id: int
    dlc: int
    cycle_ns: int
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    data_id: int | None
    signals: tuple[SignalSpec, ...]

    @property
    def data_signals(self) -> tuple[SignalSpec, ...]:
        """Signals other than the E2E counter and CRC."""
        if self.data_id is None:
            return self.signals
        return tuple(s for s in self.signals if s.name not in ("CRC", "COUNTER"))


class _Field(NamedTuple):
    """One signal, compiled: bit position and mask, conversion, limits, special raws."""

    name: str
    start: int
    mask: int
    length: int
    signed: bool
    scale: float
    offset: float
    lo: float
    hi: float
    sna: int | None
    by_name: dict[str, int]
    special: dict[int, str]
    tol: float


class MessageCodec:
    """Compiled encoder and decoder of one message (see the module docstring)."""

    def __init__(self, spec: MessageSpec) -> None:
        self.spec = spec
        self._fields = tuple(
            _Field(
                name=s.name,
                start=s.start_bit,
                mask=(1 << s.length) - 1,
                length=s.length,
                signed=s.is_signed,
                scale=s.scale,
                offset=s.offset,
                lo=s.minimum,
                hi=s.maximum,
                sna=s.sna_raw,
                by_name={v: k for k, v in s.choices.items()},
                special=s.special_raws,
                # Tolerance for float round-off at the range limits: a thousandth of a step.
                tol=1e-3 * abs(s.scale),
            )
            for s in spec.data_signals
        )
        self._names = frozenset(s.name for s in spec.data_signals)

    def encode(self, values: Mapping[str, SignalValue], counter: int = 0) -> bytes:
        """Pack every data signal, then the counter, then the CRC (last).

        Parameters
        ----------
        values
            Physical value per data signal (all of them); ``None`` for SNA, or a
            value-table name.
        counter
            Alive counter (0..15) of E2E-protected messages; ignored otherwise.

        Raises
        ------
        EncodeError
            A signal is missing, unknown, NaN, out of its DBC range or has no SNA value.
        """
        spec = self.spec
        unknown = set(values) - self._names
        if unknown:
            raise EncodeError(f"{spec.name}: unknown signal(s) {sorted(unknown)}")
        bits = 0
        for f in self._fields:
            name = f.name
            try:
                value = values[name]
            except KeyError:
                raise EncodeError(f"signal {name} of message {spec.name} has no value") from None
            if value is None:
                if f.sna is None:
                    raise EncodeError(
                        f"signal {name} of message {spec.name} has no SNA value, got None"
                    )
                raw = f.sna
            elif isinstance(value, str):
                if value not in f.by_name:
                    raise EncodeError(
                        f"signal {name} of message {spec.name}: {value!r} is not one of "
                        f"{sorted(f.by_name)}"
                    )
                raw = f.by_name[value]
            else:
                x = float(value)
                if not (f.lo - f.tol <= x <= f.hi + f.tol):
                    raise EncodeError(
                        f"signal {name} of message {spec.name}: {x!r} is outside [{f.lo}, {f.hi}]"
                    )
                raw = round((x - f.offset) / f.scale)
                if f.signed and raw < 0:
                    raw += 1 << f.length
            bits |= (raw & f.mask) << f.start
        payload = bytearray(bits.to_bytes(spec.dlc, "little"))
        if spec.data_id is not None:
            apply_e2e(payload, counter, spec.data_id)
        return bytes(payload)

    def decode(self, data: bytes | bytearray) -> tuple[dict[str, DecodedValue], int | None]:
        """Check and unpack a frame: DLC, then CRC, then each signal's range.

        Returns
        -------
        signals, counter
            Physical value per data signal (``None`` for SNA, the value-table name for
            other entries outside the valid range, such as ``UNLIMITED``) and the alive counter
            (``None`` for an unprotected message).

        Raises
        ------
        FrameError
            The whole frame is rejected; ``fault`` is DLC, CRC or RANGE.
        """
        spec = self.spec
        if len(data) != spec.dlc:
            raise FrameError(
                FrameFault.DLC, f"{spec.name}: DLC {len(data)}, the DBC says {spec.dlc}"
            )
        counter = None
        if spec.data_id is not None:
            if not check_crc(data, spec.data_id):
                raise FrameError(FrameFault.CRC, f"{spec.name}: CRC mismatch")
            counter = read_counter(data)
        bits = int.from_bytes(data, "little")
        out: dict[str, DecodedValue] = {}
        for f in self._fields:
            raw = (bits >> f.start) & f.mask
            if raw == f.sna:
                out[f.name] = None
                continue
            if raw in f.special:
                out[f.name] = f.special[raw]
                continue
            if f.signed and raw >> (f.length - 1):
                raw -= 1 << f.length
            x = f.offset + f.scale * raw
            if not (f.lo - f.tol <= x <= f.hi + f.tol):
                raise FrameError(
                    FrameFault.RANGE,
                    f"{spec.name}: signal {f.name} = {x!r} outside [{f.lo}, {f.hi}]",
                )
            out[f.name] = x
        return out, counter


class CanDatabase:
    """All message codecs of a DBC, by name and by frame ID."""

    def __init__(self, specs: tuple[MessageSpec, ...], path: Path) -> None:
        self.path = path
        self.specs = specs
        self.by_name = {s.name: MessageCodec(s) for s in specs}
        self.by_id = {c.spec.frame_id: c for c in self.by_name.values()}

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"message {name} is not in {self.path}") from None

    def sent_by(self, node: str) -> tuple[MessageCodec, ...]:
        """Codecs of the messages a node transmits, in frame-ID order."""
        return tuple(c for c in self.by_name.values() if node in c.spec.senders)

    def ids_sent_by(self, node: str) -> frozenset[int]:
        """Frame IDs of the messages a node transmits."""
        return frozenset(c.spec.frame_id for c in self.sent_by(node))

    def ids_received_by(self, node: str) -> frozenset[int]:
        """Frame IDs of the messages that list a node as a receiver."""
        return frozenset(c.spec.frame_id for c in self.specs_for(node))

    def specs_for(self, node: str) -> tuple[MessageCodec, ...]:
        """Codecs of the messages a node receives, in frame-ID order."""
        return tuple(c for c in self.by_name.values() if node in c.spec.receivers)


def _attribute(message: cantools.database.Message, name: str) -> int | None:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    return int(attrs[name].value) if name in attrs else None


def _signal_spec(message: str, sig: cantools.database.Signal) -> SignalSpec:
    where = f"signal {sig.name} of message {message}"
    if sig.byte_order != "little_endian":
        raise DbcError(f"{where} is big-endian; the tval codec handles Intel byte order only")
    if sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
        raise DbcError(f"{where}: float and multiplexed signals are not supported")
    if sig.minimum is None or sig.maximum is None:
        raise DbcError(f"{where} has no minimum/maximum")
    scale, offset = float(sig.scale), float(sig.offset)
    choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    sna = [k for k, v in choices.items() if v == SNA]
    raw_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    raw_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    for limit in (sig.minimum, sig.maximum):
        raw = round((limit - offset) / scale)
        if not raw_lo <= raw <= raw_hi:
            raise DbcError(f"{where}: limit {limit} does not fit {sig.length} bits")
    sna_raw = sna[0] if sna else None
    if sna_raw is not None and sig.minimum <= offset + scale * sna_raw <= sig.maximum:
        raise DbcError(f"{where}: the SNA raw value {sna_raw} is inside the valid range")
    return SignalSpec(
        name=sig.name,
        start_bit=sig.start,
        length=sig.length,
        is_signed=sig.is_signed,
        scale=scale,
        offset=offset,
        minimum=float(sig.minimum),
        maximum=float(sig.maximum),
        unit=sig.unit or "",
        choices=choices,
        sna_raw=sna_raw,
    )


def _message_spec(msg: cantools.database.Message) -> MessageSpec:
    if msg.is_extended_frame or msg.is_fd or msg.length > 8:
        raise DbcError(f"message {msg.name}: tval's bus is classic CAN with 11-bit IDs")
    if not msg.cycle_time:
        raise DbcError(f"message {msg.name} has no GenMsgCycleTime")
    data_id = _attribute(msg, "E2EDataId")
    signals = tuple(_signal_spec(msg.name, s) for s in msg.signals)
    if data_id is not None:
        layout = {s.name: (s.start_bit, s.length) for s in signals}
        if layout.get("CRC") != (0, 8) or layout.get("COUNTER") != (
            COUNTER_START_BIT,
            COUNTER_BITS,
        ):
            raise DbcError(
                f"message {msg.name} has an E2EDataId, so it needs CRC at bit 0 (8 bits) and "
                f"COUNTER at bit {COUNTER_START_BIT} ({COUNTER_BITS} bits)"
            )
    receivers = sorted({r for s in msg.signals for r in s.receivers})
    return MessageSpec(
        name=msg.name,
        frame_id=msg.frame_id,
        dlc=msg.length,
        cycle_ns=int(msg.cycle_time) * NS_PER_MS,
        senders=tuple(msg.senders),
        receivers=tuple(receivers),
        data_id=data_id,
        signals=signals,
    )


def dbc_path(path: str | os.PathLike[str] | None = None) -> Path:
    """The DBC to use: ``path``, else ``$TVAL_DBC``, else :data:`DEFAULT_DBC_PATH`."""
    if path is not None:
        return Path(path)
    env = os.environ.get("TVAL_DBC")
    return Path(env) if env else DEFAULT_DBC_PATH


def load_database(path: str | os.PathLike[str] | None = None) -> CanDatabase:
    """Load, check and compile a DBC (strict cantools parse, then tval's own rules).

    Raises
    ------
    DbcError
        Missing or unreadable file, a strict-parse error, or a rule broken (big-endian
        or multiplexed signals, no cycle time, E2E layout, limits that do not fit).
    """
    p = dbc_path(path)
    if p.is_dir():
        raise DbcError(f"DBC file {p} is a folder, not a file")
    if not p.is_file():
        raise DbcError(f"DBC file {p} not found")
    try:
        db = cantools.database.load_file(p, database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types for bad files
        raise DbcError(f"cannot load DBC {p}: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise DbcError(f"{p} is not a CAN database")
    specs = tuple(_message_spec(m) for m in sorted(db.messages, key=lambda m: m.frame_id))
    return CanDatabase(specs, p)
