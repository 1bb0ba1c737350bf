"""Road surfaces, their schedule in time, and the rain/light sensor state that goes with them.

The whole car changes surface at once at a scheduled time (the schedule is by time, not
by position). The rain/light sensor reports ``dry``, ``rain`` or ``snow``; each change of
surface may reach it after a delay of its own, so the ECU can be shown a sensor that
lags the road.
"""

from __future__ import annotations

import bisect
import itertools
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from types import MappingProxyType
from typing import Final

from tval_ecu.core.messages import SURFACE_STATES
from tval_ecu.core.prior import TYRE_PARAMETER_NAMES
from tval_ecu.core.tyre import MagicFormula

#: States of the rain/light sensor, in the order of its DBC value table.
RAIN_SENSOR_STATES: Final = SURFACE_STATES


@dataclass(frozen=True, slots=True)
class Surface:
    """A road surface: its Magic Formula parameters and the rain/light sensor state."""

    name: str
    tyre: MagicFormula
    rain_sensor: str


def _load_builtin() -> Mapping[str, Surface]:
    text = (resources.files("sim_bench") / "data" / "surfaces.toml").read_text("utf-8")
    data = tomllib.loads(text)
    out: dict[str, Surface] = {}
    for name, entry in data.items():
        tyre = MagicFormula(*(float(entry[k]) for k in TYRE_PARAMETER_NAMES))
        out[name] = Surface(name, tyre, str(entry["rain_sensor"]))
    return MappingProxyType(out)


#: The built-in surfaces (``sim_bench/data/surfaces.toml``): dry, wet, snow, ice.
BUILTIN_SURFACES: Final = _load_builtin()


@dataclass(frozen=True, slots=True)
class SurfaceChange:
    """The surface under the car from ``t_ns`` on; the sensor sees it ``sensor_delay_ns`` later."""

    t_ns: int
    surface: Surface
    sensor_delay_ns: int = 0


class SurfaceSchedule:
    """Piecewise-constant surface under the car and the rain/light sensor state.

    Parameters
    ----------
    changes
        Changes in strictly increasing time, the first at t = 0. At t = 0 the sensor
        already shows the first surface's state (its delay is ignored).
    """

    def __init__(self, changes: Sequence[SurfaceChange]) -> None:
        if not changes or changes[0].t_ns != 0:
            raise ValueError("a surface schedule needs a first change at t = 0")
        times = [c.t_ns for c in changes]
        if any(t1 <= t0 for t0, t1 in itertools.pairwise(times)):
            raise ValueError(f"surface change times must increase strictly, got {times}")
        if any(c.sensor_delay_ns < 0 for c in changes):
            raise ValueError("rain sensor delays must be >= 0")
        self.changes: tuple[SurfaceChange, ...] = tuple(changes)
        self._times = times
        events = sorted(
            ((0 if i == 0 else c.t_ns + c.sensor_delay_ns), i) for i, c in enumerate(changes)
        )
        self._sensor_times = [t for t, _ in events]
        self._sensor_states = [changes[i].surface.rain_sensor for _, i in events]

    def index_at(self, t_ns: int) -> int:
        """Index of the change in force at ``t_ns``."""
        return max(0, bisect.bisect_right(self._times, t_ns) - 1)

    def surface_at(self, t_ns: int) -> Surface:
        """Surface under the car at ``t_ns``."""
        return self.changes[self.index_at(t_ns)].surface

    def rain_sensor_at(self, t_ns: int) -> str:
        """State the rain/light sensor reports at ``t_ns``."""
        i = max(0, bisect.bisect_right(self._sensor_times, t_ns) - 1)
        return self._sensor_states[i]
