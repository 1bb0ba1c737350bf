"""The TVAL controller: DCEE action, regulation checks, input management, tuning file."""

import dataclasses
import math

import numpy as np
import pytest

from tval_ecu.core.allocation import driver_wheel_torques
from tval_ecu.core.controller.dcee import DceeInput, dcee_action, subsample
from tval_ecu.core.controller.regulation import (
    availability_ok,
    blend,
    cornering_stiffness_n_rad,
    critical_speed_m_s,
    energy_switch,
    reduced_cornering_stiffness_n_rad,
    request_counter,
    stability_ok,
    understeer_gradient,
)
from tval_ecu.core.controller.tuning import TuningError, TvalTuning
from tval_ecu.core.controller.tval import (
    Demand,
    RearFeedback,
    TvalInput,
    TvalPolicy,
    TvalSetup,
    TvalState,
    delta_p_steps,
    reference,
    release_steps,
    settle_steps,
    settling,
    stability_figures,
    tval_step,
)
from tval_ecu.core.estimator.belief import Belief, Row
from tval_ecu.core.estimator.model import LongitudinalModel
from tval_ecu.core.prior import PRIOR_BOX
from tval_ecu.core.vehicle import GRAVITY_M_S2
from tval_ecu.tomlfile import read_toml
from tval_ecu.tuning_file import default_tuning_path, load_tuning, parse_tuning
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
MODEL = LongitudinalModel(VEHICLE)
TUNING = TvalTuning()
FZ_F, FZ_R = MODEL.wheel_loads_n(0.0)
DT = 0.01
LIMITS = (-VEHICLE.max_brake_torque_nm, VEHICLE.max_drive_torque_nm)
MAX_STEP = VEHICLE.max_torque_rate_nm_s * DT


def belief(d=0.5, n=400, speed=20.0, spread=0.0, seed=0):
    """Free-rolling car at ``speed``, one tyre (B 10, C 1.5, E 0), D around ``d``."""
    rng = np.random.default_rng(seed)
    x = np.empty((7, n))
    x[Row.SPEED] = speed
    x[Row.OMEGA_FRONT] = x[Row.OMEGA_REAR] = speed / VEHICLE.radius_m
    x[Row.B], x[Row.C], x[Row.E] = 10.0, 1.5, 0.0
    x[Row.D] = d + spread * rng.standard_normal(n)
    return x, np.full(n, 1.0 / n)


def settle(x, rear_nm, speed=20.0):
    """The belief's wheels after 0.5 s at ``rear_nm`` (body speed held)."""
    x = x.copy()
    for _ in range(200):
        MODEL.predict(x, 0.0, rear_nm, FZ_F, FZ_R, 0.0025)
        x[Row.SPEED] = speed
    return x


def cloud(x, w):
    """The typed belief of particles ``x`` and weights ``w`` (its mean: theirs)."""
    return Belief(x, w, x @ w)


def dcee_input(rear_prev, a_ref=0.0, horizon_s=0.066):
    return DceeInput(
        rear_prev_nm=rear_prev,
        body_accel_m_s2=a_ref,
        fz_rear_n=FZ_R,
        horizon_s=horizon_s,
        period_s=DT,
        torque_limits_nm=LIMITS,
        max_step_nm=MAX_STEP,
        wheel_variance_rad2_s2=0.5,
    )


def act(x, w, rear_prev, increments=TUNING.increments_nm, rollout_dtype=np.float32):
    tuning = dataclasses.replace(TUNING, increments_nm=increments, dcee_particles=1000)
    return dcee_action(cloud(x, w), dcee_input(rear_prev), tuning, MODEL, rollout_dtype)


def peak_torque(d):
    return d * FZ_R * VEHICLE.radius_m


def test_dcee_moves_the_rear_force_towards_the_peak_from_below_and_above():
    x, w = belief(d=0.5)
    up = act(x, w, rear_prev=0.0)
    assert up.increment_nm == 100.0  # far below the peak: the largest step up
    assert up.costs_n[list(TUNING.increments_nm).index(100.0)] == up.costs_n.min()
    assert np.all(np.diff(np.sort(up.costs_n)) >= 0)
    # With the wheel spinning past its peak under too much torque: back off.
    over = peak_torque(0.5) + 300.0
    down = act(settle(x, over), w, rear_prev=over)
    assert down.increment_nm == -100.0
    # Settled just below the peak: a small step, and the predicted force is within a
    # few per cent of D Fz_r.
    below = 0.97 * peak_torque(0.5)
    near = act(settle(x, below), w, rear_prev=below)
    assert 0.0 < near.increment_nm <= 100.0
    assert near.rear_force_n == pytest.approx(0.5 * FZ_R, rel=0.05)


def prior_belief(speed, n=2000, seed=3):
    """A diffuse belief: parameters from the prior box, wheels at 0..8 % slip."""
    rng = np.random.default_rng(seed)
    box = np.array(list(PRIOR_BOX.values()))
    x = box[:, :1] + (box[:, 1:] - box[:, :1]) * rng.random((7, n))
    x[Row.SPEED] = speed + 0.05 * rng.standard_normal(n)
    x[Row.OMEGA_FRONT] = x[Row.SPEED] / VEHICLE.radius_m
    x[Row.OMEGA_REAR] = x[Row.SPEED] * (1.0 + rng.uniform(0.0, 0.08, n)) / VEHICLE.radius_m
    return x, rng.dirichlet(np.ones(n))


@pytest.mark.parametrize("speed", [2.0, 12.0, 30.0])
@pytest.mark.parametrize("rear_prev", [0.0, 400.0, 900.0])
def test_float32_rollouts_choose_what_float64_rollouts_choose(speed, rear_prev):
    """The DCEE's rollouts run in float32 (dcee.py): same choice, same predictions."""
    x, w = prior_belief(speed)
    fast = act(x, w, rear_prev)
    exact = act(x, w, rear_prev, rollout_dtype=np.float64)
    assert fast.increment_nm == exact.increment_nm
    np.testing.assert_allclose(fast.costs_n, exact.costs_n, rtol=1e-4, atol=1e-3)
    assert fast.rear_force_n == pytest.approx(exact.rear_force_n, rel=1e-4, abs=1e-3)
    assert fast.speed_m_s == pytest.approx(exact.speed_m_s, abs=1e-5)
    assert fast.s2_pred_n2 == pytest.approx(exact.s2_pred_n2, rel=1e-3)
    assert fast.s2_now_n2 == exact.s2_now_n2


def test_dcee_rollouts_follow_the_requested_acceleration_and_a_bad_one_counts_as_zero():
    """The rollouts move the body at the driver's request (what the reactive front makes
    it do): the predicted speed is v + a_ref H; a request that is not finite is taken as
    0 rather than spoiling every rollout."""
    x, w = belief(d=0.5)
    horizon = 0.066

    def with_accel(a_ref):
        tuning = dataclasses.replace(TUNING, dcee_particles=1000)
        return dcee_action(cloud(x, w), dcee_input(200.0, a_ref, horizon), tuning, MODEL)

    speed = float(w @ x[Row.SPEED])
    assert with_accel(1.5).speed_m_s == pytest.approx(speed + 1.5 * horizon, abs=1e-4)
    assert with_accel(0.0).speed_m_s == pytest.approx(speed, abs=1e-4)
    bad, zero = with_accel(math.nan), with_accel(0.0)
    assert bad.increment_nm == zero.increment_nm
    np.testing.assert_array_equal(bad.costs_n, zero.costs_n)


def test_dcee_tie_keeps_the_torque_and_limits_hold():
    x, w = belief(d=0.5)
    # Every candidate the same after clipping at the drive limit: the first (0) wins.
    at_limit = act(x, w, rear_prev=VEHICLE.max_drive_torque_nm)
    assert at_limit.rear_torque_nm <= VEHICLE.max_drive_torque_nm
    assert at_limit.increment_nm <= 0.0
    # A grippy road (peak torque 1.9 kN m) asks for more than the motor has.
    xg, wg = belief(d=1.55)
    prev = VEHICLE.max_drive_torque_nm - 30.0
    big = act(settle(xg, prev), wg, rear_prev=prev, increments=(0.0, 100.0))
    assert big.rear_torque_nm == VEHICLE.max_drive_torque_nm  # clipped to the motor
    rate = act(x, w, rear_prev=0.0, increments=(0.0, 1000.0))
    assert rate.rear_torque_nm == MAX_STEP  # and to its rate


def test_predicted_variance_falls_only_where_the_action_separates_the_particles():
    x, w = belief(d=0.5, spread=0.05)
    linear = act(x, w, rear_prev=0.0)  # 100 N m: linear region for every particle
    assert linear.s2_pred_n2 == pytest.approx(linear.s2_now_n2, rel=0.02)
    at_peak = act(settle(x, peak_torque(0.5)), w, rear_prev=peak_torque(0.5))
    assert at_peak.s2_pred_n2 < 0.5 * at_peak.s2_now_n2
    assert at_peak.s2_now_n2 == pytest.approx(np.var(x[Row.D]) * FZ_R**2, rel=1e-9)


def test_subsample_takes_every_strided_particle_with_its_d_and_renormalised_weight():
    """The DCEE's subsample (dcee.py): every N // M-th column of the belief in the
    rollouts' type, its D row in float64 and its weights renormalised; uniform weights
    where they are all zero."""
    x, _ = prior_belief(12.0, n=1000)
    w = np.random.default_rng(1).dirichlet(np.ones(1000))
    sub, d, ws = subsample(cloud(x, w), 300, np.float32)
    assert sub.dtype == np.float32 and sub.flags.c_contiguous and sub.shape == (7, 334)
    np.testing.assert_array_equal(sub, x[:, ::3].astype(np.float32))
    np.testing.assert_array_equal(d, x[Row.D, ::3])
    np.testing.assert_allclose(ws, w[::3] / w[::3].sum(), rtol=1e-12)
    _, _, uniform = subsample(cloud(x, np.zeros(1000)), 300)
    np.testing.assert_array_equal(uniform, np.full(334, 1.0 / 334))


def test_energy_switch_exact_points():
    k1, k2 = 1.02, 1.5
    assert energy_switch(False, 1.5 + 1e-9, 1.0, k1, k2)
    assert not energy_switch(False, 1.5, 1.0, k1, k2)  # strictly above k_s2
    assert energy_switch(True, 1.02, 1.0, k1, k2)  # k_s1 itself keeps it on
    assert not energy_switch(True, 1.02 - 1e-9, 1.0, k1, k2)
    for on in (False, True):
        assert energy_switch(on, 1.2, 1.0, k1, k2) is on  # in between: hold
    assert energy_switch(False, 1.0, 0.0, k1, k2)  # the action would settle it
    assert not energy_switch(True, 0.0, 0.0, k1, k2)
    assert not energy_switch(True, math.nan, 1.0, k1, k2)


def test_request_counter_ramps_in_delta_p_and_clamps():
    n = delta_p_steps(TUNING, 10_000_000)
    assert n == 100  # 1 s at 100 Hz
    count, weights = 0, []
    for _ in range(n + 20):
        count = request_counter(count, True, n)
        weights.append(count / n)
    assert weights[n - 2] < 1.0 and weights[n - 1] == 1.0 and weights[-1] == 1.0
    for _ in range(n + 20):
        count = request_counter(count, False, n)
    assert count == 0
    # A request that chatters every cycle moves w1 by at most one step of 1/Delta_P.
    count, seen = 50, set()
    for k in range(1000):
        count = request_counter(count, k % 2 == 0, n)
        seen.add(count)
    assert seen <= {50, 51}


def test_cornering_stiffness_and_critical_speed_by_hand():
    c = cornering_stiffness_n_rad(16.0, 1.5, 4000.0, 4000.0)
    assert c == pytest.approx(16.0 * 1.5 * 4000.0 * math.sin(2.0 * math.atan(1.0 / 1.5)))
    assert reduced_cornering_stiffness_n_rad(c, 0.7, 4000.0, 0.0, 4.0) == pytest.approx(c)
    assert reduced_cornering_stiffness_n_rad(c, 0.7, 4000.0, 2800.0, 4.0) == 0.0
    half = reduced_cornering_stiffness_n_rad(c, 0.7, 4000.0, -1400.0, 2.0)
    phi = math.sqrt(1.0 - 0.25)
    assert half == pytest.approx(phi * (c - 1400.0) + 0.5 * (2800.0 - 1400.0))
    k_us = understeer_gradient(9000.0, 7500.0, 2 * 90_000.0, 2 * 60_000.0)
    assert k_us == pytest.approx(9000.0 / 180_000.0 - 7500.0 / 120_000.0)  # -0.0125
    v_crit = critical_speed_m_s(k_us, 2.835)
    assert v_crit == pytest.approx(math.sqrt(GRAVITY_M_S2 * 2.835 / 0.0125))  # 47.2 m/s
    assert stability_ok(v_crit - 0.01, k_us, v_crit)
    assert not stability_ok(v_crit, k_us, v_crit)
    assert critical_speed_m_s(0.01, 2.835) == math.inf and stability_ok(80.0, 0.01, math.inf)
    assert understeer_gradient(1.0, 1.0, 1.0, 0.0) == -math.inf


def test_availability_on_both_sides_of_its_edge():
    # Driver brakes with 1,000 N per side; the rear explores +3,000 N: the front must
    # brake 4,000 N.
    assert availability_ok(-1000.0, 3000.0, 4000.0)
    assert not availability_ok(-1000.0, 3000.0, 4000.0 - 1e-6)
    assert availability_ok(5000.0, 3000.0, 2000.0)
    assert not availability_ok(5000.0, 3000.0, 1999.0)


def test_blend():
    assert blend(0.0, 500.0, 100.0) == 100.0
    assert blend(1.0, 500.0, 100.0) == 500.0
    assert blend(0.25, 500.0, 100.0) == 200.0


def step(
    x,
    w,
    state,
    a_ref=0.0,
    allowed=True,
    policy=TvalPolicy.REGULATED,
    peak=0.5,
    present_n=math.nan,
    applied_nm=0.0,
    slip=math.nan,
    driver=None,
    tuning=TUNING,
):
    """One tval_step on a toy belief whose mean D (the estimated peak) is ``peak``;
    ``driver`` defaults to the driver's torques for ``a_ref``, ``present_n`` /
    ``applied_nm`` / ``slip`` to no feedback and no measured slip."""
    if driver is None:
        driver = driver_torques(a_ref)
    mean = x @ w
    mean[Row.D] = peak
    inputs = TvalInput(
        demand=Demand(a_ref, driver, FZ_F, FZ_R),
        rear=RearFeedback(force_n=present_n, applied_nm=applied_nm, slip=slip),
        allowed=allowed,
        degraded=False,
    )
    setup = TvalSetup(MODEL, tuning, policy, 10_000_000, 0.5)
    return tval_step(Belief(x, w, mean), inputs, state, setup)


def driver_torques(a_ref):
    fl, fr, rl, rr = (float(t) for t in driver_wheel_torques(a_ref, VEHICLE))
    return (fl, fr, rl, rr)


def test_tval_step_reactive_front_keeps_the_total_force_and_respects_limits():
    x, w = belief(d=0.9, spread=0.02)
    state = TvalState()
    for _ in range(30):
        decision, state = step(x, w, state, a_ref=0.3, peak=0.9)
    f_ref = 0.5 * VEHICLE.mass_kg * 0.3 - VEHICLE.rolling_resistance_coeff * (FZ_F + FZ_R)
    assert decision.force_ref_n == pytest.approx(f_ref)
    assert decision.force_front_n + decision.force_rear_n == pytest.approx(f_ref)
    assert decision.force_rear_n > 0.5 * 0.9 * FZ_R  # exploring towards the peak
    for torque in decision.torques_nm:
        assert LIMITS[0] <= torque <= LIMITS[1]


def test_tval_step_not_allowed_clears_the_counter_and_policies_force_the_request():
    x, w = belief(d=0.5, spread=0.1)
    state = TvalState(count=70, energy_on=True)
    decision, new = step(x, w, state, allowed=False)
    assert new.count == 0 and decision.blend_weight == 0.0 and not decision.req_active
    # At w1 = 0 the torques to apply are the driver's, exactly.
    fl, _, rl, _ = driver_torques(0.0)
    assert decision.vehicle_nm == (fl, fl, rl, rl)
    on, _ = step(x, w, TvalState(), policy=TvalPolicy.ALWAYS_ON)
    assert on.req_active and on.blend_weight == 0.01 and on.rising
    off, _ = step(x, w, TvalState(count=5), policy=TvalPolicy.PASSIVE)
    assert not off.req_active and off.blend_weight == 0.04 and not off.rising


def test_tuning_file_matches_the_defaults_and_bad_values_name_their_key(tmp_path):
    assert load_tuning() == TvalTuning()
    data = read_toml(default_tuning_path(), TuningError, "tuning")
    bad_cases = [
        (("energy", "k_s1"), 6.0, "k_s1"),
        (("stability", "n"), 9.0, "[stability].n"),
        (("blend", "delta_p_s"), 0.0, "[blend].delta_p_s"),
        (("dcee", "increments_nm"), [1.0, 10.0], "must contain 0"),
        (("dcee", "particles"), 1.5, "[dcee].particles"),
        (("limits", "max_force_error_n"), "x", "[limits].max_force_error_n"),
        (("limits", "min_speed_m_s"), -1.0, "[limits].min_speed_m_s"),
        (("limits", "front_anticipation"), 0.0, "[limits].front_anticipation"),
        (("limits", "front_anticipation"), 1.5, "[limits].front_anticipation"),
        (("energy", "settle_window_s"), 0.0, "[energy].settle_window_s"),
        (("energy", "settle_tol"), -0.1, "[energy].settle_tol"),
        (("energy", "max_dwell_s"), 61.0, "[energy].max_dwell_s"),
    ]
    for (table, key), value, message in bad_cases:
        broken = {t: dict(v) for t, v in data.items()}
        broken[table][key] = value
        with pytest.raises(TuningError, match=message.replace("[", r"\[").replace("]", r"\]")):
            parse_tuning(broken, "file.toml")
    missing = {t: dict(v) for t, v in data.items()}
    del missing["stability"]["c1"]
    with pytest.raises(TuningError, match=r"\[stability\].c1 is missing"):
        parse_tuning(missing)
    extra = {**data, "extra": {}}
    with pytest.raises(TuningError, match="unknown table 'extra'"):
        parse_tuning(extra)
    with pytest.raises(TuningError, match="not found"):
        load_tuning(tmp_path / "none.toml")
    assert dataclasses.replace(TUNING, k_s2=6.0).k_s2 == 6.0


def test_tval_is_unavailable_when_the_front_cannot_balance_the_rear_within_its_limits():
    # Dry road, the driver brakes hard: the front would have to brake the driver's
    # demand plus the rear's exploration force, beyond its peak and its motor: no TVAL.
    x, w = belief(d=1.1, spread=0.01)
    state = TvalState(rear_nm=peak_torque(1.1))
    decision, _ = step(x, w, state, a_ref=-4.0, peak=1.1)
    assert not decision.req_availability and not decision.req_active
    # Cruising, the same road: available.
    decision, _ = step(x, w, state, a_ref=0.0, peak=1.1)
    assert decision.req_availability


def test_minimum_speed_inhibits_tval_on_both_sides_of_its_edge():
    """TVAL may act only from ``min_speed_m_s`` (5 m/s) of estimated speed on; the
    always-on baseline ignores it, like the other checks."""
    edge = TUNING.min_speed_m_s
    for speed, fast in ((edge - 0.01, False), (edge + 0.01, True)):
        x, w = belief(d=0.5, spread=0.1, speed=speed)
        # Half-way up the ramp: the energy switch holds until release_s at w1 = 1.
        decision, new = step(x, w, TvalState(count=50, energy_on=True))
        assert decision.req_energy and decision.req_stability and decision.req_availability
        assert decision.req_speed is fast
        assert decision.req_active is fast and new.count == (51 if fast else 49)
        on, _ = step(x, w, TvalState(), policy=TvalPolicy.ALWAYS_ON)
        assert on.req_active and on.req_speed is fast


def test_spin_limit_cuts_to_the_drivers_torque_when_the_belief_overstates_the_grip():
    """A belief whose D is far too high (1.4) predicts that the spinning wheel still
    carries about 1.3 kN m, so the cut to its force would leave the torque where it is;
    the reflex also caps the DCEE torque at the driver's rear torque."""
    x, w = belief(d=1.4, spread=0.01, speed=20.0)
    a_ref = 0.3
    driver_rear_nm = float(driver_wheel_torques(a_ref, VEHICLE)[2])
    state = TvalState(rear_nm=1400.0, count=100, energy_on=True)

    def rear_after(slip):
        decision, new = step(
            x, w, state, a_ref=a_ref, peak=1.4, present_n=1.4 * FZ_R, applied_nm=1400.0,
            slip=slip,
        )  # fmt: skip
        assert decision.torques_nm[2] == new.rear_nm
        return new.rear_nm

    assert rear_after(0.1) > 1000.0  # no spin: the DCEE's own step
    assert rear_after(TUNING.max_rear_slip + 0.01) <= driver_rear_nm
    assert rear_after(0.8) <= driver_rear_nm


def test_reactive_front_keeps_braking_for_a_rear_wheel_past_its_peak(monkeypatch):
    """A rear wheel past its peak whose torque the DCEE cuts keeps giving at least its
    present force while it slows back to the peak (its inertia gives up speed into the
    road): the front, answering the torque balance alone, would relieve its braking and
    the car would gain acceleration; past the peak it answers at least the present rear
    force."""
    from tval_ecu.core.controller import tval as tval_module
    from tval_ecu.core.tyre import mu, peak

    x, w = belief(d=0.5, spread=0.005, speed=10.0)
    kappa_peak = float(peak(10.0, 1.5, 0.5, 0.0)[0])
    past = 2.0 * kappa_peak
    # Just above what the present (past-the-peak) force balances: the DCEE cuts by more.
    applied = VEHICLE.radius_m * float(mu(past, 10.0, 1.5, 0.5, 0.0)) * FZ_R + 30.0

    def front_nm(slip, tuning=TUNING):
        present = float(mu(slip, 10.0, 1.5, 0.5, 0.0)) * FZ_R
        x[Row.OMEGA_REAR] = 10.0 * (1.0 + slip) / VEHICLE.radius_m  # the belief's rear wheel
        state = TvalState(rear_nm=applied, count=100, energy_on=True)
        decision, _ = step(
            x, w, state, present_n=present, applied_nm=applied, slip=slip,
            driver=(0.0, 0.0, 0.0, 0.0), tuning=tuning,
        )  # fmt: skip
        assert decision.vehicle_nm[2] < applied  # the rear torque is cut
        f_rr = VEHICLE.rolling_resistance_coeff
        f_ref = -f_rr * (FZ_F + FZ_R)
        r = VEHICLE.radius_m
        return decision.vehicle_nm[0], r * (f_ref - present) + f_rr * r * FZ_F

    got, braking_for_present = front_nm(past)
    assert got <= braking_for_present + 1e-6
    monkeypatch.setattr(tval_module, "PAST_PEAK_MIN_SLIP", 10.0)  # without the rule
    # (the front answering all of the cut, as when the rule was measured; with the
    # default share it relieves half as much)
    assert front_nm(past, dataclasses.replace(TUNING, front_anticipation=1.0))[0] > (
        braking_for_present + 50.0
    )


def test_past_peak_judges_the_beliefs_mean_slope_not_its_mean_parameters_curve():
    """The reactive front's past-the-peak rule (above) asks whether the belief's mean
    curve falls at the measured slip. A belief spread over E: 30 % sharp curves (E = -8,
    past their peak at a slip of 0.14) and 70 % rising ones (E = 1). Their mean slope
    there is positive, while the curve of the mean parameters (E = -1.7, its peak at
    0.12) falls: on eudc-mixed (seed 4 at 30.77 s) that curve made the front brake for a
    rear force that was not there (0.80 m/s^2)."""
    from tval_ecu.core.controller.tval import past_peak
    from tval_ecu.core.tyre import mu_and_slope

    slip = 0.14
    x, w = belief(d=0.5, n=400, speed=10.0)
    for share_sharp, expected in ((0.3, False), (0.9, True), (0.0, False), (1.0, True)):
        x[Row.E] = np.where(np.arange(400) < round(400 * share_sharp), -8.0, 1.0)
        mean_slope = float(w @ mu_and_slope(slip, *cloud(x, w).magic_formula)[1])
        assert (mean_slope < 0.0) == expected
        assert past_peak(slip, cloud(x, w)) == expected
        assert past_peak(-slip, cloud(x, w)) == expected  # braking: the same curve, mirrored
    # The mean parameters' curve of the 30 % belief falls there.
    x[Row.E] = np.where(np.arange(400) < 120, -8.0, 1.0)
    e_mean = float(w @ x[Row.E])
    assert float(mu_and_slope(slip, 10.0, 1.5, 0.5, e_mean)[1]) < 0.0
    assert not past_peak(slip, cloud(x, w))


def test_reactive_front_answers_the_share_front_anticipation_of_a_rear_step():
    """Exploring, the rear wheel is at the peak being learnt, where a torque step may or
    may not move its force. The front answers the share ``front_anticipation`` of the
    rear force change the belief expects, not all of it (with the whole answer, on
    eudc-mixed, a +100 N m step at the true peak left 0.44 m/s^2 of error for the cycle
    before the estimator saw the force); here with shares 1 and 0.5."""
    x, w = belief(d=0.9, spread=0.01, speed=15.0)
    r, f_rr = VEHICLE.radius_m, VEHICLE.rolling_resistance_coeff
    applied = 300.0  # far below the peak: the belief expects the force to follow
    present = (applied - f_rr * r * FZ_R) / r  # the force that torque balances

    def decide(share):
        state = TvalState(rear_nm=applied, count=100, energy_on=True)
        tuning = dataclasses.replace(TUNING, front_anticipation=share)
        decision, _ = step(
            x, w, state, peak=0.9, present_n=present, applied_nm=applied,
            driver=(0.0, 0.0, 0.0, 0.0), tuning=tuning,
        )  # fmt: skip
        return decision

    whole, half = decide(1.0), decide(0.5)
    step_nm = half.vehicle_nm[2] - applied
    assert step_nm == 100.0 and whole.vehicle_nm[2] == half.vehicle_nm[2]
    # The whole answer brakes the front for all of the step's force (at a_ref = 0 its
    # torque then opposes the rear's), the share for half.
    assert whole.vehicle_nm[0] == pytest.approx(-(applied + step_nm))
    assert half.vehicle_nm[0] == pytest.approx(whole.vehicle_nm[0] + 0.5 * step_nm)


def test_settling_compares_whole_window_means_against_the_tolerance():
    """Window means of D over ``window`` cycles at w1 = 1, tested at each window's end:
    never settled before two whole windows, nor where a mean is not finite; settled on
    one side of the tolerance and not on the other; off full weight it starts over."""
    window, tol = 4, 0.01

    def run(values):
        state, verdicts = TvalState(), []
        for dwell, d in enumerate(values, start=1):
            d_sum, d_mean, settled = settling(state, d, dwell, window, tol)
            state = dataclasses.replace(
                state, d_window_sum=d_sum, d_window_mean=d_mean, d_settled=settled
            )
            verdicts.append(settled)
        return state, verdicts

    state, verdicts = run([0.5] * 8)
    assert verdicts == [False] * 7 + [True] and state.d_window_mean == 0.5
    # The second window's mean 0.9 % / 1.1 % above the first's: inside / outside.
    for rise, inside in ((0.009, True), (0.011, False)):
        _, verdicts = run([0.5] * 4 + [0.5 * (1.0 + rise)] * 4)
        assert verdicts[-1] is inside
    _, verdicts = run([0.5] * 4 + [math.nan] + [0.5] * 3 + [0.5] * 4)
    assert verdicts[7] is False and verdicts[11] is False
    d_sum, d_mean, settled = settling(state, 0.5, 0, window, tol)
    assert d_sum == 0.0 and math.isnan(d_mean) and not settled


def test_energy_switch_waits_for_d_to_settle_for_at_most_max_dwell():
    """After release_s at w1 = 1 the switch releases only once D has settled, or after
    max_dwell_s; with max_dwell_s = 0 (an ECU record from before the rule) at release_s.
    The free-rolling belief's variance ratio is 1.0006: alone, it would release at once."""
    x, w = belief(d=0.5, spread=0.01)
    n = delta_p_steps(TUNING, 10_000_000)
    release = release_steps(TUNING, 10_000_000)
    window, max_dwell = settle_steps(TUNING, 10_000_000)
    assert (release, window, max_dwell) == (50, 10, 200)
    at_full = TvalState(count=n, energy_on=True, dwell_count=release)
    held, state = step(x, w, at_full)
    assert held.req_energy and held.req_active and state.dwell_count == release + 1
    released, state = step(x, w, dataclasses.replace(at_full, d_settled=True))
    assert not released.req_energy and state.dwell_count == 0 and released.blend_weight == 0.99
    timed_out, _ = step(x, w, dataclasses.replace(at_full, dwell_count=max_dwell - 1))
    assert not timed_out.req_energy
    old, _ = step(x, w, at_full, tuning=dataclasses.replace(TUNING, max_dwell_s=0.0))
    assert not old.req_energy

    def release_dwell(peaks):
        # The cycle at w1 = 1 (counted from 1) in which the switch released; the DCEE
        # torque is put back at 0 each cycle, so that the rollouts stay free-rolling.
        state = TvalState(count=n, energy_on=True)
        for k, peak in enumerate(peaks, start=1):
            decision, state = step(x, w, state, peak=peak)
            state = dataclasses.replace(state, rear_nm=0.0)
            if not decision.req_energy:
                return k
        raise AssertionError("never released")

    # A steady D settles after two windows: released at release_s. One that rises by
    # 1 % per window (twice the tolerance) never settles: released at max_dwell_s.
    assert release_dwell([0.5] * 300) == release
    assert release_dwell([0.5 * 1.01 ** (k // window) for k in range(300)]) == max_dwell


def test_stability_figures_take_the_most_oversteering_side_of_the_belief():
    # A diffuse belief (after a reset) with its mean at 0.9: driving the rear hard, the
    # lower bound of D leaves the rear less lateral stiffness than the mean does, so
    # the critical speed is that of the low-grip side, below the mean's.
    x, w = belief(d=0.9)
    demand = Demand(1.0, driver_torques(1.0), FZ_F, FZ_R)
    ref = reference(Belief(x, w, x @ w), demand, VEHICLE)
    rear_n = 0.28 * FZ_R
    at = {}
    for name, bounds in (("mean", (0.9, 0.9)), ("diffuse", (0.3, 1.5))):
        at[name] = stability_figures(Belief(x, w, x @ w, bounds), ref, rear_n, TUNING)
    assert at["diffuse"][0] < at["mean"][0]
    assert at["diffuse"][1] < at["mean"][1]
    assert math.isfinite(at["diffuse"][1])
    # The figure is the smallest K_us over the bounds and the mean, whichever it is.
    for bounds in ((0.3, 1.5), (0.85, 0.95)):
        k_us, _ = stability_figures(Belief(x, w, x @ w, bounds), ref, rear_n, TUNING)
        each = [
            stability_figures(Belief(x, w, x @ w, (mu, mu)), ref, rear_n, TUNING)[0]
            for mu in (*bounds, 0.9)
        ]
        assert k_us == min(each)


def test_the_published_stability_figures_are_those_of_the_torques_applied():
    # Driver only (w1 = 0): K_us and v_crit are those of the driver's rear torque, not
    # of the TVAL action the controller would take.
    x, w = belief(d=0.5)
    decision, _ = step(x, w, TvalState(), a_ref=1.0, allowed=False)
    assert decision.blend_weight == 0.0
    b = Belief(x, w, x @ w)
    ref = reference(b, Demand(1.0, driver_torques(1.0), FZ_F, FZ_R), VEHICLE)
    mean = x @ w
    mean[Row.D] = 0.5
    b = Belief(x, w, mean)
    rear_n = (driver_torques(1.0)[2] - VEHICLE.rolling_resistance_coeff * VEHICLE.radius_m * FZ_R
              - ref.inertia_nm) / VEHICLE.radius_m  # fmt: skip
    k_us, v_crit = stability_figures(b, ref, min(rear_n, 0.5 * FZ_R), TUNING)
    assert decision.k_us == pytest.approx(k_us)
    assert decision.v_crit_m_s == pytest.approx(v_crit)
