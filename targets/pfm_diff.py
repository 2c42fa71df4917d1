"""Mean and max |a - b| of two one-channel PFM disparities (CI: a cross build against the host).

    python3 targets/pfm_diff.py A.pfm B.pfm --max-mean 1e-3

Standard library only, so it runs before any virtual environment exists. Exit status 1 when the
mean difference is over --max-mean or the sizes differ.
"""

import argparse
import struct
import sys


def read(path):
    data = open(path, "rb").read()
    head = data.split(b"\n", 3)
    if head[0] != b"Pf":
        sys.exit(f"{path}: not a one-channel PFM")
    w, h = (int(v) for v in head[1].split())
    scale = float(head[2])
    fmt = ("<" if scale < 0 else ">") + "f" * (w * h)
    return (w, h), struct.unpack(fmt, head[3][: 4 * w * h])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--max-mean", type=float, default=1e-3)
    a = p.parse_args()
    (sa, va), (sb, vb) = read(a.a), read(a.b)
    if sa != sb:
        sys.exit(f"sizes differ: {sa} vs {sb}")
    d = [abs(x - y) for x, y in zip(va, vb)]
    mean, worst = sum(d) / len(d), max(d)
    same = sum(x == y for x, y in zip(va, vb))
    print(f"mean |diff| {mean:.3g} px, max {worst:.3g} px, {same}/{len(d)} pixels bit-identical")
    sys.exit(0 if mean <= a.max_mean else 1)


if __name__ == "__main__":
    main()
