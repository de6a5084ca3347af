"""Correctly rounded sums, independent of summation order.

Every global float sum that feeds the dynamics or the output must give the same bits
on any number of ranks. A sum here keeps Shewchuk's non-overlapping partials (the
algorithm of CPython's ``math.fsum``): their exact sum is the exact sum of all terms
added, so partials from several ranks can be concatenated and rounded once.

How many partials a sum needs is not bounded by the ~40 the double range would allow
at 53 bits each: a partial can be a few bits wide, and terms spread over hundreds of
binades make hundreds of them (the kinetic energies of a relaxed 192x192 packing, where
damped rattlers reach 1e-270, needed 71 in storage order and 247 in increasing order).
So the partials live in an array that doubles when full, as CPython's list does. A
fixed array of 72 wrote past its end there: wrong sums, then a heap corruption.

NaN and infinite terms are summed apart, in IEEE arithmetic (order-independent: NaN if
any term is NaN or infinities of both signs came, else the infinity); a NaN would
otherwise make a partial of its own at every addition (x - x is NaN, never 0). Finite
terms whose running partial sums leave the doubles (|sum| near 1.8e308, where
math.fsum raises) are outside the contract.
"""
import numpy as np
from numba import njit

_START = 64


@njit(cache=True)
def _accumulate(a):
    """(partials in increasing magnitude, their number, IEEE sum of the non-finite
    terms) of the terms ``a``."""
    p = np.empty(_START)
    n = 0
    special = 0.0
    for k in range(a.size):
        x = a[k]
        if not (x - x == 0.0):
            special += x
            continue
        i = 0
        for j in range(n):
            y = p[j]
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo != 0.0:
                p[i] = lo
                i += 1
            x = hi
        n = i
        if x != 0.0:
            if i == p.size:
                q = np.empty(2 * p.size)
                q[:i] = p[:i]
                p = q
            p[i] = x
            n = i + 1
    return p, n, special


@njit(cache=True)
def _round(p, n):
    """The correctly rounded (half-even) value of the exact sum of the partials
    ``p[:n]``, as math.fsum."""
    if n == 0:
        return 0.0
    n -= 1
    hi = p[n]
    lo = 0.0
    while n > 0:
        x = hi
        n -= 1
        y = p[n]
        hi = x + y
        yr = hi - x
        lo = y - yr
        if lo != 0.0:
            break
    if n > 0 and ((lo < 0.0 and p[n - 1] < 0.0) or (lo > 0.0 and p[n - 1] > 0.0)):
        y = lo * 2.0
        x = hi + y
        yr = x - hi
        if y == yr:
            hi = x
    return hi


@njit(cache=True)
def exact_sum(a):
    p, n, special = _accumulate(a)
    if special != 0.0:        # NaN != 0 too
        return special
    return _round(p, n)


@njit(cache=True)
def exact_partials(a):
    """Partials of the exact sum of ``a`` (to combine across ranks); the non-finite
    part, if any, as one more."""
    p, n, special = _accumulate(a)
    if special != 0.0:        # NaN != 0 too
        out = np.empty(n + 1)
        out[:n] = p[:n]
        out[n] = special
        return out
    return p[:n].copy()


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

