"""Correctly rounded, order-independent sums (``kernels/exact.py``): against math.fsum,
in any order and split across 'ranks', with non-finite terms too."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpigran.kernels.exact import ACC_LEN, acc_add, exact_partials, exact_sum

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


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


def test_many_non_finite_terms_stay_inside_the_accumulator():
    """Each NaN used to become a partial of its own: 71 of them wrote past the
    accumulator (a heap corruption in compiled code). Run in Python, where an index past
    the end raises."""
    acc = np.zeros(ACC_LEN)
    for x in [np.nan, np.inf, 1.0, -np.inf] * 500:
        acc_add.py_func(acc, x)
    assert acc[0] == 1 and acc[1] == 500.0 and np.isnan(acc[-1])
    assert np.isnan(exact_sum(np.full(10000, np.nan)))
    assert exact_sum(np.full(10000, np.inf)) == np.inf
