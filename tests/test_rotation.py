"""Euler-bin rotations: RVT's convention, round trips measured as rotation angles, gimbal lock."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from activevla_core.rotation import (
    bins_to_onehot,
    bins_to_quaternion,
    logits_to_bins,
    logits_to_quaternion,
    quaternion_to_bins,
)

RES = 5.0  # degrees per bin with 72 bins


def angle_deg(q1, q2) -> np.ndarray:
    """Angle of the rotation taking q1 to q2 (degrees), by scipy."""
    return np.degrees((Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude())


def rvt_quaternion_to_discrete_euler(q, resolution=RES):
    """RVT's own function (rvt/utils/peract_utils.py), written out as the peer to agree with."""
    euler = Rotation.from_quat(q).as_euler("xyz", degrees=True) + 180
    disc = np.around(euler / resolution).astype(int)
    disc[disc == int(360 / resolution)] = 0
    return disc


def test_hand_cases():
    assert quaternion_to_bins([0, 0, 0, 1]).tolist() == [36, 36, 36]
    s = np.sqrt(0.5)
    assert quaternion_to_bins([s, 0, 0, s]).tolist() == [54, 36, 36]  # +90 about x: (90 + 180) / 5
    assert quaternion_to_bins([0, 0, s, s]).tolist() == [36, 36, 54]  # +90 about z
    assert quaternion_to_bins([0, 0, -s, s]).tolist() == [36, 36, 18]  # -90 about z
    assert quaternion_to_bins([0, 0, 1, 0]).tolist() == [36, 36, 0]  # 180 about z: bin 72 wraps to 0
    assert np.allclose(bins_to_quaternion([36, 36, 36]), [0, 0, 0, 1])
    assert angle_deg(bins_to_quaternion([54, 36, 36]), [s, 0, 0, s]) < 1e-9


def test_agrees_with_rvt_on_random_rotations():
    q = Rotation.random(2000, random_state=0).as_quat()
    # keep away from gimbal lock, where RVT's scipy call would warn
    pitch = Rotation.from_quat(q).as_euler("xyz", degrees=True)[:, 1]
    q = q[np.abs(pitch) < 85]
    assert (quaternion_to_bins(q) == np.stack([rvt_quaternion_to_discrete_euler(x) for x in q])).all()


def test_bins_round_trip_away_from_gimbal_lock():
    rng = np.random.default_rng(1)
    bins = np.stack([rng.integers(0, 72, 3000), rng.integers(19, 54, 3000), rng.integers(0, 72, 3000)], 1)
    assert (quaternion_to_bins(bins_to_quaternion(bins)) == bins).all()


def test_quaternion_round_trip_error_is_bounded_by_the_bins():
    q = Rotation.random(5000, random_state=2).as_quat()
    back = bins_to_quaternion(quaternion_to_bins(q))
    err = angle_deg(q, back)
    # Each Euler angle moves by at most half a bin; the three moves are about different axes, so
    # the rotation moves by sqrt(3 + 2|sin(pitch)|) half-bins to first order (<= 3 half-bins always).
    pitch = Rotation.from_quat(q).as_euler("xyz")[:, 1]  # radians
    first_order = np.sqrt(3 + 2 * np.abs(np.sin(pitch))) * RES / 2
    assert (err <= first_order * 1.01).all()
    assert err.max() <= 3 * RES / 2
    assert err.max() > RES / 2  # the bound is real: rounding three angles exceeds half a bin


@pytest.mark.parametrize("pitch", [90.0, -90.0])
def test_gimbal_lock_round_trip_within_half_a_bin_and_silent(pitch):
    rng = np.random.default_rng(3)
    euler = np.stack([rng.uniform(-180, 180, 200), np.full(200, pitch), rng.uniform(-180, 180, 200)], 1)
    q = Rotation.from_euler("xyz", euler, degrees=True).as_quat()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scipy's gimbal-lock warning must not escape
        bins = quaternion_to_bins(q)
    assert (bins[:, 1] == (pitch + 180) / RES).all()
    assert angle_deg(q, bins_to_quaternion(bins)).max() <= RES / 2 + 1e-6


def test_quaternions_are_normalised_and_sign_free():
    q = Rotation.random(50, random_state=4).as_quat()
    assert (quaternion_to_bins(3.0 * q) == quaternion_to_bins(q)).all()
    assert (quaternion_to_bins(-q) == quaternion_to_bins(q)).all()  # q and -q are one rotation


def test_onehot_and_logits_helpers():
    torch = pytest.importorskip("torch")
    bins = np.array([[0, 36, 71], [10, 20, 30]])
    onehot = bins_to_onehot(bins)
    assert onehot.shape == (2, 3, 72) and onehot.dtype == np.float32
    assert (onehot.sum(-1) == 1).all() and (onehot.argmax(-1) == bins).all()
    assert (logits_to_bins(onehot) == bins).all()
    assert (logits_to_bins(onehot.reshape(2, 216)) == bins).all()  # RVT's flat 3 x 72 layout
    assert (logits_to_bins(torch.from_numpy(onehot)) == bins).all()
    assert np.allclose(logits_to_quaternion(onehot), bins_to_quaternion(bins))


@pytest.mark.parametrize("fn, arg, match", [
    (quaternion_to_bins, [0, 0, 0, 0], "zero-length"),
    (quaternion_to_bins, [np.nan, 0, 0, 1], "NaN"),
    (quaternion_to_bins, [0, 0, 1], r"\(\.\.\., 4\)"),
    (bins_to_quaternion, [0, 36, 72], r"\[0, 72\)"),
    (bins_to_quaternion, [0, -1, 3], r"\[0, 72\)"),
    (bins_to_quaternion, [0.5, 1, 2], "integer"),
    (bins_to_quaternion, [1, 2], r"\(\.\.\., 3\)"),
    (logits_to_bins, np.zeros((2, 71)), "logits"),
])
def test_bad_input_is_named(fn, arg, match):
    with pytest.raises(ValueError, match=match):
        fn(arg)


def test_bad_bin_count():
    with pytest.raises(ValueError, match="num_bins"):
        quaternion_to_bins([0, 0, 0, 1], num_bins=0)


def test_half_turn_is_the_same_parallel_grasp_and_the_policy_keeps_the_one_near_home():
    from activevla_core.rotation import half_turn, nearest_equivalent, rotation_angle_deg

    down = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])  # tool z down (the home pose)
    for yaw in (-170.0, -100.0, -30.0, 0.0, 60.0, 100.0, 179.0):
        q = (Rotation.from_euler("z", yaw, degrees=True) * down).as_quat()
        t = half_turn(q)
        # the same tool z axis, the fingers' axis reversed: the same grasp of a two-finger gripper
        assert np.allclose(Rotation.from_quat(t).as_matrix()[:, 2], [0, 0, -1], atol=1e-9)
        assert np.allclose(Rotation.from_quat(t).as_matrix()[:, 1], -Rotation.from_quat(q).as_matrix()[:, 1])
        assert rotation_angle_deg(q, t) == pytest.approx(180.0)
        assert rotation_angle_deg(q, t, "half_turn") == pytest.approx(0.0, abs=1e-6)
        # the top-down yaw is folded into [-90, 90] (the demonstrator's rule, sim_bridge.tasks.base)
        kept = nearest_equivalent(q)
        folded = (yaw + 90.0) % 180.0 - 90.0
        want = (Rotation.from_euler("z", folded, degrees=True) * down).as_quat()
        assert rotation_angle_deg(kept, want) == pytest.approx(0.0, abs=1e-6)
        assert np.array_equal(nearest_equivalent(q, symmetry="none"), q / np.linalg.norm(q))
    # batched
    qs = np.stack([(Rotation.from_euler("z", y, degrees=True) * down).as_quat() for y in (120.0, 10.0)])
    assert nearest_equivalent(qs).shape == (2, 4)
    assert rotation_angle_deg(qs, qs).tolist() == pytest.approx([0.0, 0.0], abs=1e-6)
    with pytest.raises(ValueError, match="gripper symmetry"):
        nearest_equivalent(qs, symmetry="quarter")
