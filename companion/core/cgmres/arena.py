"""One float arena per controller for all of its scratch, and its map.

The regions and their shapes are declared once (``region_shapes``); the
integer map ``lay`` carries each region's offset and shape, so the compiled
update cuts its views from the arena by name (``R_*``, derived from
``REGIONS``) without a hand-kept offset table. The float problem array
``prob`` (model, weights, target, solver settings) is declared the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from companion.core.cgmres.residual import C_SIZE, workspace_size
from companion.core.formation import GEO
from companion.core.jit import njit_inline
from companion.core.params import HP_SIZE
from companion.core.state import NU, NX
from companion.core.target import T_SIZE

# Integers of the problem and the settings, at the head of ``lay``.
HEADER = ("n_steps", "scheme", "sat", "k_max", "precondition", "block", "size", "kdim", "newton_max_iter", "shift")
H_N = HEADER.index("n_steps")
H_SCHEME = HEADER.index("scheme")
H_SAT = HEADER.index("sat")
H_KMAX = HEADER.index("k_max")
H_PRE = HEADER.index("precondition")
H_NB = HEADER.index("block")
H_SIZE = HEADER.index("size")
H_KDIM = HEADER.index("kdim")
H_NEWTON_IT = HEADER.index("newton_max_iter")
H_SHIFT = HEADER.index("shift")

# The arena's regions in memory order; their shapes are in ``region_shapes``.
REGIONS = (
    *("U", "dU", "ws", "vecs", "V", "H", "small", "prec"),
    *("lgeo", "yd", "obst", "xv", "dts", "ref", "uout", "tmp", "flags"),
)
R_U = REGIONS.index("U")
R_DU = REGIONS.index("dU")
R_WS = REGIONS.index("ws")
R_VECS = REGIONS.index("vecs")
R_V = REGIONS.index("V")
R_H = REGIONS.index("H")
R_SMALL = REGIONS.index("small")
R_PREC = REGIONS.index("prec")
R_LGEO = REGIONS.index("lgeo")
R_YD = REGIONS.index("yd")
R_OBST = REGIONS.index("obst")
R_XV = REGIONS.index("xv")
R_DTS = REGIONS.index("dts")
R_REF = REGIONS.index("ref")
R_UOUT = REGIONS.index("uout")
R_TMP = REGIONS.index("tmp")
R_FLAGS = REGIONS.index("flags")
MAX_DIMS = 4
_ENTRY = 1 + MAX_DIMS  # offset, then the shape padded with ones
_HEAD = len(HEADER)
LAY_SIZE = _HEAD + _ENTRY * len(REGIONS)

# Flags in the arena: the solution has started, and when.
F_STARTED, F_TSTART = 0, 1

# The float problem array: model, weights, target, then the solver settings.
SETTINGS = ("fd_step", "zeta", "newton_tol", "horizon_growth_rate", "horizon_dt", "warm_start")
P_HP = 0
P_CFG = P_HP + HP_SIZE
P_TP = P_CFG + C_SIZE
P_S = P_TP + T_SIZE
S_H = SETTINGS.index("fd_step")
S_ZETA = SETTINGS.index("zeta")
S_TOL = SETTINGS.index("newton_tol")
S_GROWTH = SETTINGS.index("horizon_growth_rate")
S_DTAU = SETTINGS.index("horizon_dt")
S_WARM = SETTINGS.index("warm_start")
PROB_SIZE = P_S + len(SETTINGS)


def region_shapes(n_steps: int, size: int, kdim: int, n_leaders: int, n_obstacles: int) -> dict[str, tuple[int, ...]]:
    """The shape of every region of ``REGIONS`` (the one declaration)."""
    n1 = n_steps + 1
    return {
        "U": (size,),
        "dU": (size,),
        "ws": (workspace_size(n_steps),),
        "vecs": (6, size),  # the solvers' vectors (F0, F1, F2, U + h v, r, M v)
        "V": (kdim + 1, size),  # Krylov basis
        "H": (kdim + 1, kdim),  # Hessenberg matrix
        "small": (4, kdim + 1),  # Givens cosines, sines, g, y
        "prec": (n_steps * NU, 9),  # preconditioner blocks
        "lgeo": (2, max(n_leaders, 1), n1, GEO),  # leader geometry at t and t + h
        "yd": (2, n1, 4),  # desired outputs at t and t + h
        "obst": (2, n_obstacles, n1, 3),  # neighbours' positions at t and t + h
        "xv": (2, NX),  # x(t + h) and dx/dt
        "dts": (2,),  # horizon step at t and t + h
        "ref": (6,),  # trim [u (4), roll, pitch]
        "uout": (NU,),  # the input to apply
        "tmp": (4, 16),  # forecasts read at a node
        "flags": (2,),
    }


class Krylov(NamedTuple):
    """GMRES's arrays (see ``gmres``)."""

    V: np.ndarray
    H: np.ndarray
    cs: np.ndarray
    sn: np.ndarray
    g: np.ndarray
    y: np.ndarray


class Layout:
    """The arena and its map for one problem size and neighbour count."""

    def __init__(self, n_steps: int, header: dict[str, int], n_leaders: int, n_obstacles: int) -> None:
        shapes = region_shapes(n_steps, header["size"], header["kdim"], n_leaders, n_obstacles)
        self.lay = np.zeros(LAY_SIZE, dtype=np.int64)
        self.lay[:_HEAD] = [int(header[name]) for name in HEADER]
        self.slices: dict[str, slice] = {}
        self.shapes = shapes
        offset = 0
        for k, name in enumerate(REGIONS):
            shape = shapes[name]
            size = int(np.prod(shape))
            e = _HEAD + _ENTRY * k
            self.lay[e] = offset
            self.lay[e + 1 : e + 1 + MAX_DIMS] = (*shape, *(1,) * (MAX_DIMS - len(shape)))
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.arena = np.zeros(offset)
        self.n_obstacles = n_obstacles
        self.uout = self.view("uout")

    def view(self, name: str) -> np.ndarray:
        """A region as a view of its declared shape."""
        return self.arena[self.slices[name]].reshape(self.shapes[name])


@njit_inline
def _span(lay, r):
    e = _HEAD + _ENTRY * r
    o = lay[e]
    size = lay[e + 1] * lay[e + 2] * lay[e + 3] * lay[e + 4]
    return o, o + size, e


@njit_inline
def view1(arena, lay, r):
    a, b, _ = _span(lay, r)
    return arena[a:b]


@njit_inline
def view2(arena, lay, r):
    a, b, e = _span(lay, r)
    return arena[a:b].reshape((lay[e + 1], lay[e + 2]))


@njit_inline
def view4(arena, lay, r):
    a, b, e = _span(lay, r)
    return arena[a:b].reshape((lay[e + 1], lay[e + 2], lay[e + 3], lay[e + 4]))


@njit_inline
def view3(arena, lay, r):
    a, b, e = _span(lay, r)
    return arena[a:b].reshape((lay[e + 1], lay[e + 2], lay[e + 3]))
