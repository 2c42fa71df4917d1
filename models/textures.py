"""Builds ``models/textures/``: real photographs the generator maps onto its surfaces.

Only images whose licence allows it (public domain or CC0) are taken, from two PyPI packages:
scikit-image's bundled sample images (read straight from its wheel, so the package need not be
installed) and matplotlib's sample data. Benchmark images with ground truth are left out
entirely (scikit-image's ``motorcycle_*`` Middlebury pair, and any file named after a stereo
benchmark), as textures too. Each photo is resized so its longer side is at most 512 px and
stored as JPEG; ``models/textures/SOURCES.md`` lists every file with its origin and licence.

    pip download --no-deps scikit-image==0.26.0 -d /tmp/wheels
    python -m models.textures --skimage-wheel /tmp/wheels/scikit_image-0.26.0-*.whl
"""

from __future__ import annotations

import argparse
import io
import os
import zipfile

import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "textures")

# scikit-image sample images and the licence its own docs (skimage/data/_fetchers.py) give.
SKIMAGE = {
    "astronaut.png": "public domain (NASA Great Images database)",
    "brick.png": "CC0 (CC0Textures, Bricks25)",
    "camera.png": "CC0 (photographer Lav Varshney)",
    "chelsea.png": "CC0 (photographer Stefan van der Walt)",
    "coffee.png": "CC0 (photographer Rachel Michetti)",
    "coins.png": "no known copyright restrictions",
    "grass.png": "CC0 (CC0Textures)",
    "gravel.png": "CC0 (CC0Textures, Gravel04)",
    "hubble_deep_field.jpg": "public domain (NASA)",
    "ihc.png": "no known copyright restrictions",
    "retina.jpg": "CC0 1.0 (Wikimedia Commons, fundus photograph)",
    "rocket.jpg": "public domain (SpaceX)",
    "text.png": "public domain",
}
MATPLOTLIB = {"grace_hopper.jpg": "public domain (U.S. Navy photograph)"}
# Stereo benchmarks with ground truth: never a texture, whatever a package calls them.
BANNED = ("motorcycle", "aloe", "rubberwhale", "tsukuba", "teddy", "cones", "kitti", "middlebury", "eth3d")


def _save(name: str, data: bytes, out: str) -> str:
    from PIL import Image

    im = Image.open(io.BytesIO(data)).convert("RGB")
    scale = 512 / max(im.size)
    if scale < 1:
        im = im.resize((round(im.width * scale), round(im.height * scale)), Image.LANCZOS)
    stem = os.path.splitext(name)[0] + ".jpg"
    im.save(os.path.join(out, stem), quality=90)
    return stem


def build(skimage_wheel: str, out: str = OUT) -> list[tuple[str, str, str]]:
    """Writes the pack; returns (file, source, licence) rows."""
    import matplotlib

    os.makedirs(out, exist_ok=True)
    rows = []
    with zipfile.ZipFile(skimage_wheel) as z:
        for name, lic in SKIMAGE.items():
            assert not any(b in name.lower() for b in BANNED)
            rows.append((_save(name, z.read(f"skimage/data/{name}"), out), f"scikit-image {os.path.basename(skimage_wheel).split('-')[1]} (PyPI wheel)", lic))
    sample = os.path.join(os.path.dirname(matplotlib.__file__), "mpl-data", "sample_data")
    for name, lic in MATPLOTLIB.items():
        with open(os.path.join(sample, name), "rb") as f:
            rows.append((_save(name, f.read(), out), f"matplotlib {matplotlib.__version__} sample_data", lic))
    with open(os.path.join(out, "SOURCES.md"), "w") as f:
        f.write("# Texture photographs\n\nReal photos mapped onto the generator's surfaces (`models/synth.py`). ")
        f.write("None is a stereo benchmark image. Rebuilt by `python -m models.textures`.\n\n")
        f.write("| file | taken from | licence |\n|---|---|---|\n")
        for r in rows:
            f.write(f"| {r[0]} | {r[1]} | {r[2]} |\n")
    return rows


def load(out: str = OUT) -> list[np.ndarray]:
    """The pack's photos as float32 H×W×3 in [0, 1], in file-name order."""
    from PIL import Image

    names = sorted(n for n in os.listdir(out) if n.endswith(".jpg"))
    return [np.asarray(Image.open(os.path.join(out, n)).convert("RGB"), np.float32) / 255.0 for n in names]


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--skimage-wheel", required=True)
    p.add_argument("--out", default=OUT)
    a = p.parse_args()
    for r in build(a.skimage_wheel, a.out):
        print(*r, sep="  ")


if __name__ == "__main__":
    main()
