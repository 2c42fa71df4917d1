"""Procedural stereo scenes: layered slanted planes with real occlusions.

Every layer is a shape (polygon, ellipse, thin bar, or the full-frame background) carrying a
slanted disparity plane ``d(x, y) = a·x + b·y + c`` and a texture, both defined in *left*
image coordinates. Both views are rendered by inverse mapping with a per-pixel z-buffer on
disparity (larger = nearer): for a right pixel ``xr`` the layer point it sees solves
``xl − d(xl, y) = xr``, i.e. ``xl = (xr + b·y + c) / (1 − a)``. So the right view is exactly
the left scene seen from the second camera: occlusions, disocclusions and the out-of-frame
band are physical, not painted. No real benchmark images are used anywhere.

Deterministic per seed; splits use disjoint seed ranges (see ``SPLITS``).

    python -m models.synth --split test --count 20 --out data/synthetic/test
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

import numpy as np

# Disjoint seed ranges per split: a scene is identified by its seed alone.
SPLITS = {"train": (0, 1_000_000), "val": (1_000_000, 1_100_000), "test": (2_000_000, 2_100_000)}


@dataclass
class Scene:
    """One rendered stereo pair with its left-view ground truth."""

    left: np.ndarray  # H×W×3 uint8
    right: np.ndarray  # H×W×3 uint8
    disparity: np.ndarray  # H×W float32, left view, pixels
    occlusion: np.ndarray  # H×W bool, True where the left pixel is not visible in the right view


def _value_noise(rng: np.random.Generator, h: int, w: int, octaves: int) -> np.ndarray:
    """Multi-octave value noise in [0, 1] (bilinear upsampling of random grids)."""
    import cv2

    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells + 1, cells * w // h + 2)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR if o < 3 else cv2.INTER_CUBIC)
        total += amp
        amp *= 0.6
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


_PHOTOS: list[np.ndarray] | None = None


def _package_photos() -> list[np.ndarray]:
    """Non-stereo photos shipped inside installed packages (matplotlib's / scikit-image's samples).

    Optional: returns an empty list when no such package is installed."""
    global _PHOTOS
    if _PHOTOS is not None:
        return _PHOTOS
    import glob

    from PIL import Image

    paths: list[str] = []
    for mod in ("skimage", "matplotlib"):
        try:
            pkg = __import__(mod)
        except ImportError:
            continue
        root = os.path.dirname(pkg.__file__)
        for ext in ("png", "jpg"):
            paths += glob.glob(os.path.join(root, "**", f"*.{ext}"), recursive=True)
    photos = []
    for p in sorted(paths):
        try:
            im = Image.open(p).convert("RGB")
        except Exception:  # noqa: BLE001 - any unreadable sample is skipped
            continue
        if min(im.size) >= 200:
            photos.append(np.asarray(im, np.float32) / 255.0)
    _PHOTOS = photos
    return photos


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A texture in [0,1]^3 of size h×w: noise, repetitive stripes, flat colour, or a photo crop."""
    import cv2

    kind = rng.choice(["noise", "noise", "stripes", "flat", "checker", "photo"], p=[0.3, 0.15, 0.15, 0.12, 0.08, 0.2])
    colour = rng.random(3).astype(np.float32)
    colour2 = rng.random(3).astype(np.float32)
    if kind == "photo":
        photos = _package_photos()
        if photos:
            ph = photos[rng.integers(len(photos))]
            scale = rng.uniform(0.5, 2.0)
            ph = cv2.resize(ph, None, fx=scale, fy=scale)
            ph = np.tile(ph, (h // ph.shape[0] + 1, w // ph.shape[1] + 1, 1))
            y0 = rng.integers(ph.shape[0] - h + 1)
            x0 = rng.integers(ph.shape[1] - w + 1)
            return np.ascontiguousarray(ph[y0 : y0 + h, x0 : x0 + w])
        kind = "noise"
    if kind == "noise":
        n = _value_noise(rng, h, w, int(rng.integers(3, 7)))
        fine = rng.random((h, w)).astype(np.float32)
        n = (1 - 0.3 * rng.random()) * n + 0.3 * rng.random() * fine
        return n[..., None] * colour + (1 - n[..., None]) * colour2
    if kind == "stripes":
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(4, 24)
        s = 0.5 + 0.5 * np.sin((np.cos(ang) * xx + np.sin(ang) * yy) * 2 * np.pi / period)
        return s[..., None] * colour + (1 - s[..., None]) * colour2
    if kind == "checker":
        yy, xx = np.mgrid[0:h, 0:w]
        p = int(rng.integers(4, 20))
        s = (((yy // p) + (xx // p)) % 2).astype(np.float32)
        return s[..., None] * colour + (1 - s[..., None]) * colour2
    flat = np.broadcast_to(colour, (h, w, 3)).astype(np.float32)
    return flat + 0.01 * rng.standard_normal((h, w, 3)).astype(np.float32)


def _shape_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random layer footprint in left coordinates: polygon, ellipse or thin bar."""
    import cv2

    m = np.zeros((h, w), np.uint8)
    kind = rng.choice(["poly", "ellipse", "bar"], p=[0.45, 0.3, 0.25])
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    size = rng.uniform(0.05, 0.45) * max(h, w)
    if kind == "poly":
        n = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = size * rng.uniform(0.4, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(m, [pts], 1)
    elif kind == "ellipse":
        axes = (int(size), int(size * rng.uniform(0.3, 1.0)))
        cv2.ellipse(m, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, 1, -1)
    else:  # thin structures: 1-6 px wide bars
        ang = rng.uniform(0, np.pi)
        dx, dy = np.cos(ang) * size * 2, np.sin(ang) * size * 2
        cv2.line(m, (int(cx - dx), int(cy - dy)), (int(cx + dx), int(cy + dy)), 1, int(rng.integers(1, 7)))
    return m.astype(bool)


def render(seed: int, height: int = 128, width: int = 320, max_disp: float = 180.0, photometric_strength: float = 0.35) -> Scene:
    """Render the scene with this seed at ``height``×``width``; disparities up to ``max_disp``.

    ``photometric_strength`` scales the per-view gain/gamma/noise differences (0 = identical sensors)."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = height, width
    scene_max = rng.uniform(0.15, 1.0) * max_disp
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)

    left = np.zeros((h, w, 3), np.float32)
    right = np.zeros((h, w, 3), np.float32)
    z_left = np.full((h, w), -np.inf, np.float32)
    z_right = np.full((h, w), -np.inf, np.float32)
    id_left = np.full((h, w), -1, np.int32)
    id_right = np.full((h, w), -1, np.int32)
    # Right view: for a visible pair, the right pixel sees the same layer at the same disparity.
    n_layers = int(rng.integers(3, 12))
    for layer in range(n_layers):
        background = layer == 0
        c_lo = 0.0 if background else 0.1 * scene_max
        c = rng.uniform(c_lo, 0.35 * scene_max if background else scene_max)
        # Slant: keep |a| < 0.5 so 1 − a stays far from zero and the plane maps one-to-one.
        a = rng.uniform(-0.3, 0.3) * (c / max(w, 1)) * 2
        b = rng.uniform(-0.3, 0.3) * (c / max(h, 1)) * 2
        c0 = c - a * w / 2 - b * h / 2
        # Shapes and textures live in left coordinates on a frame widened to the right, so the
        # right camera sees scene parts that lie beyond the left image's right edge.
        pad = int(np.ceil(scene_max)) + 8
        wide = w + pad
        mask = np.ones((h, wide), bool) if background else _shape_mask(rng, h, wide)
        tex = _texture(rng, h, wide + pad)
        d_l = np.clip(a * xx + b * yy + c0, 0.0, max_disp)
        vis = mask[:, :w] & (d_l > z_left)
        z_left[vis] = d_l[vis]
        id_left[vis] = layer
        left[vis] = tex[:, pad:][:h, :w][vis]
        # Right view by inverse mapping of the plane.
        xl = (xx + b * yy + c0) / (1.0 - a)
        d_r = np.clip(a * xl + b * yy + c0, 0.0, max_disp)
        inside = (xl >= 0) & (xl <= wide - 1)
        xl_i = np.clip(np.rint(xl), 0, wide - 1).astype(np.int32)
        m_r = inside & mask[yy.astype(np.int32), xl_i] & (d_r > z_right)
        samp = cv2.remap(tex, (xl + pad).astype(np.float32), yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        z_right[m_r] = d_r[m_r]
        id_right[m_r] = layer
        right[m_r] = samp[m_r]

    disp = z_left.astype(np.float32)
    xr = np.rint(xx - disp).astype(np.int32)
    in_frame = xr >= 0
    seen = np.zeros((h, w), bool)
    seen[in_frame] = id_right[yy.astype(np.int32)[in_frame], xr[in_frame]] == id_left[in_frame]
    occlusion = ~seen

    # Photometric differences between the views: gain, gamma, blur, sensor noise.
    def photometric(img: np.ndarray) -> np.ndarray:
        k = photometric_strength
        img = img * (1 + k * rng.uniform(-0.2, 0.2, 3)).astype(np.float32)
        img = np.clip(img, 0, 1) ** (1 + k * rng.uniform(-0.2, 0.25))
        if rng.random() < 0.4:
            img = cv2.GaussianBlur(img, (0, 0), 0.3 + k * rng.uniform(0, 0.9))
        img = img + rng.normal(0, k * rng.uniform(0, 0.03), img.shape).astype(np.float32)
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    return Scene(photometric(left), photometric(right), disp, occlusion)


def scenes(split: str, count: int, height: int = 128, width: int = 320):
    """The first ``count`` scenes of a split, in seed order."""
    lo, hi = SPLITS[split]
    if count > hi - lo:
        raise ValueError(f"split {split} has {hi - lo} seeds")
    for seed in range(lo, lo + count):
        yield render(seed, height, width)


def write_pfm(path: str, data: np.ndarray) -> None:
    """Little-endian PFM, rows bottom-to-top (DESIGN §6)."""
    h, w = data.shape
    with open(path, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1.0\n".encode())
        f.write(np.ascontiguousarray(data[::-1], dtype="<f4").tobytes())


def read_pfm(path: str) -> np.ndarray:
    """Read a one-channel PFM written by :func:`write_pfm` (or any Pf file)."""
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4").reshape(h, w)
    return data[::-1].astype(np.float32)


def write_split(split: str, count: int, out: str, height: int, width: int) -> None:
    """Write ``count`` scenes of a split in the layout ``dv eval --format synthetic`` reads:
    ``NNNN/left.png``, ``NNNN/right.png``, ``NNNN/disp.pfm``, ``NNNN/occlusion.png``."""
    from PIL import Image

    for i, s in enumerate(scenes(split, count, height, width)):
        d = os.path.join(out, f"{i:04d}")
        os.makedirs(d, exist_ok=True)
        Image.fromarray(s.left).save(os.path.join(d, "left.png"))
        Image.fromarray(s.right).save(os.path.join(d, "right.png"))
        write_pfm(os.path.join(d, "disp.pfm"), s.disparity)
        Image.fromarray((s.occlusion * 255).astype(np.uint8)).save(os.path.join(d, "occlusion.png"))


def colorize(disp: np.ndarray, max_disp: float) -> np.ndarray:
    """Colour-map a disparity (turbo) for people; returns H×W×3 uint8."""
    import cv2

    v = np.clip(disp / max_disp * 255, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(v, cv2.COLORMAP_TURBO)[..., ::-1]


def contact_sheet(path: str, split: str = "train", count: int = 8, height: int = 128, width: int = 320) -> None:
    """Left | right | colour-mapped disparity (occlusions darkened) for ``count`` scenes."""
    from PIL import Image

    lo, _ = SPLITS[split]
    rows = []
    for i in range(count):
        s = render(lo + i, height, width)
        col = colorize(s.disparity, 192).astype(np.float32)
        col[s.occlusion] *= 0.35
        rows.append(np.concatenate([s.left, s.right, col.astype(np.uint8)], 1))
    Image.fromarray(np.concatenate(rows, 0)).save(path)


def add_split_args(p: argparse.ArgumentParser, count: int) -> None:
    """The ``--split --count --height --width`` options every data command takes."""
    p.add_argument("--split", choices=SPLITS, default="test")
    p.add_argument("--count", type=int, default=count)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=320)


def main() -> None:
    """Command line: write a split to disk, or a contact sheet."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_args(p, 20)
    p.add_argument("--out", default="data/synthetic/test")
    p.add_argument("--contact-sheet", help="write a contact-sheet PNG instead of a split")
    a = p.parse_args()
    if a.contact_sheet:
        contact_sheet(a.contact_sheet, a.split, a.count, a.height, a.width)
    else:
        write_split(a.split, a.count, a.out, a.height, a.width)


if __name__ == "__main__":
    main()
