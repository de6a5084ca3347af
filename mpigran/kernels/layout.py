"""Column indices of the grain stores shared by all kernels.

Grains live in three row-per-grain float64 arrays: ``G`` the fields a pair reads for both
its grains and ``F`` what a pair adds to both (eight columns, 64 bytes, one cache line
per grain each), ``C`` the rest. The pair loop visits grains in neighbour order, not memory order, so
one line per grain beats one row per field. A permutation or a migration moves a grain
with one fancy index. Module-level integers are compile-time constants to numba.
"""

# G: read by the pair loop
X, Y, VX, VY, W, R, IM, II = range(8)
NG = 8
# F: what the pair loop adds to both grains of a pair. FX, FY, FT (the sum of tangential
# forces; the torque is -R FT) and FDX, FDY (the normal dashpot part of FX, FY, for the
# audit) are cleared every step, and after the closing half kick FX, FY, TQ hold the
# total force and torque. A_DAMP, A_FRIC, A_OPEN are the grain's cumulative energy audit:
# dashpot loss (booked at the closing half kick as the work of the dashpot force over
# the step, -F_d . v dt with the step's closing velocity: this discrete work is what
# velocity Verlet dissipates, to second order), slip loss and the spring energy dropped
# by contacts that opened (both with the tangential force averaged over the step:
# ``contact._tangential``). They travel with the grain; keeping them in F spares the
# integrator a write to C every step.
FX, FY, TQ, FDX, FDY, A_DAMP, A_FRIC, A_OPEN = range(8)
NF = 8
N_STEP_ACC = 5          # FX, FY, TQ, FDX, FDY: cleared before each force evaluation
FDAMP, FFRIC, FOPEN = A_DAMP, A_FRIC, A_OPEN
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
