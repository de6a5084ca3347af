"""Row indices of the structure-of-arrays stores shared by all kernels.

Grain store ``G`` is a (NG, capacity) float64 array, one row per field, so that a
row is a contiguous per-grain array and a permutation or a migration moves every
field with one fancy index. Pair store ``P`` is (NP, capacity) likewise. Module-level
integers are compile-time constants to numba.
"""

# grain fields
X, Y, VX, VY, W, FX, FY, TQ, R, M, IM, II, XREF, YREF = range(14)
# per-grain energy-audit accumulators (they travel with the grain)
A_DAMP, A_FRIC, A_OPEN, A_VISC = range(14, 18)
NG = 18
AUDIT_ROWS = (A_DAMP, A_FRIC, A_OPEN, A_VISC)

# pair fields: shear history s, the force of the pair on its canonical first grain, the
# tangential force (torque = -R F_t on both grains), and this step's dissipation of the
# pair: dashpot loss, and PLOSS > 0 slip loss or PLOSS < 0 minus the spring energy dropped
# as the contact opened (never both in one step). The grain loop adds them to per-grain
# accumulators in partner-id order, so the audit is rank-count invariant too.
PS, PFX, PFY, PFT, PDAMP, PLOSS = range(6)
NP = 6

# wall state vector: one row per wall (0 bottom, 1 top)
# WFX, WFY: force of the grains on the wall (globally, exactly summed); WYREF, WOFFREF:
# position at the last neighbour-list build; WWORK: work of this wall on the grains
WY, WVX, WVY, WOFF, WMASS, WMODE, WNSTRESS, WFX, WFY, WYREF, WOFFREF, WWORK = range(12)
NW = 12
# wall motion modes
HELD, PRESCRIBED, FREE_X, CFBC = 0, 1, 2, 3

# parameter vector
(P_KN, P_KS, P_GAMMA, P_MU, P_CLAMP, P_DT, P_L, P_SKIN, P_VISC, P_WALLR,
 P_WSPACE, P_NWALL) = range(12)
NPARAM = 12
