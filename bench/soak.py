"""A soak: ``dv eval`` over many small generated frames, one of them corrupt, with the
process's resident memory sampled as it runs.

    python bench/soak.py --dv target/ci/dv --frames 1000 --out bench/results/soak

Writes ``OUT/rss.csv`` (seconds, frames done, RSS MB) and ``OUT/soak.md`` (the curve's summary),
and fails unless the corrupt frame was reported and skipped (exit status 3) and every other
frame was scored.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from models import synth  # noqa: E402


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dv", default="target/release/dv")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--data", default=os.path.join(ROOT, "data", "soak"))
    p.add_argument("--out", default="bench/results/soak")
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if not os.path.isdir(a.data) or len(os.listdir(a.data)) < a.frames:
        synth.write_split("val", a.frames, a.data, a.height, a.width)
    # One corrupt frame in the middle: its left image is not a PNG.
    bad = os.path.join(a.data, f"{a.frames // 2:04d}", "left.png")
    with open(bad, "wb") as f:
        f.write(b"\x89PNG corrupt")
    cmd = [a.dv, "eval", "--format", "synthetic", a.data, "--json", "--limit", str(a.frames)]
    t0 = time.time()
    # Files, not pipes: a pipe nobody reads until the end would block the JSON's writer.
    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True)
        samples = []
        while proc.poll() is None:
            r = rss_mb(proc.pid)
            if r is not None:
                samples.append((time.time() - t0, r))
            time.sleep(0.1)
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read(), fe.read()
    if proc.returncode != 3 or "skipped" not in err:
        raise SystemExit(f"expected the corrupt frame skipped (exit 3): {proc.returncode}\n{err[-2000:]}")
    frames = json.loads(out)["methods"][0]["frames"]
    if len(frames) != a.frames - 1:
        raise SystemExit(f"{len(frames)} frames scored, {a.frames - 1} expected")
    # Frames done at each sample, from the frames' own times (planning is on the first).
    ends, acc = [], 0.0
    for f in frames:
        acc += f["time_ms"] / 1e3
        ends.append(acc)
    wall = samples[-1][0] if samples else 0.0
    scale = wall / acc if acc else 1.0
    with open(os.path.join(a.out, "rss.csv"), "w") as f:
        f.write("seconds,frames_done,rss_mb\n")
        for t, r in samples:
            done = sum(1 for e in ends if e * scale <= t)
            f.write(f"{t:.2f},{done},{r:.1f}\n")
    settled = [r for t, r in samples if t > 0.1 * wall]
    first = [r for t, r in samples if t <= 0.1 * wall]
    md = (
        f"`dv eval` over {a.frames} generated frames ({a.width}×{a.height}, one corrupt: reported and "
        f"skipped, exit status 3), {wall:.0f} s: resident memory {min(first or [0]):.1f}–{max(first or [0]):.1f} MB "
        f"in the first tenth of the run, {min(settled or [0]):.1f}–{max(settled or [0]):.1f} MB after it "
        f"({len(samples)} samples, `rss.csv`).\n"
    )
    with open(os.path.join(a.out, "soak.md"), "w") as f:
        f.write(md)
    print(md)


if __name__ == "__main__":
    main()
