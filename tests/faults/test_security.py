"""Security (issue #7): no pickle-based loading, no dynamic code, safetensors and JSON only; every node
parameter validated with a message that names it."""

import textwrap
from pathlib import Path

import pytest
from test_nodes_support import domain_for

from activevla_ros.runtime import create_runtime

from .harness import node_class
from .security import ALLOWED, findings, scan_source

REPO = Path(__file__).resolve().parents[2]


def test_the_source_tree_loads_nothing_unsafely():
    problems, allowed = findings(REPO)
    assert problems == [], "unsafe loading or dynamic code:\n" + "\n".join(problems)
    # every allowed exception still exists (a stale entry would hide a future one)
    assert len(allowed) == len(ALLOWED), allowed


@pytest.mark.parametrize("source, what", [
    ("import pickle\npickle.loads(b'')", "import pickle"),
    ("from dill import load", "from dill import ..."),
    ("import joblib as jl", "import joblib"),
    ("import torch\ntorch.load('w.pt')", "torch.load without weights_only=True"),
    ("from torch import load as L\nL('w.pt', weights_only=False)", "torch.load without weights_only=True"),
    ("import torch\ntorch.jit.load('m.pt')", "torch.jit.load"),
    ("import numpy as np\nnp.load('a.npy', allow_pickle=True)", "numpy.load with allow_pickle"),
    ("import pandas as pd\npd.read_pickle('x')", "pandas.read_pickle"),
    ("import yaml\nyaml.load(open('c'))", "yaml.load without Loader=SafeLoader"),
    ("import yaml\nyaml.load(s, Loader=yaml.FullLoader)", "yaml.load without Loader=SafeLoader"),
    ("import yaml\nyaml.unsafe_load(s)", "yaml.unsafe_load"),
    ("eval('1 + 1')", "eval"),
    ("def f(code):\n    exec(code)", "exec"),
])
def test_the_scan_catches_each_unsafe_construct(source, what):
    assert [w for _, _, w in scan_source(source)] == [what]


def test_the_scan_accepts_the_safe_forms():
    safe = textwrap.dedent("""
        import ast, json, torch, yaml
        import numpy as np
        from safetensors.torch import load_file
        torch.load("w.pt", weights_only=True)
        np.load("a.npy")
        np.load("a.npy", allow_pickle=False)
        yaml.load(text, Loader=yaml.SafeLoader)
        yaml.safe_load(text)
        json.loads("{}")
        ast.literal_eval("[1, 2]")
        model.eval()  # a method, not the builtin
        "pickle.load(f) in a string is no call"
        """)
    assert scan_source(safe) == []


def test_the_generated_codec_refuses_a_field_name_that_is_not_an_identifier():
    from rosbags.interfaces import Nodetype

    from activevla_ros.runtime.dds.codec import Codec, CodecError

    class Hostile:
        __ros_type__ = "x/msg/Hostile"
        __ros_fielddefs__ = (("a = __import__('os')", (Nodetype.BASE, ("int32", 0))),)

    with pytest.raises(CodecError, match="not a Python identifier"):
        Codec(Hostile, "<")


# ------------------------------------------------------------------ parameters
# (node, YAML ros__parameters, text the error must contain: the parameter's name)
BAD_PARAMETERS = [
    ("pointcloud_fusion", "cameras: []", "cameras"),
    ("pointcloud_fusion", "tf_timeout_s: fast", "tf_timeout_s"),
    ("pointcloud_fusion", "depth_min_m: 20.0", "depth_min_m"),
    ("pointcloud_fusion", "sensor_reliability: sometimes", "sensor_reliability"),
    ("pointcloud_fusion", "topics: {points: ''}", "topics.points"),
    ("pointcloud_fusion", "policy: {workspace_bounds: [0.0, 1.0, 2.0]}", "policy.workspace_bounds"),
    ("coarse_localizer", "step_timeout_s: -1.0", "step_timeout_s"),
    ("coarse_localizer", "device: tpu", "device"),
    ("coarse_localizer", "policy: {checkpoint: /nonexistent/ck}", "policy.checkpoint"),
    ("viewpoint_planner", "cloud_cache_size: 0", "cloud_cache_size"),
    ("viewpoint_planner", "policy: {views: sideways}", "policy.views"),
    ("zoom_renderer", "wait_s: 0.0", "wait_s"),
    ("zoom_renderer", "policy: {zoom: 0.5}", "policy.zoom"),
    ("action_inference", "tf_timeout_s: -0.5", "tf_timeout_s"),
    ("action_inference", "policy: {num_views: -2}", "policy.num_views"),
    ("arm_controller", "speed_scale: 1.5", "speed_scale"),
    ("arm_controller", "trajectory_stamp: later", "trajectory_stamp"),
    ("arm_controller", "robot: ur5", "robot"),
    ("arm_controller", "joint_names: [a, b]", "joint_names"),
    ("arm_controller", "policy: {voxel_size: -0.5}", "policy.voxel_size"),
]


@pytest.mark.parametrize("node, yaml_text, name", BAD_PARAMETERS, ids=[f"{n}-{p}" for n, _, p in BAD_PARAMETERS])
def test_a_bad_yaml_value_is_refused_naming_the_parameter(node, yaml_text, name, checkpoint, tmp_path, request):
    params = tmp_path / "bad.yaml"
    body = textwrap.indent(yaml_text, "    ")
    params.write_text(f"{node}:\n  ros__parameters:\n{body}\n")
    args = ["t", "--ros-args", "-p", f"policy.checkpoint:={checkpoint}", "-p", "warmup:=false",
            "--params-file", str(params)]  # the file comes last: it overrides the good checkpoint
    rt = create_runtime(args, domain_id=domain_for(request.node.name))
    try:
        with pytest.raises(ValueError) as info:
            node_class(node)(rt)
        assert name in str(info.value), f"{node}: '{name}' not in the error: {info.value}"
    finally:
        rt.shutdown()
