# %% [markdown]
# # 02 — Learned futures, the rational optimum, and one filter step
#
# Shipped models only: the 1 s CVAE (`models/cvae-ft-1s`), the IRL cost (`models/irl-ft`) and the
# FT route set, on the embedded held-out recording vehicle_tracks_033. Seeded throughout.

# %%
import numpy as np
import torch

from particlepred.geometry.routeset import RouteSet
from particlepred.learning.predictor import CVAEPredictor
from particlepred.planning.irl import CostModel
from particlepred.planning.density import RationalDensity
from particlepred.planning.mpc import MPC
from particlepred.resources import data_dir, models_dir, routeset_path
from particlepred.scenes.build import build_scenes
from particlepred.smc.filter import PredictionFilter

routes = RouteSet.load(routeset_path("DR_USA_Roundabout_FT"))
scenes = build_scenes([str(data_dir() / "recorded_trackfiles" / "DR_USA_Roundabout_FT" / "vehicle_tracks_033.csv")], routes)
cvae = CVAEPredictor.load(models_dir() / "cvae-ft-1s")
cost = CostModel.load(models_dir() / "irl-ft" / "cost.json")
w = int(np.argmin(np.abs(scenes.t_ego - scenes.t_pred)))  # the most interactive window

# %% [markdown]
# ## Joint futures from the CVAE
# The frame comes from the route posterior of the 1 s histories, never from the future.

# %%
batch = cvae.batch(scenes.take(np.array([w])), routes, "posterior")
out = cvae.sample(batch, routes, 100, torch.Generator().manual_seed(0))
err = np.hypot(*(out["xy"][0, :, 0].mean(0) - scenes.pred_xy[w, 6:]).T)
print(f"pred: error of the mean of 100 samples at 1 s {err[-1]:.2f} m; samples {out['xy'].shape}")

# %% [markdown]
# ## The rational optimum under the learned cost
# The ego's recorded future plays the ego's plan.

# %%
(p,), (u_true,) = cost.problems(scenes, routes, windows=[w])
mpc = MPC(cost)
opt = mpc.optimum(p)
print(f"C(optimum) = {opt.cost:.2f} <= C(recorded) = {mpc.true_cost(u_true, p):.2f}; fallback: {opt.fallback}")

# %% [markdown]
# The rational hypothesis is a distribution, not one trajectory: the max-ent model expanded at
# the optimum, u ~ N(u*, H⁻¹), pushed through the linear rollout.

# %%
dens = RationalDensity.at_optimum(mpc, p, opt)
_, draws, clipped = dens.sample(200, np.random.default_rng(0))
print(f"rational draws {draws.shape}; spread at 1 s {np.sqrt(np.trace(dens.cov_sd[-1])):.2f} m; clipped {clipped:.3f}")

# %% [markdown]
# ## Algorithm 1, streamed along the pair
# ρ = P(rational) starts uniform; each new observation updates it.

# %%
stream = scenes.pair_windows(scenes.pair_keys()[w])
filt = PredictionFilter(cvae, cost, routes, n_particles=300, seed=0)
for k in stream[:6]:
    r = filt.step(scenes, k, ego_plan=scenes.ego_xy[k, 6:])
    print(f"rho {r.rho_mean:.3f} [{r.rho_ci90[0]:.3f}, {r.rho_ci90[1]:.3f}]  N_s {r.n_s}  N_opt {r.n_opt}  "
          f"ESS {r.ess:.0f}  collision rate {r.collision_rate:.3f}")
