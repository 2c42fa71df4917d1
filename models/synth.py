"""Procedural stereo scenes that look like a real rectified camera's (generator version 2).

A scene is 3–11 layers (the background, then polygons, ellipses and 1–6 px bars), each a
*curved* surface: its disparity is a slanted plane plus a quadratic bowl plus a smooth
deformation, ``D(x, y)`` in left-image coordinates, with ``|∂D/∂x| ≤ 0.4`` so every surface maps
one-to-one between the views. Both views are rendered by inverse mapping with a per-pixel
z-buffer on disparity (larger = nearer): a right pixel ``xr`` sees the layer point ``xl`` that
solves ``xl − D(xl, y) = xr`` (fixed-point iteration, a contraction), so occlusions,
disocclusions and the out-of-frame band are physical, not painted.

What a real rig adds, and this generator models:
- disparities as a 640-px-wide camera sees them: a scene's nearest surface log-uniform in
  16–160 px (2.5–25 % of that width), the background at 2–35 % of it;
- textures: real photographs (``models/textures/``, public domain / CC0, no benchmark images)
  on most surfaces, value noise, stripes and checkers, and large near-textureless walls with
  only smooth shading;
- non-Lambertian highlights that do not move with the surface (a specular blob at another
  disparity in each view);
- per view: exposure and white balance, gamma, vignetting, defocus or motion blur, shot and
  read noise, JPEG artefacts;
- monochrome rigs (a third of the scenes are grey in all three channels);
- a rectification error on the right view: a vertical shift up to ±1 px and a rotation up to
  ±0.15° about the image centre (the ground truth stays the left view's horizontal disparity).

No benchmark images are used anywhere. Deterministic per seed; splits use disjoint seed ranges
(see ``SPLITS``); ``models/splits/*.sha256`` pin the validation and test splits.

    python -m models.synth --split test --count 50 --out data/synthetic/test
    python -m models.synth --split val --count 8 --frames 10 --out data/sequences/val   # video
"""

from __future__ import annotations

import argparse
import hashlib
import os
from dataclasses import dataclass

import numpy as np

# Disjoint seed ranges per split: a scene is identified by its seed alone.
SPLITS = {"train": (0, 1_000_000), "val": (1_000_000, 1_100_000), "test": (2_000_000, 2_100_000)}
# The camera width whose disparity statistics the scenes follow (a crop of such a frame).
CAMERA_WIDTH = 640


@dataclass
class Scene:
    """One rendered stereo pair with its left-view ground truth."""

    left: np.ndarray  # H×W×3 uint8
    right: np.ndarray  # H×W×3 uint8
    disparity: np.ndarray  # H×W float32, left view, pixels
    occlusion: np.ndarray  # H×W bool, True where the left pixel is not visible in the right view


def _value_noise(rng: np.random.Generator, h: int, w: int, octaves: int, first: int = 2) -> np.ndarray:
    """Multi-octave value noise in [0, 1] (bilinear upsampling of random grids)."""
    import cv2

    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + first)
        grid = rng.random((cells + 1, cells * w // h + 2)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR if o < 3 else cv2.INTER_CUBIC)
        total += amp
        amp *= 0.6
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


_PHOTOS: list[np.ndarray] | None = None


def _photos() -> list[np.ndarray]:
    """The committed texture photographs (``models/textures/``)."""
    global _PHOTOS
    if _PHOTOS is None:
        from . import textures

        _PHOTOS = textures.load()
    return _PHOTOS


def _texture(rng: np.random.Generator, h: int, w: int, background: bool) -> np.ndarray:
    """A texture in [0,1]^3 of size h×w: a photo crop, noise, stripes, checkers, or a wall."""
    import cv2

    kinds = ["photo", "noise", "stripes", "checker", "wall"]
    p = [0.2, 0.15, 0.05, 0.05, 0.55] if background else [0.5, 0.2, 0.08, 0.07, 0.15]
    kind = rng.choice(kinds, p=p)
    colour = rng.random(3).astype(np.float32)
    colour2 = rng.random(3).astype(np.float32)
    if kind == "photo":
        photos = _photos()
        ph = photos[rng.integers(len(photos))]
        scale = float(np.exp(rng.uniform(np.log(0.4), np.log(2.0))))
        ph = cv2.resize(ph, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        if rng.random() < 0.5:
            ph = ph[:, ::-1]
        if rng.random() < 0.3:  # desaturated or recoloured, as real materials vary
            g = ph.mean(2, keepdims=True)
            ph = g * colour * 1.5 if rng.random() < 0.5 else g.repeat(3, 2)
        ph = np.tile(ph, (h // ph.shape[0] + 1, w // ph.shape[1] + 1, 1))
        y0 = rng.integers(ph.shape[0] - h + 1)
        x0 = rng.integers(ph.shape[1] - w + 1)
        return np.clip(np.ascontiguousarray(ph[y0 : y0 + h, x0 : x0 + w]), 0, 1)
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
    # A wall: one colour, smooth shading, faint grain (near textureless, as painted walls are).
    shade = 0.75 + 0.25 * _value_noise(rng, h, w, 2, first=0)
    grain = rng.uniform(0.002, 0.02) * rng.standard_normal((h, w, 1)).astype(np.float32)
    return np.clip(colour * shade[..., None] + grain, 0, 1)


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


def _surface(rng: np.random.Generator, h: int, wide: int, c: float, curved: bool) -> np.ndarray:
    """A layer's disparity ``D(x, y)`` on the widened left grid, mean ``c``, ``|∂D/∂x| ≤ 0.4``."""
    yy, xx = np.mgrid[0:h, 0:wide].astype(np.float32)
    u, v = xx / wide - 0.5, yy / h - 0.5
    # Slant proportional to the depth (a tilted surface's disparity gradient scales with d).
    d = rng.uniform(-0.3, 0.3) * c * u * 2 + rng.uniform(-0.3, 0.3) * c * v * 2
    if curved:
        q = rng.uniform(-0.4, 0.4, 3) * c
        d += q[0] * (u * u - 1 / 12) + q[1] * (v * v - 1 / 12) + q[2] * u * v
        d += rng.uniform(0, 0.15) * c * (_value_noise(rng, h, wide, 2, first=0) - 0.5)
    d += c
    # Cap the horizontal slope so the views map one-to-one and the iteration contracts.
    gx = np.abs(np.diff(d, axis=1)).max() if wide > 1 else 0.0
    if gx > 0.4:
        d = c + (d - c) * (0.4 / gx)
    return d


def _row_sample(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``a[y, x]`` with linear interpolation along each row (``x`` float, same shape as the rows)."""
    x = np.clip(x, 0, a.shape[1] - 1)
    x0 = np.floor(x).astype(np.int64)
    x1 = np.minimum(x0 + 1, a.shape[1] - 1)
    f = (x - x0).astype(np.float32)
    return np.take_along_axis(a, x0, 1) * (1 - f) + np.take_along_axis(a, x1, 1) * f


def _camera(rng: np.random.Generator, img: np.ndarray, scene_gain: float, noise_rng: np.random.Generator | None = None) -> np.ndarray:
    """One view's sensor and optics: exposure and white balance, vignetting, gamma, blur, noise.
    ``noise_rng`` (a sequence's later frames) draws the sensor noise afresh; ``rng`` still
    draws it too, so the rig's other settings stay those of the sequence's first frame."""
    import cv2

    h, w = img.shape[:2]
    img = img * scene_gain * rng.uniform(0.85, 1.15) * rng.uniform(0.94, 1.06, 3).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2 + rng.uniform(-0.1, 0.1) * w) ** 2 + (yy - h / 2) ** 2) / (0.25 * (w * w + h * h))
    img = img * (1 - rng.uniform(0, 0.35) * r2)[..., None]
    img = np.clip(img, 0, 1) ** rng.uniform(0.85, 1.15)
    blur = rng.random()
    if blur < 0.45:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.2))
    elif blur < 0.55:  # motion blur along a random direction
        n = int(rng.integers(2, 5))
        k = np.zeros((2 * n + 1, 2 * n + 1), np.float32)
        ang = rng.uniform(0, np.pi)
        for s in np.linspace(-n, n, 4 * n + 1):
            k[int(round(n + s * np.sin(ang))), int(round(n + s * np.cos(ang)))] = 1
        img = cv2.filter2D(img, -1, k / k.sum())
    shot, read = rng.uniform(0, 0.002), rng.uniform(0.001, 0.006)
    z = rng.standard_normal(img.shape).astype(np.float32)
    if noise_rng is not None:
        z = noise_rng.standard_normal(img.shape).astype(np.float32)
    img = img + z * np.sqrt(shot * np.clip(img, 0, 1) + read * read)
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.random() < 0.5:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
        out = cv2.imdecode(enc, cv2.IMREAD_UNCHANGED)
    return out


@dataclass
class Motion:
    """A sequence's camera and object motion per frame (drawn from the seed, apart from the
    scene's own draws): sideways translation in baselines (a layer at disparity ``c`` moves
    ``lateral·c`` px), yaw and pitch as uniform shifts (px), forward motion as a zoom of
    ``1 + forward·c/width`` (disparity scaled alike), and one object's own velocity (px)."""

    lateral: float
    yaw: float
    pitch: float
    forward: float
    mover: int  # the layer that moves on its own (-1: none)
    velocity: tuple[float, float]

    @staticmethod
    def of(seed: int) -> "Motion":
        r = np.random.default_rng([seed, 7919])
        return Motion(
            lateral=float(r.uniform(-0.25, 0.25)),
            yaw=float(r.uniform(-4, 4)),
            pitch=float(r.uniform(-1.5, 1.5)),
            forward=float(r.uniform(-0.08, 0.15)),
            mover=int(r.integers(1, 4)) if r.random() < 0.7 else -1,
            velocity=(float(r.uniform(-6, 6)), float(r.uniform(-3, 3))),
        )


def _move(a: np.ndarray, scale: float, tx: float, ty: float, cx: float, cy: float, background: bool) -> np.ndarray:
    """``a`` (a layer's array on the widened grid) zoomed by ``scale`` about ``(cx, cy)`` and
    shifted by ``(tx, ty)``."""
    import cv2

    m = np.float32([[scale, 0, cx * (1 - scale) + tx], [0, scale, cy * (1 - scale) + ty]])
    h, w = a.shape[:2]
    if a.dtype == bool:  # a shape's mask: nothing enters from outside it (the background is whole)
        border = cv2.BORDER_REFLECT if background else cv2.BORDER_CONSTANT
        return cv2.warpAffine(a.astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR, borderMode=border) > 0.5
    return cv2.warpAffine(a, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def render(seed: int, height: int = 128, width: int = 320, max_disp: float = 180.0, frame: int = 0) -> Scene:
    """Render the scene with this seed at ``height``×``width``; disparities below ``max_disp``.
    ``frame > 0``: the same scene ``frame`` steps along its :class:`Motion` (frame 0 is the
    still scene, bit for bit)."""
    import cv2

    rng = np.random.default_rng(seed)
    motion = Motion.of(seed) if frame else None
    h, w = height, width
    near = min(float(np.exp(rng.uniform(np.log(0.025), np.log(0.25)))) * CAMERA_WIDTH, max_disp)
    far = rng.uniform(0.02, 0.35) * near
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    pad = int(np.ceil(near * 1.6)) + 8
    wide = w + pad

    left = np.zeros((h, w, 3), np.float32)
    right = np.zeros((h, w, 3), np.float32)
    z_left = np.full((h, w), -np.inf, np.float32)
    z_right = np.full((h, w), -np.inf, np.float32)
    id_left = np.full((h, w), -1, np.int32)
    id_right = np.full((h, w), -1, np.int32)
    n_layers = int(rng.integers(3, 12))
    for layer in range(n_layers):
        background = layer == 0
        # Inverse depth uniform between the background and the nearest surface.
        c = far if background else rng.uniform(far, near)
        d_wide = np.clip(_surface(rng, h, wide, c, curved=rng.random() < 0.6), 0.0, max_disp)
        # Shapes and textures live in left coordinates on a frame widened to the right, so the
        # right camera sees scene parts that lie beyond the left image's right edge.
        mask = np.ones((h, wide), bool) if background else _shape_mask(rng, h, wide)
        tex = _texture(rng, h, wide, background)
        if rng.random() < 0.3:  # smooth shading attached to the surface (seen alike by both views)
            tex = tex * (0.6 + 0.4 * _value_noise(rng, h, wide, 2, first=0))[..., None]
        if motion is not None:
            scale = (1 + motion.forward * c / w) ** frame
            tx = frame * (motion.lateral * c + motion.yaw)
            ty = frame * motion.pitch
            if layer == motion.mover:
                tx, ty = tx + frame * motion.velocity[0], ty + frame * motion.velocity[1]
            args = (scale, tx, ty, w / 2, h / 2, background)
            d_wide = np.clip(_move(d_wide.astype(np.float32), *args) * scale, 0.0, max_disp)
            mask, tex = _move(mask, *args), _move(tex.astype(np.float32), *args)
        d_l = d_wide[:, :w]
        vis = mask[:, :w] & (d_l > z_left)
        z_left[vis] = d_l[vis]
        id_left[vis] = layer
        left[vis] = tex[:, :w][vis]
        # Right view: solve xl = xr + D(xl, y) by fixed-point iteration (|∂D/∂x| ≤ 0.4).
        xl = xx + c
        for _ in range(10):
            xl = xx + _row_sample(d_wide, xl)
        d_r = _row_sample(d_wide, xl)
        inside = (xl >= 0) & (xl <= wide - 1)
        xl_i = np.clip(np.rint(xl), 0, wide - 1).astype(np.int32)
        m_r = inside & mask[yy.astype(np.int32), xl_i] & (d_r > z_right)
        samp = cv2.remap(tex, xl.astype(np.float32), yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        z_right[m_r] = d_r[m_r]
        id_right[m_r] = layer
        right[m_r] = samp[m_r]
        if rng.random() < 0.25:  # a specular highlight: it moves with the light, not the surface
            y0, x0 = rng.uniform(0, h), rng.uniform(0, w)
            rad = rng.uniform(3, 0.2 * h)
            amp = rng.uniform(0.3, 0.8)
            shift = c * rng.uniform(0.3, 0.7)
            for img, m, dx in ((left, vis, 0.0), (right, m_r, shift)):
                blob = amp * np.exp(-((xx - x0 + dx) ** 2 + (yy - y0) ** 2) / (2 * rad * rad))
                img[m] += blob[m][:, None]

    disp = z_left.astype(np.float32)
    xr = np.rint(xx - disp).astype(np.int32)
    in_frame = xr >= 0
    seen = np.zeros((h, w), bool)
    seen[in_frame] = id_right[yy.astype(np.int32)[in_frame], xr[in_frame]] == id_left[in_frame]
    occlusion = ~seen

    # Rectification error: the right view shifted vertically and rotated slightly.
    if rng.random() < 0.7:
        ang = rng.uniform(-0.15, 0.15)
        m = cv2.getRotationMatrix2D((w / 2, h / 2), ang, 1.0)
        m[1, 2] += rng.uniform(-1.0, 1.0)
        right = cv2.warpAffine(right, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gain = rng.uniform(0.7, 1.2)
    fresh = np.random.default_rng([seed, 104729, frame]) if frame else None
    views = [_camera(rng, left, gain, fresh), _camera(rng, right, gain, fresh)]
    if rng.random() < 0.35:  # a monochrome rig (as most depth cameras are): grey in all channels
        views = [np.repeat((v @ np.float32([0.299, 0.587, 0.114]) + 0.5).astype(np.uint8)[..., None], 3, 2) for v in views]
    return Scene(views[0], views[1], disp, occlusion)


def scene_hash(s: Scene) -> str:
    """SHA-256 of a scene's four arrays (pins a split: see ``models/splits/``)."""
    hsh = hashlib.sha256()
    for a in (s.left, s.right, s.disparity, s.occlusion):
        hsh.update(np.ascontiguousarray(a).tobytes())
    return hsh.hexdigest()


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
    for i, s in enumerate(scenes(split, count, height, width)):
        _write_scene(os.path.join(out, f"{i:04d}"), s)


def _write_scene(d: str, s: Scene) -> None:
    """One scene's four files in folder ``d`` (created)."""
    from PIL import Image

    os.makedirs(d, exist_ok=True)
    Image.fromarray(s.left).save(os.path.join(d, "left.png"))
    Image.fromarray(s.right).save(os.path.join(d, "right.png"))
    write_pfm(os.path.join(d, "disp.pfm"), s.disparity)
    Image.fromarray((s.occlusion * 255).astype(np.uint8)).save(os.path.join(d, "occlusion.png"))


def write_sequences(split: str, count: int, frames: int, out: str, height: int, width: int) -> None:
    """Write ``count`` moving-camera sequences of ``frames`` frames, starting from the split's
    first scenes, in the synthetic layout with names ``sSSS_fFF`` (sorted: sequence by
    sequence, frame by frame), for ``dv eval --warm-start``."""
    lo, _ = SPLITS[split]
    for i in range(count):
        for k in range(frames):
            _write_scene(os.path.join(out, f"s{i:03d}_f{k:02d}"), render(lo + i, height, width, frame=k))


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


SPLIT_HASHES = os.path.join(os.path.dirname(__file__), "splits")


def split_hashes(split: str, count: int, height: int = 128, width: int = 320) -> list[str]:
    """``seed sha256`` lines of a split's first ``count`` scenes."""
    lo, _ = SPLITS[split]
    return [f"{lo + i} {scene_hash(s)}" for i, s in enumerate(scenes(split, count, height, width))]


def check_split(split: str, count: int | None = None) -> None:
    """Raises if the generator no longer renders the pinned ``models/splits/<split>.sha256``."""
    with open(os.path.join(SPLIT_HASHES, f"{split}.sha256")) as f:
        pinned = f.read().split("\n")[1:]  # the first line names the size
    pinned = [p for p in pinned if p][:count]
    got = split_hashes(split, len(pinned))
    bad = [p.split()[0] for p, g in zip(pinned, got) if p != g]
    if bad:
        raise SystemExit(f"the generator changed: {split} seeds {', '.join(bad)} no longer match {SPLIT_HASHES}")


def main() -> None:
    """Command line: write a split to disk, a contact sheet, or a split's pinned hashes."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_args(p, 20)
    p.add_argument("--out", default="data/synthetic/test")
    p.add_argument("--contact-sheet", help="write a contact-sheet PNG instead of a split")
    p.add_argument("--pin", action="store_true", help="write models/splits/<split>.sha256 instead")
    p.add_argument("--check", action="store_true", help="check the split against its pinned hashes")
    p.add_argument("--frames", type=int, default=0,
                   help="write --count moving-camera sequences of this many frames instead (sSSS_fFF)")
    a = p.parse_args()
    if a.frames:
        write_sequences(a.split, a.count, a.frames, a.out, a.height, a.width)
    elif a.contact_sheet:
        contact_sheet(a.contact_sheet, a.split, a.count, a.height, a.width)
    elif a.pin:
        os.makedirs(SPLIT_HASHES, exist_ok=True)
        with open(os.path.join(SPLIT_HASHES, f"{a.split}.sha256"), "w") as f:
            f.write(f"# {a.split}: {a.height}x{a.width}, generator version 2 (seed sha256 of left, right, disparity, occlusion)\n")
            f.write("\n".join(split_hashes(a.split, a.count, a.height, a.width)) + "\n")
    elif a.check:
        check_split(a.split, a.count)
        print(f"{a.split}: the first {a.count} scenes match their pinned hashes")
    else:
        write_split(a.split, a.count, a.out, a.height, a.width)


if __name__ == "__main__":
    main()
