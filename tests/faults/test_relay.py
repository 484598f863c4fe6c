"""The fault relay over DDS: what arrives behind it is what its faults promise (losses near the
binomial expectation, exact duplicates, adjacent swaps only, delays of at least the set delay)."""

import time

import numpy as np
import pytest
from test_nodes_support import domain_for

from activevla_ros import interfaces as m
from activevla_ros.conversions import make_header
from activevla_ros.runtime import Node, create_runtime, qos

from .relay import FaultRelay, Faults

N = 300
DEEP = qos.RELIABLE.with_depth(1000)  # a burst of N must not be thinned by the history


@pytest.fixture
def rig(request):
    rt = create_runtime([], domain_id=domain_for(request.node.name))
    node = Node("relay_tester", rt)
    pub = node.create_publisher(m.PointStamped, "/faults_test/source", DEEP)
    arrivals = []  # (seq, arrival wall ns, sent wall ns)
    node.create_subscription(m.PointStamped, "/faults_test/target", lambda msg: arrivals.append(
        (int(msg.point.x), time.time_ns(), msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)), DEEP)
    yield rt, node, pub, arrivals
    rt.shutdown()


def run(rig, faults, n=N, seed=3):
    rt, node, pub, arrivals = rig
    relay = FaultRelay(node, m.PointStamped, "/faults_test/source", "/faults_test/target", faults, qos_in=DEEP,
                       qos_out=DEEP, seed=seed)
    assert rt.spin_until(lambda: relay.matched() and pub.get_subscription_count(), 5)
    for i in range(n):
        pub.publish(m.PointStamped(header=make_header("world", time.time_ns()), point=m.Point(x=float(i))))
        rt.spin(0.001)
    rt.spin_until(lambda: relay.counts.received == n and relay.pending == 0
                  and len(arrivals) == relay.counts.forwarded, 10 + faults.delay_s)
    return relay, [a[0] for a in arrivals]


def test_a_clean_relay_forwards_everything_in_order(rig):
    relay, seqs = run(rig, Faults())
    assert seqs == list(range(N)) and relay.counts.dropped == 0


def test_drops_are_binomial_and_only_drops(rig):
    relay, seqs = run(rig, Faults(drop=0.3))
    # 300 trials at p = 0.3: mean 90, sd 7.9; +-30 is beyond 3.5 sd
    assert 60 <= relay.counts.dropped <= 120
    assert len(seqs) == N - relay.counts.dropped and seqs == sorted(set(seqs))  # no duplicates, order kept


def test_duplicates_arrive_twice_in_place(rig):
    relay, seqs = run(rig, Faults(duplicate=1.0), n=50)
    assert seqs == [i for i in range(50) for _ in (0, 1)] and relay.counts.duplicated == 50


def test_reordering_swaps_neighbours_and_loses_nothing(rig):
    relay, seqs = run(rig, Faults(reorder=0.5))
    assert sorted(seqs) == list(range(N)) and relay.counts.reordered > 0
    swaps = [i for i in range(N - 1) if seqs[i] > seqs[i + 1]]
    # each held sample swaps with the next one; one held at the very end goes out alone after hold_s
    assert relay.counts.reordered - 1 <= len(swaps) <= relay.counts.reordered
    assert all(abs(s - i) <= 1 for i, s in enumerate(seqs))  # a held sample goes right after the next one


def test_delay_holds_every_sample_at_least_the_delay(rig):
    relay, _ = run(rig, Faults(delay_s=0.3), n=20)
    lags = np.array([(arrived - sent) * 1e-9 for _, arrived, sent in rig[3]])
    assert len(lags) == 20 and lags.min() >= 0.3 and lags.max() < 1.0


def test_bad_faults_are_refused():
    with pytest.raises(ValueError, match="drop"):
        Faults(drop=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        Faults(delay_s=-1)
