"""Feeding a trace's ECU input frames to the ECU, cycle by cycle: one rule for every command.

``tval-ecu timing`` and ``tval-bench replay`` run the ECU on a trace's inputs in the
trace's own time through :class:`InputFeeder`. The ECU cycles at its period from the
time of the trace's first DBC frame to its last; before the cycle at ``t`` it is handed
every input frame stamped before ``t``, and those stamped ``t`` that were logged before
the ECU's first output frame of ``t`` (that is how a lock-step bench run ordered them:
what the bench sent in its tick reached the ECU's cycle of the same time). A frame
stamped ``t`` but logged after that output reaches the next cycle. In a trace without
ECU outputs every frame stamped at or before ``t`` reaches the cycle at ``t``.

The cycle count is bounded: a trace whose span needs more than :data:`MAX_CYCLES` cycles
of the period is refused (the trace reader already bounds gaps and span,
:mod:`tval_ecu.can.trace`), so a run's time and its per-cycle arrays stay bounded.
"""

from __future__ import annotations

from typing import Final

import can
import numpy as np
import numpy.typing as npt

from tval_ecu.can.bus import data_frame
from tval_ecu.can.dbc import CanDatabase
from tval_ecu.can.trace import FLAG_FD, Trace, TraceError
from tval_ecu.runtime.app import ECU_NODE

#: The most cycles one run goes through (6 h at 100 Hz).
MAX_CYCLES: Final = 2_160_000


def input_positions(trace: Trace, db: CanDatabase) -> npt.NDArray[np.intp]:
    """Positions of the ECU's input frames in the trace; a trace without any is refused."""
    ecu_in = db.ids_received_by(ECU_NODE)
    positions: npt.NDArray[np.intp] = np.flatnonzero(np.isin(trace.frames.can_id, sorted(ecu_in)))
    if positions.size == 0:
        raise TraceError(
            f"{trace.path}: no ECU input messages in it (none of "
            f"{', '.join(db.by_id[i].spec.name for i in sorted(ecu_in))})"
        )
    return positions


class InputFeeder:
    """The ECU input frames of a trace, handed out cycle by cycle (module docstring).

    Parameters
    ----------
    trace
        The checked trace (its frames in time order).
    db
        The DBC: which IDs the ECU receives and which it sends.
    period_ns
        The ECU's cycle period.
    """

    def __init__(self, trace: Trace, db: CanDatabase, period_ns: int) -> None:
        frames = trace.frames
        ecu_out = db.ids_sent_by(ECU_NODE)
        in_pos = input_positions(trace, db)
        self.frames = frames
        self.period_ns = period_ns
        self._in_pos = in_pos
        self._in_t = frames.t_ns[in_pos]
        out_pos = np.flatnonzero(np.isin(frames.can_id, sorted(ecu_out)))
        self.output_positions = out_pos
        # For each time with ECU outputs in the log, the position of the first of them.
        self._cut_t, first = np.unique(frames.t_ns[out_pos], return_index=True)
        self._cut_pos = out_pos[first]
        self.start_ns = int(frames.t_ns[0])
        self.end_ns = int(frames.t_ns[-1])
        self.cycles = (self.end_ns - self.start_ns) // period_ns + 1
        if self.cycles > MAX_CYCLES:
            raise TraceError(
                f"{trace.path}: its {(self.end_ns - self.start_ns) / 1e9:.0f} s need "
                f"{self.cycles} cycles of {period_ns / 1e6:g} ms, more than the {MAX_CYCLES} "
                f"one run may go through"
            )
        #: Input frames handed out so far.
        self.fed = 0

    @property
    def inputs(self) -> int:
        """How many ECU input frames the trace holds."""
        return int(self._in_pos.size)

    def cycle_ns(self, n: int) -> int:
        """The time of cycle ``n`` (from 0)."""
        return self.start_ns + n * self.period_ns

    def due(self, t_ns: int) -> list[can.Message]:
        """The input frames to hand over before the cycle at ``t_ns`` (in log order).

        Call with increasing times; each frame is handed out once.
        """
        in_t = self._in_t
        lo = int(np.searchsorted(in_t, t_ns, side="left"))
        hi = int(np.searchsorted(in_t, t_ns, side="right"))
        c = int(np.searchsorted(self._cut_t, t_ns))
        if hi > lo and c < self._cut_t.size and int(self._cut_t[c]) == t_ns:
            # Frames of t logged after the ECU's first output of t wait for the next cycle.
            cut = int(self._cut_pos[c])
            hi = lo + int(np.searchsorted(self._in_pos[lo:hi], cut))
        start, self.fed = self.fed, max(self.fed, hi)
        return [self._message(int(p)) for p in self._in_pos[start:hi]]

    def _message(self, pos: int) -> can.Message:
        frames = self.frames
        if not int(frames.flags[pos]) & FLAG_FD:  # classic CAN: the fast frame type
            return data_frame(int(frames.can_id[pos]), frames.data(pos), int(frames.t_ns[pos]))
        return frames.message(pos)
