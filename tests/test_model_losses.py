"""Losses against hand-computed values."""

import math

import pytest
import torch

from activevla_core.model import (
    ActionOutput,
    action_losses,
    gaussian_heatmap_target,
    heatmap_cross_entropy,
    heatmap_loss,
    rotation_loss,
)


def test_heatmap_loss_matches_hand_computed_cross_entropy_on_2x2():
    # Target at pixel (u=0, v=0), sigma 1: squared distances [[0, 1], [1, 2]] (rows v, columns u),
    # Gaussian [1, e^-1/2, e^-1/2, e^-1] / Z.
    g = [1.0, math.exp(-0.5), math.exp(-0.5), math.exp(-1.0)]
    z = sum(g)
    target = [x / z for x in g]
    # Logits [[2, 0], [0, -1]]: log p = logit - log(e^2 + 1 + 1 + e^-1).
    logits = [2.0, 0.0, 0.0, -1.0]
    log_z = math.log(sum(math.exp(x) for x in logits))
    ce = -sum(t * (x - log_z) for t, x in zip(target, logits))
    got = heatmap_loss(torch.tensor(logits).view(1, 1, 2, 2), torch.tensor([[[0.0, 0.0]]]), sigma=1.0)
    assert got.item() == pytest.approx(ce, rel=1e-6)
    tgt, in_view = gaussian_heatmap_target(torch.tensor([[[0.0, 0.0]]]), 2, 2, sigma=1.0)
    assert tgt.flatten().tolist() == pytest.approx(target, rel=1e-6)
    assert in_view.item()


def test_gaussian_target_orientation_and_centroid():
    # uv = (u=column, v=row): the mass centre of the map sits at (u, v) away from the borders.
    uv = torch.tensor([[[20.3, 11.6]]])
    tgt, _ = gaussian_heatmap_target(uv, height=32, width=40, sigma=2.0)
    vs, us = torch.meshgrid(torch.arange(32.0), torch.arange(40.0), indexing="ij")
    assert tgt.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert (tgt[0, 0] * us).sum().item() == pytest.approx(20.3, abs=1e-3)
    assert (tgt[0, 0] * vs).sum().item() == pytest.approx(11.6, abs=1e-3)
    assert tgt[0, 0].argmax().item() == 12 * 40 + 20  # row 12, column 20


def test_tiny_sigma_does_not_underflow():
    tgt, _ = gaussian_heatmap_target(torch.tensor([[[3.0, 4.0]]]), 8, 8, sigma=1e-3)
    assert torch.isfinite(tgt).all()
    assert tgt[0, 0, 4, 3].item() == pytest.approx(1.0)


def test_views_whose_point_falls_outside_are_left_out():
    torch.manual_seed(0)
    logits = torch.randn(1, 3, 8, 8, requires_grad=True)
    uv = torch.tensor([[[3.0, 4.0], [-5.0, 2.0], [2.0, 8.2]]])  # only view 0 sees the point
    ce, visible = heatmap_cross_entropy(logits, uv, sigma=1.5)
    assert visible.tolist() == [[True, False, False]]
    assert heatmap_loss(logits, uv, sigma=1.5).item() == pytest.approx(ce[0, 0].item(), rel=1e-6)
    # A caller-side mask (e.g. behind the camera) removes view 0 too: no target, loss 0, graph kept.
    loss = heatmap_loss(logits, uv, sigma=1.5, in_view=torch.tensor([[False, True, True]]))
    assert loss.item() == 0.0
    loss.backward()
    assert logits.grad is not None and logits.grad.abs().sum().item() == 0.0


def test_heatmap_cross_entropy_is_minimal_at_the_target():
    uv = torch.tensor([[[2.0, 5.0]]])
    target, _ = gaussian_heatmap_target(uv, 8, 8, sigma=1.0)
    entropy = -(target * target.log()).sum().item()
    ce_at_target = heatmap_loss(target.log(), uv, sigma=1.0).item()
    assert ce_at_target == pytest.approx(entropy, rel=1e-5)
    assert heatmap_loss(torch.zeros(1, 1, 8, 8), uv, sigma=1.0).item() > entropy + 0.5


def test_rotation_gripper_collision_cross_entropies():
    B = 2
    out = ActionOutput(torch.zeros(B, 3, 72), torch.tensor([[0.0, math.log(3.0)]] * B), torch.zeros(B, 2))
    terms = action_losses(out, torch.tensor([[0, 35, 71], [1, 2, 3]]), torch.tensor([True, False]),
                          torch.tensor([False, True]))
    assert terms["rotation"].item() == pytest.approx(math.log(72.0), rel=1e-6)  # uniform over 72 bins
    # p(open) = 3/4: CE = (-log 3/4 - log 1/4) / 2
    assert terms["gripper"].item() == pytest.approx((-math.log(0.75) - math.log(0.25)) / 2, rel=1e-6)
    assert terms["collision"].item() == pytest.approx(math.log(2.0), rel=1e-6)
    # Label smoothing eps: target (1 - eps) one-hot + eps / 72 uniform; with uniform logits still log 72.
    assert rotation_loss(torch.zeros(1, 3, 72), torch.zeros(1, 3, dtype=torch.long),
                         label_smoothing=0.1).item() == pytest.approx(math.log(72.0), rel=1e-6)


def test_loss_inputs_are_checked():
    with pytest.raises(ValueError, match="bin indices"):
        rotation_loss(torch.zeros(1, 3, 72), torch.tensor([[0, 72, 1]]))
    with pytest.raises(ValueError, match="labels must be 0 or 1"):
        action_losses(ActionOutput(torch.zeros(1, 3, 72), torch.zeros(1, 2), torch.zeros(1, 2)),
                      torch.zeros(1, 3, dtype=torch.long), torch.tensor([2]), torch.tensor([0]))
    with pytest.raises(ValueError, match="sigma"):
        gaussian_heatmap_target(torch.zeros(1, 1, 2), 4, 4, sigma=0.0)
    with pytest.raises(ValueError, match=r"\(B, V, 2\)"):
        heatmap_loss(torch.zeros(1, 2, 4, 4), torch.zeros(1, 3, 2))


def test_symmetric_rotation_loss_scores_each_sample_against_the_nearer_label():
    # Sample 0 puts its mass on the alternative label, sample 1 on the first: each pays only the
    # cross-entropy of the label it matches, by hand: a logit of 10 on one bin of 72.
    logits = torch.zeros(2, 3, 72)
    first = torch.tensor([[0, 36, 20], [0, 36, 50]])
    alt = torch.tensor([[0, 36, 56], [0, 36, 14]])
    logits[0, torch.arange(3), alt[0]] = 10.0
    logits[1, torch.arange(3), first[1]] = 10.0
    hit = -math.log(math.exp(10.0) / (math.exp(10.0) + 71.0))
    miss_yaw = -math.log(1.0 / (math.exp(10.0) + 71.0))
    assert rotation_loss(logits, first, alt_bins=alt).item() == pytest.approx(hit, rel=1e-4)
    # Without the alternative sample 0's yaw is a miss: (2 hits + 1 miss) / 3 for it.
    plain = rotation_loss(logits, first).item()
    assert plain == pytest.approx(((2 * hit + miss_yaw) / 3 + hit) / 2, rel=1e-4)
    # alt equal to the label is the plain loss, and the gradient reaches the logits
    logits.requires_grad_(True)
    same = rotation_loss(logits, first, alt_bins=first)
    assert same.item() == pytest.approx(plain, rel=1e-6)
    same.backward()
    assert logits.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="bin indices"):
        rotation_loss(logits, first, alt_bins=torch.tensor([[0, 72, 1], [0, 0, 0]]))
