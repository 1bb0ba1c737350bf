"""Test helpers: drive the plant directly; feed an ECU on a virtual bus."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np

from sim_bench.plant import PlantState, VehiclePlant
from tval_ecu.can import frames
from tval_ecu.can.dbc import SignalValue, load_database
from tval_ecu.can.transmitter import Transmitter
from tval_ecu.core.messages import DriverDemand, GnssSpeed, RainLight, WheelSpeeds
from tval_ecu.core.tyre import ArrayLike, MagicFormula
from tval_ecu.runtime.app import EcuApp

#: The repository's root, and the committed reference trace (``tests/data``).
REPO = Path(__file__).resolve().parents[1]
REFERENCE_TRACE = REPO / "tests" / "data" / "reference.log.gz"

DB = load_database()
#: The published figures' ranges of the packaged DBC, for steps run without an EcuApp.
RANGES = frames.published_ranges(DB)
#: The ECU's base period (ns).
P = 10_000_000


def wheel_omega(k: int) -> float:
    """A wheel speed near 20 rad/s that moves by a few resolution steps from cycle to
    cycle, as a real sensor's noise makes it (the ECU flags exact repeats as frozen)."""
    return 20.0 + 0.05 * ((7 * k) % 5 - 2)


#: The messages :func:`send_inputs` sends.
INPUT_MESSAGES = ("WHEEL_SPEEDS", "DRIVER_DEMAND", "GNSS_SPEED", "RAIN_LIGHT")


def input_transmitters() -> dict[str, Transmitter]:
    """Fresh transmitters (alive counters at 0) of :data:`INPUT_MESSAGES`, by name."""
    return {name: Transmitter(DB[name]) for name in INPUT_MESSAGES}


def send_inputs(bus: can.BusABC, k: int, transmitters: dict[str, Transmitter]) -> None:
    """Send the ECU's inputs of cycle ``k`` (wheels at 20 rad/s, GNSS 6.6 m/s, a 0.5 m/s^2
    request, rain) with ``transmitters`` (:func:`input_transmitters`)."""

    def tx(name: str, signals: dict[str, SignalValue]) -> None:
        bus.send(transmitters[name].frame(signals, k * P))

    omega = wheel_omega(k)
    tx("WHEEL_SPEEDS", frames.wheel_speeds_signals(WheelSpeeds((omega, omega, omega, omega))))
    tx("DRIVER_DEMAND", frames.driver_demand_signals(DriverDemand(0.5, True, False, True, 12.0)))
    if k % 10 == 0:
        tx("GNSS_SPEED", frames.gnss_signals(GnssSpeed(6.6, True)))
        tx("RAIN_LIGHT", frames.rain_light_signals(RainLight("rain", 60.0)))


def run_cycles(
    app: EcuApp, bench: can.BusABC, transmitters: dict[str, Transmitter], cycles: range
) -> list[can.Message]:
    """Feed and run ``app``'s cycles ``cycles`` (:func:`send_inputs`); what it sent."""
    for k in cycles:
        send_inputs(bench, k, transmitters)
        app.cycle(k * P)
    return received(bench)


def received(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus``, without blocking."""
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append(m)
    return out


def brake_holding_slip(
    plant: VehiclePlant,
    state: PlantState,
    surface: MagicFormula,
    kappa: float,
    stop_speed_m_s: float = 0.05,
    max_s: float = 60.0,
) -> float:
    """Brake all four wheels at slip ``kappa`` (< 0) until the car stops; return the distance.

    Deadbeat slip holding: the torque that makes the plant's own linearly implicit wheel
    step land on omega* = U (1 + kappa) / R, clamped to braking torques.
    """
    p = plant.params
    h = plant.substep_ns * 1e-9
    x0 = state.position_m
    for _ in range(round(max_s / h)):
        if state.speed_m_s <= stop_speed_m_s:
            return state.position_m - x0
        _, mu_w, slope, fz = plant.tyre_state(state, surface)
        jac = plant.wheel_jacobian(state, slope, fz)
        omega_target = state.speed_m_s * (1.0 + kappa) / p.radius_m
        rolling = plant.rolling_moment_nm(state.omega_rad_s, fz)
        torque = (
            p.inertia_kg_m2 * (omega_target - state.omega_rad_s) * (1.0 - h * jac) / h
            + p.radius_m * mu_w * fz
            + rolling
        )
        plant.substep(state, np.minimum(torque, 0.0), surface)
    raise AssertionError("the car did not stop")


def magic_formula_numpy(
    kappa: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """The Magic Formula and its slip derivative as printed (numpy's arctan and sin): the
    reference the compiled ones are checked against (their results differ in the last
    bits from CPU to CPU, which is why the product does not use them)."""
    bk = np.multiply(B, kappa)
    phi = bk - np.multiply(E, bk - np.arctan(bk))
    dphi = np.multiply(B, 1.0 - np.asarray(E) + np.divide(E, 1.0 + bk * bk))
    c_atan = np.multiply(C, np.arctan(phi))
    slope = np.multiply(D, np.cos(c_atan)) * np.divide(C, 1.0 + phi * phi) * dphi
    return np.asarray(np.multiply(D, np.sin(c_atan))), np.asarray(slope)
