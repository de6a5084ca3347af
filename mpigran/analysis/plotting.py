"""Figure plumbing: a Figure on the Agg canvas (no pyplot, no global backend switch,
so the report runs headless and leaves a notebook's backend alone), colours, packings
with their contact forces drawn, and the scaling / accuracy plots of ``scaling/``."""
from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from .loading import _shear_rows, _steady


def _new_figure(w, h, layout=None):
    """A figure on its own Agg canvas. ``layout="constrained"`` lays out the axes with
    their legends placed outside them (then no ``tight_layout``)."""
    fig = Figure(figsize=(w, h), dpi=110, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    fig.savefig(path, dpi=110)
    return str(path)


_MU_COLOR = {0.0: "tab:blue", 0.5: "tab:red"}
_SIZE_MARKER = {"12x12": "o", "24x24": "s"}


def _mu_color(mu):
    return _MU_COLOR.get(round(mu, 6), "tab:green")


def nu_key(nu):
    """A box solid fraction as a grouping key: four decimals (0.8125 and 0.812 apart)."""
    return round(float(nu), 4)


def nu_text(nu):
    """A box solid fraction as text: three decimals, four where it needs them."""
    s = f"{float(nu):.4f}"
    return s[:-1] if s.endswith("0") else s


def group_colors(groups):
    """A colour per (mu, v) group: mu = 0.5 (and any other mu > 0) along plasma, mu = 0
    along the greens, the slowest v darkest, so that one figure's many (mu, v) lines
    and the same groups in the other figures read alike."""
    from matplotlib import colormaps
    out = {}
    for mu in sorted({g[0] for g in groups}):
        vs = sorted({g[1] for g in groups if g[0] == mu})
        cmap, lo, hi = (colormaps["Greens"], 0.55, 0.95) if mu == 0 else \
            (colormaps["plasma"], 0.0, 0.82)
        pos = np.linspace(hi, lo, len(vs)) if mu == 0 else np.linspace(lo, hi, len(vs))
        for v, p in zip(vs, pos):
            out[(mu, v)] = cmap(float(p))
    return out


_PALETTE = ("k", "tab:orange", "tab:purple", "tab:cyan", "tab:olive", "tab:brown",
            "tab:pink")


def _palette(keys):
    """A colour per key (sorted), cycling."""
    return {k: _PALETTE[i % len(_PALETTE)] for i, k in enumerate(sorted(keys))}


def plot_scaling(curves, path, title):
    """curves: {label: [(ranks, particle-steps/s, efficiency)]}; rate and efficiency
    against the rank count (used by scaling/strong.py and scaling/weak.py)."""
    fig = _new_figure(8, 3.4)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for label, pts in curves.items():
        p = np.array([q[0] for q in pts], float)
        a1.loglog(p, [q[1] / 1e6 for q in pts], "o-", label=label)
        a2.semilogx(p, [q[2] for q in pts], "o-", label=label)
    a1.set_xlabel("ranks")
    a1.set_ylabel("particle-steps / s (M)")
    a2.set_xlabel("ranks")
    a2.set_ylabel("parallel efficiency")
    a2.axhline(0.9, color="0.6", lw=0.8, ls="--")
    a2.set_ylim(0, 1.15)
    a1.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_speed_vs_error(rows, path):
    """rows: dicts with dt_over_tcol, cost (wall seconds per unit simulated time) and the
    errors (e_n, audit, observables' biases); error against cost, one curve each."""
    fig = _new_figure(8, 3.6)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for key, label in (("err_en", "|e_n error| (binary collision)"),
                       ("err_audit", "audit residual / work (CVBC)"),
                       ("err_sigma", "|bias of <sigma>| / <sigma>"),
                       ("err_Z", "|bias of <Z>| / <Z>"),
                       ("err_nu", "|bias of CFBC <nu>| / <nu>")):
        pts = [(r["cost"], r[key]) for r in rows if r.get(key) is not None
               and np.isfinite(r[key]) and r[key] > 0]
        if pts:
            c, e = zip(*sorted(pts))
            a1.loglog(c, e, "o-", label=label)
    from matplotlib.ticker import NullFormatter
    a1.xaxis.set_minor_formatter(NullFormatter())
    a1.set_xlabel("wall-clock s per unit simulated time (CVBC 24x24)")
    a1.set_ylabel("relative error")
    a1.axhline(0.01, color="0.6", lw=0.8, ls="--")
    a1.legend(fontsize=7)
    inv = [1.0 / r["dt_over_tcol"] for r in rows]
    a2.semilogx(inv, [r["rate"] / 1e6 for r in rows], "o-")
    a2.set_xlabel("t_col / dt")
    a2.set_ylabel("particle-steps / s (M)")
    fig.tight_layout()
    return _save(fig, path)


def _snapshot_frames(info):
    """Snapshots of the shear stage with contacts: [(step, series row index)]."""
    kind = "shear_cvbc" if "shear_cvbc" in info.kinds else "shear_cfbc"
    mask, idx, _ = _shear_rows(info, kind)
    s = info.series
    if mask is None or not info.run.snapshots:
        return []
    steps = s["step"]
    steady = _steady(mask)
    out, out_steady = [], []
    for snap in info.run.snapshots:
        k = int(np.clip(np.searchsorted(steps, snap), 0, steps.size - 1))
        if k > 0 and abs(steps[k - 1] - snap) <= abs(steps[k] - snap):
            k -= 1
        if s["stage"][k] == idx:
            out.append((snap, k))
            if steady[k]:
                out_steady.append((snap, k))
    # the start of a shear stage is the prestressed relaxed packing, not a state of the
    # flow: pick from the steady part when it has snapshots enough
    return out_steady if len(out_steady) >= 2 else out


def _wall_positions(info, row, kind_idx):
    """Wall grain (id, x, y, radius) at series row ``row``, rebuilt from /walls (final):
    the bottom wall is fixed; the top wall moved at the stage velocity in x and follows h
    in y (CFBC)."""
    w = info.run.walls
    if not w:
        return None
    s = info.series
    length = float(w["length"][0])
    x = np.array(w["x"], float)
    y = np.array(w["y"], float)
    top = np.asarray(w["side"]) == 1
    _, res = info.result(kind_idx)
    v = float(res.get("velocity", 0.0)) if res else 0.0
    # the last series row is the final state (write_final)
    dt_back = float(s["time"][-1] - s["time"][row])
    x[top] = np.mod(x[top] - v * dt_back, length)
    y[top] = y[top] - float(s["h"][-1]) + float(s["h"][row])
    wall_d = float(info.scene.get("walls", {}).get("grain_diameter", 1.0))
    return np.asarray(w["id"]), x, y, np.full(x.size, 0.5 * wall_d), length


def _draw_packing(ax, snap, walls, fn_ref, title, face=None):
    """Grains, wall grains and every contact with fn > 0 as a line of width ∝ fn.
    ``face``: optional RGBA colour per free grain (default light grey)."""
    ids, x, y, r = snap["id"], snap["x"], snap["y"], snap["radius"]
    wid, wx, wy, wr, length = walls[:5]
    # grains, plus their periodic images near the seam (clipped by the axes)
    circles, faces = [], []
    for dx in (-length, 0.0, length):
        near = (x + dx > -1.0) & (x + dx < length + 1.0)
        circles += [Circle((xi + dx, yi), ri)
                    for xi, yi, ri in zip(x[near], y[near], r[near])]
        if face is not None:
            faces.append(np.asarray(face)[near])
    ax.add_collection(PatchCollection(circles, facecolor=np.concatenate(faces)
                                      if face is not None else "0.88", edgecolor="0.55",
                                      linewidths=0.3))
    wc = []
    for dx in (-length, 0.0, length):
        wc += [Circle((xi + dx, yi), ri) for xi, yi, ri in zip(wx, wy, wr)]
    ax.add_collection(PatchCollection(wc, facecolor="0.45", edgecolor="0.25",
                                      linewidths=0.3))
    ci, cj, fn = snap["contact_i"], snap["contact_j"], snap["fn"]
    pos = fn > 0
    ci, cj, fn = ci[pos], cj[pos], fn[pos]
    allid = np.concatenate([ids, wid])
    allx = np.concatenate([x, wx])
    ally = np.concatenate([y, wy])
    order = np.argsort(allid)
    allid, allx, ally = allid[order], allx[order], ally[order]
    pi = np.searchsorted(allid, ci)
    pj = np.searchsorted(allid, cj)
    valid = (pi < allid.size) & (pj < allid.size)
    valid[valid] &= (allid[pi[valid]] == ci[valid]) & (allid[pj[valid]] == cj[valid])
    pi, pj, fn = pi[valid], pj[valid], fn[valid]
    xi, yi, xj, yj = allx[pi], ally[pi], allx[pj], ally[pj]
    d = xj - xi
    d -= length * np.round(d / length)       # minimum image across the periodic seam
    # each contact as two halves, from each centre towards the other's nearest image:
    # a seam-crossing contact then shows on both sides of the box, each half clipped
    seg_a = np.stack([np.c_[xi, yi], np.c_[xi + 0.5 * d, 0.5 * (yi + yj)]], axis=1)
    seg_b = np.stack([np.c_[xj, yj], np.c_[xj - 0.5 * d, 0.5 * (yi + yj)]], axis=1)
    lw = 0.3 + 3.5 * np.clip(fn / fn_ref, 0, 1.5)
    ax.add_collection(LineCollection(np.concatenate([seg_a, seg_b]),
                                     linewidths=np.concatenate([lw, lw]), colors="k",
                                     capstyle="round"))
    ax.set_xlim(0, length)
    ax.set_ylim(wy.min() - wr.max(), wy.max() + wr.max())
    ax.set_aspect("equal")
    ax.set_xlabel("x / x0")
    ax.set_ylabel("y / x0")
    ax.set_title(title, fontsize=9)
    return int(fn.size)


def _ledger_hint(runs, kind):
    """What to add to a note on a missing picture when some runs of ``kind`` are
    results-ledger points (they keep no series and no snapshots)."""
    if any(kind in r.kinds and not r.series for r in runs):
        return (" Results-ledger points keep no snapshots: report their run directories "
                "for this picture.")
    return ""


def _contact_runs(runs, kind):
    """(run, shear-stage snapshot frames) of the runs of a shear kind that saved contact
    forces (``[output] contacts = true``)."""
    return [(r, _snapshot_frames(r)) for r in runs
            if kind in r.kinds and r.scene.get("output", {}).get("contacts")]
