"""Bench runs: plant, road, driver and sensors in lock-step, with or without the ECU.

With ``--ecu none`` (:func:`run_offline`) the driver's wheel torques go straight to the
plant. With an ECU (:func:`run_on_bus`) the sensors and the driver reach it only as CAN
frames, and the plant gets the torques the motor controller applies
(:mod:`sim_bench.bus_link`). Time is an integer nanosecond counter advanced by a fixed
tick (the greatest common divisor of the driver period and the sensor periods); the
plant integrates each tick in sub-steps. Everything random comes from generators spawned
from the scenario's seed, one per sensor (and one for the wheels' bias, one for the bus
jitter of ``[plant]``), so the same scenario and seed give identical arrays, and another
seed changes the sensor noise only (the driver perceives the true motion). The ECU never
sees the bench's truth.

The plant is the scenario's car as ``[plant]`` makes it (:mod:`sim_bench.plant_config`);
the ECU, the driver model and the motor controller know only the vehicle file. With
``can_delay_ms`` (and ``can_jitter_ms``) the motor controller's torques of a tick act that
long after the tick's start: the plant's tick is split at the moment they arrive.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from sim_bench.bus_link import BusLink, BusOptions, TickInputs, TickOutputs
from sim_bench.cycles import KMH_PER_M_S
from sim_bench.driver import DRIVER_PERIOD_NS, PIDriver
from sim_bench.energy import cumulative_energy_j, total_power_w, wheel_power_w
from sim_bench.learning import learning_figures
from sim_bench.plant import DEFAULT_SUBSTEP_NS, VehiclePlant
from sim_bench.scenario import Scenario
from sim_bench.sensors import NS_PER_S, SensorModel
from sim_bench.surfaces import RAIN_SENSOR_STATES
from tval_ecu.can.dbc import CanDatabase, load_database
from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.messages import Mode

FloatArray = npt.NDArray[np.float64]


#: The ECU's published estimates as the bench received them (NaN: not available).
ESTIMATE_KEYS = (
    "est_mu_front",
    "est_mu_rear",
    "est_peak_mu",
    "est_peak_mu_std",
    "est_fmax_rear_std_n",
    "est_stop_dist_min_m",
    "est_v_crit_m_s",
    "est_k_us",
    "est_fmax_rear_n",
    "est_fmax_rear_std_fine_n",
    "est_energy_ratio",
    "est_dcee_increment_nm",
    "est_peak_mu_p05",
    "est_peak_mu_p95",
)

#: The ECU's TVAL_STATUS flags as the bench received them (0/1; NaN before the first).
STATUS_FLAG_KEYS = tuple(
    f"ecu_{name}"
    for name in (
        "req_energy",
        "req_stability",
        "req_availability",
        "req_active",
        "fault_wheel_speeds",
        "fault_gnss",
        "fault_driver_demand",
        "fault_rain_light",
        "fault_overrun",
        "fault_estimator",
        "est_reinit",
        "est_meas_rejected",
        "est_retro_reset",
        "req_speed",
        "fault_mcu",
        "brake_override",
        "fault_tx",
        "est_prior_edge",
        "est_change_detected",
    )
)
#: The ECU's TVAL_STATUS as the bench received it (blend weight and flags; NaN before
#: the first frame).
STATUS_KEYS = ("ecu_blend_weight", *STATUS_FLAG_KEYS)
#: The ECU's TVAL_DIAG_BELIEF counts since its start as the bench received them (NaN
#: before the first frame).
DIAG_BELIEF_KEYS = ("ecu_prior_edge_count", "ecu_change_detect_count")


@dataclass(frozen=True, slots=True)
class RunResult:
    """Recorded arrays (one row per tick, at the tick's end) and the summary figures."""

    timeseries: dict[str, npt.NDArray[Any]]
    summary: dict[str, Any]


def make_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the GNSS and wheel-speed sensors, from one seed."""
    gnss, wheels = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(gnss), np.random.default_rng(wheels)


def make_truth_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Generators of the wheels' bias and of the bus jitter (``[plant]``), from the seed.

    The third and fourth children of the seed's sequence: the sensors' two
    (:func:`make_rngs`) are the same whether or not these are drawn.
    """
    bias, jitter = np.random.SeedSequence(seed).spawn(4)[2:]
    return np.random.default_rng(bias), np.random.default_rng(jitter)


class CommandDelay:
    """When the motor controller's torques of each tick reach the wheels (``can_delay_ms``).

    Each tick's torques act ``delay + j * step`` after the tick's start, j drawn uniformly
    from 0..jitter/step, and never before the previous tick's (frames from one node
    arrive in order). Delays are whole plant steps.
    """

    def __init__(
        self, delay_ms: float, jitter_ms: float, step_ns: int, rng: np.random.Generator
    ) -> None:
        self.delay_ns = round(delay_ms * 1e6)
        jitter_ns = round(jitter_ms * 1e6)
        for what, ns, ms in (
            ("can_delay_ms", self.delay_ns, delay_ms),
            ("can_jitter_ms", jitter_ns, jitter_ms),
        ):
            if ns % step_ns:
                raise ValueError(
                    f"plant.{what} = {ms:g} is not a whole number of plant steps "
                    f"({step_ns / 1e6:g} ms)"
                )
        self._jitter_steps = jitter_ns // step_ns
        self._step_ns = step_ns
        self._rng = rng
        self._pending: list[tuple[int, FloatArray]] = []
        self._last_ns = -1
        self._current = np.zeros(4)

    def push(self, t_ns: int, torque_nm: FloatArray) -> None:
        """The motor controller chose ``torque_nm`` at ``t_ns``."""
        delay = self.delay_ns
        if self._jitter_steps:
            delay += self._step_ns * int(self._rng.integers(0, self._jitter_steps + 1))
        self._last_ns = max(t_ns + delay, self._last_ns)
        self._pending.append((self._last_ns, np.array(torque_nm, dtype=np.float64)))

    def segments(self, t_ns: int, tick_ns: int) -> list[tuple[int, FloatArray]]:
        """(duration_ns, torque) pieces of the tick from ``t_ns`` (0 N m before a first command)."""
        out: list[tuple[int, FloatArray]] = []
        start = t_ns
        end = t_ns + tick_ns
        while self._pending and self._pending[0][0] < end:
            at, nxt = self._pending.pop(0)
            if at > start:
                out.append((at - start, self._current))
                start = at
            self._current = nxt
        out.append((end - start, self._current))
        return out


def run_offline(
    scenario: Scenario,
    substep_ns: int = DEFAULT_SUBSTEP_NS,
    progress: bool = False,
    stop: threading.Event | None = None,
    progress_lines: TextIO | None = None,
) -> RunResult:
    """Run a scenario with the driver's torques applied directly (``--ecu none``).

    Parameters
    ----------
    scenario
        The checked scenario.
    substep_ns
        Plant integration step (ns).
    progress
        Show a progress bar (on a terminal).
    stop
        Checked between ticks: when set, the run ends there and is reported as
        interrupted (the CLI sets it on SIGINT and SIGTERM, so that no tick, and no frame
        on its way to the log, is cut in half).
    progress_lines
        Where to print plain progress lines instead of a bar (stderr when it is not a
        terminal: a pipe, a CI log): one at each tenth of the ticks
        (:data:`PROGRESS_LINES`), from the simulated time, so the lines are the same
        however fast the machine is, but for the wall time they end with.

    Returns
    -------
    RunResult
        Time series and summary (see :mod:`sim_bench.report` for the file layout).
    """
    return _simulate(scenario, substep_ns, progress, None, stop, progress_lines)


def run_on_bus(
    scenario: Scenario,
    options: BusOptions,
    db: CanDatabase | None = None,
    substep_ns: int = DEFAULT_SUBSTEP_NS,
    progress: bool = False,
    stop: threading.Event | None = None,
    progress_lines: TextIO | None = None,
) -> RunResult:
    """Run a scenario with the ECU in the loop over CAN (``--ecu internal|external``).

    Parameters
    ----------
    scenario
        The checked scenario.
    options
        ECU mode, bus, timing, log file and injected faults.
    db
        Compiled DBC (default: :func:`~tval_ecu.can.dbc.load_database`).
    substep_ns, progress, stop, progress_lines
        As for :func:`run_offline`.

    Returns
    -------
    RunResult
        As :func:`run_offline`, plus the motor controller's record (``torque_driver_nm``,
        ``mcu_fallback``, ``ecu_mode``) and the bus figures under ``summary["bus"]``.
    """
    return _simulate(
        scenario,
        substep_ns,
        progress,
        (options, db if db is not None else load_database()),
        stop,
        progress_lines,
    )


def _record_ecu_figures(rec: dict[str, FloatArray], k: int, tick: TickOutputs) -> None:
    """Store what the ECU's figures and its TVAL_STATUS said at ``k``.

    ``TVAL_ESTIMATE``, ``TVAL_SAFETY``, ``TVAL_LEARNING``, ``TVAL_BOUNDS`` (NaN while not
    valid), ``TVAL_STATUS`` and ``TVAL_DIAG_BELIEF``'s counts (NaN before the first).
    """
    est, saf, lrn, bnd = tick.estimate, tick.safety, tick.learning, tick.bounds
    groups = (
        (
            est.valid,
            (
                ("est_mu_front", est.mu_front),
                ("est_mu_rear", est.mu_rear),
                ("est_peak_mu", est.peak_mu),
                ("est_peak_mu_std", est.peak_mu_std),
                ("est_fmax_rear_std_n", est.fmax_rear_std_n),
            ),
        ),
        (
            saf.valid,
            (
                ("est_stop_dist_min_m", saf.stop_dist_min_m),
                ("est_v_crit_m_s", saf.v_crit_m_s),
                ("est_k_us", saf.k_us),
            ),
        ),
        (
            lrn.valid,
            (
                ("est_fmax_rear_n", lrn.fmax_rear_n),
                ("est_fmax_rear_std_fine_n", lrn.fmax_rear_std_n),
                ("est_energy_ratio", lrn.energy_ratio),
                ("est_dcee_increment_nm", lrn.dcee_increment_nm),
            ),
        ),
        (
            bnd.valid,
            (
                ("est_peak_mu_p05", bnd.peak_mu_p05),
                ("est_peak_mu_p95", bnd.peak_mu_p95),
            ),
        ),
    )
    for valid, pairs in groups:
        if valid:
            for key, value in pairs:
                if value is not None:
                    rec[key][k] = value
    st = tick.status
    if st is not None:
        rec["ecu_blend_weight"][k] = st.blend_weight
        for key in STATUS_FLAG_KEYS:
            rec[key][k] = getattr(st, key[4:])
    belief = tick.diag_belief
    if belief is not None:
        rec["ecu_prior_edge_count"][k] = belief.prior_edge_count
        rec["ecu_change_detect_count"][k] = belief.change_detect_count


#: How many plain progress lines a run prints (``progress_lines``): one at each tenth.
PROGRESS_LINES = 10


def _progress_line(scenario: Scenario, k: int, n: int, tick_ns: int, wall_s: float) -> str:
    """The plain progress line after tick ``k + 1`` of ``n``."""
    t_s = (k + 1) * tick_ns / NS_PER_S
    return (
        f"{scenario.name}: {100 * (k + 1) // n:3d} % ({t_s:.1f} of "
        f"{n * tick_ns / NS_PER_S:.1f} s simulated, {wall_s:.1f} s wall)"
    )


def _progress_text(t_s: float, mode: int | None) -> str:
    """The progress bar's suffix: simulated time and the ECU's mode."""
    if mode is None:
        return f"t={t_s:.1f} s"
    try:
        name = Mode(mode).name
    except ValueError:
        name = f"mode {mode}"
    return f"t={t_s:.1f} s, ECU {name}"


def _simulate(
    scenario: Scenario,
    substep_ns: int,
    progress: bool,
    bus: tuple[BusOptions, CanDatabase] | None,
    stop: threading.Event | None,
    progress_lines: TextIO | None = None,
) -> RunResult:
    wall0 = time.perf_counter()
    vehicle = scenario.vehicle
    truth = scenario.plant
    plant = VehiclePlant(vehicle, substep_ns, truth)
    rng_bias, rng_jitter = make_truth_rngs(scenario.seed)
    sensors = SensorModel(scenario.sensors, *make_rngs(scenario.seed), truth, rng_bias)
    tick_ns = math.gcd(DRIVER_PERIOD_NS, sensors.gnss_period_ns, sensors.wheel_period_ns)
    if tick_ns % substep_ns:
        raise ValueError(
            f"bench tick {tick_ns} ns (from the driver and sensor periods) is not a multiple "
            f"of the plant step {substep_ns} ns"
        )
    sensors.use_tick(tick_ns)
    # With the motors' lag and limits the torque changes within a tick: its power is the
    # plant's mean over its steps; otherwise the torque is held and one product gives it.
    exact_power = plant.drivetrain.idealised
    delay = (
        CommandDelay(truth.can_delay_ms, truth.can_jitter_ms, substep_ns, rng_jitter)
        if truth.can_delay_ms > 0.0 or truth.can_jitter_ms > 0.0
        else None
    )
    n = scenario.duration_ns // tick_ns
    if n < 1:
        raise ValueError(f"duration {scenario.duration_s} s is shorter than one tick")

    cycle = scenario.cycle
    state = plant.initial_state(cycle.speed_at(0.0))
    driver = PIDriver(cycle, scenario.driver, state.speed_m_s)
    schedule = scenario.surfaces
    plant.warm_up(state, schedule.changes[0].surface.tyre)

    rec_f = {
        k: np.empty(n)
        for k in (
            "t_s",
            "speed_m_s",
            "speed_ref_m_s",
            "accel_m_s2",
            "accel_request_m_s2",
            "position_m",
            "heave_m",
            "pitch_rad",
            "surface_B",
            "surface_C",
            "surface_D",
            "surface_E",
        )
    }
    rec_w = {
        k: np.empty((n, 4))
        for k in (
            "omega_rad_s",
            "slip",
            "mu",
            "fx_n",
            "fz_n",
            "torque_nm",
            "torque_cmd_nm",
            "peak_mu_wheel",
        )
    }
    wheel_power = np.empty((n, 4))
    surface_index = np.empty(n, dtype=np.int16)
    rain_code = np.empty(n, dtype=np.int8)
    gnss_t: list[float] = []
    gnss_y: list[float] = []
    wheel_t: list[float] = []
    wheel_y: list[FloatArray] = []

    accel = 0.0
    torque = np.zeros(4)
    driver_torque = np.zeros(4)
    accel_request = 0.0
    link: BusLink | None = None
    if bus is not None:
        rec_w["torque_driver_nm"] = np.empty((n, 4))
        mcu_fallback = np.empty(n, dtype=np.int8)
        ecu_mode = np.empty(n, dtype=np.int8)
        rec_est = {k: np.full(n, np.nan) for k in ESTIMATE_KEYS + STATUS_KEYS + DIAG_BELIEF_KEYS}
    bar = tqdm(total=n, unit="tick", disable=not progress, mininterval=0.5, leave=False)
    # The ticks after which a plain progress line is due: each tenth, and never after the
    # last (the sentinel).
    line_ticks = [-(-n * i // PROGRESS_LINES) for i in range(1, PROGRESS_LINES + 1)]
    line_ticks.append(n + 1)
    next_line = 0
    interrupted = False
    with contextlib.ExitStack() as stack:
        if bus is not None:
            link = stack.enter_context(BusLink(scenario, bus[1], bus[0], tick_ns))
        completed = 0
        try:
            for k in range(n):
                if stop is not None and stop.is_set():
                    interrupted = True
                    break
                t_ns = k * tick_ns
                t_s = t_ns / NS_PER_S
                gnss_meas = wheel_meas = request = None
                sensors.observe_speed(state.speed_m_s)
                if sensors.gnss_due(t_ns):
                    gnss_meas = sensors.gnss_speed(state.speed_m_s)
                    gnss_t.append(t_s)
                    gnss_y.append(gnss_meas)
                if sensors.wheel_speeds_due(t_ns):
                    wheel_meas = sensors.wheel_speeds(
                        state.omega_rad_s, state.wheel_angle_rad, t_ns
                    )
                    wheel_t.append(t_s)
                    wheel_y.append(wheel_meas)
                if t_ns % DRIVER_PERIOD_NS == 0:
                    accel_request = request = driver.accel_request(t_s, state.speed_m_s, accel)
                    driver_torque = driver_wheel_torques(accel_request, vehicle)
                if link is None:
                    command = driver_torque
                else:
                    tick = link.exchange(
                        TickInputs(
                            t_ns, gnss_meas, wheel_meas, request, schedule.rain_sensor_at(t_ns)
                        )
                    )
                    command = tick.torque_nm
                    rec_w["torque_driver_nm"][k] = driver_torque
                    mcu_fallback[k] = tick.mcu_fallback
                    ecu_mode[k] = tick.ecu_mode
                    _record_ecu_figures(rec_est, k, tick)
                omega_start = state.omega_rad_s
                idx = schedule.index_at(t_ns)
                surface = schedule.changes[idx].surface
                if delay is None:
                    out = plant.advance(state, command, surface.tyre, tick_ns)
                    power = None if exact_power else out.wheel_power_w
                else:
                    delay.push(t_ns, command)
                    power = np.zeros(4)
                    for dt_ns, held in delay.segments(t_ns, tick_ns):
                        out = plant.advance(state, held, surface.tyre, dt_ns)
                        power += out.wheel_power_w * (dt_ns / tick_ns)
                torque = out.torque_nm
                accel = out.accel_m_s2

                t_end_ns = t_ns + tick_ns
                t_end_s = t_end_ns / NS_PER_S
                rec_f["t_s"][k] = t_end_s
                rec_f["speed_m_s"][k] = state.speed_m_s
                rec_f["speed_ref_m_s"][k] = cycle.speed_at(t_end_s)
                rec_f["accel_m_s2"][k] = accel
                rec_f["accel_request_m_s2"][k] = accel_request
                rec_f["position_m"][k] = state.position_m
                rec_f["heave_m"][k] = state.heave_m
                rec_f["pitch_rad"][k] = state.pitch_rad
                tyre = surface.tyre
                rec_f["surface_B"][k] = tyre.B
                rec_f["surface_C"][k] = tyre.C
                rec_f["surface_D"][k] = tyre.D
                rec_f["surface_E"][k] = tyre.E
                rec_w["omega_rad_s"][k] = state.omega_rad_s
                rec_w["slip"][k] = out.slip
                rec_w["mu"][k] = out.mu
                rec_w["fx_n"][k] = out.fx_n
                rec_w["fz_n"][k] = out.fz_n
                rec_w["torque_nm"][k] = torque
                rec_w["peak_mu_wheel"][k] = out.peak_mu
                if power is None:
                    # Torque held over the tick: the mean of its start and end spins gives
                    # its power.
                    power = wheel_power_w(torque, 0.5 * (omega_start + state.omega_rad_s))
                wheel_power[k] = power
                rec_w["torque_cmd_nm"][k] = command
                surface_index[k] = idx
                rain_code[k] = RAIN_SENSOR_STATES.index(schedule.rain_sensor_at(t_end_ns))
                if k % 256 == 255 or k == n - 1:
                    if progress:
                        mode = ecu_mode[k] if link is not None else None
                        bar.set_postfix_str(_progress_text(t_end_s, mode), refresh=False)
                    bar.update(k + 1 - bar.n)
                completed = k + 1
                if progress_lines is not None and completed >= line_ticks[next_line]:
                    while next_line < PROGRESS_LINES and completed >= line_ticks[next_line]:
                        next_line += 1
                    print(
                        _progress_line(scenario, k, n, tick_ns, time.perf_counter() - wall0),
                        file=progress_lines,
                        flush=True,
                    )
        except KeyboardInterrupt:
            # Ctrl-C without a stop event: stop here; the with-block still closes the bus
            # and its log, and the ticks done so far are kept and reported as interrupted.
            interrupted = True
    bar.close()
    sim_wall_s = time.perf_counter() - wall0
    if interrupted:
        if completed == 0:
            raise KeyboardInterrupt("interrupted before the first tick")
        n = completed
        tables: list[dict[str, npt.NDArray[Any]]] = [rec_f, rec_w]
        if link is not None:
            tables.append(rec_est)
        for table in tables:
            for key in table:
                table[key] = table[key][:n]
        wheel_power, surface_index, rain_code = wheel_power[:n], surface_index[:n], rain_code[:n]
        if link is not None:
            mcu_fallback, ecu_mode = mcu_fallback[:n], ecu_mode[:n]

    power, power_regen = total_power_w(wheel_power, vehicle.regen_efficiency)
    t = rec_f["t_s"]
    energy = cumulative_energy_j(t, power)
    energy_regen = cumulative_energy_j(t, power_regen)
    ts: dict[str, npt.NDArray[Any]] = {**rec_f, **rec_w}
    ts["peak_mu"] = rec_f["surface_D"].copy()
    # The rear tyres' own peak at their load (the road's D unless the plant's tyre is
    # load-sensitive): what the ECU's D, learnt on the rear wheels, is compared with.
    ts["peak_mu_rear"] = rec_w["peak_mu_wheel"][:, 2:].mean(axis=1)
    ts["mu_front"] = rec_w["mu"][:, :2].mean(axis=1)
    ts["mu_rear"] = rec_w["mu"][:, 2:].mean(axis=1)
    ts["slip_front"] = rec_w["slip"][:, :2].mean(axis=1)
    ts["slip_rear"] = rec_w["slip"][:, 2:].mean(axis=1)
    ts["wheel_power_w"] = wheel_power
    ts["power_w"] = power
    ts["power_regen_w"] = power_regen
    ts["energy_j"] = energy
    ts["energy_regen_j"] = energy_regen
    ts["surface_index"] = surface_index
    ts["rain_sensor"] = rain_code
    ts["rain_sensor_states"] = np.array(RAIN_SENSOR_STATES)
    ts["surface_names"] = np.array([c.surface.name for c in schedule.changes])
    # The rain/light sensor state that goes with each surface (its silent changes).
    ts["surface_rain_sensor"] = np.array([c.surface.rain_sensor for c in schedule.changes])
    ts["gnss_t_s"] = np.array(gnss_t)
    ts["gnss_speed_m_s"] = np.array(gnss_y)
    ts["wheel_speed_t_s"] = np.array(wheel_t)
    ts["wheel_speed_rad_s"] = np.array(wheel_y).reshape(-1, 4)
    if link is not None:
        ts["mcu_fallback"] = mcu_fallback
        ts["ecu_mode"] = ecu_mode
        ts.update(rec_est)

    err_kmh = (ts["speed_m_s"] - ts["speed_ref_m_s"]) * KMH_PER_M_S
    duration = float(t[-1])
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "source": scenario.source,
        "seed": scenario.seed,
        "ecu": "none" if bus is None else bus[0].ecu,
        "interrupted": interrupted,
        "vehicle": vehicle.label,
        "plant": truth.as_dict(),
        "wall_s": sim_wall_s,
        "sim_s": duration,
        "real_time_factor": duration / sim_wall_s if sim_wall_s > 0 else math.inf,
        "tick_ns": tick_ns,
        "plant_substep_ns": substep_ns,
        "speed_error_max_kmh": float(np.max(np.abs(err_kmh))),
        "speed_error_rms_kmh": float(np.sqrt(np.mean(err_kmh**2))),
        "distance_m": float(state.position_m),
        "mean_power_kw": float(energy[-1] / duration / 1e3),
        "mean_power_regen_kw": float(energy_regen[-1] / duration / 1e3),
        "energy_kwh": float(energy[-1] / 3.6e6),
        "energy_regen_kwh": float(energy_regen[-1] / 3.6e6),
        "surface_changes": len(schedule.changes) - 1,
        "gnss_samples": len(gnss_t),
        "wheel_speed_samples": len(wheel_t),
    }
    if link is not None:
        summary["bus"] = link.summary()
        summary["tval_policy"] = (
            link.ecu_config.step.policy.value if link.options.ecu == "internal" else None
        )
        summary["tval"] = learning_figures(ts, vehicle)
    return RunResult(ts, summary)
