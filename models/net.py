"""GwcNet-style lite backbone and the DiffuVolume pieces (DESIGN §1, §4, §5).

The encoder maps a normalised pair to 1/4-resolution features; the cost volume is built from
them outside the graphs (in ``dv-core`` at inference, :func:`build_volume` here); the
aggregator maps a ``C×L×h×w`` volume (times the filter ``W``) to a one-channel logit cost;
regression (:func:`regress`) is trilinear upsampling + softmax + soft-argmin.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

MAXDISP = 192
LEVELS = MAXDISP // 4  # L
GROUPS = 8  # G: group-wise correlation groups (paper Eq. 2)
GWC_FEATURES = 32  # F: channels correlated in groups of F/G
CAT_FEATURES = 4  # Fc: concatenation features per view (paper Eq. 1)
VOLUME_CHANNELS = GROUPS + 2 * CAT_FEATURES  # C
T_STEPS = 1000
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
PAD_MULTIPLE = 16  # two stride-2 3-D convs below 1/4 resolution


# ---------------------------------------------------------------- schedule (DESIGN §1.1)
def cosine_alphas_cumprod(t_steps: int = T_STEPS, s: float = 0.008) -> np.ndarray:
    """ᾱ_t for t = 0..T−1 in float64, recomputed from the clipped betas."""
    i = np.arange(t_steps + 1, dtype=np.float64)
    ab = np.cos(((i / t_steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    ab = ab / ab[0]
    betas = np.clip(1 - ab[1:] / ab[:-1], 0, 0.999)
    return np.cumprod(1.0 - betas)


def ddim_pairs(steps: int, t_steps: int = T_STEPS) -> list[tuple[int, int]]:
    """(t, t_next) pairs: linspace(−1, T−1, S+1) truncated, reversed."""
    times = [int(v) for v in np.linspace(-1, t_steps - 1, steps + 1)][::-1]
    return list(zip(times[:-1], times[1:]))


# ---------------------------------------------------------------- two-hot (DESIGN §1.2)
def twohot(disp: torch.Tensor, maxdisp: int = MAXDISP) -> torch.Tensor:
    """Full-res disparity [B,H,W] -> two-hot probabilities [B,L,H/4,W/4]."""
    levels = maxdisp // 4
    d = disp.clamp(0, maxdisp - 1).unsqueeze(1)
    d = F.interpolate(d, scale_factor=0.25, mode="bilinear", align_corners=False)[:, 0] / 4.0
    k = d.floor()
    frac = d - k
    k = k.long()
    top = k >= levels - 1
    out = torch.zeros(d.shape[0], levels, d.shape[1], d.shape[2], dtype=disp.dtype, device=disp.device)
    lo = torch.where(top, torch.ones_like(frac), 1 - frac)
    hi = torch.where(top, torch.zeros_like(frac), frac)
    out.scatter_(1, k.clamp(max=levels - 1).unsqueeze(1), lo.unsqueeze(1))
    out.scatter_add_(1, (k + 1).clamp(max=levels - 1).unsqueeze(1), hi.unsqueeze(1))
    return out


# ---------------------------------------------------------------- regression (DESIGN §3)
def regress(cost: torch.Tensor, maxdisp: int = MAXDISP) -> tuple[torch.Tensor, torch.Tensor]:
    """cost [B,L,h,w] (logit) -> disparity, uncertainty [B,4h,4w]."""
    b, _, h, w = cost.shape
    up = F.interpolate(cost.unsqueeze(1), size=(maxdisp, 4 * h, 4 * w), mode="trilinear", align_corners=False)[:, 0]
    p = F.softmax(up, dim=1)
    dv = torch.arange(maxdisp, dtype=cost.dtype, device=cost.device).view(1, maxdisp, 1, 1)
    d = (p * dv).sum(1)
    u = (p * (dv - d.unsqueeze(1)).abs()).sum(1)
    return d, u


# ---------------------------------------------------------------- volume (DESIGN §4, features form)
def build_volume(gl: torch.Tensor, gr: torch.Tensor, cl: torch.Tensor, cr: torch.Tensor, levels: int = LEVELS) -> torch.Tensor:
    """[B,C,L,h,w]: G group means of products, then Fc left, then Fc right at x−l; 0 where x<l."""
    b, f, h, w = gl.shape
    fc = cl.shape[1]
    vol = gl.new_zeros(b, GROUPS + 2 * fc, levels, h, w)
    for l in range(levels):
        if l >= w:
            break
        prod = (gl[..., l:] * gr[..., : w - l]).view(b, GROUPS, f // GROUPS, h, w - l).mean(2)
        vol[:, :GROUPS, l, :, l:] = prod
        vol[:, GROUPS : GROUPS + fc, l, :, l:] = cl[..., l:]
        vol[:, GROUPS + fc :, l, :, l:] = cr[..., : w - l]
    return vol


# ---------------------------------------------------------------- networks
def conv_bn(cin: int, cout: int, k: int = 3, s: int = 1, relu: bool = True) -> nn.Sequential:
    """2-D conv + BN (+ ReLU)."""
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def conv3d_bn(cin: int, cout: int, s: int = 1, relu: bool = True) -> nn.Sequential:
    """3-D 3×3×3 conv + BN (+ ReLU)."""
    layers: list[nn.Module] = [nn.Conv3d(cin, cout, 3, s, 1, bias=False), nn.BatchNorm3d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ResBlock(nn.Module):
    """Basic 2-D residual block."""

    def __init__(self, c: int):
        super().__init__()
        self.a = conv_bn(c, c)
        self.b = conv_bn(c, c, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


class Encoder(nn.Module):
    """Image pair -> 1/4-resolution group-correlation and concatenation features."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_bn(3, 16, s=2), conv_bn(16, 32, s=2))
        self.res = nn.Sequential(ResBlock(32), ResBlock(32))
        self.gwc = nn.Conv2d(32, GWC_FEATURES, 1)
        self.cat = nn.Conv2d(32, CAT_FEATURES, 1)

    def one(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.res(self.stem(x))
        return self.gwc(f), self.cat(f)

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        gl, cl = self.one(left)
        gr, cr = self.one(right)
        return gl, gr, cl, cr


class Aggregator(nn.Module):
    """Small 3-D hourglass: most work at 1/8 and 1/16 of the image, a cheap 1/4 skip.

    ``forward(volume, filter)`` multiplies the filter in (DESIGN §4: the graph takes both so the
    runtime never materialises ``V ⊙ W``); the base network is called with ``filter=None``."""

    def __init__(self, c: int = VOLUME_CHANNELS):
        super().__init__()
        self.skip = nn.Sequential(nn.Conv3d(c, 8, 1, bias=False), nn.BatchNorm3d(8), nn.ReLU(inplace=True))
        self.down1 = conv3d_bn(c, 16, s=2)  # 1/8
        self.mid1 = conv3d_bn(16, 16)
        self.down2 = conv3d_bn(16, 32, s=2)  # 1/16
        self.mid2 = conv3d_bn(32, 32)
        self.up2 = nn.Sequential(nn.ConvTranspose3d(32, 16, 3, 2, 1, 1, bias=False), nn.BatchNorm3d(16))
        self.mid3 = conv3d_bn(16, 16)
        self.up1 = nn.Sequential(nn.ConvTranspose3d(16, 8, 3, 2, 1, 1, bias=False), nn.BatchNorm3d(8))
        # No 8→8 conv at 1/4: it alone would cost 3.2 GFLOP at 640×480 (budget: 8 per pass).
        self.head = nn.Conv3d(8, 1, 3, 1, 1)

    def forward(self, volume: torch.Tensor, filt: torch.Tensor | None = None) -> torch.Tensor:
        """Cost [B,L,h,w]."""
        return self.cost5d(volume, filt)[:, 0]  # index, never squeeze (DESIGN §8)

    def cost5d(self, volume: torch.Tensor, filt: torch.Tensor | None = None) -> torch.Tensor:
        """Cost [B,1,L,h,w] (the exported graph's output)."""
        v = volume if filt is None else volume * filt
        a = self.down1(v)
        a = self.mid1(a)
        b = self.mid2(self.down2(a))
        a = F.relu(self.up2(b) + a)
        a = self.mid3(a)
        x = F.relu(self.up1(a) + self.skip(v))
        return self.head(x)


def sinusoidal(t: torch.Tensor, dim: int = LEVELS) -> torch.Tensor:
    """Sinusoidal embedding of integer t: dim/2 sines then dim/2 cosines."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32, device=t.device) / (half - 1))
    arg = t.float()[:, None] * freqs[None]
    return torch.cat([arg.sin(), arg.cos()], -1)


class TimeMLP(nn.Module):
    """b(t) ∈ R^L: Linear(L,4L) → GELU → Linear(4L,4L) → SiLU → Linear(4L,L) (DESIGN §1.3)."""

    def __init__(self, levels: int = LEVELS):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(levels, 4 * levels), nn.GELU(), nn.Linear(4 * levels, 4 * levels), nn.SiLU(), nn.Linear(4 * levels, levels)
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.net(sinusoidal(t))


def diffusion_filter(x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """W = (clamp(x + b, −1, 1) + 1)/2, x [B,L,h,w], bias [B,L] -> [B,1,L,h,w]."""
    return ((x + bias[:, :, None, None]).clamp(-1, 1) + 1).mul(0.5).unsqueeze(1)


def normalise(img_u8: torch.Tensor) -> torch.Tensor:
    """[B,H,W,3] uint8 -> [B,3,H,W] float, RGB, (x/255 − mean)/std."""
    x = img_u8.permute(0, 3, 1, 2).float() / 255.0
    m = torch.tensor(MEAN).view(1, 3, 1, 1)
    s = torch.tensor(STD).view(1, 3, 1, 1)
    return (x - m) / s


def _linear_weights(n_out: int, n_in: int) -> torch.Tensor:
    """[n_out, n_in] matrix of 1-D linear interpolation, align_corners=False, PyTorch clamping."""
    scale = n_in / n_out
    src = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * scale - 0.5).clamp(min=0)
    i0 = src.floor().long().clamp(max=n_in - 1)
    i1 = (i0 + 1).clamp(max=n_in - 1)
    frac = (src - i0).float()
    m = torch.zeros(n_out, n_in)
    m[torch.arange(n_out), i0] += 1 - frac
    m[torch.arange(n_out), i1] += frac
    return m


def _taps(dst: torch.Tensor, n_in: int, n_out: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two source taps and the fraction for destination indices (align_corners=False)."""
    src = ((dst.double() + 0.5) * (n_in / n_out) - 0.5).clamp(min=0)
    i0 = src.floor().long().clamp(max=n_in - 1)
    return i0, (i0 + 1).clamp(max=n_in - 1), (src - i0).float()


def regress_at(cost: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor, maxdisp: int = MAXDISP) -> torch.Tensor:
    """:func:`regress`'s disparity at chosen full-res pixels only (same semantics, far cheaper).

    cost [B,L,h,w]; ys, xs [B,N] integer pixel coordinates -> [B,N]. Used for the training loss."""
    b, levels, h, w = cost.shape
    y0, y1, fy = _taps(ys, h, 4 * h)
    x0, x1, fx = _taps(xs, w, 4 * w)
    flat = cost.reshape(b, levels, h * w)

    def at(yi: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        return torch.gather(flat, 2, (yi * w + xi)[:, None, :].expand(b, levels, -1))  # [B,L,N]

    fy, fx = fy[:, None], fx[:, None]
    col = (1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x1)) + fy * ((1 - fx) * at(y1, x0) + fx * at(y1, x1))
    up = torch.einsum("dl,bln->bdn", _linear_weights(maxdisp, levels).to(cost.device), col)
    p = F.softmax(up, dim=1)
    dv = torch.arange(maxdisp, dtype=cost.dtype, device=cost.device).view(1, maxdisp, 1)
    return (p * dv).sum(1)
