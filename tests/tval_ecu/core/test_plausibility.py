"""Plausibility of intact wheel-speed frames (tval_ecu/core/plausibility.py)."""

import numpy as np

from tval_ecu.core.messages import Received, RxStatus, WheelSpeeds
from tval_ecu.core.plausibility import (
    FROZEN_RECOVER_FRAMES,
    FROZEN_REPEATS,
    NOISE_ALLOWANCE_RAD_S,
    FrozenCheck,
    WheelCheck,
    frozen_check,
    max_wheel_accel_rad_s2,
    wheel_check,
)
from tval_ecu.vehicle import load_vehicle

VEHICLE = load_vehicle()
OK = RxStatus.OK
P = 10_000_000


def feed_wheels(frames, gnss=None, check=None, start_k=0):
    """One fresh frame per 10 ms; the statuses after each, and the check."""
    check = check or WheelCheck()
    statuses = []
    for k, omega in enumerate(frames, start=start_k):
        ws = Received(WheelSpeeds(tuple(omega)), OK, True, 1)
        out, check = wheel_check(ws, gnss, k * P, check, VEHICLE, P)
        statuses.append(out.status)
    return statuses, check


def test_frozen_wheel_speeds_are_invalid_until_they_move_again():
    """A stuck sensor or gateway sends intact frames: the check marks WHEEL_SPEEDS frozen
    after FROZEN_REPEATS (2) exact repeats of all four values in fresh frames while the
    car moves, not at rest, not on a stale (not fresh) cycle, and clears it after
    FROZEN_RECOVER_FRAMES (3) changed frames in a row."""
    radius = VEHICLE.radius_m

    def feed(values, check=None, fresh=True):
        check = check or FrozenCheck()
        statuses = []
        for omega in values:
            ws = Received(WheelSpeeds((omega, omega, omega, omega)), OK, fresh)
            out, check = frozen_check(ws, check, radius)
            statuses.append(out.status)
        return statuses, check

    # The first frame, then FROZEN_REPEATS repeats: frozen at the last of them.
    statuses, check = feed([20.0] * (FROZEN_REPEATS + 1))
    assert statuses[:-1] == [OK] * FROZEN_REPEATS and statuses[-1] is RxStatus.FROZEN
    # Changing again: frozen until the FROZEN_RECOVER_FRAMES-th changed frame.
    moving = [20.0 + 0.025 * (i + 1) for i in range(FROZEN_RECOVER_FRAMES)]
    statuses, _ = feed(moving, check)
    assert statuses == [RxStatus.FROZEN] * (FROZEN_RECOVER_FRAMES - 1) + [OK]
    # A single changed frame among the repeats does not recover it.
    statuses, _ = feed([20.1, 20.1, 20.1], check)
    assert statuses == [RxStatus.FROZEN] * 3
    # At rest (wheel speeds x R below 1 m/s) repeats are normal; stale cycles do not count.
    assert feed([0.5] * 10)[0] == [OK] * 10
    assert feed([20.0] * 10, fresh=False)[0] == [OK] * 10


def test_the_rate_bound_is_physical_and_above_what_noise_and_driving_give():
    """omega_dot_max = (max torque + R mu_max k_z Fz) / I_w: about 5,000 rad/s^2 for the
    sedan (2,500 N m, R 0.33 m, mu 1.5, twice the heavier axle's static wheel load,
    I_w 1.4 kg m^2), 50 rad/s in one 10 ms frame."""
    a_max = max_wheel_accel_rad_s2(VEHICLE)
    fz = max(VEHICLE.static_axle_loads_n)  # two static wheel loads
    expected = (2500.0 + 0.33 * 1.5 * fz) / 1.4
    assert abs(a_max - expected) < 1e-9
    assert 4500.0 < a_max < 5500.0
    # Sensor noise of 5 rad/s (7 times the bench's), 2,000 frames: never implausible.
    rng = np.random.default_rng(3)
    base = 30.0 + 0.02 * np.arange(2000)[:, None]
    noisy = base + 5.0 * rng.standard_normal((2000, 4))
    statuses, _ = feed_wheels(noisy.tolist(), gnss=30.0 * VEHICLE.radius_m)
    assert set(statuses) == {OK}


def test_a_wheel_that_jumps_is_implausible_until_it_agrees_with_the_others_again():
    normal = [30.0, 30.0, 30.0, 30.0]
    jumped = [30.0, 30.0, 190.0, 30.0]
    statuses, check = feed_wheels([normal] * 5 + [jumped] * 20)
    assert statuses[:5] == [OK] * 5
    # Flagged at the jump, and held while the wheel stays there (the rate test alone
    # would pass a value that holds still).
    assert set(statuses[5:]) == {RxStatus.IMPLAUSIBLE}
    assert check.flagged == (False, False, True, False)
    # Back with the others: its return is a jump too, then three agreeing frames.
    statuses, check = feed_wheels([normal] * 5, check=check, start_k=25)
    assert statuses == [RxStatus.IMPLAUSIBLE] * 3 + [OK] * 2
    assert check.flagged == (False, False, False, False)


def test_a_jump_within_the_physical_bound_is_plausible_and_lost_frames_widen_it():
    step = max_wheel_accel_rad_s2(VEHICLE) * 0.01 + NOISE_ALLOWANCE_RAD_S
    below = [[90.0] * 4, [90.0, 90.0, 90.0 + 0.95 * step, 90.0]]
    above = [[90.0] * 4, [90.0, 90.0, 90.0 + 1.05 * step, 90.0]]
    assert feed_wheels(below)[0] == [OK, OK]
    assert feed_wheels(above)[0] == [OK, RxStatus.IMPLAUSIBLE]
    # The same change over 20 ms (a cycle without a frame) is plausible, and so it is
    # when the sender's counter says 2 periods passed between the frames (a frame lost,
    # or the previous one late) though the cycles are 10 ms apart.
    check = feed_wheels([[90.0] * 4])[1]
    jumped = WheelSpeeds((90.0, 90.0, 90.0 + 1.05 * step, 90.0))
    assert wheel_check(Received(jumped, OK, True, 1), None, 2 * P, check, VEHICLE, P)[0].valid
    assert wheel_check(Received(jumped, OK, True, 2), None, P, check, VEHICLE, P)[0].valid
    assert not wheel_check(Received(jumped, OK, True, 1), None, P, check, VEHICLE, P)[0].valid


def test_a_wheel_far_faster_than_the_others_and_gnss_is_implausible_from_the_first_frame():
    r = VEHICLE.radius_m
    fast = [30.0, 30.0, 100.0, 30.0]  # 33 m/s at the tyre against 9.9 m/s
    assert feed_wheels([fast], gnss=30.0 * r)[0] == [RxStatus.IMPLAUSIBLE]
    assert feed_wheels([fast])[0] == [RxStatus.IMPLAUSIBLE]  # no GNSS: the others decide
    # GNSS says the car is that fast (three wheels locked): plausible.
    assert feed_wheels([fast], gnss=100.0 * r)[0] == [OK]
    # Both rear wheels spinning alike: a spin they share is physical.
    assert feed_wheels([[30.0, 30.0, 100.0, 100.0]], gnss=30.0 * r)[0] == [OK]
    # A locked wheel (0 while the car moves) is physical.
    assert feed_wheels([[30.0, 30.0, 0.0, 30.0]], gnss=30.0 * r)[0] == [OK]


def test_only_fresh_valid_frames_move_the_wheel_check():
    check = feed_wheels([[30.0] * 4])[1]
    stale = Received(WheelSpeeds((30.0, 30.0, 190.0, 30.0)), OK, False)
    out, new = wheel_check(stale, None, P, check, VEHICLE, P)
    assert out is stale and new is check


def test_a_wheel_that_is_not_finite_is_implausible_and_a_nan_gnss_counts_as_none():
    nan = float("nan")
    statuses, check = feed_wheels([[30.0, 30.0, nan, 30.0]])
    assert statuses == [RxStatus.IMPLAUSIBLE] and check.flagged == (False, False, True, False)
    fast = [30.0, 30.0, 100.0, 30.0]
    assert feed_wheels([fast], gnss=nan)[0] == [RxStatus.IMPLAUSIBLE]  # the others decide


def test_four_wheels_wrong_alike_do_not_clear_each_other_while_gnss_disagrees():
    r = VEHICLE.radius_m
    normal, scaled = [30.0] * 4, [90.0] * 4  # a gateway tripling every wheel at once
    statuses, _ = feed_wheels([normal, scaled] + [scaled] * 10, gnss=30.0 * r)
    assert statuses[0] is OK and set(statuses[1:]) == {RxStatus.IMPLAUSIBLE}
    # Without GNSS they would agree with each other after three frames.
    statuses, _ = feed_wheels([normal, scaled] + [scaled] * 4)
    assert statuses[1:4] == [RxStatus.IMPLAUSIBLE] * 3 and statuses[4] is OK


def test_a_message_the_monitor_invalidated_keeps_its_status():
    check = feed_wheels([[30.0] * 4, [30.0, 30.0, 190.0, 30.0]])[1]
    assert any(check.flagged)
    timed_out = Received(WheelSpeeds((30.0,) * 4), RxStatus.TIMEOUT, False)
    assert wheel_check(timed_out, None, 3 * P, check, VEHICLE, P)[0] is timed_out
