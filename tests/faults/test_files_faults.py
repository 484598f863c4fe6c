"""Corrupt bags and checkpoints, and recorders killed mid-run: refused with a message naming the
file, nothing else affected, nothing on disk changed by loading, closed bags never lost."""

import numpy as np
import pytest
from test_nodes_support import domain_for

from . import files_faults as ff


def check(out):
    assert out.passed, f"{out.scenario}: {out.problems}\n{out.happened}"


def test_corrupt_bags_are_refused_by_name_and_the_others_still_load(tmp_path_factory):
    check(ff.corrupt_bags(tmp_path_factory.mktemp("bags") / "demos", np.random.default_rng(0)))


def test_corrupt_checkpoints_are_refused_by_name(tmp_path):
    check(ff.corrupt_checkpoint(tmp_path, np.random.default_rng(0)))


def test_a_corrupt_policy_json_is_refused_by_name(tmp_path):
    check(ff.corrupt_policy_json(tmp_path))


def test_a_node_refuses_to_start_on_a_corrupt_checkpoint(tmp_path):
    line = ff.node_on_corrupt_checkpoint(tmp_path)
    assert line.startswith("exit 2:") and "model.safetensors does not match the checksum" in line, line


def test_killed_bag_recorders_never_lose_closed_bags(tmp_path, request):
    check(ff.kill_bag_record(tmp_path, domain_for(request.node.name)))


@pytest.mark.slow
def test_a_killed_collection_keeps_its_episodes_and_resumes(tmp_path):
    check(ff.kill_collect(tmp_path / "demos"))
