"""Physics of the engine against the contact law of SPEC §1 and the tolerances of SPEC §7.

Every tolerance below is derived in the comment next to it (from the equations, the
discretisation or floating-point rounding); none is a number copied from a run.

Conventions used throughout (SPEC §1): for a pair (a, b), a the lower id,
n = (r_a - r_b)/d, t = (-n_y, n_x), force on a = F_n n + F_t t, on b the opposite;
torque on a is -R_a F_t and on b -R_b F_t. Rows of the engine's arrays are in memory
order, which every neighbour-list rebuild permutes, so grains are always looked up by id.
"""
import math

import numpy as np
import pytest
from numba import njit

from mpigran.engine import Engine, collision_time
from mpigran.kernels import layout as K
from mpigran.state import make_grains
from mpigran.walls import Walls

EPS = np.finfo(float).eps
WALL_ID0 = 100_000          # wall ids, distinct from grain ids 0..n-1
KEY = np.int64(1) << np.int64(32)   # pair key lo * KEY + hi


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def make_engine(x, y, r, *, L, dt, vx=None, vy=None, w=None, m=None, kn=1.0, ks=0.0,
                gamma=1.0, mu=0.0, skin=0.2, clamp=False, y_bottom=0.0, y_top=50.0,
                wall_diameter=1.0):
    n = len(x)
    z = np.zeros(n)
    vx = z if vx is None else np.asarray(vx, float)
    vy = z if vy is None else np.asarray(vy, float)
    w = z if w is None else np.asarray(w, float)
    m = np.ones(n) if m is None else np.asarray(m, float)
    g = make_grains(np.arange(n), np.asarray(x, float), np.asarray(y, float), vx, vy, w,
                    np.asarray(r, float), m)
    walls = Walls.regular(L, y_bottom, y_top, wall_diameter, WALL_ID0, 1.0)
    return Engine(g, walls, L, kn, ks, gamma, mu, dt, skin, clamp_attraction=clamp)


def rows(e):
    """Memory row of every grain id (ids are 0..n-1)."""
    g = e.grains
    out = np.empty(g.n_own, np.int64)
    out[g.ids[:g.n_own]] = np.arange(g.n_own)
    return out


def by_id(e):
    """(G, F) rows sorted by grain id (copies)."""
    r = rows(e)
    return e.grains.G[r].copy(), e.F[r].copy()


def wall_centres(e):
    w = e.walls
    return w.gx + w.state[w.side, K.WOFF], w.state[w.side, K.WY].copy()


@njit(cache=True)
def _brute_pairs(x, y, r, L):
    """All overlapping pairs (i < j), minimum image in x: O(N^2), no list, no cells."""
    n = x.size
    out = np.empty(8 * n + 16, np.int64)
    m = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[i] - x[j]
            dx -= L * np.rint(dx / L)
            dy = y[i] - y[j]
            rs = r[i] + r[j]
            if dx * dx + dy * dy < rs * rs:
                if m == out.size:
                    new = np.empty(2 * out.size, np.int64)
                    new[:m] = out[:m]
                    out = new
                out[m] = i * (1 << 32) + j
                m += 1
    return out[:m].copy()


@njit(cache=True)
def _brute_wall(x, y, r, wx, wy, rw, L):
    """All overlapping (grain index, wall grain index) contacts, keyed i * 2^32 + k."""
    n = x.size
    out = np.empty(4 * n + 16, np.int64)
    m = 0
    for i in range(n):
        for k in range(wx.size):
            dx = x[i] - wx[k]
            dx -= L * np.rint(dx / L)
            dy = y[i] - wy[k]
            rs = r[i] + rw
            if dx * dx + dy * dy < rs * rs:
                if m == out.size:
                    new = np.empty(2 * out.size, np.int64)
                    new[:m] = out[:m]
                    out = new
                out[m] = i * (1 << 32) + k
                m += 1
    return out[:m].copy()


def brute_contacts(G, L):
    """Keys (lo id * 2^32 + hi id) of all overlapping pairs; G sorted by id."""
    return _brute_pairs(G[:, K.X].copy(), G[:, K.Y].copy(), G[:, K.R].copy(), L)


@njit(cache=True)
def _elastic_energy(x, y, r, wx, wy, rw, L, kn):
    n = x.size
    e = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[i] - x[j]
            dx -= L * np.rint(dx / L)
            dy = y[i] - y[j]
            rs = r[i] + r[j]
            d2 = dx * dx + dy * dy
            if d2 < rs * rs:
                dl = rs - np.sqrt(d2)
                e += 0.5 * kn * dl * dl
        for k in range(wx.size):
            dx = x[i] - wx[k]
            dx -= L * np.rint(dx / L)
            dy = y[i] - wy[k]
            rs = r[i] + rw
            d2 = dx * dx + dy * dy
            if d2 < rs * rs:
                dl = rs - np.sqrt(d2)
                e += 0.5 * kn * dl * dl
    return e


def elastic_energy(G, L, walls_xy, rw, kn):
    """0.5 kn delta^2 over every grain-grain and grain-wall contact (brute force)."""
    wx, wy = walls_xy
    return _elastic_energy(G[:, K.X].copy(), G[:, K.Y].copy(), G[:, K.R].copy(), wx, wy,
                           rw, L, kn)


def force_scale(G, L, walls_xy, rw, kn, gamma, mu):
    """An upper bound of sum over contacts of |pair force| (both copies counted), and the
    largest number of contacts of one grain: the scale of the rounding of per-grain force
    sums. |F| <= (1 + mu)(kn delta + gamma m_eff |v_n|); the engine's dashpot sees
    half-step velocities, so the full-step |v_n| is doubled for margin."""
    keys = brute_contacts(G, L)
    i, j = keys // KEY, keys % KEY
    dx = G[i, K.X] - G[j, K.X]
    dx -= L * np.rint(dx / L)
    dy = G[i, K.Y] - G[j, K.Y]
    d = np.hypot(dx, dy)
    dl = G[i, K.R] + G[j, K.R] - d
    vn = np.abs(((G[i, K.VX] - G[j, K.VX]) * dx + (G[i, K.VY] - G[j, K.VY]) * dy) / d)
    meff = 1.0 / (G[i, K.IM] + G[j, K.IM])
    s = 2.0 * np.sum((1 + mu) * (kn * dl + 2 * gamma * meff * vn))
    deg = np.bincount(np.concatenate([i, j]), minlength=G.shape[0])
    wx, wy = walls_xy
    wk = _brute_wall(G[:, K.X].copy(), G[:, K.Y].copy(), G[:, K.R].copy(), wx, wy, rw, L)
    if wk.size:
        gi, k = wk // KEY, wk % KEY
        dx = G[gi, K.X] - wx[k]
        dx -= L * np.rint(dx / L)
        dy = G[gi, K.Y] - wy[k]
        d = np.hypot(dx, dy)
        dl = G[gi, K.R] + rw - d
        vn = np.abs((G[gi, K.VX] * dx + G[gi, K.VY] * dy) / d) + 1.0   # + wall speed bound
        s += np.sum((1 + mu) * (kn * dl + 2 * gamma * vn / G[gi, K.IM]))
        deg = deg + np.bincount(gi, minlength=G.shape[0])
    return s, int(deg.max()) if deg.size else 0


def hex_layer(ncol, nrow, pitch, y0, rng, rlo=0.4, rhi=0.55):
    """Grains on a periodic triangular lattice of pitch ``pitch`` (radii uniform in
    [rlo, rhi], so pairs with r_i + r_j > pitch start overlapped: a compressed packing).
    Even rows start exactly on the periodic seam x = 0."""
    L = ncol * pitch
    k = np.arange(ncol * nrow)
    row, col = k // ncol, k % ncol
    x = (col + 0.5 * (row % 2)) * pitch
    y = y0 + row * pitch * math.sqrt(3) / 2
    r = rng.uniform(rlo, rhi, k.size)
    return x, y, r, L


# ---------------------------------------------------------------------------------------
# 1, 2. normal restitution and contact duration (SPEC §1, §7)
# ---------------------------------------------------------------------------------------
# The dashpot sees v_{n+1/2} = v(t - dt/2) + O(dt^2). For the relative coordinate u with
# u'' = -w0^2 u - gamma u' (w0^2 = kn / m_eff), -gamma u'(t - dt/2) = -gamma u' +
# (gamma dt / 2) u'' = -gamma (1 + eps) u' - eps w0^2 u with eps = gamma dt / 2: to first
# order the integrated contact is an exact one with gamma' = gamma (1 + eps) and
# w0'^2 = w0^2 (1 + eps). Its restitution exp(-gamma' pi / (2 sqrt(w0'^2 - gamma'^2/4)))
# gives the first-order bias (pair at t_col/50: -1.6 %; wall at dt = 0.0475: -2.8 %, the
# two numbers SPEC §7 quotes).
def first_order_bias(dt, w02, gamma):
    eps = 0.5 * gamma * dt
    g1, w1 = gamma * (1 + eps), w02 * (1 + eps)
    e1 = math.exp(-g1 * math.pi / (2 * math.sqrt(w1 - 0.25 * g1 * g1)))
    e0 = math.exp(-gamma * math.pi / (2 * math.sqrt(w02 - 0.25 * gamma * gamma)))
    return e1 / e0 - 1.0


KN, GAMMA = 1.0, 1.0
V0, GAP0 = 0.1, 0.02
# The restitution of one impact is a sawtooth in the impact phase with one jump (where
# the number of contact steps changes: about 5 % for a pair and 7 % against a wall at
# t_col/50, proportional to dt). An average over N equally spaced phases (midpoint rule)
# is off the true phase average by at most jump / (2 N): 0.04 % (pair) and 0.06 % (wall)
# for N = 64 at t_col/50, small against the 1.6 % and 4.3 % biases.
NPHASE = 64


def impact(dt, frac, wall):
    """One head-on impact, the gap shortened by ``frac`` of one step's travel. Returns
    (e_n, number of steps at which the grains overlap, force after separation)."""
    L = 20.0
    if wall:
        # a grain falling straight onto one wall grain (exactly above its centre)
        walls = Walls.regular(L, 0.0, 50.0, 1.0, WALL_ID0, 1.0)
        xw = walls.gx[10]
        y0 = 0.5 + 0.5 + GAP0 + frac * V0 * dt
        e = make_engine([xw], [y0], [0.5], vy=[-V0], L=L, dt=dt, kn=KN, gamma=GAMMA)

        def gap(G):
            return math.hypot(G[0, K.X] - xw, G[0, K.Y] - 0.0) - 1.0

        def vrel(G):
            return G[0, K.VY]
    else:
        x = [8.0, 9.0 + GAP0 + frac * V0 * dt]
        e = make_engine(x, [25.0, 25.0], [0.5, 0.5], vx=[0.5 * V0, -0.5 * V0], L=L, dt=dt,
                        kn=KN, gamma=GAMMA)

        def gap(G):
            return (G[1, K.X] - G[0, K.X]) - 1.0

        def vrel(G):
            return G[1, K.VX] - G[0, K.VX]
    v_before = vrel(by_id(e)[0])
    overlap_steps = 0
    seen = False
    for _ in range(100000):
        e.advance(1)
        G, F = by_id(e)
        if gap(G) < 0:
            overlap_steps += 1
            seen = True
        elif seen:
            break
    e.advance(2)
    G, F = by_id(e)
    return -vrel(G) / v_before, overlap_steps, np.abs(F[:, [K.FX, K.FY]]).max()


_IMPACTS = {}


def phase_average(dt, wall):
    key = (dt, wall)
    if key not in _IMPACTS:
        res = [impact(dt, (p + 0.5) / NPHASE, wall) for p in range(NPHASE)]
        en = np.array([a for a, _, _ in res])
        steps = np.array([b for _, b, _ in res])
        fmax = max(c for _, _, c in res)
        _IMPACTS[key] = (en, steps, fmax)
    return _IMPACTS[key]


def bias(dt, wall):
    meff = 1.0 if wall else 0.5
    tc = collision_time(KN, GAMMA, meff)
    return phase_average(dt, wall)[0].mean() / math.exp(-GAMMA * tc / 2) - 1.0


TC_PAIR = collision_time(KN, GAMMA, 0.5)
TC_WALL = collision_time(KN, GAMMA, 1.0)


def test_collision_time_formula():
    # SPEC §1: t_col = pi (2 kn/m - gamma^2/4)^(-1/2) for two equal grains of mass m
    assert collision_time(1.0, 1.0, 0.5) == pytest.approx(math.pi / math.sqrt(2 - 0.25), 1e-14)
    assert math.exp(-TC_PAIR / 2) == pytest.approx(0.305, abs=5e-4)   # the paper's e_n


def test_pair_restitution_within_1pct_at_tcol_100():
    en, _, fmax = phase_average(TC_PAIR / 100, wall=False)
    assert fmax == 0.0                      # measured after the contact has opened
    assert abs(bias(TC_PAIR / 100, False)) < 0.01


@pytest.mark.parametrize("wall", [False, True], ids=["pair", "wall"])
def test_restitution_error_is_first_order_in_dt(wall):
    """The phase-averaged bias halves with dt. With the phase-average error bounded by
    jump/(2N) above (0.04 % at t_col/50, less at smaller dt), a pure first-order error
    gives ratios 2 +- 0.15, and the O(dt^2) remainder (relative size ~ eps ~ 2 %) adds
    little: accept 1.6-2.4 (a second-order error would give 4, a dt-independent one 1)."""
    tc = TC_WALL if wall else TC_PAIR
    b = [bias(tc / d, wall) for d in (50, 100, 200)]
    assert all(x < 0 for x in b), b
    assert 1.6 < b[0] / b[1] < 2.4, b
    assert 1.6 < b[1] / b[2] < 2.4, b


@pytest.mark.parametrize("wall, div", [(False, 50), (True, 50), (True, "default")],
                         ids=["pair-tcol/50", "wall-tcol/50", "wall-dt0.0475"])
def test_restitution_bias_matches_first_order_estimate(wall, div):
    """Sign and size of the bias as the lagged-dashpot estimate predicts. The estimate is
    first order: its relative error is O(eps) (a few %), plus the phase-average error of
    at most jump/(2N) (0.04 % absolute out of 1.6 %): accept 15 % of the prediction.

    SPEC §7's -2.8 % 'against a wall at t_col/50' is the bias at the default dt = t_col/50
    of the lightest *pair* (0.0475); at the wall's own t_col/50 the same estimate gives
    -4.3 %. Both are checked."""
    if div == "default":
        dt = TC_PAIR / 50
    else:
        dt = (TC_WALL if wall else TC_PAIR) / div
    w02 = KN / (1.0 if wall else 0.5)
    pred = first_order_bias(dt, w02, GAMMA)
    got = bias(dt, wall)
    assert got * pred > 0
    assert abs(got - pred) < 0.15 * abs(pred), (got, pred)


def test_spec_bias_numbers_are_the_first_order_estimate():
    # the numbers of SPEC §7, from the estimate alone (guards the derivation above)
    assert first_order_bias(TC_PAIR / 50, 2.0, 1.0) == pytest.approx(-0.016, abs=0.001)
    assert first_order_bias(TC_PAIR / 50, 1.0, 1.0) == pytest.approx(-0.028, abs=0.001)


@pytest.mark.parametrize("wall", [False, True], ids=["pair", "wall"])
@pytest.mark.parametrize("div", [50, 100, 200])
def test_contact_duration_within_two_steps(wall, div):
    """The overlap lasts t_col exactly in the continuous model (delta = v0/w_d e^{-gamma
    t/2} sin(w_d t) vanishes at pi/w_d); counting the sampled steps that overlap gives
    t_col/dt +- 1, and the O(eps) shift of w_d adds a fraction of a step at t_col/50."""
    tc = TC_WALL if wall else TC_PAIR
    dt = tc / div
    steps = phase_average(dt, wall)[1]
    assert np.all(np.abs(steps * dt - tc) <= 2 * dt), (steps.min(), steps.max(), tc / dt)


# ---------------------------------------------------------------------------------------
# 3. elastic gas: energy bounded, error O(dt^2)
# ---------------------------------------------------------------------------------------
def gas_energy_error(dt, nsteps, every, seed, n=150, L=20.0, H=16.0, speed=0.1):
    rng = np.random.default_rng(seed)
    nx = int(L / 1.3)
    k = np.arange(n)
    x = np.mod((k % nx + 0.5) * (L / nx) + rng.uniform(-0.04, 0.04, n), L)
    y = 1.75 + (k // nx) * 1.3 + rng.uniform(-0.04, 0.04, n)
    r = rng.uniform(0.35, 0.55, n)          # 2 r_max + 2 jitter < pitch: no initial overlap
    th = rng.uniform(0, 2 * np.pi, n)
    e = make_engine(x, y, r, vx=speed * np.cos(th), vy=speed * np.sin(th), L=L, dt=dt,
                    kn=1.0, ks=0.0, gamma=0.0, mu=0.0, y_bottom=0.0, y_top=H)
    rw = e.walls.radius

    def energy():
        G = e.grains.G[:e.grains.n_own]
        ke = 0.5 * np.sum((G[:, K.VX] ** 2 + G[:, K.VY] ** 2) / G[:, K.IM])
        pe = elastic_energy(G, L, wall_centres(e), rw, 1.0)
        return ke + pe, pe

    E0, pe0 = energy()
    assert pe0 == 0.0
    err = np.empty(nsteps // every)
    pe_seen = 0.0
    wall_hits = 0
    for s in range(err.size):
        e.advance(every)
        E, pe = energy()
        err[s] = E - E0
        pe_seen = max(pe_seen, pe)
        wall_hits += int(np.any(e.walls.state[:, K.WFY] != 0.0))
    assert wall_hits > 0          # wall contacts are part of the audited energy
    assert pe_seen > 0.0
    return np.abs(err).max() / E0, abs(err[-1]) / E0


def test_elastic_gas_energy_bounded_and_second_order():
    """gamma = mu = 0: velocity Verlet conserves energy to O(dt^2).

    Bound: a harmonic contact of frequency w integrated by velocity Verlet has an energy
    error of relative size <= (w dt)^2/4 of that contact's energy; summed over contacts
    this is <= (w dt)^2/4 E0 with w = sqrt(kn/m_eff) of the stiffest pair (w dt = pi/div).
    The per-contact errors left behind at opening are O(dt^3) with random sign, so a
    factor 2 on top covers their drift: max |E - E0| <= (w dt)^2/2 E0.

    Order: the maximum error of one chaotic run is an extreme value whose ratio between
    dt and dt/2 scatters (single runs give 2-10), so the maximum is averaged over 8
    independent gases before taking the ratio; pure O(dt^2) gives 4, O(dt^3) 8, O(dt) 2:
    accept 2.5-6. Both runs are sampled at the same times (every 2 coarse steps, a tenth
    of a collision time: the sampled maximum is within a few % of the true one)."""
    tc = collision_time(1.0, 0.0, 0.5)
    div, nsteps, seeds = 50, 2000, range(8)
    coarse, fine = [], []
    for seed in seeds:
        a, a_end = gas_energy_error(tc / div, nsteps, 2, seed)
        b, b_end = gas_energy_error(tc / (2 * div), 2 * nsteps, 4, seed)
        assert a < 0.5 * (math.pi / div) ** 2
        assert b < 0.5 * (math.pi / (2 * div)) ** 2
        coarse.append(a)
        fine.append(b)
    ratio = np.mean(coarse) / np.mean(fine)
    print("energy error ratio", ratio)
    assert 2.5 < ratio < 6.0, (ratio, coarse, fine)


# ---------------------------------------------------------------------------------------
# 4. oblique frictional impacts: Coulomb sliding, spin, I = m R^2 / 2
# ---------------------------------------------------------------------------------------
MU, KS = 0.5, 0.5
DT_DEFAULT = TC_PAIR / 50


def record_pair_impact(vn, vt, *, spin, dt=DT_DEFAULT, ra=0.4, rb=0.6, mu=MU):
    """Grains a (id 0, radius ra) and b (id 1, radius rb), equal masses 1, approaching
    head-on along x at relative speed vn; the initial slip v_t = vt is given either by
    spin (w_a = w_b = -vt/(ra + rb), centres moving only along n) or by opposite y
    velocities. For a left of b, n = (-1, 0), t = (0, -1).
    Returns per-step (n, t, F_a, TQ_a, TQ_b) while in contact, and states by id before
    and after."""
    x = [10.0, 10.0 + ra + rb + 0.3 * vn * dt]
    if spin:
        w = [-vt / (ra + rb)] * 2
        vy = [0.0, 0.0]
    else:
        w = [0.0, 0.0]
        vy = [-0.5 * vt, 0.5 * vt]          # (v_a - v_b) . t = -(vy_a - vy_b) = vt
    e = make_engine(x, [25.0, 25.0], [ra, rb], vx=[0.5 * vn, -0.5 * vn], vy=vy, w=w,
                    L=20.0, dt=dt, kn=1.0, ks=KS, gamma=1.0, mu=mu, clamp=True)
    G0, _ = by_id(e)
    rec = []
    seen = False
    for _ in range(100000):
        e.advance(1)
        G, F = by_id(e)
        d = G[0, [K.X, K.Y]] - G[1, [K.X, K.Y]]
        dist = math.hypot(*d)
        if dist < ra + rb or np.any(F[0, [K.FX, K.FY]] != 0):
            seen = True
            n = d / dist
            t = np.array([-n[1], n[0]])
            rec.append((n, t, F[0, [K.FX, K.FY]].copy(), F[0, K.TQ], F[1, K.TQ]))
        elif seen:
            break
    e.advance(2)
    G1, F1 = by_id(e)
    assert np.all(F1[:, [K.FX, K.FY, K.TQ]] == 0)
    return rec, G0, G1


def impulses(rec, dt):
    jn = sum(float(F @ n) for n, t, F, _, _ in rec) * dt
    jt = sum(float(F @ t) for n, t, F, _, _ in rec) * dt
    return jn, jt


@pytest.mark.parametrize("spin", [True, False], ids=["spin-slip", "translational-slip"])
def test_gross_sliding_tangential_impulse_is_mu_normal(spin):
    """vt/vn = 20. At each contact step the trial shear s + vt dt exceeds the Coulomb cap
    when ks |vt| dt > mu dF_n, dF_n the growth of F_n in one step: at the first step
    F_n <= kn vn dt + gamma m_eff vn, giving vt/vn > mu (kn dt + gamma m_eff)/(ks dt)
    = 11.5; later dF_n/dt <= (kn + gamma^2 m_eff) vn = 1.5 vn needs vt/vn > 1.5; and the
    slip vt falls by at most (1/m_a + 1/m_b + R_a^2/I_a + R_b^2/I_b) mu J_n = 6 mu J_n
    <= 2 vn during the impact. So every contact step slides and |F_t| = mu F_n holds step
    by step (F_n >= 0 with the clamp): the impulses agree to rounding."""
    vn = 0.002
    rec, G0, G1 = record_pair_impact(vn, 20 * vn, spin=spin)
    fn = np.array([F @ n for n, t, F, _, _ in rec])
    ft = np.array([F @ t for n, t, F, _, _ in rec])
    assert len(rec) > 10 and np.all(fn >= -1e-18)
    jn, jt = impulses(rec, DT_DEFAULT)
    # the slip is +vt, so friction on a acts along -t
    assert jt < 0
    assert abs(-jt - MU * jn) <= 1e-9 * MU * jn, (jt, jn)
    np.testing.assert_allclose(np.abs(ft), MU * fn, rtol=1e-9, atol=1e-18)
    # torque convention: TQ_a = -R_a F_t and TQ_b = -R_b F_t, each with its own radius
    tqa = np.array([a for *_, a, b in rec])
    tqb = np.array([b for *_, a, b in rec])
    np.testing.assert_allclose(tqa, -0.4 * ft, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(tqb, -0.6 * ft, rtol=1e-12, atol=1e-20)


def test_partial_slip_obeys_coulomb_inequality():
    # vt/vn = 0.5: the contact sticks for most of the impact; |J_t| < mu J_n strictly
    vn = 0.002
    rec, G0, G1 = record_pair_impact(vn, 0.5 * vn, spin=True)
    jn, jt = impulses(rec, DT_DEFAULT)
    assert 0 < -jt < MU * jn * (1 - 1e-3)
    ft = np.array([F @ t for n, t, F, _, _ in rec])
    fn = np.array([F @ n for n, t, F, _, _ in rec])
    assert np.all(np.abs(ft) <= MU * fn * (1 + 1e-12) + 1e-20)


def test_sliding_impact_spin_and_velocity_changes_pair():
    """Observable changes (velocities, spins before/after) of a spin-driven sliding impact
    against I = m R^2 / 2 and the torque convention -R_i F_t.

    With J_t the tangential impulse on a (along t), m_a dv_a.t = J_t, I_a dw_a = -R_a J_t
    and I_b dw_b = -R_b J_t, i.e. m R dv_t + I dw = 0 for each grain (angular momentum
    about the contact point), and dw_a/dw_b = (R_a/I_a)/(R_b/I_b) = R_b/R_a for equal
    masses. Velocity Verlet telescopes, so dw = dt/I sum(torque) exactly: the spin
    relations hold to rounding. The translational ones are read in the fixed initial
    frame (n0, t0) while n turns by at most theta (measured from the recorded normals):
    their error is <= theta J_n (the normal impulse leaking into t0) + theta^2 terms."""
    vn = 0.001
    ra, rb = 0.4, 0.6
    rec, G0, G1 = record_pair_impact(vn, 20 * vn, spin=True, ra=ra, rb=rb)
    jn, jt = impulses(rec, DT_DEFAULT)
    n0, t0 = np.array([-1.0, 0.0]), np.array([0.0, -1.0])
    theta = max(math.acos(min(1.0, float(n @ n0))) for n, *_ in rec)
    assert theta < 0.01
    tol = 2 * theta * jn + 1e-15
    ia, ib = 0.5 * ra ** 2, 0.5 * rb ** 2          # m = 1
    dva = G1[0, [K.VX, K.VY]] - G0[0, [K.VX, K.VY]]
    dvb = G1[1, [K.VX, K.VY]] - G0[1, [K.VX, K.VY]]
    dwa = G1[0, K.W] - G0[0, K.W]
    dwb = G1[1, K.W] - G0[1, K.W]
    # spins from the exact tangential impulse
    assert ia * dwa == pytest.approx(-ra * jt, rel=1e-9)
    assert ib * dwb == pytest.approx(-rb * jt, rel=1e-9)
    assert dwa / dwb == pytest.approx(rb / ra, rel=1e-9)
    # friction opposes the slip: the slip +vt comes from negative spins, which friction
    # reduces in magnitude (dw > 0 for both grains)
    assert dwa > 0 and dwb > 0
    # observable impulses in the fixed frame: J_t = -mu J_n, momentum exchanged equally
    jt_obs = float(dva @ t0)
    jn_obs = float(dva @ n0)
    assert abs(jt_obs + MU * jn_obs) <= tol * (1 + MU)
    np.testing.assert_allclose(dva, -dvb, rtol=0, atol=1e-15)
    # angular momentum of each grain about its contact point
    assert abs(ra * jt_obs + ia * dwa) <= ra * tol
    assert abs(rb * float(-dvb @ t0) + ib * dwb) <= rb * tol    # b's tangent is -t
    # friction does not enter the normal law: the normal impulse is that of the same
    # impact without friction, up to the geometry: the tangential velocity of the centres
    # that friction builds up (<= mu J_n / m_eff, below vn) gains a normal component of
    # relative size <= theta as n turns, so J_n moves by at most ~theta of itself
    rec0, _, _ = record_pair_impact(vn, 20 * vn, spin=True, ra=ra, rb=rb, mu=0.0)
    jn0, jt0 = impulses(rec0, DT_DEFAULT)
    assert jt0 == 0.0
    assert jn == pytest.approx(jn0, rel=2 * theta + 1e-12), theta
    # slip after: vt' = vt - 6 mu J_n (contact-point inverse mass 1+1+2+2), still > 0
    vt_after = (-(G1[0, K.VY] - G1[1, K.VY]) - (ra * G1[0, K.W] + rb * G1[1, K.W]))
    assert vt_after == pytest.approx(20 * vn - 6 * MU * jn, abs=6 * tol + 1e-15)
    assert vt_after > 0


def test_sliding_impact_on_wall_grain_spin():
    """A spinning grain (R = 0.5, m = 1) falling head-on onto one wall grain; m_eff = m.
    Gross sliding needs vt/vn > mu (kn dt + gamma m)/(ks dt) = 22 at dt = 0.0475; take 40.
    Then J_t = -mu J_n to rounding, I dw = -R J_t, and m R dv_t + I dw = 0 (dv_t read in
    the frame of the wall grain below, which n leaves by at most theta)."""
    vn, vt = 0.001, 0.04
    L = 20.0
    walls = Walls.regular(L, 0.0, 50.0, 1.0, WALL_ID0, 1.0)
    xw = walls.gx[10]
    R = 0.5
    # n = (0, 1) (grain above), t = (-1, 0): v_t = -vx - R w = vt for w = -vt / R
    e = make_engine([xw], [1.0 + 0.3 * vn * DT_DEFAULT], [R], vy=[-vn], w=[-vt / R], L=L,
                    dt=DT_DEFAULT, kn=1.0, ks=KS, gamma=1.0, mu=MU, clamp=True)
    G0, _ = by_id(e)
    jn = jt = 0.0
    theta = 0.0
    nsteps_contact = 0
    seen = False
    for _ in range(10000):
        e.advance(1)
        G, F = by_id(e)
        d = np.array([G[0, K.X] - xw, G[0, K.Y]])
        dist = math.hypot(*d)
        if dist < R + 0.5:
            seen = True
            nsteps_contact += 1
            n = d / dist
            t = np.array([-n[1], n[0]])
            fn, ft = float(F[0, [K.FX, K.FY]] @ n), float(F[0, [K.FX, K.FY]] @ t)
            assert F[0, K.TQ] == pytest.approx(-R * ft, rel=1e-12, abs=1e-20)
            assert abs(ft) == pytest.approx(MU * fn, rel=1e-9, abs=1e-20)
            jn += fn * DT_DEFAULT
            jt += ft * DT_DEFAULT
            theta = max(theta, math.acos(min(1.0, n[1])))
        elif seen:
            break
    e.advance(2)
    G1, F1 = by_id(e)
    assert nsteps_contact > 50 and theta < 0.01
    assert jt < 0 and abs(-jt - MU * jn) <= 1e-9 * MU * jn
    I = 0.5 * R ** 2
    dw = G1[0, K.W] - G0[0, K.W]
    assert I * dw == pytest.approx(-R * jt, rel=1e-9)
    dvt = -(G1[0, K.VX] - G0[0, K.VX])            # along t0 = (-1, 0)
    tol = 2 * theta * jn + 1e-15
    assert abs(R * dvt + I * dw) <= R * tol
    assert abs(dvt + MU * (G1[0, K.VY] - G0[0, K.VY])) <= tol * (1 + MU)
    # friction does not enter the normal law: compare with the frictionless impact (the
    # same first-order-in-theta geometric allowance as for the pair)
    e0 = make_engine([xw], [1.0 + 0.3 * vn * DT_DEFAULT], [R], vy=[-vn], L=L,
                     dt=DT_DEFAULT, kn=1.0, ks=KS, gamma=1.0, mu=0.0, clamp=True)
    e0.advance(nsteps_contact + 20)
    jn0 = e0.grains.G[0, K.VY] + vn
    assert jn == pytest.approx(jn0, rel=2 * theta + 1e-9), theta


# ---------------------------------------------------------------------------------------
# 5. internal forces cancel; momentum balance with the walls
# ---------------------------------------------------------------------------------------
def dense_free_layer(seed=3):
    """A compressed periodic layer (initial overlaps) far from both walls."""
    rng = np.random.default_rng(seed)
    x, y, r, L = hex_layer(14, 14, 0.95, 20.0, rng)
    n = x.size
    e = make_engine(x, y, r, vx=rng.normal(0, 0.05, n), vy=rng.normal(0, 0.05, n),
                    w=rng.normal(0, 0.05, n), L=L, dt=DT_DEFAULT, kn=1.0, ks=KS, gamma=1.0,
                    mu=MU, y_bottom=0.0, y_top=50.0)
    return e, L


def step_rounding(G, F, L, walls_xy, rw, dt, mu):
    """Rounding bounds of one step: of the sum of all grain forces (each grain's force is
    a float sum of at most z terms, each sum off by <= z eps sum|terms|; numpy's pairwise
    sum over grains adds log2(n) eps sum|F_i|), and of the momentum update (two half
    kicks per grain, each rounded to eps |v|, plus the final sum)."""
    scale, z = force_scale(G, L, walls_xy, rw, 1.0, 1.0, mu)
    n = G.shape[0]
    tol_f = (z + 2 + math.log2(n)) * EPS * scale
    tol_p = (3 + math.log2(n)) * EPS * np.sum(np.abs(G[:, [K.VX, K.VY]]) / G[:, [K.IM]], axis=0)
    return tol_f, tol_p + dt * tol_f


def test_internal_forces_cancel_and_momentum_conserved():
    e, L = dense_free_layer()
    rw = e.walls.radius
    G, F = by_id(e)
    p0 = np.sum(G[:, [K.VX, K.VY]] / G[:, [K.IM]], axis=0)
    budget = np.zeros(2)
    maxforce = 0.0
    for s in range(300):
        e.advance(1)
        G, F = by_id(e)
        assert np.all(e.walls.state[:, [K.WFX, K.WFY]] == 0.0)   # no wall contact at all
        tol_f, tol_p = step_rounding(G, F, L, wall_centres(e), rw, e.dt, MU)
        fsum = np.sum(F[:, [K.FX, K.FY]], axis=0)
        assert np.all(np.abs(fsum) <= tol_f), (s, fsum, tol_f)
        maxforce = max(maxforce, np.abs(F[:, [K.FX, K.FY]]).max())
        budget += tol_p
        p = np.sum(G[:, [K.VX, K.VY]] / G[:, [K.IM]], axis=0)
        assert np.all(np.abs(p - p0) <= budget), (s, p - p0, budget)
    # non-vacuous: forces of order the initial overlaps, the bound ~1e-13 of them
    assert maxforce > 1e-2
    assert np.all(budget < 1e-9)


def sheared_packing(seed=5, ncol=15, nrow=20, vx_top=0.05, skin=0.2):
    """~300 grains compressed between the walls (initial overlaps with each other and with
    the wall grains), bottom wall held, top wall prescribed at vx_top."""
    rng = np.random.default_rng(seed)
    pitch = 0.95
    x, y, r, L = hex_layer(ncol, nrow, pitch, 1.0, rng)
    yb = 1.0 - 0.9                  # first row overlaps the bottom wall grains
    yt = y.max() + 0.9
    n = x.size
    e = make_engine(x, y, r, vx=rng.normal(0, 0.02, n), vy=rng.normal(0, 0.02, n), L=L,
                    dt=DT_DEFAULT, kn=1.0, ks=KS, gamma=1.0, mu=MU, skin=skin,
                    y_bottom=yb, y_top=yt)
    e.walls.set_mode(0, K.HELD)
    e.walls.set_mode(1, K.PRESCRIBED, vx=vx_top, vy=0.0)
    return e, L


def test_momentum_change_equals_wall_impulse():
    """Velocity Verlet: p_N - p_0 = dt sum_k (F_k + F_{k+1})/2 exactly in exact arithmetic
    (the velocity update telescopes), F_k the total force on the grains at step k, which
    is the force of the walls, -(WF_bottom + WF_top), plus internal forces that cancel.
    Tolerance: the rounding budget of every step (step_rounding) plus the correctly
    rounded wall sums (eps/2 |WF| each)."""
    e, L = sheared_packing()
    rw = e.walls.radius
    G, F = by_id(e)
    p0 = np.sum(G[:, [K.VX, K.VY]] / G[:, [K.IM]], axis=0)
    fw_prev = -(e.walls.state[0, [K.WFX, K.WFY]] + e.walls.state[1, [K.WFX, K.WFY]])
    impulse = np.zeros(2)
    budget = np.zeros(2)
    wall_scale = 0.0
    dt = e.dt
    for s in range(400):
        e.advance(1)
        G, F = by_id(e)
        fw = -(e.walls.state[0, [K.WFX, K.WFY]] + e.walls.state[1, [K.WFX, K.WFY]])
        impulse += 0.5 * dt * (fw_prev + fw)
        fw_prev = fw
        tol_f, tol_p = step_rounding(G, F, L, wall_centres(e), rw, dt, MU)
        # each wall total is an exact (order-independent) sum rounded to a double, off
        # by about eps/2 |WF|, and adding the two and the running impulse rounds again
        wf = np.abs(e.walls.state[:, [K.WFX, K.WFY]]).sum(axis=0)
        budget += tol_p + 2 * dt * EPS * wf + EPS * np.abs(impulse)
        wall_scale += dt * np.abs(fw).sum()
        p = np.sum(G[:, [K.VX, K.VY]] / G[:, [K.IM]], axis=0)
        assert np.all(np.abs(p - p0 - impulse) <= budget), (s, p - p0 - impulse, budget)
    assert wall_scale > 1.0          # the walls did push
    assert np.all(np.abs(impulse) > 1e6 * budget)


# ---------------------------------------------------------------------------------------
# 6. neighbour lists never miss a contact
# ---------------------------------------------------------------------------------------
def engine_contacts(e):
    """Keys of the pairs in the engine's list that overlap now, and of the overlapping
    grain-wall contacts in its wall list (grain id * 2^32 + wall index)."""
    g = e.grains
    G = g.G
    L = e.L
    a, b = e.pa, e.pb
    dx = G[a, K.X] - G[b, K.X]
    dx -= L * np.rint(dx / L)
    dy = G[a, K.Y] - G[b, K.Y]
    rs = G[a, K.R] + G[b, K.R]
    ov = dx * dx + dy * dy < rs * rs
    ia, ib = g.ids[a[ov]], g.ids[b[ov]]
    assert np.all(ia < ib)                 # canonical orientation, lower id first
    pairs = np.sort(ia * KEY + ib)
    wx, wy = wall_centres(e)
    i, k = e.wi, e.wk
    dx = G[i, K.X] - wx[k]
    dx -= L * np.rint(dx / L)
    dy = G[i, K.Y] - wy[k]
    rs = G[i, K.R] + e.walls.radius
    ov = dx * dx + dy * dy < rs * rs
    wall = np.sort(g.ids[i[ov]] * KEY + k[ov])
    return pairs, wall


def displacement_since_build(e):
    """Largest displacement of a grain since the last build (minimum image)."""
    g = e.grains
    n = g.n_own
    dx = g.G[:n, K.X] - g.C[:n, K.XREF]
    dx -= e.L * np.rint(dx / e.L)
    dy = g.G[:n, K.Y] - g.C[:n, K.YREF]
    return float(np.sqrt(np.max(dx * dx + dy * dy)))


@pytest.mark.parametrize("drift", [0.0, 0.3])
def test_neighbour_lists_never_miss_a_contact(drift):
    """Every overlapping pair and grain-wall contact is in the lists at every step. With
    ``drift`` the whole layer also slides in x relative to both walls (six times the top
    wall's speed): grains then move far more than skin/2 between builds (the rebuild
    test bounds the difference of two displacements, not each, see
    ``integrate.rebuild_needed``), while the wall contacts must still force rebuilds in
    time."""
    e, L = sheared_packing()
    if drift:
        g = e.grains
        g.G[:g.n_own, K.VX] += drift
    rw = e.walls.radius
    seam_contacts = 0
    wall_sides = set()
    crossings = 0
    beyond_half_skin = 0
    x_prev = by_id(e)[0][:, K.X]
    nsteps = 2000
    for s in range(nsteps):
        e.advance(1)
        beyond_half_skin += displacement_since_build(e) > 0.5 * e.skin
        G, _ = by_id(e)
        x = G[:, K.X]
        assert np.all((x >= 0) & (x < L))          # wrapped on the step they leave
        crossings += int(np.sum(np.abs(x - x_prev) > 0.5 * L))
        x_prev = x
        brute = np.sort(brute_contacts(G, L))
        wx, wy = wall_centres(e)
        bw = np.sort(_brute_wall(x.copy(), G[:, K.Y].copy(), G[:, K.R].copy(), wx, wy, rw, L))
        pairs, wall = engine_contacts(e)
        if not np.array_equal(brute, pairs):
            missing = np.setdiff1d(brute, pairs)
            pytest.fail(f"step {s + 1}: {missing.size} contacts missing from the pair list "
                        f"(ids {[(int(m // KEY), int(m % KEY)) for m in missing[:5]]})")
        if not np.array_equal(bw, wall):
            missing = np.setdiff1d(bw, wall)
            pytest.fail(f"step {s + 1}: {missing.size} wall contacts missing")
        i, j = brute // KEY, brute % KEY
        seam_contacts += int(np.sum(np.abs(x[i] - x[j]) > 0.5 * L))
        wall_sides.update(e.walls.side[bw % KEY].tolist())
    # non-vacuous: many rebuilds, contacts across the seam, grains crossing it, both walls
    assert e.rebuilds > 20
    assert seam_contacts > 100
    assert crossings > 5
    assert wall_sides == {0, 1}
    assert e.walls.state[1, K.WOFF] == pytest.approx(0.05 * e.dt * nsteps, rel=1e-9)
    if drift:
        # the block's common motion is not charged to the skin: many steps past the
        # per-grain test of LAMMPS without a rebuild, and never a missed contact
        assert beyond_half_skin > 100


# ---------------------------------------------------------------------------------------
# 7. shear history of a pair across the seam survives rebuilds
# ---------------------------------------------------------------------------------------
def test_seam_pair_keeps_shear_history_through_rebuilds():
    """A compressed ring of 10 grains (spacing 0.8, overlap 0.2) around the periodic box
    L = 8: grain 0 at x = 0.2 and grain 9 at x = L - 0.6 touch across the seam. The ring
    drifts at vx = -0.1 (grain 0 crosses the seam, so the pair straddles it first and then
    not), grains 0-4 move up and 5-9 down (the seam pair shears by translation) and all
    spin (shear by rotation). e.rebuild() is called every 29 steps on top of the automatic
    rebuilds: the ring drifts as a block, so those come from the cap on any grain's
    displacement (half a cutoff, 0.6: about every 14 steps at this speed). The run is
    short (the compressed ring slowly buckles).

    Expected s: the SPEC §1 update s += v_t dt at every force evaluation, with the
    half-step velocities and spins the engine kicks with (v + dt/2 F/m from the stored
    totals, by row, exactly as the opening half kick) and the new positions. The
    contact never reaches the Coulomb cap (checked), so s is never truncated and must
    equal this sum to rounding; it must also be bitwise unchanged by each rebuild."""
    N, L, dt = 10, 8.0, DT_DEFAULT
    x = np.mod(0.2 + 0.8 * np.arange(N), L)
    assert x[9] == pytest.approx(L - 0.6)
    e = make_engine(x, np.full(N, 25.0), np.full(N, 0.5), vx=np.full(N, -0.2),
                    vy=np.where(np.arange(N) < 5, 0.001, -0.001), w=np.full(N, 0.01),
                    L=L, dt=dt, kn=1.0, ks=KS, gamma=1.0, mu=MU, skin=0.2)
    h = 0.5 * dt

    def pair_s():
        ids = e.grains.ids
        k = np.nonzero((ids[e.pa] == 0) & (ids[e.pb] == 9))[0]
        assert k.size == 1
        return float(e.S[k[0]])

    s_model = pair_s()        # the engine's value after its initial force evaluation
    straddle = set()
    rebuilds0 = e.rebuilds
    smax = 0.0
    auto = 0
    for step in range(150):
        G, F = e.grains.G, e.F
        r = rows(e)
        vh = {}
        for gid in (0, 9):
            i = r[gid]
            vh[gid] = (G[i, K.VX] + h * F[i, K.FX] * G[i, K.IM],
                       G[i, K.VY] + h * F[i, K.FY] * G[i, K.IM],
                       G[i, K.W] + h * F[i, K.TQ] * G[i, K.II])
        nb = e.rebuilds
        e.advance(1)
        auto += e.rebuilds - nb
        G = e.grains.G
        r = rows(e)
        a, b = r[0], r[9]
        dx = G[a, K.X] - G[b, K.X]
        straddle.add(bool(abs(dx) > 0.5 * L))
        if dx > 0.5 * L:
            dx -= L
        elif dx < -0.5 * L:
            dx += L
        dy = G[a, K.Y] - G[b, K.Y]
        d = np.sqrt(dx * dx + dy * dy)
        assert d < 1.0                               # the contact stays closed
        inv = 1.0 / d
        nx, ny = dx * inv, dy * inv
        dvx = vh[0][0] - vh[9][0]
        dvy = vh[0][1] - vh[9][1]
        vt = dvy * nx - dvx * ny - (G[a, K.R] * vh[0][2] + G[b, K.R] * vh[9][2])
        s_model = s_model + vt * dt
        vn = dvx * nx + dvy * ny
        fn = (1.0 - d) - 0.5 * vn
        s_eng = pair_s()
        assert KS * abs(s_eng) < 0.5 * MU * fn        # well inside the cap: no truncation
        assert s_eng == pytest.approx(s_model, rel=1e-12, abs=1e-15), step
        smax = max(smax, abs(s_eng))
        if step % 29 == 28:
            before = s_eng
            e.rebuild()
            assert pair_s() == before                 # bitwise, never reset
    assert straddle == {True, False}
    assert auto >= 5 and e.rebuilds - rebuilds0 - auto == 150 // 29
    assert smax > 1e-3                               # s really evolved


# ---------------------------------------------------------------------------------------
# bugs found while writing the tests above
# ---------------------------------------------------------------------------------------
def test_manual_rebuild_keeps_forces_aligned_with_grains():
    """Engine.rebuild() permutes the grain rows (spatial sort) but not Engine.F, so after
    a rebuild between advances the stored totals belong to other grains, and the next
    step's opening half kick applies them to the wrong grains. A rebuild must not change
    the physical state: F by id before and after must be equal, and the next step must
    match a twin engine that did not rebuild (up to summation-order rounding)."""
    e, L = sheared_packing(seed=11)
    twin, _ = sheared_packing(seed=11)
    for trial in range(100):
        e.advance(3)
        twin.advance(3)
        order = e.grains.ids[:e.grains.n_own].copy()
        _, F_before = by_id(e)
        e.rebuild()
        if not np.array_equal(order, e.grains.ids[:e.grains.n_own]):
            break
    else:
        pytest.skip("no rebuild changed the row order")
    _, F_after = by_id(e)
    e.advance(1)
    twin.advance(1)
    Ge, _ = by_id(e)
    Gt, _ = by_id(twin)
    np.testing.assert_array_equal(F_after[:, [K.FX, K.FY, K.TQ]],
                                  F_before[:, [K.FX, K.FY, K.TQ]])
    np.testing.assert_allclose(Ge[:, [K.X, K.Y, K.VX, K.VY, K.W]],
                               Gt[:, [K.X, K.Y, K.VX, K.VY, K.W]], rtol=0, atol=1e-12)


def test_prime_does_not_advance_shear_history():
    """Engine.prime() is documented as 'forces and torques for the current positions,
    without moving anything', but it runs the force kernel, which advances every shear
    displacement by v_t dt. Calling it twice (as a protocol may, e.g. after an affine
    step) changes the state; at construction it gives every initial contact a history
    of v_t(0) dt that SPEC §1 (s grows by v_t dt each *step*) and LAMMPS (no shear
    update during setup) do not."""
    e = make_engine([10.0, 10.9], [25.0, 25.0], [0.5, 0.5], vy=[0.01, -0.01], L=20.0,
                    dt=DT_DEFAULT, kn=1.0, ks=KS, gamma=1.0, mu=MU)
    s0 = e.S.copy()
    F0 = e.F.copy()
    e.prime()
    np.testing.assert_array_equal(e.S, s0)
    np.testing.assert_array_equal(e.F, F0)


@pytest.mark.parametrize("how", ["advance", "rebuild"])
def test_grain_moving_farther_than_a_cutoff_between_builds_stops_the_run(how):
    """A grain that moved more than a neighbour cutoff (2 R_max + skin = 1.2 here) since
    the last build may have passed partners no list holds: the rebuild refuses, naming
    it. Through ``advance`` the rebuild takes the largest displacement from the step's
    own extremes (no pass of its own); called directly it measures it. One step of
    v dt = 1.5 > 1.2 from a standing start; a grain that moved 1.1 (under the cutoff)
    rebuilds without complaint."""
    from mpigran.engine import SimulationError
    x, y, r = [2.0, 8.0, 14.0], [5.0, 5.0, 5.0], [0.5, 0.5, 0.5]
    e = make_engine(x, y, r, L=20.0, dt=0.1, vx=[0.0, 15.0, 0.0])
    if how == "rebuild":
        e.grains.G[1, K.X] += 1.1
        e.rebuild()
        e.grains.G[1, K.X] += 1.5
    with pytest.raises(SimulationError, match=r"grain\(s\) \[1\] moved farther than a "
                                              r"neighbour cutoff"):
        e.advance(1) if how == "advance" else e.rebuild()
