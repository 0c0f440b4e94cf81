"""A fitted cost as an artifact: named features, θ, scales and how its problems are built.

The file (``format: particlepred-irl-2``) holds θ and the scales by feature name, the horizon,
the nominal future and the KF it starts from, and the desired-speed rule, so a cost file is
all the MPC and the rational density need beside a route set and the ego's plan.
"""

from __future__ import annotations

import json
import os

import numpy as np

from particlepred._atomic import atomic_path
from particlepred._integrity import KF_SCHEMA, checked_fields, is_int, is_number
from particlepred.errors import DataError
from particlepred.kinematics import KFConfig
from particlepred.planning.cost import Cost
from particlepred.planning.demos import NOMINALS, V_DES_RULES, problems
from particlepred.planning.features import check_names

FORMAT = "particlepred-irl-2"


# the fit's record beside θ (fit_irl's meta and what fit-irl adds): a cost file holds no other field
META_KEYS = frozenset({"train_loglik_controls", "heldout_loglik", "heldout_loglik_handset", "heldout_loglik_shuffled",
                       "loglik_of", "theta_shuffled", "interaction_fixed_from", "collision_weight_fixed",
                       "n_train_demos", "n_heldout_demos", "scenario", "train_files", "heldout_files", "command"})


class CostModel:
    """θ by feature, the feature scales (each Σ_t φ's training mean, so θ = 1 is a neutral
    hand-set reference) and the problem settings.

    Parameters
    ----------
    names : sequence of str
    theta, scales : array (K,)
    n_steps : int
        Horizon in steps of ``dt``.
    nominal : {"kf", "ctra", "frenet"}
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
        unknown = sorted(set(self.meta) - META_KEYS)
        if unknown:  # refused before writing: the file could not be loaded back
            raise ValueError(f"{path}: the cost's meta has an unknown field {unknown[0]!r} (known: {', '.join(sorted(META_KEYS))})")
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
        from particlepred import _manifest

        _manifest.record(path)

    @classmethod
    def load(cls, path, allow_modified=None):
        """Read a cost file; every problem is one :class:`~particlepred.errors.DataError` line
        (a file modified since its folder's manifest too, unless ``allow_modified``)."""
        from particlepred import _manifest

        if os.path.exists(path):
            _manifest.check(path, allow_modified)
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
            feats = obj["features"]
            if not (isinstance(feats, list) and all(isinstance(k, str) for k in feats)):
                raise ValueError(f"features must be a list of names, got {feats!r}")
            names = check_names(tuple(feats))
            for key in ("theta", "scales"):
                block = obj[key]
                if not isinstance(block, dict):
                    raise ValueError(f"{key} must map each feature to a number")
                extra = sorted(set(block) - set(names))
                if extra:
                    raise ValueError(f"{key} has unknown feature {extra[0]!r}")
            theta = [obj["theta"][k] for k in names]
            scales = [obj["scales"][k] for k in names]
            if not all(is_number(v, 0.0, 1e6) for v in theta):
                raise ValueError(f"theta must be finite numbers in [0, 1e6], got {_first_bad(theta, 0.0, 1e6)!r}")
            if not all(is_number(v, 1e-9, 1e9) for v in scales):
                raise ValueError(f"scales must be finite numbers in [1e-09, 1e+09], got {_first_bad(scales, 1e-9, 1e9)!r}")
            kf = KFConfig(**checked_fields(obj["kf"], KF_SCHEMA, "kf", required=True))
            n_steps = obj["n_steps"]
            if not is_int(n_steps, 1, 100):
                raise ValueError(f"n_steps must be an integer in [1, 100], got {n_steps!r}")
            if not is_number(obj["dt"], 1e-3, 10.0):
                raise ValueError(f"dt must be a number in [0.001, 10] s, got {obj['dt']!r}")
            if obj["nominal"] not in NOMINALS or obj["v_des"] not in V_DES_RULES:
                raise ValueError(f"nominal must be one of {NOMINALS} and v_des one of {V_DES_RULES}")
            if "scenario" in obj and not isinstance(obj["scenario"], str):
                raise ValueError(f"scenario must be a string, got {obj['scenario']!r}")
            meta = {k: v for k, v in obj.items()
                    if k not in ("format", "features", "theta", "scales", "n_steps", "dt", "nominal", "v_des", "kf")}
            unknown = sorted(set(meta) - META_KEYS)
            if unknown:
                raise ValueError(f"unknown field {unknown[0]!r}")
            return cls(names, theta, scales, n_steps, obj["nominal"], kf, obj["v_des"], obj["dt"], meta)
        except DataError as exc:  # a schema line names the field; add the file
            raise DataError(f"{path}: corrupt IRL cost file ({exc})") from None
        except (KeyError, TypeError, ValueError) as exc:
            what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc)
            raise DataError(f"{path}: corrupt IRL cost file ({what})") from None


def _first_bad(values, lo, hi):
    return next((v for v in values if not is_number(v, lo, hi)), None)
