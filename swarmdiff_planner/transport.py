"""Transport weights between a start and a goal GMM: the one linear program of the planner.

Both SwarmPRM and SwarmDiff plan one Gaussian trajectory per (start, goal) component
pair, then choose how much mass each pair carries:

    min_P  sum_ij P_ij C_ij   s.t.  sum_j P_ij = a_i,  sum_i P_ij = b_j,  P >= 0,

solved with HiGHS through scipy.optimize.linprog. Pairs without a trajectory get cost
+inf and are excluded from the program.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog


class TransportError(RuntimeError):
    """No feasible transport plan (e.g. every pair from one component failed)."""


def transport_plan(a: np.ndarray, b: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Optimal pair weights P (Ka, Kb) for marginals a (Ka,), b (Kb,) and costs (Ka, Kb).

    `a` and `b` are normalised to sum to one. Entries of `cost` that are inf or NaN mark
    pairs that cannot be used; their weight is exactly 0.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cost = np.asarray(cost, dtype=np.float64)
    ka, kb = len(a), len(b)
    if cost.shape != (ka, kb):
        raise ValueError(f"cost has shape {cost.shape}, expected ({ka}, {kb})")
    if np.any(a < 0) or np.any(b < 0) or a.sum() <= 0 or b.sum() <= 0:
        raise ValueError("marginals must be non-negative with positive mass")
    a, b = a / a.sum(), b / b.sum()
    usable = np.isfinite(cost)
    ii, jj = np.nonzero(usable)
    n = len(ii)
    # Equality rows: one per start component (sum over j), one per goal component (sum over i).
    a_eq = np.zeros((ka + kb, n))
    a_eq[ii, np.arange(n)] = 1.0
    a_eq[ka + jj, np.arange(n)] = 1.0
    res = linprog(cost[ii, jj], A_eq=a_eq, b_eq=np.concatenate([a, b]), bounds=(0, None),
                  method="highs")
    if res.status != 0:
        raise TransportError(f"no transport plan over the {n} usable pairs: {res.message}")
    plan = np.zeros((ka, kb))
    plan[ii, jj] = np.maximum(res.x, 0.0)
    return plan
