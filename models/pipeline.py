"""A trained checkpoint as one frame pipeline (pad → normalise → encoder → volume → sampler →
crop), the PyTorch twin of what ``dv-tract`` runs from the exported bundle."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from . import net, sampler


class Model:
    """Encoder, base and DV aggregators and the b(t) table of a checkpoint (eval mode)."""

    def __init__(self, ckpt_path: str):
        ck = torch.load(ckpt_path, map_location="cpu")
        self.encoder = net.Encoder().eval()
        self.encoder.load_state_dict(ck["encoder"])
        self.base = net.Aggregator().eval()
        self.base.load_state_dict(ck["aggregator"])
        self.dv = net.Aggregator().eval()
        self.tmlp = net.TimeMLP().eval()
        self.has_dv = "dv_aggregator" in ck
        if self.has_dv:
            self.dv.load_state_dict(ck["dv_aggregator"])
            self.tmlp.load_state_dict(ck["time_mlp"])
        else:  # a base-only checkpoint: the DV net is the base net with b(t) = 0
            self.dv.load_state_dict(ck["aggregator"])
        with torch.no_grad():
            self.bias = self.tmlp(torch.arange(net.T_STEPS)).float()  # [T, L]
        self.iters = ck.get("iter", 0)

    @staticmethod
    def pad(img: np.ndarray, multiple: int = net.PAD_MULTIPLE) -> np.ndarray:
        """Edge-replicate at the bottom and right to a multiple (DESIGN §4)."""
        h, w = img.shape[:2]
        ph, pw = -h % multiple, -w % multiple
        return np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge")

    @torch.no_grad()
    def volume(self, left: np.ndarray, right: np.ndarray) -> torch.Tensor:
        """Padded RGB uint8 pair -> volume [1,C,L,h,w]."""
        lt = net.normalise(torch.from_numpy(left)[None])
        rt = net.normalise(torch.from_numpy(right)[None])
        return net.build_volume(*self.encoder(lt, rt))

    @torch.no_grad()
    def run(self, left: np.ndarray, right: np.ndarray, method: str, seed: int = 0, noise: sampler.Noise | None = None):
        """Disparity [H,W] of one pair with ``method`` = ``base``, a sampler preset name or ``bundle-default``."""
        h, w = left.shape[:2]
        vol = self.volume(self.pad(left), self.pad(right))
        if method == "base":
            d, _ = net.regress(self.base(vol))
            return d[0, :h, :w].numpy()
        cfg = sampler.config(method) if isinstance(method, str) else method
        d, _, _ = sampler.sample(vol, self.base, self.dv, self.bias, cfg, noise or sampler.Noise(seed))
        return d[:h, :w].numpy()

    @torch.no_grad()
    def run_with_uncertainty(self, left: np.ndarray, right: np.ndarray, method: str, seed: int = 0):
        """(disparity, uncertainty) [H,W] of one pair: the base's or the last step's ``u``."""
        h, w = left.shape[:2]
        vol = self.volume(self.pad(left), self.pad(right))
        if method == "base":
            d, u = net.regress(self.base(vol))
            return d[0, :h, :w].numpy(), u[0, :h, :w].numpy()
        d, u, _ = sampler.sample(vol, self.base, self.dv, self.bias, sampler.config(method), sampler.Noise(seed))
        return d[:h, :w].numpy(), u[:h, :w].numpy()


def pad_like_runtime(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """[B,C,H,W] edge padding at bottom/right (used by tests of the export)."""
    h, w = x.shape[-2:]
    return F.pad(x, (0, -w % multiple, 0, -h % multiple), mode="replicate")
