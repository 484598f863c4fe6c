"""activevla_core.overlay: the colour map against matplotlib's turbo (the peer), heatmap blending and
crosses against hand-computed pixels."""

import matplotlib
import numpy as np
import pytest

from activevla_core.overlay import (
    colormap,
    draw_cross,
    heatmap_strip,
    overlay_heatmap,
    peak_pixel,
    upscale,
)

MPL_TURBO = matplotlib.colormaps["turbo"]


def _mpl(x) -> np.ndarray:
    """matplotlib's turbo at table entry round(x * 255), RGB in [0, 1]."""
    return np.asarray(MPL_TURBO(np.rint(np.asarray(x) * 255).astype(int)))[..., :3]


def test_colormap_endpoints_and_every_entry_match_matplotlib_turbo():
    assert np.allclose(colormap(0.0), MPL_TURBO(0)[:3], atol=1e-4)
    assert np.allclose(colormap(1.0), MPL_TURBO(255)[:3], atol=1e-4)
    x = np.arange(256) / 255.0
    assert np.abs(colormap(x) - _mpl(x)).max() < 2.5 / 255  # 33 control points, interpolated
    assert colormap(np.zeros((2, 5))).shape == (2, 5, 3)
    # out of range clips to the ends; NaN is an error, not a colour
    assert np.array_equal(colormap([-3.0, 7.0]), colormap([0.0, 1.0]))
    with pytest.raises(ValueError, match="NaN"):
        colormap([0.5, np.nan])


def test_delta_heatmap_colours_one_pixel_and_leaves_the_rest():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    heat = np.zeros((6, 8), np.float32)
    heat[2, 5] = 0.003  # a probability: the overlay normalises to the maximum
    out = overlay_heatmap(rgb, heat, alpha=1.0)
    top = np.rint(np.asarray(MPL_TURBO(255)[:3]) * 255)
    assert np.abs(out[2, 5].astype(int) - top).max() <= 1
    mask = np.ones((6, 8), bool)
    mask[2, 5] = False
    assert np.array_equal(out[mask], rgb[mask])
    assert np.array_equal(overlay_heatmap(rgb, np.zeros((6, 8))), rgb)  # nothing to show


def test_blend_weight_is_alpha_times_the_normalised_value():
    # Hand computation: a grey pixel under half the peak heat, alpha 0.5, gets weight 0.25 of
    # turbo(0.5); the peak pixel weight 0.5 of turbo(1).
    rgb = np.full((1, 2, 3), 100, np.uint8)
    out = overlay_heatmap(rgb, np.array([[2.0, 4.0]]), alpha=0.5).astype(float)
    half = np.rint(_mpl(0.5) * 255)
    top = np.rint(_mpl(1.0) * 255)
    assert np.abs(out[0, 0] - (100 + 0.25 * (half - 100))).max() <= 1.0
    assert np.abs(out[0, 1] - (100 + 0.5 * (top - 100))).max() <= 1.0
    # float RGB in [0, 1] is accepted and gives the same picture as its uint8 rounding
    assert np.array_equal(overlay_heatmap(rgb / 255.0, np.array([[2.0, 4.0]]), 0.5), out.astype(np.uint8))


def test_bad_overlay_inputs_raise():
    rgb = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="non-negative"):
        overlay_heatmap(rgb, -np.ones((4, 4)))
    with pytest.raises(ValueError, match="expected shape"):
        overlay_heatmap(rgb, np.ones((4, 5)))
    with pytest.raises(ValueError, match="NaN"):
        overlay_heatmap(rgb, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="alpha"):
        overlay_heatmap(rgb, np.ones((4, 4)), alpha=1.5)
    with pytest.raises(ValueError, match="H, W, 3"):
        overlay_heatmap(np.zeros((4, 4)), np.ones((4, 4)))


def test_cross_pixels_are_the_hand_computed_plus():
    img = np.zeros((21, 21, 3), np.uint8)
    draw_cross(img, 5, 7, 3, color=(255, 0, 0), outline=None)
    lit = {tuple(p) for p in np.argwhere(img[..., 0] == 255)}
    expected = {(5, c) for c in range(4, 11)} | {(r, 7) for r in range(2, 9)}
    assert lit == expected
    assert (img[..., 1:] == 0).all()
    # with the outline: a 3-wide black plus under the 1-wide colour, clipped at the border
    img = np.full((10, 10, 3), 128, np.uint8)
    draw_cross(img, 0, 0, 2)
    assert (img[0, 0] == 255).all() and (img[0, 2] == 255).all() and (img[2, 0] == 255).all()
    assert (img[1, 1] == 0).all() and (img[0, 3] == 0).all() and (img[3, 1] == 0).all()
    assert (img[4:, 4:] == 128).all()
    with pytest.raises(ValueError, match="outside"):
        draw_cross(img, 10, 0, 2)
    with pytest.raises(ValueError, match="uint8"):
        draw_cross(np.zeros((4, 4, 3)), 1, 1, 1)


def test_upscale_is_nearest_neighbour():
    a = np.array([[1, 2], [3, 4]], np.uint8)[..., None]
    expected = np.array([[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]], np.uint8)
    assert np.array_equal(upscale(a, 2)[..., 0], expected)
    with pytest.raises(ValueError, match="scale"):
        upscale(a, 0)


def test_peak_pixel_is_row_major_first_maximum():
    h = np.zeros((4, 5))
    h[3, 1] = h[1, 4] = 2.0
    assert peak_pixel(h) == (1, 4)


def test_strip_marks_each_delta_peak_at_its_upscaled_pixel():
    v, size, s = 3, 16, 2
    colours = np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200]], np.uint8)
    rgb = np.broadcast_to(colours[:, None, None, :], (v, size, size, 3)).copy()
    peaks = [(3, 4), (10, 0), (15, 15)]
    heat = np.zeros((v, size, size), np.float32)
    for i, (r, c) in enumerate(peaks):
        heat[i, r, c] = 1.0
    strip = heatmap_strip(rgb, heat, scale=s, alpha=0.6)
    assert strip.shape == (size * s, v * size * s, 3) and strip.dtype == np.uint8
    arm = max(3, size * s // 16)
    for i, (r, c) in enumerate(peaks):
        row, col = r * s + s // 2, (i * size + c) * s + s // 2
        assert (strip[row, col] == 255).all()  # the cross centre, white
        # the white plus lies on the centre's row and column only, within the tile's reach
        tile = strip[:, i * size * s:(i + 1) * size * s]
        white = np.argwhere((tile == 255).all(axis=2))
        white[:, 1] += i * size * s
        assert ((white[:, 0] == row) | (white[:, 1] == col)).all()
        assert np.abs(white - [row, col]).max() <= arm
        # far from the peak the tile is its render, untouched
        far = ((r + size // 2) % size * s, ((c + size // 2) % size + i * size) * s)
        assert np.array_equal(strip[far], colours[i])
    # tile 1's peak sits on its left edge: its cross does not spill into tile 0
    assert (strip[:, size * s - 2:size * s] == colours[0]).all()
    with pytest.raises(ValueError, match="one per view"):
        heatmap_strip(rgb, heat[:2])
