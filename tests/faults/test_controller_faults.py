"""arm_controller under garbage and unsafe targets (in this process over DDS): no motion command
from invalid data, refusals reported, every trajectory within the limits."""

import numpy as np
import pytest
from test_nodes_support import domain_for

from .controller_faults import ControllerBench, garbage_on_controller_inputs, unsafe_targets


@pytest.fixture
def bench(request, panda):
    b = ControllerBench(domain_for(request.node.name), panda)
    yield b
    b.close()


def test_garbage_on_every_input_never_becomes_a_motion(bench):
    out = garbage_on_controller_inputs(bench, np.random.default_rng(0))
    assert out.passed, out.problems
    assert out.trajectories >= 2  # the good step (and the joint-state cases' steps and halts) were checked


def test_unsafe_targets_are_refused_and_safe_ones_land_on_target(bench):
    out = unsafe_targets(bench, np.random.default_rng(1))
    assert out.passed, out.problems
