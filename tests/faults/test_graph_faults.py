"""The whole graph under faults, in this process (fast) and as processes (slow): lossy sensors, late
TF, duplicated and reordered messages, garbage on every input, restarted nodes. Each scenario checks
that the graph keeps running, nothing moves from invalid data, every trajectory is within the
limits, and the graph recovers."""

import numpy as np
import pytest
from test_nodes_support import domain_for

from activevla_ros.nodes import NODE_NAMES

from . import graph_faults as gf
from .harness import GraphHarness


@pytest.fixture(scope="module")
def graph(checkpoint):
    h = GraphHarness(checkpoint, domain_for("faults_graph"))
    try:
        assert h.wait_ready(90)
        yield h
    finally:
        h.close()


def check(out):
    assert out.passed, f"{out.scenario}: {out.problems}\n{out.happened}"


def test_sensor_loss(graph):
    check(gf.sensor_drop(graph, 0, window_s=6.0))


def test_tf_later_than_the_lookup_timeout(graph):
    check(gf.tf_delay(graph, 1, delay_s=1.5, window_s=6.0))


def test_a_camera_clock_an_hour_ahead(graph):
    check(gf.clock_skew(graph, 5, window_s=5.0))


def test_duplicated_and_reordered_messages(graph):
    check(gf.duplicate_reorder(graph, 2, window_s=6.0))


def test_garbage_on_every_input(graph):
    check(gf.garbage_everywhere(graph, 3, np.random.default_rng(7)))


@pytest.mark.parametrize("node", ["arm_controller", "coarse_localizer"])
def test_a_restarted_stateful_node_rejoins(graph, node):
    check(gf.kill_restart(graph, 6, node))


@pytest.mark.slow
@pytest.mark.parametrize("node", NODE_NAMES)
def test_a_sigkilled_node_process_is_restarted_and_rejoins(checkpoint, node, request):
    h = GraphHarness(checkpoint, domain_for(request.node.name), processes=True)
    try:
        assert h.wait_ready(120), h.logs()
        check(gf.kill_restart(h, 0, node))
    finally:
        codes = h.close()
    assert all(c == 0 for c in codes.values()), codes
