"""A run's controller is designed once (scan/plan.py): through `simulate` and through the set-up
of a graph run, the PVPF design (eqs. 29-38) is computed once, and the helpers take the plan's."""

import numpy as np
import pytest

import piezo_scanner.core.controller as controller
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop.simulator import ClosedLoop, simulate
from piezo_scanner.ros import run_graph
from piezo_scanner.scan.plan import RunPlan
from piezo_scanner.scan.spec import ScanSpec


@pytest.fixture
def designs(monkeypatch):
    """The number of PVPF/PPF designs made so far."""
    count = [0]
    real = controller.design

    def counted(*args, **kwargs):
        count[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(controller, "design", counted)
    return count


@pytest.mark.parametrize("method", ["block", "stepped"])
def test_simulate_designs_the_controller_once(designs, method):
    voltage = InstrumentConfig.load("config/voltage.yaml")
    spec = ScanSpec(duration_s=0.05, feedforward="closed-loop")
    simulate(voltage, spec, method)
    assert designs[0] == 1


@pytest.mark.parametrize("method", ["block", "stepped"])
def test_simulate_by_chunks_designs_the_controller_once(designs, method):
    from piezo_scanner.loop.chunked import simulate_chunked

    voltage = InstrumentConfig.load("config/voltage.yaml")
    simulate_chunked(voltage, ScanSpec(duration_s=0.05, feedforward="closed-loop"), method)
    assert designs[0] == 1


def test_a_graph_runs_set_up_designs_the_controller_once(designs):
    spec = ScanSpec(duration_s=0.05, feedforward="closed-loop")
    plan, n, _ = run_graph.plan_run("config/voltage.yaml", spec)
    run_graph.collector(plan, n)
    run_graph.collector(plan, n)  # a reset's new record
    assert designs[0] == 1


def test_the_loops_laws_are_copies_of_the_plans_at_rest():
    voltage = InstrumentConfig.load("config/voltage.yaml")
    plan = RunPlan.build(voltage, ScanSpec(duration_s=0.05))
    x, y = plan.axis_laws()
    assert x is not plan.law and y is not plan.law and x is not y
    loop = ClosedLoop.of(plan)
    x, y = loop.controller.axes
    loop.run(plan.references().r)
    assert x.step.__self__ is x and y.step.__self__ is y  # each steps its own state
    assert (plan.law.x0, plan.law.x1) == (0.0, 0.0)  # the plan's own law never stepped
    assert loop.controller.axes[0].x0 != 0.0


def test_the_plans_loop_is_the_designed_helpers():
    voltage = InstrumentConfig.load("config/voltage.yaml")
    spec = ScanSpec(duration_s=0.05, controller="ppf")
    plan = RunPlan.build(voltage, spec)
    from piezo_scanner.instrument.linear import linear_loop
    from piezo_scanner.scan.paths import settle_time_s

    want = linear_loop(voltage, "ppf", spec.shift_rad_s)
    assert np.array_equal(plan.loop.A, want.A) and np.array_equal(plan.loop.B, want.B)
    assert plan.settle_s == settle_time_s(voltage, spec)
