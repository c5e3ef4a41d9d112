"""Anderson acceleration of a fixed-point pose iteration (AA-ICP, Pavlov et al. 2018).

Point-to-point ICP is a fixed-point map T -> G(T) (match, then the closed-form fit) that converges
linearly and slowly when the overlap is partial: each step moves a fraction of the remaining way.
Anderson mixing extrapolates from the last few (T, G(T)) pairs in a 6/7-vector parameterisation
[rotation vector, translation(, log-scale)]; a jump that raises the truncated matching cost is undone
(back to the plain step G(T) of the point before it) and the history restarts.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf


def _params(T: np.ndarray) -> np.ndarray:
    s, R, t = tf.sim3_decompose(T)
    return np.concatenate([tf.so3_log(R), t, [np.log(s)]])


def _transform(u: np.ndarray) -> np.ndarray:
    return tf.make_transform(tf.so3_exp(u[:3]), u[3:6], scale=float(np.exp(u[6])))


class AndersonAccelerator:
    """``next(T, G(T), cost(T))`` returns the pose to evaluate next."""

    def __init__(self, memory: int = 5):
        self.memory = memory
        self.g: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.best_cost = np.inf
        self.fallback: np.ndarray | None = None  # the plain step to return to if the jump fails

    def next(self, T: np.ndarray, T_g: np.ndarray, cost: float) -> np.ndarray:
        if self.fallback is not None and cost > self.best_cost:
            # the last extrapolated pose is worse than where it came from: take the plain step instead
            T_back = self.fallback
            self.g, self.f, self.fallback = [], [], None
            return T_back
        self.best_cost = min(self.best_cost, cost)
        u, g = _params(T), _params(T_g)
        self.g.append(g)
        self.f.append(g - u)
        if len(self.g) > self.memory + 1:
            self.g.pop(0)
            self.f.pop(0)
        if len(self.g) < 2:
            self.fallback = None
            return T_g
        dF = np.diff(np.array(self.f), axis=0).T
        dG = np.diff(np.array(self.g), axis=0).T
        gamma = np.linalg.lstsq(dF, self.f[-1], rcond=None)[0]
        u_next = g - dG @ gamma
        if not np.all(np.isfinite(u_next)) or np.linalg.norm(u_next[:3]) >= np.pi:
            self.fallback = None
            return T_g
        self.fallback = T_g
        return _transform(u_next)
