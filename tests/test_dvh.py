"""Tests of the DVH metrics (jointopt.dose.dvh) on analytic dose distributions."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jointopt.dose.dvh import coin, cumulative_dvh, dose_at_volume, oar_metrics, target_metrics, volume_at_dose


def test_uniform_dose():
    d = np.full(1000, 7.0)
    m = target_metrics(d, 0.001, prescription_gy=7.0)
    assert m["V100"] == 100.0 and m["V150"] == 0.0 and m["V200"] == 0.0
    assert m["D90"] == 7.0 and m["D98"] == 7.0 and m["mean"] == pytest.approx(7.0)
    assert m["volume_cm3"] == pytest.approx(1.0)
    m = target_metrics(d, 0.001, prescription_gy=7.0000001)
    assert m["V100"] == 0.0


def test_linear_ramp_equal_voxels():
    d = np.arange(1, 101, dtype=float)  # 1 ... 100 Gy, 100 equal voxels
    rng = np.random.default_rng(0)
    d = rng.permutation(d)
    m = target_metrics(d, 0.5, prescription_gy=50.0)
    assert m["D90"] == 11.0  # hottest 90 voxels are 11..100 Gy
    assert m["D98"] == 3.0
    assert m["V100"] == pytest.approx(51.0)  # 50..100
    assert m["V150"] == pytest.approx(26.0)  # 75..100
    assert m["V200"] == pytest.approx(1.0)  # 100
    assert m["mean"] == pytest.approx(50.5)
    assert dose_at_volume(d, 0.5, percent=100) == 1.0
    assert dose_at_volume(d, 0.5, percent=1) == 100.0
    assert dose_at_volume(d, 0.5, percent=0.5) == 100.0
    assert dose_at_volume(d, 0.5, volume_cm3=5.0) == 91.0


def test_weighted_voxels():
    d = np.array([1.0, 10.0])
    w = np.array([9.0, 1.0])
    m = target_metrics(d, w, prescription_gy=5.0)
    assert m["V100"] == pytest.approx(10.0)
    assert m["D90"] == 1.0  # 90 % of the volume = 9 cm3, reached only with the cold voxel
    assert dose_at_volume(d, w, percent=10) == 10.0
    assert m["mean"] == pytest.approx(1.9)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.lists(st.integers(0, 50), min_size=1, max_size=30), st.lists(st.integers(1, 4), min_size=30, max_size=30),
       st.floats(1, 99))
def test_weights_equal_replication(doses, reps, x):
    """A voxel of weight k behaves like k voxels of weight 1."""
    d = np.array(doses, dtype=float)
    k = np.array(reps[: d.size])
    rep = np.repeat(d, k)
    assert dose_at_volume(d, k.astype(float), percent=x) == dose_at_volume(rep, 1.0, percent=x)
    assert volume_at_dose(d, k.astype(float), 20.0) == pytest.approx(volume_at_dose(rep, 1.0, 20.0))


def test_oar_d2cc_known_distribution():
    d = np.arange(1, 101, dtype=float)[::-1].copy()  # 100 voxels of 0.1 cc = 10 cc
    m = oar_metrics(d, 0.1, d2cc_limit_gy=85.0)
    assert m["D2cc"] == 81.0  # hottest 2 cc = 20 voxels 81..100
    assert m["D1cc"] == 91.0
    assert m["D0.1cc"] == 100.0
    assert m["within_limit"] is True and m["d2cc_limit_gy"] == 85.0
    assert not (m["D2cc_undersized"] or m["D1cc_undersized"] or m["D0.1cc_undersized"])
    assert m["volume_cm3"] == pytest.approx(10.0) and m["max"] == 100.0
    assert oar_metrics(d, 0.1, d2cc_limit_gy=81.0)["within_limit"] is True  # inclusive
    assert oar_metrics(d, 0.1, d2cc_limit_gy=80.99)["within_limit"] is False
    # D2cc = dose where the hottest-first accumulated volume first reaches 2 cc, independent of voxel order
    assert oar_metrics(np.random.default_rng(1).permutation(d), 0.1, 1.0)["D2cc"] == 81.0


def test_oar_smaller_than_2cc():
    d = np.array([3.0, 5.0, 4.0, 9.0, 6.0])  # 5 voxels x 0.3 cc = 1.5 cc
    m = oar_metrics(d, 0.3, d2cc_limit_gy=4.0)
    assert m["D2cc_undersized"] is True and m["D2cc"] == 3.0  # the organ's minimum dose
    assert m["D1cc_undersized"] is False and m["D1cc"] == 4.0  # hottest 4 voxels (9, 6, 5, 4 Gy) = 1.2 cc
    assert m["D0.1cc_undersized"] is False and m["D0.1cc"] == 9.0
    assert m["within_limit"] is True  # 3 Gy <= 4 Gy
    assert oar_metrics(d, 0.4, 4.0)["D2cc_undersized"] is False  # exactly 2 cc
    assert oar_metrics(d, 0.4, 4.0)["D2cc"] == 3.0


def test_coin():
    rx = 7.0
    t = np.full(50, 8.0)
    body = np.full(200, 3.0)
    assert coin(t, 0.1, body, 0.1, rx) == pytest.approx(1.0)
    assert coin(t, 0.1, np.zeros(0), 0.1, rx) == pytest.approx(1.0)  # empty body sample
    t2 = np.concatenate([np.full(25, 8.0), np.full(25, 2.0)])
    body2 = np.concatenate([np.full(25, 9.0), np.full(175, 1.0)])
    # V_T = 5, V_T,ref = 2.5, V_ref = 2.5 + 2.5  ->  0.5 * 0.5
    assert coin(t2, 0.1, body2, 0.1, rx) == pytest.approx(0.25)
    # body voxels of different size
    assert coin(t2, 0.1, body2, 0.2, rx) == pytest.approx(0.5 * 2.5 / 7.5)
    assert coin(np.zeros(10), 1.0, np.zeros(10), 1.0, rx) == 0.0


def test_cumulative_dvh():
    d = np.arange(1, 101, dtype=float)
    axis, vol = cumulative_dvh(d, 0.1)
    assert axis[0] == 0.0 and axis[-1] == 100.0 and axis.size == 501
    assert vol[0] == 100.0 and vol[-1] == pytest.approx(1.0)
    assert np.all(np.diff(vol) <= 0)
    axis, vol = cumulative_dvh(d, 0.1, dose_bins_gy=[0, 50, 50.5, 100, 101])
    np.testing.assert_allclose(vol, [100, 51, 50, 1, 0])
    for x in (0, 10.5, 33, 99.9):
        assert cumulative_dvh(d, 0.1, [x])[1][0] == pytest.approx(volume_at_dose(d, 0.1, x))


def test_validation():
    with pytest.raises(ValueError):
        target_metrics(np.zeros(0), 1.0, 1.0)
    with pytest.raises(ValueError):
        target_metrics(np.ones(3), [1.0, 2.0], 1.0)
    with pytest.raises(ValueError):
        target_metrics(np.ones(3), -1.0, 1.0)
    with pytest.raises(ValueError):
        target_metrics(np.ones(3), 1.0, 0.0)
    with pytest.raises(ValueError):
        oar_metrics(np.array([np.nan]), 1.0, 1.0)
    with pytest.raises(ValueError):
        dose_at_volume(np.ones(3), 1.0)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log2n=st.integers(4, 15))
def test_mean_dose_does_not_depend_on_the_points_order(seed, log2n):
    """The volume-weighted mean is an exact sum (math.fsum): the same bits in any order of the points, so on any
    number of BLAS threads (np.dot's sum followed OpenBLAS's split and differed in the last bit between one and
    two cores on gyn1). Equal voxels of 1/8 cm^3 and 2^k points keep the total itself exact in any order."""
    rng = np.random.default_rng(seed)
    d = rng.gamma(2.0, 4.0, 2 ** log2n)
    m = target_metrics(d, 0.125, 7.0)["mean"]
    for _ in range(3):
        p = rng.permutation(len(d))
        assert target_metrics(d[p], 0.125, 7.0)["mean"] == m
    assert m == math.fsum(d * 0.125) / (0.125 * len(d))
