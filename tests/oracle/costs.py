"""The numpy search costs (eqs. 1 and 3) of commit 0469354, frozen as the compiled kernels' oracle (tests only).

As it was: Search costs of the paper: formational error g_f (eq. 1), obstacle term g_o (eq. 3), edge cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation.params import Weights

Array = NDArray[np.float64]


def formational_error(x: Array, tau: Array) -> float:
    """E_f = 1/2 sum_i sum_{j != i} ||Y_ij||, Y_i = X_i - tau_i; x, tau (N, 2)."""
    y = x - tau
    d = y[:, None, :] - y[None, :, :]
    return 0.5 * float(np.sum(np.sqrt(np.sum(d * d, axis=-1))))


def g_formation(x: Array, tau: Array, beta: float) -> float:
    """Eq. (1): g_f = E_f / (N^2 beta), beta the formation's RMS radius (m)."""
    n = x.shape[0]
    if n < 2 or beta <= 0:
        return 0.0
    return formational_error(x, tau) / (n * n * beta)


def g_obstacle(c_o: Array, c_o_parent: Array, o_s: float) -> float:
    """Eq. (3) with c_o, c_o^P (per-agent clearances, (N,)) clipped to [0, o_s].

    Decision (METHOD): unclipped, g_o < 0 once min c_o > o_s, which breaks A*/RRT*; clipping (a range
    sensor saturating at o_s) keeps a = (o_s - min c_o)/o_s in [0, 1], g_o >= 0, and is the paper's
    formula inside the range.
    """
    c = np.clip(np.asarray(c_o, dtype=float), 0.0, o_s)
    cp = np.clip(np.asarray(c_o_parent, dtype=float), 0.0, o_s)
    a = (o_s - float(np.min(c))) / o_s
    return a * math.exp(-a * float(np.mean(c - cp)))


@dataclass(frozen=True)
class EdgeCost:
    """Cost terms of one edge; `total` = w_L L + lambda_1 g_f + lambda_2 g_o + w_s [switch]."""

    length: float
    formation: float
    obstacle: float
    switched: bool
    total: float

    @staticmethod
    def of(length: float, g_f: float, g_o: float, switched: bool, w: Weights) -> EdgeCost:
        total = w.length * length + w.formation * g_f + w.obstacle * g_o + (w.switch if switched else 0.0)
        return EdgeCost(length, g_f, g_o, switched, total)


def edge_cost(
    length: float, x: Array, tau: Array, beta: float, c_o: Array, c_o_parent: Array, o_s: float, switched: bool, w: Weights
) -> EdgeCost:
    """The cost of an edge from its predicted end state: length, eq. (1) at the end, eq. (3) between
    the parent's and the end's clearances, and the switch charge."""
    return EdgeCost.of(length, g_formation(x, tau, beta), g_obstacle(c_o, c_o_parent, o_s), switched, w)


def edge_costs(
    length: Sequence[float],
    x: Sequence[Array],
    tau: Sequence[Array],
    beta: Sequence[float],
    c_o: Sequence[Array],
    c_o_parent: Sequence[Array],
    o_s: float,
    switched: Sequence[bool],
    w: Weights,
) -> list[EdgeCost]:
    """`edge_cost` for M edges of one team size at once, one entry per edge: x, tau (N, 2), c_o,
    c_o_parent (N,) (equal to edge_cost edge by edge, to rounding)."""
    m = len(length)
    if m == 0:
        return []
    y = np.asarray(x, dtype=float) - np.asarray(tau, dtype=float)  # (M, N, 2)
    b = np.asarray(beta, dtype=float)
    n = y.shape[1]
    g_f = np.zeros(m)
    if n >= 2:
        dx = y[:, :, None, 0] - y[:, None, :, 0]
        dy = y[:, :, None, 1] - y[:, None, :, 1]
        e_f = 0.5 * np.sqrt(dx * dx + dy * dy).sum(axis=(1, 2))
        g_f = np.where(b > 0, e_f / (n * n * np.where(b > 0, b, 1.0)), 0.0)
    c = np.clip(np.asarray(c_o, dtype=float), 0.0, o_s)
    cp = np.clip(np.asarray(c_o_parent, dtype=float), 0.0, o_s)
    a = (o_s - c.min(axis=1)) / o_s
    g_o = a * np.exp(-a * (c - cp).mean(axis=1))
    terms = zip(length, g_f.tolist(), g_o.tolist(), switched, strict=True)
    return [EdgeCost.of(float(ln), gf, go, bool(sw), w) for ln, gf, go, sw in terms]


@dataclass(frozen=True)
class CostBreakdown:
    """Sums over a path: total (weighted), and the unweighted length, g_f and g_o sums."""

    total: float = 0.0
    length: float = 0.0
    formation: float = 0.0
    obstacle: float = 0.0
    switches: int = 0

    def add(self, e: EdgeCost) -> CostBreakdown:
        return CostBreakdown(
            self.total + e.total,
            self.length + e.length,
            self.formation + e.formation,
            self.obstacle + e.obstacle,
            self.switches + int(e.switched),
        )
