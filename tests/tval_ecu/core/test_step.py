import copy
import dataclasses
import itertools

import numpy as np
import pytest

from tests.helpers import DB, RANGES, wheel_omega
from tval_ecu.can import frames
from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.controller.tval import TvalState
from tval_ecu.core.estimator.filter import Estimate, ParticleFilter
from tval_ecu.core.messages import (
    DriverDemand,
    EcuInputs,
    GnssSpeed,
    McuStatus,
    Mode,
    RainLight,
    Received,
    RuntimeHealth,
    RxStatus,
    TvalBounds,
    TvalDiagBelief,
    TvalEstimate,
    TvalSafety,
    WheelSpeeds,
)
from tval_ecu.core.plausibility import FROZEN_REPEATS
from tval_ecu.core.step import (
    EVENT_FLAG_NS,
    STOP_MIN_FRICTION,
    EcuParams,
    EcuState,
    applied_torques,
    ecu_step,
    mcu_fallback,
)
from tval_ecu.core.vehicle import GRAVITY_M_S2
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
PARAMS = EcuParams(
    vehicle=VEHICLE, fallback_hold_ns=50_000_000, fallback_ramp_nm_s=2000.0, ranges=RANGES
)
P = PARAMS.period_ns
RAMP = 20.0  # N m per 10 ms step at 2000 N m/s
RATE = VEHICLE.max_torque_rate_nm_s * P / 1e9  # the motor: 200 N m per 10 ms step
OK = RxStatus.OK


def inputs(
    k, accel=1.0, wheels=OK, gnss=OK, driver=OK, accel_valid=True, speed_valid=True, fresh=False
):
    omega = wheel_omega(k)
    return EcuInputs(
        t_ns=k * P,
        wheel_speeds=Received(WheelSpeeds((omega, omega, omega, omega)), wheels, fresh),
        gnss=Received(GnssSpeed(6.6, speed_valid), gnss, fresh),
        driver=Received(DriverDemand(accel, accel_valid, accel < 0, accel > 0, 10.0), driver),
        rain_light=Received(RainLight("dry", 0.0), OK),
        health=RuntimeHealth(0, 0, False, 0),
    )


def run(seq, state=None):
    state = state or EcuState.without_estimator()
    outs = []
    for inp in seq:
        out, state = ecu_step(inp, state, PARAMS)
        outs.append(out)
    return outs, state


def drv(a):
    return tuple(float(x) for x in driver_wheel_torques(a, VEHICLE))


def synced_state(accel=1.0):
    _, state = run([inputs(k, accel) for k in range(100)])
    assert state.mode is Mode.DRIVER_ONLY
    return state


def test_start_up_ramps_to_the_driver_then_passes_it_through():
    outs, state = run([inputs(k, 1.0) for k in range(100)])
    target = drv(1.0)
    assert outs[0].status.mode is Mode.INIT
    assert outs[0].torque_cmd.torque_nm[0] == pytest.approx(RAMP)
    steps = int(np.ceil(target[0] / RAMP))
    assert outs[steps - 1].torque_cmd.torque_nm == target
    assert outs[steps - 1].status.mode is Mode.DRIVER_ONLY
    # Driver-only: a pass-through, as fast as the motor's torque rate allows.
    k = 100
    for a in (-3.0, 0.2, 2.5):
        prev = state.torque_nm
        for _ in range(20):
            out, state = ecu_step(inputs(k, a), state, PARAMS)
            k += 1
            step = max(abs(x - y) for x, y in zip(out.torque_cmd.torque_nm, prev, strict=True))
            assert step <= RATE + 1e-9
            assert out.status.mode is Mode.DRIVER_ONLY
            prev = out.torque_cmd.torque_nm
            if prev == drv(a):
                break
        assert out.torque_cmd.torque_nm == drv(a)


def test_sensor_fault_holds_then_ramps_to_the_driver_exactly_in_time():
    state = synced_state(1.0)
    held = state.torque_nm
    seq = [inputs(100 + i, 0.0, wheels=RxStatus.TIMEOUT) for i in range(30)]
    outs, state = run(seq, state)
    hold_steps = PARAMS.fallback_hold_ns // P
    for i in range(hold_steps):
        assert outs[i].torque_cmd.torque_nm == held, i
        assert outs[i].status.mode is Mode.FALLBACK_HOLD
        assert outs[i].status.fault_wheel_speeds and not outs[i].status.fault_gnss
    first_ramp = outs[hold_steps].torque_cmd.torque_nm
    assert first_ramp[0] == pytest.approx(held[0] - RAMP)
    assert outs[hold_steps].status.mode is Mode.FALLBACK_RAMP
    n_ramp = int(np.ceil(held[0] / RAMP))
    done = outs[hold_steps + n_ramp - 1]
    assert done.torque_cmd.torque_nm == drv(0.0)
    assert done.status.mode is Mode.DRIVER_ONLY and done.status.fault_wheel_speeds
    # Still degraded afterwards, but following the driver.
    assert outs[-1].torque_cmd.torque_nm == drv(0.0)


def test_hand_back_ends_in_time_while_the_driver_moves_faster_than_the_ramp():
    # The driver's request sweeps up and down at 5,800 N m/s per front wheel during the
    # hand-back, nearly three times the fallback ramp: the output follows it, and its
    # difference from it decays at the ramp's rate, so the hand-back ends after the
    # hold plus |difference| / ramp (a pursuit of the request would never meet it).
    state = synced_state(1.0)
    assert state.torque_nm == drv(1.0)
    hold_steps = PARAMS.fallback_hold_ns // P
    sweep = [1.0 + 0.2 * min(i % 20, 20 - i % 20) for i in range(60)]
    accels = [1.0] * hold_steps + sweep
    seq = [inputs(100 + i, a, wheels=RxStatus.TIMEOUT) for i, a in enumerate(accels)]
    # A TVAL-like action when the fault comes: the output differs from the driver's by
    # 300 N m per wheel, braking at the front and driving at the rear.
    held = state.torque_nm
    held = (held[0] - 300.0, held[1] - 300.0, held[2] + 300.0, held[3] + 300.0)
    state = dataclasses.replace(state, torque_nm=held)
    outs, _ = run(seq, state)
    n_ramp = int(np.ceil(300.0 / RAMP))
    for i in range(hold_steps):
        assert outs[i].torque_cmd.torque_nm == held
    prev = held
    for i in range(hold_steps, len(seq)):
        target = drv(accels[i])
        out = outs[i].torque_cmd.torque_nm
        left = max(0.0, 300.0 - RAMP * (i - hold_steps + 1))
        expected = (target[0] - left, target[1] - left, target[2] + left, target[3] + left)
        assert out == pytest.approx(expected, abs=1e-9), i
        step = max(abs(x - y) for x, y in zip(out, prev, strict=True))
        assert step <= RATE + 1e-9
        prev = out
        if i - hold_steps + 1 < n_ramp:
            assert outs[i].status.mode is Mode.FALLBACK_RAMP, i
        else:
            assert outs[i].status.mode is Mode.DRIVER_ONLY, i
            assert out == target


def test_gnss_validity_bit_counts_as_a_gnss_fault():
    state = synced_state()
    out, _ = ecu_step(inputs(100, speed_valid=False), state, PARAMS)
    assert out.status.fault_gnss and out.status.mode is Mode.FALLBACK_HOLD


@pytest.mark.parametrize("how", ["timeout", "validity_bit"])
def test_invalid_driver_request_cuts_drive_as_fast_as_the_motor_allows(how):
    state = synced_state(1.0)
    drive = state.torque_nm[0]
    assert drive > RATE  # one cycle cannot cut it: two do
    for k, expected in ((100, drive - RATE), (101, 0.0)):
        bad = (
            inputs(k, driver=RxStatus.TIMEOUT) if how == "timeout" else inputs(k, accel_valid=False)
        )
        out, state = ecu_step(bad, state, PARAMS)
        assert out.torque_cmd.torque_nm == pytest.approx((expected, expected, 0.0, 0.0))
        assert out.status.mode is Mode.NO_DRIVER_DEMAND and out.status.fault_driver_demand


def test_invalid_driver_request_while_braking_holds_then_releases_the_brake():
    state = synced_state(-4.0)
    braking = state.torque_nm
    assert all(t < 0 for t in braking)
    outs, state = run([inputs(100 + i, driver=RxStatus.FRAME_ERRORS) for i in range(200)], state)
    for i in range(5):
        assert outs[i].torque_cmd.torque_nm == braking
    assert outs[5].torque_cmd.torque_nm[0] == pytest.approx(braking[0] + RAMP)
    assert outs[-1].torque_cmd.torque_nm == (0.0, 0.0, 0.0, 0.0)
    # The driver comes back: the torque rejoins on the ramp, never with a step.
    outs, state = run([inputs(300 + i, 1.0) for i in range(40)], state)
    assert outs[0].torque_cmd.torque_nm[0] == pytest.approx(RAMP)
    assert outs[0].status.mode is Mode.FALLBACK_RAMP
    assert outs[-1].torque_cmd.torque_nm == drv(1.0)
    assert outs[-1].status.mode is Mode.DRIVER_ONLY


def test_outputs_stay_inside_the_vehicle_limits_and_estimates_are_not_invented():
    _, state = run([inputs(k, 4.0) for k in range(300)])
    out, _ = ecu_step(inputs(300, 4.0), state, PARAMS)
    assert max(out.torque_cmd.torque_nm) <= VEHICLE.max_drive_torque_nm
    out, _ = ecu_step(inputs(301, -12.0), state, PARAMS)
    assert min(out.torque_cmd.torque_nm) >= -VEHICLE.max_brake_torque_nm
    assert out.estimate == TvalEstimate.not_available()
    assert out.safety == TvalSafety.not_available()
    assert out.status.fault_estimator and not out.status.req_active
    assert out.status.blend_weight == 0.0 and out.diag.ess is None


def test_the_arbiter_alone_is_pure_same_inputs_same_outputs():
    seq = [
        inputs(k, 0.5 * np.sin(k / 7), wheels=OK if k % 50 < 40 else RxStatus.TIMEOUT)
        for k in range(300)
    ]
    a, sa = run(seq)
    b, sb = run(seq)
    assert a == b and sa == sb


def same(a, b):
    """Whether two values are equal: arrays by dtype, shape and bytes, NaN equal to NaN."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and (a.dtype, a.shape) == (b.dtype, b.shape)
            and a.tobytes() == b.tobytes()
        )
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, tuple | list):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return type(a) is type(b) and a == b


def test_the_step_with_the_estimator_is_pure():
    """The full step (filter, controller, arbiter): from one state and the same inputs,
    two calls give the same outputs and the same next state to the byte, share no array
    with each other, and leave the state they started from as it was; across cycles that
    resample, run a deferred move, gate a measurement and reset on a rain change."""
    params = dataclasses.replace(
        PARAMS, estimator=dataclasses.replace(PARAMS.estimator, n_particles=300)
    )
    state = EcuState.initial(params)
    for k in range(40):
        _, state = ecu_step(inputs(k, 0.5, fresh=True), state, params)
    seen = {"resampled": 0, "moved": 0, "gated": 0, "retro": 0}
    for k in range(40, 160):
        x = inputs(k, 0.5 + 0.5 * np.sin(k / 9), fresh=True)
        if k == 100:  # a wheel speed far from the cloud: gated out
            x = dataclasses.replace(
                x,
                wheel_speeds=Received(
                    WheelSpeeds((wheel_omega(k) - 15.0,) + (20.0,) * 3), OK, True
                ),
            )
        if k >= 130:
            x = dataclasses.replace(x, rain_light=Received(RainLight("wet", 0.0), OK))
        assert state.estimator is not None
        before = copy.deepcopy(state)
        out_a, a = ecu_step(x, state, params)
        out_b, b = ecu_step(x, state, params)
        assert same(out_a, out_b) and same(a, b)
        assert same(state, before)  # the input state is unchanged
        assert a.estimator is not None and b.estimator is not None
        assert not np.shares_memory(a.estimator.particles, b.estimator.particles)
        assert not np.shares_memory(a.estimator.particles, state.estimator.particles)
        assert not np.shares_memory(a.estimator.weights, state.estimator.weights)
        seen["resampled"] += a.estimator.pending is not None
        seen["moved"] += state.estimator.pending is not None
        seen["gated"] += out_a.status.est_meas_rejected and k == 100
        seen["retro"] += out_a.status.est_retro_reset and k == 130
        state = a
    assert all(seen.values()), seen


def test_the_step_refuses_to_run_without_the_dbcs_ranges():
    with pytest.raises(ValueError, match="published_ranges"):
        ecu_step(inputs(0), EcuState.without_estimator(), dataclasses.replace(PARAMS, ranges=None))


def test_a_state_without_an_estimator_is_built_only_on_purpose():
    with pytest.raises(TypeError):
        EcuState()  # type: ignore[call-arg]
    out, state = ecu_step(inputs(0), EcuState.without_estimator(), PARAMS)
    assert state.estimator is None and not out.estimate.valid
    assert EcuState.initial(PARAMS).estimator is not None


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="fallback_ramp_nm_s"):
        dataclasses.replace(PARAMS, fallback_ramp_nm_s=0.0)
    with pytest.raises(ValueError, match="period_ns"):
        dataclasses.replace(PARAMS, period_ns=0)


def test_applied_torques_follow_the_mcus_own_fallback_at_the_motor_rate():
    """While MCU_STATUS reports the motor controller's driver fallback, the torques the
    estimator is given are the driver's, reached from what was applied at the motor's
    rate, not the ECU's commands; a silent, invalid or normal MCU_STATUS leaves them the
    commands."""
    commanded = (-500.0, -500.0, 900.0, 900.0)
    state = dataclasses.replace(
        EcuState.without_estimator(), torque_nm=commanded, applied_nm=commanded
    )
    target = drv(0.5)

    def with_mcu(mcu):
        return dataclasses.replace(inputs(0, 0.5), mcu=mcu)

    for mcu in (
        None,
        Received(McuStatus(False, False, 0), OK),
        Received(McuStatus(True, True, 0), RxStatus.TIMEOUT),
    ):
        assert not mcu_fallback(with_mcu(mcu))
        assert applied_torques(False, target, state, PARAMS) == commanded
    fallback = with_mcu(Received(McuStatus(True, True, 0), OK))
    assert mcu_fallback(fallback)
    applied = applied_torques(True, target, state, PARAMS)
    for a, c, t in zip(applied, commanded, target, strict=True):
        assert a == pytest.approx(c + max(-RATE, min(RATE, t - c)))
    # Without a valid driver request the MCU applies no torque.
    assert applied_torques(True, None, state, PARAMS) == (-300.0, -300.0, 700.0, 700.0)


def test_an_mcu_fallback_hands_tval_back_and_shows_on_tval_status():
    """TVAL at full weight on a running estimator: a cycle in which MCU_STATUS reports the
    MCU's fallback clears the request (w1 = 0, FAULT_MCU set); the same cycle without it
    keeps TVAL acting."""
    params = dataclasses.replace(
        PARAMS, estimator=dataclasses.replace(PARAMS.estimator, n_particles=200)
    )
    state = EcuState.initial(params)
    for k in range(60):
        _, state = ecu_step(inputs(k, 0.5, fresh=True), state, params)
    assert state.estimator is not None and state.estimator.initialised
    active = dataclasses.replace(state, tval=TvalState(count=100, energy_on=True))
    normal = dataclasses.replace(
        inputs(60, 0.5, fresh=True), mcu=Received(McuStatus(False, False, 0), OK)
    )
    fallback = dataclasses.replace(normal, mcu=Received(McuStatus(True, True, 0), OK))
    out, _ = ecu_step(normal, active, params)
    assert out.status.blend_weight > 0.9 and not out.status.fault_mcu
    out, new = ecu_step(fallback, active, params)
    assert out.status.blend_weight == 0.0 and out.status.fault_mcu
    assert not out.status.req_active and new.tval.count == 0


def test_frozen_wheel_speeds_hand_tval_back_and_show_as_a_wheel_speed_fault():
    """In the step, frozen wheel speeds count as invalid: FAULT_WHEEL_SPEEDS, TVAL's
    request cleared, and the arbiter's hold and ramp to the driver's torques."""
    params = dataclasses.replace(
        PARAMS, estimator=dataclasses.replace(PARAMS.estimator, n_particles=200)
    )
    state = EcuState.initial(params)
    for k in range(60):
        _, state = ecu_step(inputs(k, 0.5, fresh=True), state, params)
    state = dataclasses.replace(state, tval=TvalState(count=100, energy_on=True))
    stuck = inputs(59, 0.5, fresh=True).wheel_speeds
    out = None
    for k in range(60, 60 + FROZEN_REPEATS):
        out, state = ecu_step(
            dataclasses.replace(inputs(k, 0.5, fresh=True), wheel_speeds=stuck), state, params
        )
    assert out is not None
    assert out.status.fault_wheel_speeds and out.status.blend_weight == 0.0
    assert out.status.mode is Mode.FALLBACK_HOLD and state.tval.count == 0


def _learning_state(params):
    """A state after 60 cycles with the estimator running and TVAL at full weight."""
    state = EcuState.initial(params)
    for k in range(60):
        _, state = ecu_step(inputs(k, 0.5, fresh=True), state, params)
    return dataclasses.replace(state, tval=TvalState(count=100, energy_on=True))


SMALL = dataclasses.replace(
    PARAMS, estimator=dataclasses.replace(PARAMS.estimator, n_particles=200)
)


def with_driver(inp, accel, brake):
    demand = DriverDemand(accel, True, brake, accel > 0 and not brake, 10.0)
    return dataclasses.replace(inp, driver=Received(demand, OK, True))


def test_a_pressed_brake_hands_tval_back_at_once_and_requests_no_drive_torque():
    """Brake pressed with a +6 m/s^2 request: BRAKE_OVERRIDE, w1 = 0 and the request off
    in the same cycle, and the drive torque cut at the motor's rate to zero, never
    raised; without the brake the same request drives."""
    state = _learning_state(SMALL)
    prev = state.torque_nm
    braked, free = state, state
    for k in range(60, 80):
        out, braked = ecu_step(with_driver(inputs(k, fresh=True), 6.0, True), braked, SMALL)
        assert out.status.brake_override and out.status.blend_weight == 0.0
        assert not out.status.req_active and braked.tval.count == 0
        torque = out.torque_cmd.torque_nm
        for now, before in zip(torque, prev, strict=True):
            assert now <= max(before, 0.0) + 1e-9  # no wheel is driven harder
            assert abs(now - before) <= RATE + 1e-9
        prev = torque
        out_free, free = ecu_step(with_driver(inputs(k, fresh=True), 6.0, False), free, SMALL)
        assert not out_free.status.brake_override
    assert braked.torque_nm == (0.0, 0.0, 0.0, 0.0)
    assert min(free.torque_nm) > 0.0
    # Braking with the pedal still brakes: the driver's negative torques pass.
    for k in range(80, 100):
        out, braked = ecu_step(with_driver(inputs(k, fresh=True), -3.0, True), braked, SMALL)
    assert braked.torque_nm == pytest.approx(drv(-3.0))


def test_one_implausible_wheel_never_turns_the_drivers_demand_into_the_opposite_torque():
    """A single wheel at 190 rad/s in valid frames for 0.8 s: FAULT_WHEEL_SPEEDS on every
    cycle, TVAL handed back, and no torque below what the driver asks (all positive)."""
    state = _learning_state(SMALL)
    driver = drv(0.5)
    for k in range(60, 140):
        inp = inputs(k, 0.5, fresh=True)
        w = inp.wheel_speeds.message.omega_rad_s
        bad = Received(WheelSpeeds((w[0], w[1], 190.0, w[3])), OK, True)
        out, state = ecu_step(dataclasses.replace(inp, wheel_speeds=bad), state, SMALL)
        assert out.status.fault_wheel_speeds and out.status.blend_weight == 0.0
        assert out.status.mode in (Mode.FALLBACK_HOLD, Mode.FALLBACK_RAMP, Mode.DRIVER_ONLY)
        assert sum(out.torque_cmd.torque_nm) >= 0.0
    assert state.torque_nm == pytest.approx(driver)
    # The wheel agrees with the others again: valid after three frames (the first back
    # is a jump itself).
    statuses = []
    for k in range(140, 145):
        out, state = ecu_step(inputs(k, 0.5, fresh=True), state, SMALL)
        statuses.append(out.status.fault_wheel_speeds)
    assert statuses == [True, True, True, False, False]


def test_rain_light_at_sna_is_a_rain_light_fault():
    sna = dataclasses.replace(inputs(0), rain_light=Received(RainLight(None, 0.0), OK, True))
    out, _ = ecu_step(sna, EcuState.without_estimator(), PARAMS)
    assert out.status.fault_rain_light
    out, _ = ecu_step(inputs(0), EcuState.without_estimator(), PARAMS)
    assert not out.status.fault_rain_light


def test_a_withheld_frame_shows_fault_tx_for_a_second_and_hands_tval_back():
    """One encode failure: FAULT_TX and TVAL's request off for EVENT_FLAG_NS (1 s), so w1
    ramps down even if the frames fail only every other cycle."""
    state = _learning_state(SMALL)
    weights, flags = [], []
    for k in range(60, 200):
        health = RuntimeHealth(0, 0, False, 0, k % 2 == 0 and k < 100)
        inp = dataclasses.replace(inputs(k, 0.5, fresh=True), health=health)
        out, state = ecu_step(inp, state, SMALL)
        weights.append(out.status.blend_weight)
        flags.append(out.status.fault_tx)
        assert not out.status.req_active or not out.status.fault_tx
    last_failure = 98 - 60  # index of the last failing cycle (k = 98)
    assert all(flags[: last_failure + 100]) and not any(flags[last_failure + 100 :])
    assert all(b <= a for a, b in itertools.pairwise(weights[: last_failure + 100]))


def test_the_brake_forbids_drive_torque_in_the_fallback_modes_too():
    """A sensor fault holds the last (driving) torques; the brake pedal pressed meanwhile
    brings every wheel down to zero drive at the motor's rate, held or ramped."""
    state = synced_state(accel=1.0)
    prev = state.torque_nm
    assert max(prev) > RATE  # driving
    modes = set()
    for k in range(100, 130):
        inp = with_driver(inputs(k, wheels=RxStatus.TIMEOUT), 1.0, True)
        out, state = ecu_step(inp, state, PARAMS)
        modes.add(out.status.mode)
        for now, before in zip(out.torque_cmd.torque_nm, prev, strict=True):
            assert now <= max(before, 0.0) and (before - now) <= RATE + 1e-9
        prev = out.torque_cmd.torque_nm
    assert Mode.FALLBACK_HOLD in modes and max(prev) <= 0.0


#: A speed (m/s) at which braking at STOP_MIN_FRICTION takes 1,270 m.
FAST_M_S = 35.3


def fast_inputs(k, wheels=OK):
    """Fresh inputs of cycle ``k`` at :data:`FAST_M_S`, a light drive request."""
    omega = FAST_M_S / VEHICLE.radius_m + 0.05 * ((7 * k) % 5 - 2)
    return EcuInputs(
        t_ns=k * P,
        wheel_speeds=Received(WheelSpeeds((omega,) * 4), wheels, True),
        gnss=Received(GnssSpeed(FAST_M_S, True), OK, True),
        driver=Received(DriverDemand(0.3, True, False, True, 10.0), OK, True),
        rain_light=Received(RainLight("dry", 0.0), OK),
        health=RuntimeHealth(0, 0, False, 0),
    )


def patch_estimates(monkeypatch, fields_of):
    """Make the filter's i-th estimate from now on carry ``fields_of(i)`` (its key
    ``counters``: the filter's counters to set); returns the estimates the step sees."""
    real = ParticleFilter.step
    seen: list[Estimate] = []

    def step(self, *args, **kwargs):
        est, state = real(self, *args, **kwargs)
        values = dict(fields_of(len(seen)))
        counters = values.pop("counters", None)
        if counters is not None:
            state = dataclasses.replace(
                state, counters=dataclasses.replace(state.counters, **counters)
            )
        est = dataclasses.replace(est, **values)
        seen.append(est)
        return est, state

    monkeypatch.setattr(ParticleFilter, "step", step)
    return seen


def _started(params):
    state = EcuState.initial(params)
    _, state = ecu_step(fast_inputs(0), state, params)  # draws the cloud
    assert state.estimator is not None and state.estimator.initialised
    return state


def test_d_bounds_round_outwards_and_the_stop_distance_brakes_at_the_published_p05(monkeypatch):
    """PEAK_MU_P05 rounded down, PEAK_MU_P95 up to the 0.001 step (a value on the step
    stays); STOP_DIST_MIN from the published p05, rounded up to 0.05 m, and no longer
    clipped at 800 m; the frames carry exactly those values."""
    state = _started(SMALL)
    step_m = RANGES.resolution["stop_dist_min_m"]
    cases = (
        # (p05, p95) from the filter -> (p05, p95) published
        ((0.1234, 0.5671), (0.123, 0.568)),
        ((0.123, 0.568), (0.123, 0.568)),
        ((0.02, 2.3), (0.02, 2.0)),  # p95 clipped to the signal's range
        ((-0.01, 0.0001), (0.0, 0.001)),
    )
    seen = patch_estimates(
        monkeypatch, lambda i: {"peak_mu_p05": cases[i][0][0], "peak_mu_p95": cases[i][0][1]}
    )
    for k, ((p05, p95), (want05, want95)) in enumerate(cases, start=1):
        out, _ = ecu_step(fast_inputs(k), state, SMALL)  # one filter step from one state
        b = out.bounds
        assert b.valid and out.estimate.valid
        low, high = b.peak_mu_p05, b.peak_mu_p95
        assert low is not None and high is not None
        assert low == pytest.approx(want05, abs=1e-12)
        assert high == pytest.approx(want95, abs=1e-12)
        assert low <= max(p05, 0.0) and high >= min(p95, 2.0)
        speed = seen[k - 1].belief.speed_m_s
        stop = speed**2 / (2 * GRAVITY_M_S2 * max(low, STOP_MIN_FRICTION))
        published = out.safety.stop_dist_min_m
        assert published is not None and stop <= published < stop + step_m
        assert published / step_m == pytest.approx(round(published / step_m), abs=1e-9)
        # What goes on the bus is the same, raw value for raw value.
        bnd, saf = DB["TVAL_BOUNDS"], DB["TVAL_SAFETY"]
        raw = int.from_bytes(bnd.encode(frames.bounds_signals(b)), "little")
        assert (raw >> 13) & 0x7FF == round(want05 * 1000)
        assert (raw >> 24) & 0x7FF == round(want95 * 1000)
        sent = frames.safety_from(saf.decode(saf.encode(frames.safety_signals(out.safety)))[0])
        assert sent.stop_dist_min_m is not None and sent.stop_dist_min_m >= stop
    # At D's floor (0.05) from 35.3 m/s: about 1,270 m, published whole.
    assert published is not None and 1_260.0 < published < 1_280.0


def test_d_bounds_are_invalid_exactly_while_the_estimate_is():
    out, _ = ecu_step(inputs(0), EcuState.without_estimator(), PARAMS)
    assert out.bounds == TvalBounds.not_available() and not out.estimate.valid
    assert out.diag_belief == TvalDiagBelief(0, 0, None)
    state = EcuState.initial(SMALL)
    out, state = ecu_step(fast_inputs(0), state, SMALL)  # draws the cloud: no estimate yet
    assert out.bounds == TvalBounds.not_available() and out.diag_belief.change_statistic is None
    out, state = ecu_step(fast_inputs(1), state, SMALL)
    assert out.estimate.valid and out.bounds.valid
    out, _ = ecu_step(fast_inputs(2, wheels=RxStatus.TIMEOUT), state, SMALL)
    assert not out.estimate.valid and out.bounds == TvalBounds.not_available()


def test_prior_edge_shows_live_and_a_detected_change_for_a_second(monkeypatch):
    """EST_PRIOR_EDGE only in the cycles the belief is at the prior's edge;
    EST_CHANGE_DETECTED for EVENT_FLAG_NS after the cycle of a detection; TVAL_DIAG_BELIEF
    carries the filter's counts and the CUSUM statistic clipped to its range."""
    state = _started(SMALL)

    def fields_of(i):
        return {
            "prior_edge": i in (3, 4),
            "change_detected": i == 5,
            "change_statistic": 1000.0 if i == 5 else 0.25 * i,
            "counters": {"prior_edge_events": 1 if i >= 3 else 0, "change_detections": i // 5},
        }

    patch_estimates(monkeypatch, fields_of)
    edge, change, belief = [], [], []
    for k in range(1, 120):
        out, state = ecu_step(fast_inputs(k), state, SMALL)
        edge.append(out.status.est_prior_edge)
        change.append(out.status.est_change_detected)
        belief.append(out.diag_belief)
    assert [i for i, e in enumerate(edge) if e] == [3, 4]
    cycles = EVENT_FLAG_NS // P
    assert [i for i, c in enumerate(change) if c] == list(range(5, 5 + cycles))
    assert belief[2] == TvalDiagBelief(0, 0, 0.5)
    assert belief[5] == TvalDiagBelief(1, 1, RANGES.diag_belief["change_statistic"][1])
    assert belief[-1].prior_edge_count == 1 and belief[-1].change_detect_count == 118 // 5
