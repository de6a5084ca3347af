"""Correctly rounded sums, independent of summation order.

Every global float sum that feeds the dynamics or the output must give the same bits
on any number of ranks. An accumulator here holds Shewchuk's non-overlapping partials
(the algorithm of CPython's ``math.fsum``): their exact sum is the exact sum of all terms
added, so partials from several ranks can be concatenated and rounded once.

Layout of an accumulator: a float64 array, ``acc[0]`` the number of partials, then the
partials in increasing magnitude. Non-overlapping doubles number at most ~40, so
``ACC_LEN`` leaves ample room.
"""
import numpy as np
from numba import njit

ACC_LEN = 72


@njit(cache=True)
def acc_new():
    return np.zeros(ACC_LEN)


@njit(cache=True)
def acc_clear(acc):
    acc[0] = 0.0


@njit(cache=True, inline="always")
def acc_add(acc, x):
    n = int(acc[0])
    i = 0
    for j in range(n):
        y = acc[1 + j]
        if abs(x) < abs(y):
            x, y = y, x
        hi = x + y
        lo = y - (hi - x)
        if lo != 0.0:
            acc[1 + i] = lo
            i += 1
        x = hi
    acc[1 + i] = x
    acc[0] = i + 1


@njit(cache=True)
def acc_merge(acc, other):
    for j in range(int(other[0])):
        acc_add(acc, other[1 + j])


@njit(cache=True)
def acc_value(acc):
    """The correctly rounded (half-even) value of the exact sum, as math.fsum."""
    n = int(acc[0])
    if n == 0:
        return 0.0
    n -= 1
    hi = acc[1 + n]
    lo = 0.0
    while n > 0:
        x = hi
        n -= 1
        y = acc[1 + n]
        hi = x + y
        yr = hi - x
        lo = y - yr
        if lo != 0.0:
            break
    if n > 0 and ((lo < 0.0 and acc[n] < 0.0) or (lo > 0.0 and acc[n] > 0.0)):
        y = lo * 2.0
        x = hi + y
        yr = x - hi
        if y == yr:
            hi = x
    return hi


@njit(cache=True)
def exact_sum(a):
    acc = acc_new()
    for x in a:
        acc_add(acc, x)
    return acc_value(acc)


@njit(cache=True)
def exact_partials(a):
    """Partials of the exact sum of ``a`` (to combine across ranks)."""
    acc = acc_new()
    for x in a:
        acc_add(acc, x)
    return acc[1:1 + int(acc[0])].copy()
