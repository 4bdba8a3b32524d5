"""IT2 fuzzy inference (paper 002 eq. 10-14) against independent references:
a per-rule loop written from the equations, a brute force over every vertex of
the firing box, the textbook KM iteration, and pyit2fls."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyit2fls import pyit2fls as p2

from services.fuzzy_servo.it2fls import (IT2FLS, it2_gaussian_bounds, km_brute_force, km_iterative,
                                         km_type_reduce)


def eq11_by_hand(x: float, m1: float, m2: float, sigma: float) -> tuple[float, float]:
    g = lambda m: math.exp(-0.5 * ((x - m) / sigma) ** 2)  # noqa: E731
    upper = g(m1) if x < m1 else (1.0 if x <= m2 else g(m2))
    lower = g(m2) if x <= 0.5 * (m1 + m2) else g(m1)
    return lower, upper


def random_firing(rng, n):
    lower = rng.random(n) * rng.random(n)
    upper = lower + rng.random(n) * (1.0 - lower)
    return lower, upper


def test_membership_bounds_match_eq11_and_pyit2fls():
    rng = np.random.default_rng(1)
    for _ in range(300):
        m1 = rng.uniform(-1, 1)
        m2 = m1 + rng.uniform(0, 0.6)
        sigma = rng.uniform(0.05, 0.8)
        x = rng.uniform(-2, 2, 16)
        lower, upper = it2_gaussian_bounds(x, m1, m2, sigma)
        assert np.all(lower >= 0) and np.all(lower <= upper + 1e-15) and np.all(upper <= 1.0)
        for xi, lo, up in zip(x, lower, upper):
            ref_lo, ref_up = eq11_by_hand(float(xi), m1, m2, sigma)
            assert lo == pytest.approx(ref_lo, abs=1e-14) and up == pytest.approx(ref_up, abs=1e-14)
        np.testing.assert_allclose(upper, p2.gauss_uncert_mean_umf(x, [m1, m2, sigma, 1.0]), atol=1e-14)
        np.testing.assert_allclose(lower, p2.gauss_uncert_mean_lmf(x, [m1, m2, sigma, 1.0]), atol=1e-14)


def test_membership_shape():
    # Inside the uncertain mean the upper bound is 1; with no uncertainty the bounds coincide.
    lower, upper = it2_gaussian_bounds(np.array([0.1, 0.2, 0.3]), 0.1, 0.3, 0.2)
    assert np.all(upper == 1.0) and lower[1] < 1.0
    lower, upper = it2_gaussian_bounds(np.linspace(-1, 1, 11), 0.25, 0.25, 0.3)
    np.testing.assert_array_equal(lower, upper)
    # The footprint of uncertainty widens with the spread of the mean.
    narrow = it2_gaussian_bounds(0.7, 0.0, 0.1, 0.3)
    wide = it2_gaussian_bounds(0.7, -0.2, 0.3, 0.3)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 11])
def test_km_matches_brute_force_over_all_vertices(n):
    rng = np.random.default_rng(n)
    for trial in range(120):
        lower, upper = random_firing(rng, n)
        if trial % 4 == 0:
            lower[rng.random(n) < 0.5] = 0.0          # lower firings that underflowed
        a = rng.uniform(-1, 1, n)
        if trial % 5 == 0:
            a = np.round(a, 1)                           # tied consequents
        order = np.argsort(a, kind="stable")
        u_l, u_r, sw_l, sw_r, defined = km_type_reduce(lower[order][None], upper[order][None], a[order][None])
        ref_l, ref_r = km_brute_force(lower, upper, a)
        assert defined[0]
        assert u_l[0] == pytest.approx(ref_l, abs=1e-12) and u_r[0] == pytest.approx(ref_r, abs=1e-12)
        it_l, it_r = km_iterative(lower, upper, a)
        assert it_l == pytest.approx(ref_l, abs=1e-12) and it_r == pytest.approx(ref_r, abs=1e-12)
        # The switch points satisfy KM's characterisation a_L <= u_L <= a_{L+1}, a_R <= u_R <= a_{R+1}.
        a_sorted = a[order]
        ext = np.concatenate(([-np.inf], a_sorted, [np.inf]))
        assert ext[sw_l[0]] <= u_l[0] + 1e-12 and u_l[0] <= ext[sw_l[0] + 1] + 1e-12
        assert ext[sw_r[0]] <= u_r[0] + 1e-12 and u_r[0] <= ext[sw_r[0] + 1] + 1e-12


def test_km_nothing_fires_is_undefined_and_neutral():
    zeros = np.zeros((1, 4))
    u_l, u_r, _, _, defined = km_type_reduce(zeros, zeros, np.array([[-1.0, 0.0, 0.5, 1.0]]))
    assert not defined[0] and u_l[0] == 0.0 and u_r[0] == 0.0


def fls_5x5(rng, outputs=4):
    centers = [[-1.0, -0.5, 0.0, 0.5, 1.0], [-1.0, -0.5, 0.0, 0.5, 1.0]]
    spreads = [list(rng.uniform(0.0, 0.2, 5)) for _ in range(2)]
    sigmas = [list(rng.uniform(0.15, 0.4, 5)) for _ in range(2)]
    return IT2FLS(centers, spreads, sigmas, rng.uniform(-1, 1, (25, outputs))), centers, spreads, sigmas


def test_inference_matches_per_rule_loop_and_vertex_brute_force():
    rng = np.random.default_rng(7)
    fls, centers, spreads, sigmas = fls_5x5(rng)
    for _ in range(40):
        x = rng.uniform(-1, 1, 2)
        # eq. 10-12 written out rule by rule, independently of the vectorised code
        f_lo, f_up = [], []
        for i0 in range(5):
            for i1 in range(5):
                lo = up = 1.0
                for j, i in ((0, i0), (1, i1)):
                    c, s, g = centers[j][i], spreads[j][i], sigmas[j][i]
                    l_, u_ = eq11_by_hand(float(x[j]), c - s / 2, c + s / 2, g)
                    lo, up = lo * l_, up * u_
                f_lo.append(lo)
                f_up.append(up)
        got_lo, got_up = fls.firing(x)
        np.testing.assert_allclose(got_lo, f_lo, rtol=1e-12)
        np.testing.assert_allclose(got_up, f_up, rtol=1e-12)
        result = fls.infer(x, switch_points=True)
        for d in range(4):
            a = fls.consequents[:, d]
            ref_l, ref_r = \
                km_iterative(np.array(f_lo), np.array(f_up), a)
            assert result.u_left[d] == pytest.approx(ref_l, abs=1e-12)
            assert result.u_right[d] == pytest.approx(ref_r, abs=1e-12)
            assert result.output[d] == pytest.approx(0.5 * (ref_l + ref_r), abs=1e-12)  # eq. 14
        fast = fls.infer(x)
        np.testing.assert_array_equal(fast.output, result.output)


def test_inference_vertex_brute_force_on_a_small_rule_base():
    # 3 x 3 = 9 rules: the 2^9 vertices of the firing box are enumerated exhaustively.
    rng = np.random.default_rng(3)
    c = [-1.0, 0.0, 1.0]
    fls = IT2FLS([c, c], [[0.1, 0.2, 0.1]] * 2, [[0.4, 0.3, 0.4]] * 2, rng.uniform(-1, 1, (9, 3)))
    for _ in range(60):
        x = rng.uniform(-1, 1, 2)
        r = fls.infer(x, switch_points=True)
        for d in range(3):
            ref_l, ref_r = km_brute_force(r.f_lower, r.f_upper, fls.consequents[:, d])
            assert r.u_left[d] == pytest.approx(ref_l, abs=1e-12)
            assert r.u_right[d] == pytest.approx(ref_r, abs=1e-12)


def test_inference_matches_pyit2fls_km():
    rng = np.random.default_rng(11)
    fls, *_ = fls_5x5(rng)
    for _ in range(50):
        x = rng.uniform(-1, 1, 2)
        r = fls.infer(x)
        for d in range(4):
            a = fls.consequents[:, d]
            l, rr = p2.KM_algorithm(np.column_stack((a, a, r.f_lower, r.f_upper)))
            assert r.output[d] == pytest.approx(0.5 * (l + rr), abs=1e-9)


def test_inputs_outside_the_universe_are_clipped():
    rng = np.random.default_rng(5)
    fls, *_ = fls_5x5(rng)
    np.testing.assert_array_equal(fls(np.array([5.0, -9.0])), fls(np.array([1.0, -1.0])))


def test_a_rule_base_that_steers_toward_the_target():
    # Consequent = the centre of the rule's first-input set: the output follows input 0.
    c = [-1.0, -0.5, 0.0, 0.5, 1.0]
    a = np.repeat(c, 5)[:, None]
    fls = IT2FLS([c, c], [[0.1] * 5] * 2, [[0.25] * 5] * 2, a)
    outs = [fls(np.array([x, 0.3]))[0] for x in np.linspace(-1, 1, 21)]
    assert np.all(np.diff(outs) > 0) and outs[0] < -0.8 and outs[-1] > 0.8
    assert abs(fls(np.array([0.0, -0.7]))[0]) < 1e-12


def test_bad_rule_bases_are_refused_clearly():
    c = [-1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="shape"):
        IT2FLS([c, c], [[0.1] * 3] * 2, [[0.3] * 3] * 2, np.zeros((8, 4)))
    with pytest.raises(ValueError, match="finite"):
        IT2FLS([c, c], [[0.1] * 3] * 2, [[0.3] * 3] * 2, np.full((9, 4), np.nan))
    with pytest.raises(ValueError, match="sigma"):
        IT2FLS([c, c], [[0.1] * 3] * 2, [[0.0] * 3] * 2, np.zeros((9, 4)))
    with pytest.raises(ValueError, match="underflow"):
        IT2FLS([c, c], [[0.0] * 3] * 2, [[0.01] * 3] * 2, np.zeros((9, 4)))
