"""Measurements of SPEC §3: coordination Z and Z_nr, wall stresses N and sigma on both
walls, solid fraction, height, strain, energies and the energy audit.

Every float that sums over grains or contacts is an exact (correctly rounded) global
sum, so a measurement is bitwise the same on any number of ranks.
"""
import math

import numpy as np

from .kernels import layout as K
from .kernels.measure import contacts, kinetic, non_rattler_coordination
from .kernels.measure import contact_forces as _contact_forces

SERIES = ("step", "time", "stage", "strain", "h", "nu", "Z", "Z_nr", "N", "sigma",
          "N_bottom", "sigma_bottom", "kinetic_energy", "work_walls", "energy_kinetic",
          "energy_elastic", "loss_damping", "loss_friction", "loss_viscous", "loss_opening",
          "audit_residual")


def _contacts(engine):
    g, w = engine.grains, engine.walls
    return contacts(g.G, g.ids, g.n_own, engine.pa, engine.pb, engine.S, engine.wi,
                    engine.wk, engine.WS, w.gx, w.side, w.state, engine.prm)


def grain_area(engine, world):
    r = engine.grains.col(K.R)
    return world.exact_sum(math.pi * r * r)


def energies(engine, world):
    """(kinetic, elastic, damping loss, friction loss, viscous loss, opening loss)."""
    g = engine.grains
    contacts_cache = _contacts(engine)
    ke = world.exact_sum(kinetic(g.G, g.C, g.n_own))
    el = world.exact_sum(contacts_cache[5])
    n = g.n_own
    A, C = engine.A, g.C
    losses = [world.exact_sum(A[:n, K.A_DAMP]), world.exact_sum(A[:n, K.A_FRIC]),
              world.exact_sum(C[:n, K.A_VISC]), world.exact_sum(A[:n, K.A_OPEN])]
    return (ke, el, *losses), contacts_cache


def coordination(engine, world, cts=None):
    """Z over interior grains (no wall contact) and Z_nr without rattlers."""
    g = engine.grains
    nfree, nwall, ea, eb, ew, _ = cts if cts is not None else _contacts(engine)
    interior = nwall == 0
    zsum, zcnt = world.int_sum(np.array([nfree[interior].sum(), interior.sum()]))
    Z = zsum / zcnt if zcnt else 0.0
    # rattler removal is global: gather the contact graph. A contact with a ghost is seen
    # by both ranks (weight 1/2); the rank owning its lower-id grain sends it.
    sel = ew == 1.0
    half = ~sel
    if half.any():
        sel[half] = np.isin(ea[half], g.ids[:g.n_own])
    parts = world.gather((g.ids[:g.n_own].copy(), nwall, ea[sel], eb[sel]))
    znr = 0.0
    if parts is not None:
        gid = np.concatenate([p[0] for p in parts])
        nw = np.concatenate([p[1] for p in parts])
        order = np.argsort(gid)
        tot, cnt = non_rattler_coordination(gid[order], nw[order],
                                            np.concatenate([p[2] for p in parts]),
                                            np.concatenate([p[3] for p in parts]))
        znr = tot / cnt if cnt else 0.0
    znr = world.bcast(znr)
    return Z, znr


def walls_row(engine):
    st = engine.walls.state
    L = engine.L
    return {"N": st[1, K.WFY] / L, "sigma": -st[1, K.WFX] / L,
            "N_bottom": -st[0, K.WFY] / L, "sigma_bottom": st[0, K.WFX] / L}


def series_row(engine, world, stage_index, strain_origin, audit_origin, area):
    """One row of /series. ``strain_origin``: top-wall x displacement at the start of the
    stage; ``audit_origin``: (kinetic, elastic) energy at the start of the run, against
    which the audit balance is drawn, and the residual of the moment from which it is
    drawn (0, or what ``Simulation._start_audit`` set)."""
    w = engine.walls
    h = w.h
    (ke, el, ld, lf, lv, lo), cts = energies(engine, world)
    Z, znr = coordination(engine, world, cts)
    work = float(w.state[0, K.WWORK] + w.state[1, K.WWORK])
    row = {"step": engine.step, "time": engine.time, "stage": stage_index,
           "strain": (w.state[1, K.WOFF] - strain_origin) / h, "h": h,
           "nu": area / (engine.L * h), "Z": Z, "Z_nr": znr}
    row.update(walls_row(engine))
    ke0, el0, r0 = audit_origin
    if not engine.audit:
        # a stage run without the audit (``[output] energy_audit``): the contact losses
        # were not accumulated
        ld = lf = lo = math.nan
    row.update({"kinetic_energy": ke, "work_walls": work, "energy_kinetic": ke,
                "energy_elastic": el, "loss_damping": ld, "loss_friction": lf,
                "loss_viscous": lv, "loss_opening": lo,
                "audit_residual": work - (ke - ke0) - (el - el0) - ld - lf - lv - lo - r0})
    return row


def contact_forces(engine):
    """(id_i, id_j, fn, ft) of this rank's share of the contacts (for force chains), at
    the state's own velocities. Collective on several ranks: the ghosts' velocities are
    refreshed first — between steps they are the half-step ones of the last exchange, so
    the dashpot part of a contact across a strip edge would differ from one rank's —
    which changes nothing the next step uses (it refreshes them again before its forces)."""
    g, w = engine.grains, engine.walls
    if engine.domain is not None:
        engine.domain.forward(engine)
    return _contact_forces(g.G, g.ids, g.n_own, engine.pa, engine.pb, engine.S, engine.wi,
                           engine.wk, engine.WS, w.gx, w.side, w.ids, w.state, engine.prm,
                           engine.prm[K.P_CLAMP] != 0.0)
