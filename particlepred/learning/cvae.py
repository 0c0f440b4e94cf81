"""The CVAE: joint futures of (pred, ego) as residuals on a kinematic prior (paper Sec. III-B).

    L = -E_q[log p(Y | X, z)] + beta * KL(q(z | X, Y) || N(0, I))

X is the conditioning (both histories in their own frames, Frenet states, path curvature ahead,
the surrounding vehicles as a set); Y the joint future residual in (s, d), normalised per
coordinate. The surrounding vehicles go through a shared per-vehicle MLP and a masked max-pool
(a permutation-invariant set encoder), so their number and order do not matter; dropout
regularises, because a naive interaction input overfits at 1 s (measured in the project's
design notes, and again here: see docs/learning.md, "Surrounding vehicles"). Only the decoder
runs at test time, with z ~ N(0, I) drawn from the caller's ``torch.Generator``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class CVAEConfig:
    """Sizes and loss weights. ``n_x``, ``n_future`` and ``n_surr_feat`` come from the data."""

    n_x: int
    n_future: int
    n_surr_feat: int = 10
    z_dim: int = 8
    hidden: int = 128
    surr_hidden: int = 32
    dropout: float = 0.1
    beta: float = 0.1
    use_surr: bool = True

    def as_dict(self):
        return asdict(self)


def _mlp(sizes, dropout=0.0):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.GELU())
            if dropout:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


class CVAE(nn.Module):
    """Conditional VAE over the joint (pred, ego) future residual, shape (2, F, 2).

    Examples
    --------
    >>> cfg = CVAEConfig(n_x=20, n_future=5)
    >>> model = CVAE(cfg).eval()
    >>> x, surr, mask = torch.zeros(3, 20), torch.zeros(3, 6, 10), torch.zeros(3, 6, dtype=torch.bool)
    >>> g = torch.Generator().manual_seed(0)
    >>> model.sample(x, surr, mask, 4, g).shape
    torch.Size([3, 4, 2, 5, 2])
    """

    def __init__(self, config: CVAEConfig):
        super().__init__()
        c = self.config = config
        self.n_y = 2 * c.n_future * 2
        cond_in = c.n_x + (c.surr_hidden if c.use_surr else 0)
        self.surr_net = _mlp([c.n_surr_feat, c.surr_hidden, c.surr_hidden])
        self.cond = _mlp([cond_in, c.hidden, c.hidden], c.dropout)
        self.posterior = _mlp([c.hidden + self.n_y, c.hidden, 2 * c.z_dim])
        self.decoder = _mlp([c.hidden + c.z_dim, c.hidden, c.hidden, self.n_y], c.dropout)

    def condition(self, x, surr, mask):
        """(B, n_x), (B, K, S), (B, K) -> (B, hidden)."""
        if self.config.use_surr:
            h = self.surr_net(surr)
            h = torch.where(mask[..., None], h, torch.full_like(h, -1e4)).amax(dim=1)
            h = torch.where(mask.any(dim=1, keepdim=True), h, torch.zeros_like(h))
            x = torch.cat([x, h], dim=-1)
        return self.cond(x)

    RES_BOUND = 6.0
    """Residuals are bounded softly to this many training standard deviations per coordinate."""

    def decode(self, h, z):
        raw = self.decoder(torch.cat([h, z], dim=-1)).view(*z.shape[:-1], 2, self.config.n_future, 2)
        return self.RES_BOUND * torch.tanh(raw / self.RES_BOUND)

    def loss(self, x, surr, mask, y):
        """Negative ELBO per window (mean), and its two parts."""
        h = self.condition(x, surr, mask)
        mu, logvar = self.posterior(torch.cat([h, y.flatten(1)], dim=-1)).chunk(2, dim=-1)
        logvar = logvar.clamp(-8.0, 8.0)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        recon = 0.5 * ((self.decode(h, z) - y) ** 2).flatten(1).sum(dim=1).mean()
        kl = 0.5 * (mu**2 + logvar.exp() - 1.0 - logvar).sum(dim=1).mean()
        return recon + self.config.beta * kl, recon, kl

    @torch.no_grad()
    def sample(self, x, surr, mask, n, generator=None):
        """N joint futures per window: (B, n, 2, F, 2) normalised residuals."""
        h = self.condition(x, surr, mask)
        z = torch.randn((h.shape[0], n, self.config.z_dim), generator=generator, dtype=h.dtype)
        return self.decode(h[:, None].expand(-1, n, -1), z)


def member_samples(k, n_members):
    """The samples member ``k`` of an ensemble of ``n_members`` decodes: every ``n_members``-th
    from ``k`` (``k::n_members``), so that any leading run of a window's samples (the first 6
    for minADE6, the first 20 drawn) mixes the members as the whole set does."""
    return slice(k, None, n_members)


class CVAEEnsemble(nn.Module):
    """K CVAEs of one architecture, sampled as one equal-weight mixture.

    Members are trained alone, each on its own draws of the training data, on one prior
    (``particlepred train --seed S --kf-from MODEL``); :meth:`sample` gives member k the samples
    ``k, k + K, k + 2K, …`` of each window (:func:`member_samples`). A mixture
    of independently trained networks averages out part of each one's own error (a deep
    ensemble, Lakshminarayanan et al., NeurIPS 2017); its cost is K condition passes, while the
    decoder still decodes n samples in all.

    Each member reads its own normalisation of the inputs: ``x`` is the K members' inputs side
    by side, (B, K n_x) (:meth:`~particlepred.learning.predictor.CVAEPredictor.tensors`), and
    each member's residuals are in its own units (the predictor scales each block back).
    It has the interface the predictor and the filters use (``config``, :meth:`condition`,
    :meth:`decode`, :meth:`sample`), and no loss.

    Examples
    --------
    >>> cfg = CVAEConfig(n_x=20, n_future=5)
    >>> ens = CVAEEnsemble([CVAE(cfg), CVAE(cfg)]).eval()
    >>> x, surr, mask = torch.zeros(3, 2 * 20), torch.zeros(3, 6, 10), torch.zeros(3, 6, dtype=torch.bool)
    >>> ens.sample(x, surr, mask, 5, torch.Generator().manual_seed(0)).shape
    torch.Size([3, 5, 2, 5, 2])
    """

    def __init__(self, members):
        super().__init__()
        members = list(members)
        if len(members) < 2 or any(m.config != members[0].config for m in members):
            raise ValueError("an ensemble needs two or more CVAEs of one config")
        self.config = members[0].config
        self.members = nn.ModuleList(members)

    def condition(self, x, surr, mask):
        """(B, members x n_x), (B, K, S), (B, K) -> (B, members x hidden): each member's
        conditioning of its own inputs, side by side."""
        n_x = self.config.n_x
        return torch.cat([m.condition(x[:, k * n_x:(k + 1) * n_x], surr, mask) for k, m in enumerate(self.members)],
                         dim=-1)

    def decode(self, h, z):
        """(B, n, members x hidden), (B, n, z_dim) -> (B, n, 2, F, 2): member k decodes the
        samples ``k::K`` (:func:`member_samples`) from its own part of ``h``."""
        if z.dim() != 3:
            raise ValueError("an ensemble decodes (windows, samples, z_dim) latents")
        K, H, F = len(self.members), self.config.hidden, self.config.n_future
        out = z.new_empty((*z.shape[:2], 2, F, 2))
        for k, m in enumerate(self.members):
            mine = member_samples(k, K)
            out[:, mine] = m.decode(h[:, mine, k * H:(k + 1) * H], z[:, mine])
        return out

    sample = CVAE.sample
