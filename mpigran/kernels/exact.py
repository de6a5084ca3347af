"""Correctly rounded sums, independent of summation order.

Every global float sum that feeds the dynamics or the output must give the same bits
on any number of ranks. An accumulator here holds Shewchuk's non-overlapping partials
(the algorithm of CPython's ``math.fsum``): their exact sum is the exact sum of all terms
added, so partials from several ranks can be concatenated and rounded once.

Layout of an accumulator: a float64 array, ``acc[0]`` the number of partials, then the
partials in increasing magnitude, and in the last slot the IEEE sum of the non-finite
terms (0 while there is none). Non-overlapping finite doubles number at most ~40, so
``ACC_LEN`` leaves ample room; a NaN or an infinity would make a partial of its own at
every addition (x - x is NaN, never 0), so it goes to the last slot instead: NaN if any
term is NaN or infinities of both signs came, else the infinity — the same whatever the
order. (A run of NaN terms used to write past the accumulator.)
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
    acc[ACC_LEN - 1] = 0.0


@njit(cache=True, inline="always")
def acc_add(acc, x):
    if not (x - x == 0.0):
        # NaN or infinite: their IEEE sum is order-independent
        acc[ACC_LEN - 1] += x
        return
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
    if other[ACC_LEN - 1] != 0.0:
        acc_add(acc, other[ACC_LEN - 1])


@njit(cache=True)
def acc_value(acc):
    """The correctly rounded (half-even) value of the exact sum, as math.fsum (NaN where
    math.fsum would raise: infinities of both signs)."""
    if acc[ACC_LEN - 1] != 0.0:
        return acc[ACC_LEN - 1]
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
    """Partials of the exact sum of ``a`` (to combine across ranks); the non-finite
    part, if any, as one more."""
    acc = acc_new()
    for x in a:
        acc_add(acc, x)
    n = int(acc[0])
    if acc[ACC_LEN - 1] != 0.0:
        acc[1 + n] = acc[ACC_LEN - 1]
        n += 1
    return acc[1:1 + n].copy()


# ---- a two-word fixed-point accumulator, for the wall forces summed every step -------
#
# A term's magnitude is split into h = floor(|v| 2^16) (an int64 while |v| < 2^46) and
# the exact rest r in [0, 2^-16), kept as round(r 2^78) <= 2^62; both are added with the
# term's sign, and lo is kept in [0, 2^62) by carrying into hi (2^62 units of lo are
# one unit of hi). Integer addition is associative, so the total is the same
# whatever the order and the grouping of the terms (across ranks too); it is exact up to
# the 2^-78 ~ 3e-24 quantum of lo. Cheaper than Shewchuk's partials for the few hundred
# wall contacts of every step. Layout: int64[3] = (hi, lo, bad), ``bad`` counting
# non-finite or out-of-range terms (the value is then NaN).

FIX_HI = 2.0 ** 16
FIX_LO = 2.0 ** 78
FIX_CARRY = np.int64(1) << np.int64(62)
FIX_LIMIT = 2.0 ** 46
FIX_LEN = 3


@njit(cache=True, error_model="numpy", inline="always")
def fix_add(acc, v):
    if not (abs(v) < FIX_LIMIT):
        acc[2] += 1
        return
    a = abs(v)
    h = np.floor(a * FIX_HI)
    # exact: h 2^-16 lies within 2^-16 below a, in a's binade (Sterbenz), or is 0
    r = a - h / FIX_HI
    lo = np.int64(np.rint(r * FIX_LO))
    if v < 0.0:
        acc[0] -= np.int64(h)
        acc[1] -= lo
        if acc[1] < 0:
            acc[1] += FIX_CARRY
            acc[0] -= 1
    else:
        acc[0] += np.int64(h)
        acc[1] += lo
        if acc[1] >= FIX_CARRY:
            acc[1] -= FIX_CARRY
            acc[0] += 1


@njit(cache=True)
def fix_merge(acc, other):
    acc[0] += other[0]
    acc[2] += other[2]
    acc[1] += other[1] - FIX_CARRY   # both < 2^62: no overflow on the way
    if acc[1] >= 0:
        acc[0] += 1
    else:
        acc[1] += FIX_CARRY


@njit(cache=True)
def fix_value(acc):
    if acc[2] != 0:
        return np.nan
    return acc[0] / FIX_HI + acc[1] / FIX_LO


@njit(cache=True)
def fix_merge_ranks(parts, Wst, cfx, cfy):
    """Merge every rank's fixed-point wall accumulators (``parts[r, 2 side + c]``) and
    set each wall's force columns ``cfx``, ``cfy`` in ``Wst`` from the exact totals."""
    tot = np.zeros(parts.shape[1:], np.int64)
    for r in range(parts.shape[0]):
        for a in range(parts.shape[1]):
            fix_merge(tot[a], parts[r, a])
    for side in range(Wst.shape[0]):
        Wst[side, cfx] = fix_value(tot[2 * side])
        Wst[side, cfy] = fix_value(tot[2 * side + 1])

