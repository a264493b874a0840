"""Chamfer distance and image MSE against hand-computed values."""

import numpy as np
import pytest

from eval.metrics import chamfer_both, directional_nn_distances, image_mse


def test_chamfer_hand_computed():
    # a = {(0,0,0), (1,0,0)}, b = {(0,0,0), (0,2,0), (0,0,3)}
    a = np.array([[0, 0, 0], [1, 0, 0]], float)
    b = np.array([[0, 0, 0], [0, 2, 0], [0, 0, 3]], float)
    # a -> b: 0, 1          b -> a: 0, 2, 3
    d_ab, d_ba = directional_nn_distances(a, b)
    np.testing.assert_allclose(d_ab, [0, 1])
    np.testing.assert_allclose(d_ba, [0, 2, 3])
    assert chamfer_both(a, b)["chamfer_l2"] == pytest.approx((0 + 1) / 2 + (0 + 2 + 3) / 3)
    assert chamfer_both(a, b)["chamfer_sq"] == pytest.approx((0 + 1) / 2 + (0 + 4 + 9) / 3)
    assert chamfer_both(a, b) == {"chamfer_sq": pytest.approx(0.5 + 13 / 3), "chamfer_l2": pytest.approx(0.5 + 5 / 3)}


def test_chamfer_symmetric_and_zero_on_identical():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(500, 3)), rng.normal(size=(300, 3))
    for key in ("chamfer_sq", "chamfer_l2"):
        assert chamfer_both(a, b)[key] == pytest.approx(chamfer_both(b, a)[key])
        assert chamfer_both(a, a)[key] == 0.0
        assert chamfer_both(a, a[::-1])[key] == 0.0  # order does not matter
        assert chamfer_both(a, b)[key] > 0


def test_chamfer_translation():
    # Shifting a cloud whose points are far apart (spacing 10) by 0.1 moves every nearest neighbour by 0.1.
    a = np.stack(np.meshgrid(*[np.arange(4) * 10.0] * 3), -1).reshape(-1, 3)
    b = a + np.array([0.1, 0, 0])
    assert chamfer_both(a, b)["chamfer_l2"] == pytest.approx(0.2)
    assert chamfer_both(a, b)["chamfer_sq"] == pytest.approx(0.02)


def test_chamfer_matches_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.random((200, 3)), rng.random((150, 3))
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    assert chamfer_both(a, b)["chamfer_l2"] == pytest.approx(d.min(1).mean() + d.min(0).mean(), rel=1e-12)
    assert chamfer_both(a, b)["chamfer_sq"] == pytest.approx((d**2).min(1).mean() + (d**2).min(0).mean(), rel=1e-12)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((5, 2)), np.array([[0, 0, np.nan]])])
def test_chamfer_bad_input(bad):
    with pytest.raises(ValueError, match="point cloud"):
        chamfer_both(bad, np.zeros((3, 3)))


def test_image_mse():
    a = np.zeros((4, 4, 3), np.uint8)
    b = np.full((4, 4, 3), 255, np.uint8)
    assert image_mse(a, b) == pytest.approx(1.0)
    assert image_mse(a, a) == 0.0
    c = a.copy()
    c[0, 0, 0] = 255  # one of 48 values differs by 1
    assert image_mse(a, c) == pytest.approx(1 / 48)
    assert image_mse(a, c) == pytest.approx(image_mse(c, a))
    assert image_mse(a.astype(np.float32), b.astype(np.float32) / 255) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shapes differ"):
        image_mse(a, np.zeros((5, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        image_mse(a.astype(np.float32), b.astype(np.float32))
