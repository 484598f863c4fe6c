"""`activevla bench policy`: one ActiveVLA step on the CPU, active against fixed views, and training speed.

- the whole step (fusion skipped: the input is already a cloud) of the default model with the
  default active configuration (A-VS K = 3, A-3Z zoom 4) against the same model's fixed-view step
  (the three orthographic views re-centred on the critical point, same zoom): the paper's 0.53 s /
  0.26 s = 2.0x on an H100; the goal here is at most 1.3x; then each stage of both (coarse, view
  selection, fine render, action);
- one training step at the default batch size (data: augmentation + coarse and fine renders +
  view selection; model: forward, backward, AdamW) against the model part alone, with samples/s.

The scene is ``activevla_core.synthetic.table_scene`` voxelised at the policy's 4 mm, about the size
of a fused four-camera cloud at 128 x 128. The default model is freshly initialised; its heatmaps are
flatter than a trained one's, which makes the coarse back-projection's branch and bound search more
cells, so its step times are an upper bound. The shipped checkpoint (``checkpoints/activevla-sim``,
64 px views) is timed the same way when it is there.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from activevla_benchmarks.common import Report, Row, median_time
from activevla_core.data import AugmentConfig, BatchDataset, Sample
from activevla_core.fusion import voxel_downsample
from activevla_core.model import ActiveVLAModel, ModelConfig, total_loss
from activevla_core.policy import ActiveVLAPolicy, PolicyConfig
from activevla_core.synthetic import table_scene
from activevla_core.train import TrainConfig, training_losses

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "activevla-sim"

INSTRUCTION = "put the small red block on top of the green one"
STAGES = ("coarse", "view selection", "fine render", "action")


def run(args: argparse.Namespace) -> Report:
    report = Report("policy")
    repeats = max(3, args.repeats // 4) if args.quick else max(5, args.repeats // 2)
    torch.manual_seed(0)
    scene = table_scene(40_000 if args.quick else 100_000, seed=0)
    cloud = voxel_downsample(scene.cloud, PolicyConfig().voxel_size)
    model = ActiveVLAModel(ModelConfig()).eval()
    _step_case(report, model, cloud, repeats)
    if (SHIPPED / "model.safetensors").is_file():
        shipped = ActiveVLAPolicy.from_pretrained(SHIPPED)
        _step_case(report, shipped.model.eval(), cloud, repeats, shipped.config, "shipped checkpoint, ")
    _train_case(report, model, cloud, scene.target, max(2, repeats // 3))
    report.notes.append(f"cloud {len(cloud)} points (table_scene, 4 mm voxels); default ModelConfig "
                        f"({model.num_parameters() / 1e6:.1f} M parameters, untrained); torch "
                        f"{torch.__version__}, {torch.get_num_threads()} threads")
    return report


def _step_case(report: Report, model: ActiveVLAModel, cloud, repeats: int, config: PolicyConfig | None = None,
               prefix: str = "") -> None:
    config = config or PolicyConfig()
    policies = {"active": ActiveVLAPolicy(model, config),
                "fixed": ActiveVLAPolicy(model, replace(config, views="fixed"))}
    timings: dict[str, list[dict[str, float]]] = {k: [] for k in policies}
    for pol in policies.values():  # warm-up: language cache, ray caches, allocator
        pol.step(cloud, INSTRUCTION)
    for _ in range(repeats):  # alternate, so that machine noise hits both alike
        for name, pol in policies.items():
            t0 = time.perf_counter()
            _, trace = pol.step(cloud, INSTRUCTION)
            timings[name].append(dict(trace.timings, wall=time.perf_counter() - t0))

    def med(name: str, key: str) -> float:
        return statistics.median(t[key] for t in timings[name])

    stages = {k: f"{1e3 * med('active', k):.0f} ms" for k in STAGES}
    size, k, z = config.image_size, config.num_views, f"{config.zoom:g}"
    report.add(Row(f"{prefix}policy step {size}px, active (A-VS K={k}, zoom {z})", med("active", "wall"),
                   f"fixed-view step (same model, zoom {z})", med("fixed", "wall"), goal_ratio=1.3,
                   extra={"active stages": "; ".join(f"{k} {v}" for k, v in stages.items())}))
    for stage in STAGES:
        report.add(Row(f"{prefix}stage: {stage} (active)", med("active", stage), f"{stage} (fixed)",
                       med("fixed", stage)))


def _train_case(report: Report, model: ActiveVLAModel, cloud, target, repeats: int) -> None:
    cfg = TrainConfig()
    policy = PolicyConfig()
    model = ActiveVLAModel(model.config)
    model.train()
    top_down = np.array([1.0, 0.0, 0.0, 0.0])
    samples = [Sample(cloud, np.asarray(target) + [0, 0, dz], top_down, bool(i % 2), False, INSTRUCTION, "bench")
               for i, dz in enumerate((0.0, 0.05, 0.1, 0.15))]
    ds = BatchDataset(samples, policy, cfg.batch_size, 0, AugmentConfig(), cfg.fine_noise,
                      model.config.rotation_bins, 10_000)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    state = {"step": 0}
    batch = ds[0]

    def model_step(b) -> None:
        loss = total_loss(training_losses(model, b, cfg))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()

    def full_step() -> None:
        state["step"] += 1
        model_step(ds[state["step"]])

    t_full = median_time(full_step, repeats, 1)
    t_model = median_time(lambda: model_step(batch), repeats, 1)
    t_data = median_time(lambda: ds[state["step"] + 1], repeats, 1)
    report.add(Row(f"training step, B={cfg.batch_size} (data + forward/backward + AdamW)", t_full,
                   "forward/backward + AdamW only", t_model,
                   extra={"samples_per_s": round(cfg.batch_size / t_full, 2),
                          "data_ms_per_sample": round(1e3 * t_data / cfg.batch_size, 1)}))
