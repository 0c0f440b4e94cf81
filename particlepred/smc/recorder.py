"""Collect chosen quantities of each filter step; export to numpy or pandas.

The recorder keeps plain values (floats, small arrays) per step, never a copy of the filter:
``rho_posterior``, the grid posterior p(ρ) (G,), is the step result's own copy of the regime
posterior's marginal, so a recorder of a long stream holds G floats per step.
:func:`particlepred.viz.plot_rho` draws ``rho_mean``, ``rho_ci90``, ``p_rational_now`` and
``rho_posterior`` over time.

Examples
--------
>>> rec = Recorder(["rho_mean", "n_s"])
>>> class R: rho_mean, n_s = 0.4, 120
>>> rec.record(0.0, R()); rec.record(0.2, R())
>>> rec.to_numpy()["n_s"].tolist()
[120, 120]
"""

from __future__ import annotations

import numpy as np

QUANTITIES = ("rho_mean", "rho_ci90", "p_rational_now", "rational_share", "rho_posterior", "r", "ess", "n_s", "n_opt",
              "collision_rate", "mean_prediction")


class Recorder:
    """Record ``quantities`` (names of :class:`~particlepred.smc.filter.StepResult` fields, or
    ``mean_prediction``: the resampled pred trajectories' mean, (F, 2)) at each step."""

    def __init__(self, quantities=QUANTITIES):
        unknown = sorted(set(quantities) - set(QUANTITIES))
        if unknown:
            raise ValueError(f"unknown quantities {unknown}; choose from {list(QUANTITIES)}")
        self.quantities = tuple(quantities)
        self.t = []
        self.values = {q: [] for q in self.quantities}

    def record(self, t, result):
        """Append ``result``'s quantities (copies of its arrays) at time ``t`` (None: ``result.t``)."""
        self.t.append(float(result.t if t is None else t))
        for q in self.quantities:
            v = result.pred_xy.mean(0) if q == "mean_prediction" else getattr(result, q)
            self.values[q].append(np.array(v, copy=True) if isinstance(v, (np.ndarray, tuple, list)) else v)

    def to_numpy(self):
        """``{"t": (S,), name: (S, ...)}``."""
        return {"t": np.array(self.t), **{q: np.array(v) for q, v in self.values.items()}}

    def to_pandas(self):
        """One row per step; array quantities are flattened into columns (needs pandas)."""
        import pandas as pd

        cols = {"t": self.t}
        for q, vals in self.values.items():
            arr = np.array(vals)
            if arr.ndim == 1:
                cols[q] = arr
            else:
                flat = arr.reshape(len(arr), -1)
                for j in range(flat.shape[1]):
                    cols[f"{q}_{j}"] = flat[:, j]
        return pd.DataFrame(cols)
