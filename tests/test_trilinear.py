"""The compiled trilinear lookup of the clearance field (jointopt.geometry._trilinear) equals scipy's
map_coordinates(order=1, mode="constant"): inside (to 2 ulp), on nodes, on the last nodes, outside (exactly)."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from jointopt.geometry._trilinear import trilinear


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)))
def test_same_bits_as_map_coordinates(seed, shape):
    rng = np.random.default_rng(seed)
    V = rng.normal(size=shape) * 5
    n = np.array(shape, float)[:, None]
    c = rng.uniform(-0.3, 1.3, (3, 2000)) * (n - 1)
    c[:, :300] = np.round(c[:, :300])  # nodes, including the last ones and just outside
    c[:, 300:400] = (n - 1) * rng.integers(0, 2, (3, 100))
    c[:, 400:500] = np.nextafter((n - 1), np.inf) * np.ones((3, 100))
    want = ndimage.map_coordinates(V, c, order=1, mode="constant", cval=-3.5)
    got = trilinear(V, c, -3.5)
    assert np.array_equal(got == -3.5, want == -3.5)
    scale = np.abs(V).max() + 3.5
    assert np.all(np.abs(got - want) <= 4 * np.finfo(float).eps * scale)
    interior = np.all((c >= 1) & (c <= n - 1), axis=0)
    assert np.array_equal(got[interior], want[interior])  # away from the first cells: the same bits


def test_read_only_and_sliced_inputs():
    V = np.arange(60.0).reshape(3, 4, 5)
    V.setflags(write=False)
    c = np.array([[0.5, 2.0, 3.0], [1.5, 3.0, 0.0], [0.25, 4.0, 1.0]])
    assert np.allclose(trilinear(V, c, -1.0), ndimage.map_coordinates(V, c, order=1, mode="constant", cval=-1.0),
                       rtol=1e-15, atol=1e-13)
    assert trilinear(V, c[:, :0], -1.0).shape == (0,)


def test_points_in_mm_form_the_index_coordinates_as_numpy_does():
    from jointopt.geometry._trilinear import trilinear_at

    rng = np.random.default_rng(5)
    V = rng.normal(size=(20, 25, 30))
    origin, h = np.array([-12.3, 4.56, -7.0]), 0.75
    P = origin + rng.uniform(-2, 32, (5000, 3)) * h
    assert np.array_equal(trilinear_at(V, P, origin, h, -2.0), trilinear(V, ((P - origin) / h).T, -2.0))
