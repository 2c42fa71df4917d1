"""The robot workflow's benchmarks of BENCHMARKS.md, measured side by side on this machine.

    python bench/video.py --dv target/release/dv --out bench/results/video

1. Sequence throughput: one ``dv infer`` over a folder of pairs (the real OAK-D pairs in
   ``tests/data/oakd``, 640×480) against one ``dv infer`` process per pair, same pairs, wall time.
2. Warm against cold start on the generator's moving-camera test sequences (``models.synth
   --frames``, written if missing): ``dv eval --warm-start`` against ``dv eval``, EPE, bad-2 and
   ms per frame.
3. Accuracy against deadline on the synthetic test split: ``dv eval --max-steps K`` (the
   deadline by count: a frame is deterministic given the steps it ran) for every K of the
   bundle's default and of ``acvnet-sceneflow``, with each K's median frame time: the curve a
   ``--deadline-ms`` walks along.

Writes ``OUT/video.json``, ``OUT/video.md`` and ``OUT/deadline.png``; prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from models import synth  # noqa: E402


def run_json(cmd: list[str]) -> dict:
    """Runs a ``dv … --json`` command; its JSON (exit status 0, or 3 for some failed frames)."""
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed: {out.stderr.strip()}")
    return json.loads(out.stdout)


def throughput(dv: str, pairs: int) -> dict:
    """Wall seconds for the OAK-D pairs: one sequence run against one process per pair."""
    src = os.path.join(ROOT, "tests", "data", "oakd")
    names = sorted(f[: -len("_left.png")] for f in os.listdir(src) if f.endswith("_left.png"))[:pairs]
    with tempfile.TemporaryDirectory() as t:
        for side in ("left", "right"):
            os.makedirs(os.path.join(t, side))
            for n in names:
                shutil.copy(os.path.join(src, f"{n}_{side}.png"), os.path.join(t, side, f"{n}.png"))
        t0 = time.perf_counter()
        doc = run_json([dv, "infer", os.path.join(t, "left"), os.path.join(t, "right"), "-o", os.path.join(t, "seq"), "--json"])
        seq = time.perf_counter() - t0
        t0 = time.perf_counter()
        for n in names:
            subprocess.run(
                [dv, "infer", os.path.join(t, "left", f"{n}.png"), os.path.join(t, "right", f"{n}.png"), "-o", os.path.join(t, f"{n}.pfm")],
                check=True, capture_output=True,
            )
        single = time.perf_counter() - t0
    return {"pairs": len(names), "size": "640x480", "sequence_s": seq, "per_pair_s": single,
            "latency_ms": doc["latency_ms"], "speedup": single / seq}


def frames_mean(doc: dict) -> dict:
    m = doc["methods"][0]
    times = [f["time_ms"] for f in m["frames"]]
    return {"epe": m["mean"]["epe"], "bad2": m["mean"]["bad2"], "ms_mean": statistics.mean(times),
            "ms_median": statistics.median(times), "frames": len(times), "starts": m.get("starts")}


def warm_cold(dv: str, folder: str) -> dict:
    base = [dv, "eval", "--format", "synthetic", folder, "--json"]
    return {"cold": frames_mean(run_json(base)), "warm": frames_mean(run_json(base + ["--warm-start"]))}


def deadline_curve(dv: str, folder: str) -> dict:
    """Per method, per steps run K: EPE, bad-2, median ms."""
    curves = {}
    for label, args in (("bundle default", []), ("acvnet-sceneflow", ["--preset", "acvnet-sceneflow"])):
        doc = run_json([dv, "eval", "--format", "synthetic", folder, "--json", *args])
        steps = doc["methods"][0]["steps"]
        rows = []
        for k in range(steps + 1):
            r = frames_mean(run_json([dv, "eval", "--format", "synthetic", folder, "--json", *args, "--max-steps", str(k)]))
            rows.append({"steps": k, **{key: r[key] for key in ("epe", "bad2", "ms_median")}})
        curves[label] = rows
    return curves


def plot(curves: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, rows in curves.items():
        ax.plot([r["ms_median"] for r in rows], [r["epe"] for r in rows], "o-", label=label)
        for r in rows:
            ax.annotate(str(r["steps"]), (r["ms_median"], r["epe"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlabel("median ms per frame (320×128, 1 thread)")
    ax.set_ylabel("EPE (px), synthetic test split")
    ax.set_title("Accuracy against deadline (labels: DDIM steps run)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def tables(res: dict) -> str:
    t = res["throughput"]
    lines = [
        f"**Sequence throughput** ({t['pairs']} OAK-D pairs, {t['size']}, bundle default, 1 thread): one `dv infer` "
        f"over the folders {t['sequence_s']:.1f} s, one `dv infer` per pair {t['per_pair_s']:.1f} s "
        f"({t['speedup']:.2f}x); per-frame latency median {t['latency_ms']['median']:.0f} ms, "
        f"p95 {t['latency_ms']['p95']:.0f} ms, max {t['latency_ms']['max']:.0f} ms.",
        "",
        "| start (moving-camera test sequences) | frames | EPE | bad-2 % | ms/frame (mean) | warm / cold / scene cut / unsure |",
        "|---|---|---|---|---|---|",
    ]
    for k in ("cold", "warm"):
        r = res["warm_cold"][k]
        s = r["starts"]
        starts = f"{s['warm']} / {s['cold']} / {s['scene_cut']} / {s['unsure']}" if s else "—"
        lines.append(f"| {k} | {r['frames']} | {r['epe']:.3f} | {100 * r['bad2']:.1f} | {r['ms_mean']:.1f} | {starts} |")
    lines += ["", "| method | DDIM steps run | EPE | bad-2 % | median ms |", "|---|---|---|---|---|"]
    for label, rows in res["deadline"].items():
        for r in rows:
            lines.append(f"| {label} | {r['steps']} | {r['epe']:.3f} | {100 * r['bad2']:.1f} | {r['ms_median']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dv", default="target/release/dv")
    p.add_argument("--out", default="bench/results/video")
    p.add_argument("--count", type=int, default=30, help="synthetic test scenes for the deadline curve")
    p.add_argument("--sequences", type=int, default=8, help="moving-camera test sequences")
    p.add_argument("--frames", type=int, default=8, help="frames per sequence")
    p.add_argument("--pairs", type=int, default=12, help="OAK-D pairs for the throughput row")
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    test = os.path.join(ROOT, "data", "synthetic", "test")
    if len([d for d in os.listdir(test)] if os.path.isdir(test) else []) < a.count:
        synth.write_split("test", a.count, test, 128, 320)
    seq = os.path.join(ROOT, "data", "sequences", "test")
    if not os.path.isdir(seq) or len(os.listdir(seq)) < a.sequences * a.frames:
        synth.write_sequences("test", a.sequences, a.frames, seq, 128, 320)
    res = {"throughput": throughput(a.dv, a.pairs), "warm_cold": warm_cold(a.dv, seq)}
    with tempfile.TemporaryDirectory() as t:
        # The first --count scenes of the split, as the accuracy table scores them.
        for d in sorted(os.listdir(test))[: a.count]:
            os.symlink(os.path.join(test, d), os.path.join(t, d))
        res["deadline"] = deadline_curve(a.dv, t)
    with open(os.path.join(a.out, "video.json"), "w") as f:
        json.dump(res, f, indent=1)
    md = tables(res)
    with open(os.path.join(a.out, "video.md"), "w") as f:
        f.write(md)
    plot(res["deadline"], os.path.join(a.out, "deadline.png"))
    print(md)


if __name__ == "__main__":
    main()
