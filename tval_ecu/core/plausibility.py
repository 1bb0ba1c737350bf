r"""Plausibility of intact wheel-speed frames: values the receive monitor cannot judge.

The receive monitor checks the frames (length, CRC, counter, ranges, timeouts); these
checks judge the values of intact, valid ``WHEEL_SPEEDS`` frames, each on fresh frames
only, and mark the message invalid while they fail (the step then falls back as for any
invalid input, ``FAULT_WHEEL_SPEEDS``).

Frozen values (:func:`frozen_check`): the four values repeat the previous frame's
exactly in :data:`FROZEN_REPEATS` fresh frames in a row while a wheel turns faster than
:data:`FROZEN_MIN_SPEED_M_S` (``RxStatus.FROZEN``), until :data:`FROZEN_RECOVER_FRAMES`
changed frames in a row. A turning wheel's sensor noise (0.7 rad/s on the bench, against
the signal's 0.025 rad/s resolution) makes an exact repeat of all four values about a
1e-8 chance per frame.

An implausible wheel (:func:`wheel_check`, ``RxStatus.IMPLAUSIBLE``) is one that is not
finite, or that

- moved since the previous fresh frame by more than any torque can turn it,

  .. math::

      |\omega_i(t) - \omega_i(t')| > \dot\omega_{max}\, \Delta t + \delta\omega,
      \qquad \dot\omega_{max} = \frac{\max(T_{drive}, T_{brake})
      + R\,\mu_{max}\,k_z F_{z,max}}{I_w}

  with :math:`\Delta t` the longer of the time between the two cycles and the sender's
  periods between the two frames (the alive counter's advance times the ECU period: a
  frame that arrived late is not judged on a shorter interval than it spans)
  (the motor's largest torque plus the largest tyre moment, with :data:`MAX_FRICTION`,
  the heavier axle's static wheel load times :data:`LOAD_TRANSFER_FACTOR`, and
  :data:`NOISE_ALLOWANCE_RAD_S` for the sensor's noise), or
- turns far faster than the other three wheels and than the GNSS speed (where valid):
  :math:`|\omega_i| R > \max(k_v v_{ref}, v_{ref} + \Delta v)` for both references,
  with :math:`v_{ref}` the fastest other wheel (a spin that two wheels share is
  physical) and :math:`k_v`, :math:`\Delta v` = :data:`OVERSPEED_RATIO`,
  :data:`OVERSPEED_MARGIN_M_S`.

A wheel found implausible stays so until it agrees with the median of the other three,
and with the GNSS speed where valid (within :data:`AGREE_FRACTION` of it, or
:data:`AGREE_MIN_M_S`), in :data:`FROZEN_RECOVER_FRAMES` fresh frames in a row: a sensor
stuck at a wrong value cannot pass the rate check by merely holding still, and four
wheels scaled alike by a faulty gateway cannot clear each other.

Both checks mark only a message the monitor passed as valid; a timed-out or broken one
keeps the monitor's status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tval_ecu.core.messages import Received, RxStatus, WheelSpeeds
from tval_ecu.core.vehicle import VehicleParams

NS_PER_S = 1_000_000_000

#: Exact repeats of all four wheel speeds in a row that make them frozen.
FROZEN_REPEATS = 2
#: Fastest wheel (m/s at the tyre) below which repeats are normal (a car at rest).
FROZEN_MIN_SPEED_M_S = 1.0
#: Fresh frames in a row that make frozen or implausible wheel speeds valid again (as
#: the monitor's ``frames_to_recover``).
FROZEN_RECOVER_FRAMES = 3

#: Friction coefficient above any road tyre's, for the largest tyre moment.
MAX_FRICTION = 1.5
#: The heaviest wheel load as a multiple of the heavier axle's static wheel load.
LOAD_TRANSFER_FACTOR = 2.0
#: Change of a wheel speed between two frames that noise alone may give (rad/s): about
#: seven standard deviations of the bench's sensor noise (0.7 rad/s).
NOISE_ALLOWANCE_RAD_S = 5.0
#: A wheel is faster than a reference speed beyond belief above
#: max(OVERSPEED_RATIO v, v + OVERSPEED_MARGIN_M_S).
OVERSPEED_RATIO = 2.0
OVERSPEED_MARGIN_M_S = 10.0
#: A flagged wheel agrees with the others again within this fraction of their median ...
AGREE_FRACTION = 0.3
#: ... or this speed (m/s), whichever is larger.
AGREE_MIN_M_S = 3.0

Wheels = tuple[float, float, float, float]
Flags = tuple[bool, bool, bool, bool]
NO_FLAGS: Flags = (False, False, False, False)


@dataclass(frozen=True, slots=True)
class FrozenCheck:
    """The frozen-value check's memory (:func:`frozen_check`)."""

    last: Wheels | None = None
    repeats: int = 0
    changes: int = 0
    frozen: bool = False


def frozen_check(
    ws: Received[WheelSpeeds], check: FrozenCheck, radius_m: float
) -> tuple[Received[WheelSpeeds], FrozenCheck]:
    """``ws`` marked ``RxStatus.FROZEN`` while its values are frozen (module docstring).

    Only a fresh, valid frame moves the check; the returned message is ``ws`` itself
    when it is not frozen.
    """
    if ws.fresh and ws.valid and ws.message is not None:
        omega = ws.message.omega_rad_s
        moving = max(abs(w) for w in omega) * radius_m > FROZEN_MIN_SPEED_M_S
        same = moving and omega == check.last
        # (both counts capped where they stop mattering, so the state stays bounded)
        repeats = min(check.repeats + 1, FROZEN_REPEATS) if same else 0
        changes = 0 if same else min(check.changes + 1, FROZEN_RECOVER_FRAMES)
        frozen = repeats >= FROZEN_REPEATS if not check.frozen else changes < FROZEN_RECOVER_FRAMES
        check = FrozenCheck(omega, repeats, changes, frozen)
    if check.frozen and ws.valid:
        return Received(ws.message, RxStatus.FROZEN, ws.fresh, ws.steps), check
    return ws, check


def max_wheel_accel_rad_s2(vehicle: VehicleParams) -> float:
    r""":math:`\dot\omega_{max}`, the fastest a wheel can change its spin (module docstring)."""
    fz_max_n = LOAD_TRANSFER_FACTOR * 0.5 * max(vehicle.static_axle_loads_n)
    torque_nm = max(vehicle.max_drive_torque_nm, vehicle.max_brake_torque_nm)
    return (torque_nm + vehicle.radius_m * MAX_FRICTION * fz_max_n) / vehicle.inertia_kg_m2


@dataclass(frozen=True, slots=True)
class WheelCheck:
    """The implausible-wheel check's memory (:func:`wheel_check`)."""

    last: Wheels | None = None
    """The wheel speeds of the last fresh frame (rad/s)."""
    last_t_ns: int = 0
    flagged: Flags = NO_FLAGS
    """Which wheels are implausible."""
    agree: int = 0
    """Fresh frames in a row in which every flagged wheel agreed with the others."""


def _overspeed_limit(ref_m_s: float) -> float:
    """The speed above which a wheel is faster than ``ref_m_s`` beyond belief."""
    ref = abs(ref_m_s)
    return max(OVERSPEED_RATIO * ref, ref + OVERSPEED_MARGIN_M_S)


def implausible_now(
    omega: Wheels,
    previous: Wheels | None,
    dt_s: float,
    gnss_speed_m_s: float | None,
    vehicle: VehicleParams,
) -> Flags:
    """Which wheels fail the rate or the overspeed test in this frame (module docstring).

    ``gnss_speed_m_s`` must be finite or None; a wheel that is not finite fails (and is
    left out of the others' references).
    """
    r = vehicle.radius_m
    step = max_wheel_accel_rad_s2(vehicle) * dt_s + NOISE_ALLOWANCE_RAD_S
    finite = [math.isfinite(w) for w in omega]
    speeds = [abs(w) * r if ok else 0.0 for w, ok in zip(omega, finite, strict=True)]
    ranked = sorted(speeds)
    fastest, second = ranked[3], ranked[2]
    # Faster than both references: above the larger of their limits (GNSS: none if None).
    gnss_limit = -math.inf if gnss_speed_m_s is None else _overspeed_limit(gnss_speed_m_s)
    out = [True, True, True, True]
    for i in range(4):
        if not finite[i]:
            continue
        jump = previous is not None and not abs(omega[i] - previous[i]) <= step
        fastest_other = second if speeds[i] == fastest else fastest
        out[i] = jump or speeds[i] > max(_overspeed_limit(fastest_other), gnss_limit)
    return out[0], out[1], out[2], out[3]


def _close(speed_m_s: float, ref_m_s: float) -> bool:
    return abs(speed_m_s - ref_m_s) <= max(AGREE_FRACTION * abs(ref_m_s), AGREE_MIN_M_S)


def _agrees(omega: Wheels, i: int, gnss_speed_m_s: float | None, radius_m: float) -> bool:
    """Whether wheel i agrees with the others' median and with GNSS (module docstring)."""
    others = sorted(omega[j] for j in range(4) if j != i)
    speed = omega[i] * radius_m
    with_gnss = gnss_speed_m_s is None or _close(speed, gnss_speed_m_s)
    return _close(speed, others[1] * radius_m) and with_gnss


def wheel_check(
    ws: Received[WheelSpeeds],
    gnss_speed_m_s: float | None,
    t_ns: int,
    check: WheelCheck,
    vehicle: VehicleParams,
    period_ns: int,
) -> tuple[Received[WheelSpeeds], WheelCheck]:
    """``ws`` marked ``RxStatus.IMPLAUSIBLE`` while a wheel is implausible (module docstring).

    ``gnss_speed_m_s`` is the last valid GNSS speed (None: none, or not finite); the
    sender's periods are ``ws.steps`` ECU periods ``period_ns``. Only a fresh, valid frame
    moves the check.
    """
    gnss = gnss_speed_m_s if gnss_speed_m_s is not None and math.isfinite(gnss_speed_m_s) else None
    if ws.fresh and ws.valid and ws.message is not None:
        omega = ws.message.omega_rad_s
        dt_s = max(t_ns - check.last_t_ns, ws.steps * period_ns) / NS_PER_S
        now = implausible_now(omega, check.last, dt_s, gnss, vehicle)
        flagged = tuple(a or b for a, b in zip(check.flagged, now, strict=True))
        agree = 0
        if any(flagged) and not any(now):
            r = vehicle.radius_m
            settled = all(_agrees(omega, i, gnss, r) for i in range(4) if flagged[i])
            agree = min(check.agree + 1, FROZEN_RECOVER_FRAMES) if settled else 0
            if agree >= FROZEN_RECOVER_FRAMES:
                flagged, agree = NO_FLAGS, 0
        f0, f1, f2, f3 = flagged
        check = WheelCheck(omega, t_ns, (f0, f1, f2, f3), agree)
    if any(check.flagged) and ws.valid:
        return Received(ws.message, RxStatus.IMPLAUSIBLE, ws.fresh, ws.steps), check
    return ws, check
