"""The two rigid rough walls: rows of glued grains and their motion laws.

Each wall is a rigid body: its grains keep their base x positions, shifted by the wall's
x displacement ``WOFF``, at the wall's height ``WY``. Motion modes (``kernels.layout``):
held, prescribed velocity, free in x (relaxation: M dvx/dt = F_x of the grains), and CFBC
(prescribed vx, M dvy/dt = F_y of the grains - N l). The wall forces are global exact
sums, so the walls move identically on every rank.
"""
from dataclasses import dataclass

import numpy as np

from .kernels import layout as K


@dataclass
class Walls:
    gx: np.ndarray       # base x of every wall grain, bottom wall first
    side: np.ndarray     # 0 bottom, 1 top
    ids: np.ndarray      # global ids (distinct from free-grain ids)
    start: np.ndarray    # wall grains of side s: [start[s], start[s+1])
    state: np.ndarray    # (2, NW)
    radius: float

    @classmethod
    def build(cls, bottom_x, bottom_ids, y_bottom, top_x, top_ids, y_top, radius, grain_mass,
              mass=None):
        gx = np.concatenate([bottom_x, top_x]).astype(float)
        side = np.concatenate([np.zeros(len(bottom_x), np.int64), np.ones(len(top_x), np.int64)])
        ids = np.concatenate([bottom_ids, top_ids]).astype(np.int64)
        # within a side, order by id so that a grain's wall contacts are summed in id order
        order = np.lexsort((ids, side))
        gx, side, ids = gx[order], side[order], ids[order]
        start = np.array([0, len(bottom_x), len(bottom_x) + len(top_x)], np.int64)
        st = np.zeros((2, K.NW))
        st[0, K.WY] = y_bottom
        st[1, K.WY] = y_top
        for s, n in ((0, len(bottom_x)), (1, len(top_x))):
            st[s, K.WMASS] = mass if mass is not None else grain_mass * n
        st[:, K.WYREF] = st[:, K.WY]
        return cls(gx, side, ids, start, st, float(radius))

    @classmethod
    def regular(cls, length, y_bottom, y_top, diameter, first_id, grain_mass, mass=None):
        """Touching grains of the given diameter spaced l/round(l) along x (SPEC §1)."""
        nw = max(1, int(round(length / diameter)))
        x = (np.arange(nw) + 0.5) * (length / nw)
        ids_b = first_id + np.arange(nw)
        ids_t = first_id + nw + np.arange(nw)
        return cls.build(x, ids_b, y_bottom, x, ids_t, y_top, diameter / 2, grain_mass, mass)

    @property
    def h(self):
        """Distance between the walls' inner tangent lines."""
        return self.state[1, K.WY] - self.state[0, K.WY] - 2.0 * self.radius

    def set_mode(self, side, mode, vx=0.0, vy=0.0, normal_stress=0.0):
        st = self.state[side]
        st[K.WMODE] = mode
        st[K.WVX] = vx
        st[K.WVY] = vy
        st[K.WNSTRESS] = normal_stress

    def hold_all(self):
        for s in (0, 1):
            self.set_mode(s, K.HELD)
