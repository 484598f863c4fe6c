"""Fixtures of the fault suite: the Panda model and a tiny untrained checkpoint (its targets are
arbitrary but valid; the controller refuses the unreachable ones)."""

import pytest


@pytest.fixture(scope="session")
def panda():
    from activevla_core.control import RobotModel

    return RobotModel.load("panda")


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    from test_nodes_support import make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("faults_ck"), seed=0)
