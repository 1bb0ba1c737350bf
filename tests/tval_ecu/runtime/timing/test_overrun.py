"""The overrun policy, exactly in simulated time: an overrunning cycle is counted and
reported on TVAL_DIAG, a run of overruns degrades TVAL to the driver on its ramp, and a
run of clean cycles recovers (issue 10). The scheduler's own logic is in
``test_scheduler.py``."""

import dataclasses

import numpy as np
import pytest

from tests.helpers import DB, P, input_transmitters, received, run_cycles, send_inputs
from tests.tval_ecu.core.test_step import PARAMS, inputs
from tval_ecu.can import frames
from tval_ecu.config import default_config
from tval_ecu.core.controller.tval import TvalPolicy
from tval_ecu.core.estimator.filter import EstimatorParams
from tval_ecu.core.messages import Mode, RuntimeHealth
from tval_ecu.core.step import EcuState, ecu_step
from tval_ecu.runtime.app import EcuApp
from tval_ecu.runtime.clock import SimulatedClock


class SteppingClock(SimulatedClock):
    """Each reading of the clock moves it on by 1.234 ms: every cycle then 'takes' that."""

    def now_ns(self) -> int:
        self.advance_ns(1_234_000)
        return super().now_ns()


def test_overruns_and_step_time_reach_status_and_diag(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SteppingClock())
    inputs = input_transmitters()
    run_cycles(app, bench, inputs, range(10))
    app.note_overrun(3)
    send_inputs(bench, 10, inputs)
    app.cycle(10 * P)
    sent = {m.arbitration_id: m for m in received(bench)}
    status = frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0])
    diag = frames.diag_from(DB["TVAL_DIAG"].decode(sent[0x104].data)[0])
    assert status.fault_overrun
    assert diag.overrun_count == 3 and diag.step_time_us == 1234 and diag.ess is None
    send_inputs(bench, 11, inputs)
    app.cycle(11 * P)
    sent = {m.arbitration_id: m for m in received(bench)}
    assert not frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0]).fault_overrun


def test_three_overruns_in_a_row_keep_the_fault_set_until_the_recovery(buses):
    ecu_bus, bench = buses
    app = EcuApp(DB, default_config(), ecu_bus, SteppingClock())
    inputs = input_transmitters()

    def cycle(k):
        send_inputs(bench, k, inputs)
        app.cycle(k * P)
        sent = {m.arbitration_id: m for m in received(bench)}
        return frames.status_from(DB["TVAL_STATUS"].decode(sent[0x101].data)[0])

    for k in range(10):
        cycle(k)
    for k in range(10, 13):  # the scheduler reports an overrun before each of 3 cycles
        app.note_overrun(k - 9)
        assert cycle(k).fault_overrun
    assert app.state.degraded
    recover = app.config.step.overrun_recover_cycles
    for k in range(13, 13 + recover - 1):
        assert cycle(k).fault_overrun  # degraded: still flagged
    assert not cycle(13 + recover - 1).fault_overrun and not app.state.degraded


def test_a_run_of_overruns_degrades_to_the_driver_on_the_ramp_and_recovers():
    """3 overrunning cycles in a row: TVAL's request goes off, w1 ramps down by 1/Delta_P
    per cycle and FAULT_OVERRUN stays set; 100 clean cycles in a row: it recovers."""

    params = dataclasses.replace(
        PARAMS, estimator=EstimatorParams(n_particles=500), policy=TvalPolicy.ALWAYS_ON
    )
    state = EcuState.initial(params)

    def cycle(k, overrun=False):
        base = inputs(k, 0.0)
        inp = dataclasses.replace(
            base,
            wheel_speeds=dataclasses.replace(base.wheel_speeds, fresh=True),
            gnss=dataclasses.replace(base.gnss, fresh=k % 10 == 0),
            health=RuntimeHealth(0, 0, overrun, 0),
        )
        return ecu_step(inp, state, params)

    for k in range(300):
        out, state = cycle(k)
    assert out.status.blend_weight == 1.0 and out.status.mode is Mode.TVAL_ACTIVE
    k = 300
    for i in range(3):  # two overruns in a row are tolerated, the third degrades
        out, state = cycle(k, overrun=True)
        k += 1
        assert out.status.fault_overrun
        assert state.degraded is (i == 2)
    weights = []
    for _ in range(99):  # 99 clean cycles: still degraded
        out, state = cycle(k)
        k += 1
        weights.append(out.status.blend_weight)
        assert out.status.fault_overrun and state.degraded
    assert weights[0] == pytest.approx(0.98) and weights[98] == 0.0
    assert np.all(np.diff(weights) >= -0.01 - 1e-12)  # the Delta_P ramp, not a step
    out, state = cycle(k)  # the 100th clean cycle: recovered, and TVAL ramps in again
    assert not state.degraded and not out.status.fault_overrun
    assert out.status.blend_weight == pytest.approx(0.01)
