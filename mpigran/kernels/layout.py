"""Column indices of the grain stores shared by all kernels.

Grains live in row-per-grain float64 arrays: ``G`` the fields a pair reads for both its
grains (eight columns, 64 bytes, one cache line per grain), ``F`` what every pair loop
adds to both (four columns, 32 bytes: two grains a line), ``A`` what only the loops
compiled with the energy audit touch, ``C`` the rest. The pair loop visits grains in
neighbour order, not memory order, so one line per grain beats one row per field; and a
loop without the audit streams half the force lines it would with the audit's columns
in ``F`` (10^5 grains on an AMD EPYC: the pair loop and the integrator 12% faster,
docs/BENCHMARKS.md). A permutation or a migration moves a grain with one fancy index.
Module-level integers are compile-time constants to numba.
"""

# G: read by the pair loop
X, Y, VX, VY, W, R, IM, II = range(8)
NG = 8
# F: what the pair loop adds to both grains of a pair: FX, FY and FT (the sum of
# tangential forces; the torque is -R FT), cleared every step; after the closing half
# kick FX, FY, TQ hold the total force and torque. The fourth column pads a row to 32
# bytes.
FX, FY, TQ = range(3)
NF = 4
# A: the energy audit. FDX, FDY (the normal dashpot part of FX, FY) are cleared every
# step with F. A_DAMP, A_FRIC, A_OPEN are the grain's cumulative audit: dashpot loss
# (booked at the closing half kick as the work of the dashpot force over the step,
# -F_d . v dt with the step's closing velocity: this discrete work is what velocity
# Verlet dissipates, to second order), slip loss and the spring energy dropped by
# contacts that opened (both with the tangential force averaged over the step:
# ``contact._tangential``). They travel with the grain (a write to C every step would
# cost the integrator a line more).
FDX, FDY, A_DAMP, A_FRIC, A_OPEN = range(5)
NA = 5
FDAMP, FFRIC, FOPEN = A_DAMP, A_FRIC, A_OPEN
# checkpoints and migration carry F's three columns and A's five as one row of eight
# (FX, FY, TQ, FDX, FDY, A_DAMP, A_FRIC, A_OPEN: the order of checkpoints written before
# the two were split, so those still restart)
N_FORCE_ROW = 8
# C: mass and position at the last neighbour-list build (read every step, written at
# builds), and the cumulative loss to the background viscous damping (relaxations)
M, XREF, YREF, A_VISC = range(4)
NC = 4
AUDIT_F = (A_DAMP, A_FRIC, A_OPEN)

# wall state vector: one row per wall (0 bottom, 1 top). WFX, WFY: force of the grains
# on the wall (globally, exactly summed); WYREF, WOFFREF: position at the last
# neighbour-list build; WWORK: work of this wall on the grains
WY, WVX, WVY, WOFF, WMASS, WMODE, WNSTRESS, WFX, WFY, WYREF, WOFFREF, WWORK = range(12)
NW = 12
# wall motion modes
HELD, PRESCRIBED, FREE_X, CFBC = 0, 1, 2, 3

# parameter vector
(P_KN, P_KS, P_GAMMA, P_MU, P_CLAMP, P_DT, P_L, P_SKIN, P_VISC, P_WALLR,
 P_CELL, P_Y0) = range(12)
NPARAM = 12
