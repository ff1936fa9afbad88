import numpy as np
import pytest

from inclet.encoder.core.projection import project, projection_matrix


def test_matrix_is_fixed_per_seed_and_read_only():
    a = projection_matrix(576, 16, 0)
    assert a.shape == (16, 576) and a.dtype == np.float32
    np.testing.assert_array_equal(a, projection_matrix(576, 16, 0).copy())
    assert not np.array_equal(a, projection_matrix(576, 16, 1))
    with pytest.raises(ValueError):
        a[0, 0] = 1.0


def test_entries_have_variance_one_over_k():
    a = projection_matrix(576, 16, 3)
    assert abs(a.mean()) < 0.01
    assert a.var() == pytest.approx(1 / 16, rel=0.05)


def test_norms_are_preserved_on_average():
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(2000, 576)).astype(np.float32) * rng.uniform(0.1, 10, size=(2000, 1))
    norms = np.linalg.norm(theta, axis=1) ** 2
    ratios = [np.linalg.norm(project(theta, 16, seed), axis=1) ** 2 / norms for seed in range(20)]
    # E ||A x||^2 = ||x||^2 for A with N(0, 1/k) entries.
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.03)


def test_projection_is_linear_and_row_wise():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(2, 64)).astype(np.float32)
    np.testing.assert_allclose(project(x + 2 * y, 8, 0), project(x, 8, 0) + 2 * project(y, 8, 0), atol=1e-4)
    np.testing.assert_allclose(project(np.stack([x, y]), 8, 0)[1], project(y, 8, 0), atol=1e-6)


def test_uniform_entries_are_bounded_with_the_same_variance():
    a = projection_matrix(576, 16, 3, "uniform")
    bound = np.sqrt(3 / 16)
    assert np.abs(a).max() <= bound + 1e-6 and np.abs(a).max() > 0.95 * bound
    assert a.var() == pytest.approx(1 / 16, rel=0.05)
    assert not np.allclose(a, projection_matrix(576, 16, 3, "gaussian"))
