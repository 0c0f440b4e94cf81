"""A fitted cost as an artifact: named features, θ, scales and how its problems are built.

The file (``format: particlepred-irl-2``) holds θ and the scales by feature name, the horizon,
the nominal future and the KF it starts from, and the desired-speed rule, so a cost file is
all the MPC and the rational density need beside a route set and the ego's plan.
"""

from __future__ import annotations

import json
import math

import numpy as np

from particlepred._atomic import atomic_path
from particlepred.errors import DataError
from particlepred.kinematics import KFConfig
from particlepred.planning.cost import Cost
from particlepred.planning.demos import NOMINALS, V_DES_RULES, problems
from particlepred.planning.features import check_names

FORMAT = "particlepred-irl-2"


class CostModel:
    """θ by feature, the feature scales (each Σ_t φ's training mean, so θ = 1 is a neutral
    hand-set reference) and the problem settings.

    Parameters
    ----------
    names : sequence of str
    theta, scales : array (K,)
    n_steps : int
        Horizon in steps of ``dt``.
    nominal : {"kf", "frenet"}
    kf : KFConfig
        The pred's KF the state and the nominal come from.
    v_des : str
        Desired-speed rule (:data:`~particlepred.planning.demos.V_DES_RULES`).
    meta : dict
        Fit results and provenance, saved as is.
    """

    def __init__(self, names, theta, scales, n_steps=5, nominal="kf", kf=KFConfig(), v_des="hist_max", dt=0.2,
                 meta=None):
        self.names = check_names(tuple(names))
        self.theta = np.asarray(theta, dtype=np.float64)
        self.scales = np.asarray(scales, dtype=np.float64)
        if self.theta.shape != (len(self.names),) or self.scales.shape != self.theta.shape:
            raise ValueError("theta and scales need one value per feature")
        if nominal not in NOMINALS or v_des not in V_DES_RULES:
            raise ValueError(f"nominal must be one of {NOMINALS} and v_des one of {V_DES_RULES}")
        self.n_steps, self.nominal, self.kf, self.v_des, self.dt = int(n_steps), nominal, kf, v_des, float(dt)
        self.meta = dict(meta or {})

    @property
    def weights(self):
        """θ / scales (K,), in the order of :attr:`names`."""
        return self.theta / self.scales

    def weight(self, name):
        """θ / scale of one feature (0 if the cost lacks it)."""
        return float(self.weights[self.names.index(name)]) if name in self.names else 0.0

    @property
    def cost(self):
        """The :class:`~particlepred.planning.cost.Cost` with these weights."""
        return Cost(self.names, self.weights)

    def with_theta(self, theta):
        """The same model with other weights (the hand-set and shuffled references)."""
        return CostModel(self.names, theta, self.scales, self.n_steps, self.nominal, self.kf, self.v_des, self.dt,
                         self.meta)

    def problems(self, scenes, routeset, **kw):
        """:func:`~particlepred.planning.demos.problems` with this model's settings."""
        return problems(scenes, routeset, nominal=self.nominal, kf=self.kf, v_des=self.v_des,
                        n_future=kw.pop("n_future", self.n_steps), **kw)

    def save(self, path):
        obj = {
            "format": FORMAT,
            "features": list(self.names),
            "theta": {k: float(v) for k, v in zip(self.names, self.theta)},
            "scales": {k: float(v) for k, v in zip(self.names, self.scales)},
            "n_steps": self.n_steps, "dt": self.dt, "nominal": self.nominal, "v_des": self.v_des,
            "kf": {"q": self.kf.q, "r": self.kf.r, "p_vel": self.kf.p_vel, "p_acc": self.kf.p_acc, "dt": self.kf.dt},
            **self.meta,
        }
        with atomic_path(path) as tmp:
            with open(tmp, "w") as fh:
                json.dump(obj, fh, indent=2)
                fh.write("\n")

    @classmethod
    def load(cls, path):
        """Read a cost file; every problem is one :class:`~particlepred.errors.DataError` line."""
        try:
            with open(path) as fh:
                obj = json.load(fh)
        except FileNotFoundError:
            raise DataError(f"{path}: IRL cost file not found") from None
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: unreadable IRL cost file ({type(exc).__name__}: {exc})") from None
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            fmt = obj.get("format") if isinstance(obj, dict) else None
            hint = " (an older cost: refit it with `particlepred fit-irl`)" if fmt == "particlepred-irl-1" else ""
            raise DataError(f"{path}: not a {FORMAT} cost file{hint}")
        try:
            names = check_names(tuple(obj["features"]))
            theta = [obj["theta"][k] for k in names]
            scales = [obj["scales"][k] for k in names]
            kf = obj["kf"]
            nums = theta + scales + [kf[k] for k in ("q", "r", "p_vel", "p_acc", "dt")] + [obj["dt"]]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in nums):
                raise ValueError("theta, scales, kf and dt must be finite numbers")
            n_steps = obj["n_steps"]
            if not (isinstance(n_steps, int) and not isinstance(n_steps, bool) and 1 <= n_steps <= 100):
                raise ValueError(f"n_steps must be an integer in [1, 100], got {n_steps!r}")
            if min(theta) < 0 or max(theta) > 1e6 or min(scales) <= 0 or kf["q"] <= 0 or kf["r"] <= 0 or obj["dt"] <= 0:
                raise ValueError("theta must be in [0, 1e6], scales, kf q and r and dt > 0")
            meta = {k: v for k, v in obj.items()
                    if k not in ("format", "features", "theta", "scales", "n_steps", "dt", "nominal", "v_des", "kf")}
            return cls(names, theta, scales, n_steps, obj["nominal"], KFConfig(**kf), obj["v_des"], obj["dt"], meta)
        except (KeyError, TypeError, ValueError) as exc:
            what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc)
            raise DataError(f"{path}: corrupt IRL cost file ({what})") from None
