"""The DiffuVolume reverse process in PyTorch (DESIGN §1.4–1.5), mirroring ``dv-core``.

Used for the PyTorch evaluation and to record the parity fixtures: every random draw goes
through :class:`Noise`, in the documented order (start state if from noise; then per step
with ``t_next ≥ 0`` the DDIM noise and the renewal draw), and can be recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from . import net


@dataclass
class Config:
    """A sampler configuration (fields as in ``dv_core::Config``)."""

    steps: int
    start: str  # "twohot" | "gaussian"
    eps_from: str  # "filter" | "state"
    renewal: str | None  # "uniform" | "gaussian" | "qsample_base" | "qsample_chain" | None
    tau_base: float
    tau_unc: float
    weights: list[float]
    eta: float = 1.0


PRESETS = {
    "acvnet-sceneflow": Config(5, "twohot", "filter", "uniform", 1.0, 3.0, [0.5, 0, 0, 0, 0.2, 0.3]),
    "pcwnet-kitti12": Config(3, "gaussian", "filter", "qsample_chain", 1.0, 1.0, [0.9, 0, 0, 0.1]),
    "igev-kitti15": Config(2, "gaussian", "filter", "qsample_base", 5.0, math.inf, [0.6, 0.1, 0.3]),
    "paper": Config(5, "gaussian", "state", "gaussian", 1.0, 3.0, [0.5, 0, 0, 0, 0.2, 0.3]),
    "no-iteration": Config(1, "gaussian", "filter", None, 1.0, 3.0, [0.0, 1.0]),
}
# The shipped bundle's default (model.toml): 3 steps from two-hot(d_base), no renewal, the last
# step alone (``dv --steps 3 --no-renewal --no-integration``).
BUNDLE_DEFAULT = Config(3, "twohot", "filter", None, 1.0, 3.0, [0.0, 0.0, 0.0, 1.0])


def config(method: str) -> Config:
    """A preset by name, ``bundle-default``, or ``plain-N``: N steps from two-hot(d_base)
    without renewal, the last step alone (``dv --steps N --no-renewal --no-integration``)."""
    if method == "bundle-default":
        return BUNDLE_DEFAULT
    if method.startswith("plain-"):
        n = int(method.removeprefix("plain-"))
        return Config(n, "twohot", "filter", None, 1.0, 3.0, [0.0] * n + [1.0])
    return PRESETS[method]


@dataclass
class Noise:
    """Seeded draws of full ``[L,h,w]`` tensors; ``record`` keeps them (little-endian f32)."""

    seed: int = 0
    record: bool = False
    replay: list[np.ndarray] | None = None
    drawn: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.gen = torch.Generator().manual_seed(self.seed)

    def _out(self, t: torch.Tensor) -> torch.Tensor:
        if self.replay is not None:
            t = torch.from_numpy(self.replay.pop(0)).reshape(t.shape)
        if self.record:
            self.drawn.append(t.numpy().astype("<f4").copy())
        return t

    def gaussian(self, shape) -> torch.Tensor:
        return self._out(torch.randn(shape, generator=self.gen))

    def uniform(self, shape) -> torch.Tensor:
        return self._out(torch.rand(shape, generator=self.gen))


def reliable_update(reliable: torch.Tensor, d: torch.Tensor, d_base: torch.Tensor, u: torch.Tensor, cfg: Config) -> torch.Tensor:
    """``reliable |= (bilinear ×4 reduction of keep) > 0`` (DESIGN §1.4)."""
    keep = ((d - d_base).abs() < cfg.tau_base) & (u < cfg.tau_unc)
    red = F.interpolate(keep.float()[:, None], scale_factor=0.25, mode="bilinear", align_corners=False)[:, 0]
    return reliable | (red > 0)


@torch.no_grad()
def sample(volume: torch.Tensor, base_agg, dv_agg, bias_table: torch.Tensor, cfg: Config, noise: Noise, renewed: list | None = None):
    """One frame. volume [1,C,L,h,w]; bias_table [T,L]. Returns (disparity, uncertainty, steps)
    where ``steps`` lists each step's full-res disparity. With a list ``renewed``, appends the
    share of cells each renewal resets (those not yet reliable)."""
    ab = net.cosine_alphas_cumprod()
    _, _, levels, h, w = volume.shape
    shape = (levels, h, w)
    needs_base = cfg.start == "twohot" or cfg.renewal is not None or cfg.weights[0] != 0
    d_base = u = None
    out = None
    if needs_base:
        d_base, u = net.regress(base_agg(volume))
        out = cfg.weights[0] * d_base
    if cfg.start == "twohot":
        x = (2 * net.twohot(d_base) - 1)[0]
    else:
        x = noise.gaussian(shape)
    # PCWNet's chained renewal lives in x-space from the start (DESIGN §1.5).
    chain = (2 * net.twohot(d_base) - 1)[0] if cfg.renewal == "qsample_chain" else None
    reliable = torch.zeros(1, h, w, dtype=torch.bool)
    steps = []
    for i, (t, t_next) in enumerate(net.ddim_pairs(cfg.steps)):
        filt = net.diffusion_filter(x[None], bias_table[t][None])
        d, u = net.regress(dv_agg(volume, filt))
        if cfg.renewal is not None:
            reliable = reliable_update(reliable, d, d_base, u, cfg)
        out = cfg.weights[i + 1] * d if out is None else out + cfg.weights[i + 1] * d
        steps.append(d[0].clone())
        if t_next < 0:
            break
        x0 = (2 * net.twohot(d) - 1).clamp(-1, 1)[0]
        e = filt[0, 0] if cfg.eps_from == "filter" else x
        inv = 1.0 / ab[t]
        eps = (math.sqrt(inv) / math.sqrt(inv - 1)) * e - (1.0 / math.sqrt(inv - 1)) * x0
        ab_next = ab[t_next]
        sigma = cfg.eta * math.sqrt((1 - ab[t] / ab_next) * (1 - ab_next) / (1 - ab[t]))
        c = math.sqrt(1 - ab_next - sigma**2)
        x = math.sqrt(ab_next) * x0 + c * eps + sigma * noise.gaussian(shape)
        if cfg.renewal is None:
            continue
        sa, sb = math.sqrt(ab[t]), math.sqrt(1 - ab[t])
        if cfg.renewal == "uniform":
            value = noise.uniform(shape)
        elif cfg.renewal == "gaussian":
            value = noise.gaussian(shape)
        elif cfg.renewal == "qsample_base":
            value = sa * (2 * net.twohot(d_base)[0] - 1) + sb * noise.gaussian(shape)
        else:
            chain = sa * chain + sb * noise.gaussian(shape)
            value = chain
        if renewed is not None:
            renewed.append(float((~reliable).float().mean()))
        x = torch.where(reliable, x, value)
    return out[0], u[0], steps
