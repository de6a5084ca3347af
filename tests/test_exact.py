"""Correctly rounded, order-independent sums (``kernels/exact.py``): against math.fsum,
in any order and split across 'ranks', with non-finite terms too."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpigran.kernels.exact import _accumulate, exact_partials, exact_sum

# magnitudes up to 1e300: 60 of them never take a running sum out of the doubles (an
# intermediate overflow near 1.8e308 is outside the contract, as math.fsum raises there)
finite = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False,
                   allow_infinity=False, width=64)


@settings(max_examples=300, deadline=None)
@given(st.lists(finite, min_size=0, max_size=60), st.randoms(use_true_random=False),
       st.integers(min_value=1, max_value=5))
def test_equals_fsum_in_any_order_and_split(terms, rnd, parts):
    try:
        ref = math.fsum(terms)
    except OverflowError:          # fsum raises where the exact sum leaves the doubles
        return
    a = np.array(terms, float)
    assert exact_sum(a) == ref
    rnd.shuffle(terms)
    b = np.array(terms, float)
    cuts = sorted(rnd.randrange(0, len(terms) + 1) for _ in range(parts - 1))
    chunks = np.split(b, cuts)
    merged = np.concatenate([exact_partials(c) for c in chunks]) if chunks else b
    assert exact_sum(merged) == ref


def test_a_zero_sum_is_positive_zero_as_fsum():
    """math.fsum keeps no zero partial: terms of -0.0 alone sum to +0.0, on any split."""
    for terms in ([-0.0], [-0.0, -0.0], [1.5, -1.5], [-0.0, 0.0]):
        a = np.array(terms)
        for got in (exact_sum(a),
                    exact_sum(np.concatenate([exact_partials(a[:1]), exact_partials(a[1:])]))):
            assert got == 0.0 and math.copysign(1.0, got) == math.copysign(1.0, math.fsum(terms))


def test_terms_spanning_the_whole_range():
    a = np.array([1e308, 1.0, -1e308, 1e-300, 5e-324, 2.0 ** -60, 1.0])
    assert exact_sum(a) == math.fsum(a) == 2.0 + 2.0 ** -60


@pytest.mark.parametrize("terms, expect", [
    ([1.0, np.nan, 2.0], "nan"),
    ([np.inf, 1.0, 2.0], np.inf),
    ([-np.inf, 1e300, -3.0], -np.inf),
    ([np.inf, -np.inf, 1.0], "nan"),
])
def test_non_finite_terms(terms, expect):
    for order in (terms, terms[::-1]):
        got = exact_sum(np.array(order))
        assert (np.isnan(got) if expect == "nan" else got == expect), (order, got)
        parts = [exact_partials(np.array(order[:1])), exact_partials(np.array(order[1:]))]
        got = exact_sum(np.concatenate(parts))
        assert (np.isnan(got) if expect == "nan" else got == expect), (order, got)


def test_many_non_finite_terms_take_no_partials():
    """Each NaN used to become a partial of its own: 71 of them wrote past a fixed
    accumulator (a heap corruption in compiled code). Run in Python, where an index past
    the end raises."""
    p, n, special = _accumulate.py_func(np.array([np.nan, np.inf, 1.0, -np.inf] * 500))
    assert n == 1 and p[0] == 500.0 and np.isnan(special)
    assert np.isnan(exact_sum(np.full(10000, np.nan)))
    assert exact_sum(np.full(10000, np.inf)) == np.inf


def _wide_terms(n, seed):
    """Positive terms spread evenly over the binades 2^-1070..2^-80, as the kinetic
    energies of damped rattlers are in a long relaxation."""
    rng = np.random.default_rng(seed)
    return (1.0 + rng.random(n)) * np.exp2(-rng.uniform(80.0, 1070.0, n))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_terms_over_hundreds_of_binades_need_hundreds_of_partials(seed):
    """In increasing order such terms keep hundreds of partials alive (each a few bits
    wide), far more than the ~40 the double range allows at 53 bits each: the sum must
    still be math.fsum's, in any order and split into 'ranks'. (A fixed accumulator of
    72 returned one partial as the sum, then corrupted the heap.)"""
    a = np.sort(_wide_terms(3000, seed))
    ref = math.fsum(a)
    p, n, _ = _accumulate.py_func(a)          # Python indexing: no write past the end
    assert n > 72
    assert exact_sum(a) == ref
    assert exact_sum(a[::-1]) == ref
    chunks = np.array_split(a, 7)
    assert exact_sum(np.concatenate([exact_partials(c) for c in chunks])) == ref
    merged = np.concatenate([exact_partials(c) for c in chunks[::-1]])
    assert exact_sum(merged) == ref
