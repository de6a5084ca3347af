"""Column indices of the grain stores shared by all kernels.

Grains live in three row-per-grain float64 arrays of eight columns (64 bytes, one cache
line per grain): ``G`` the fields a pair reads for both its grains, ``F`` what a pair
adds to both its grains (force, the sum of tangential forces, this step's dissipation),
``C`` the rest. The pair loop visits grains in neighbour order, not memory order, so
one line per grain beats one row per field. A permutation or a migration moves a grain
with one fancy index. Module-level integers are compile-time constants to numba.
"""

# G: read by the pair loop
X, Y, VX, VY, W, R, IM, II = range(8)
NG = 8
# F: accumulated by the pair loop each step. FT is the sum of the tangential forces
# (the torque is -R FT); FDAMP, FFRIC, FOPEN this step's dashpot loss, slip loss and the
# spring energy dropped by contacts that opened, half of each pair's to each grain.
# After the closing half kick FX, FY, TQ hold the total force and torque.
FX, FY, TQ, FDAMP, FFRIC, FOPEN = range(6)
NF = 8
# C: mass, position at the last neighbour-list build, and the cumulative energy audit
# (it travels with the grain)
M, XREF, YREF, A_DAMP, A_FRIC, A_OPEN, A_VISC = range(7)
NC = 8
AUDIT_COLS = (A_DAMP, A_FRIC, A_OPEN, A_VISC)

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
