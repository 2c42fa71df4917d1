"""Every benchmark table and plot of BENCHMARKS.md, measured side by side on this machine.

    python bench/run.py --dv target/release/dv --out bench/out
    python bench/run.py --dv target/release/dv --dataset middlebury:/data/MiddEval3/trainingQ

1. Accuracy on the synthetic test split (written by ``models.synth`` if missing) and on any
   ``--dataset FORMAT:DIR``: ours through ``dv eval`` (base, every preset, the paper's
   ablations) and OpenCV StereoSGBM (3-way, parameters tuned on the validation split by
   ``models.sgbm --tune``, holes filled to full density) on the same pairs.
2. Speed and memory per size, precision and thread count (``dv bench``, each setting in its own
   process), the same ONNX graphs in onnxruntime right after each setting (ratio per graph), SGBM's time
   on pairs of the same size, and the graphs' achieved GFLOP/s against the machine's peak.
3. Plots: EPE against time per frame; one scene after every DDIM step; the filter's entropy per
   step (paper §4.3.1).

Writes ``OUT/results.json``, ``OUT/tables.md`` and the PNGs; prints the tables as it goes.
Timings are medians of ``--runs`` frames after one warm-up frame.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import ort_compare  # noqa: E402  (same directory)
from models import metrics, net, report, sgbm, synth  # noqa: E402

# (label, dv eval arguments): base, the bundle's default, every preset, then the paper's
# ablations (Table 5 / 6).
METHODS = [
    ("base", ["--preset", "base"]),
    ("bundle default", []),  # what `dv` runs without options (`dv model info` names it)
    ("acvnet-sceneflow", ["--preset", "acvnet-sceneflow"]),
    ("pcwnet-kitti12", ["--preset", "pcwnet-kitti12"]),
    ("igev-kitti15", ["--preset", "igev-kitti15"]),
    ("paper", ["--preset", "paper"]),
    ("no-iteration", ["--preset", "no-iteration"]),
    # The ablations vary the paper's main schedule (acvnet-sceneflow), whatever the default.
    *[(f"{s} steps", ["--preset", "acvnet-sceneflow", "--steps", str(s)]) for s in (1, 2, 4, 5, 10)],
    ("acvnet-sceneflow without renewal", ["--preset", "acvnet-sceneflow", "--no-renewal"]),
    ("acvnet-sceneflow without integration", ["--preset", "acvnet-sceneflow", "--no-integration"]),
    # The same three steps, integrated with the base (an earlier default of the bundle).
    ("3 steps without renewal", ["--preset", "acvnet-sceneflow", "--steps", "3", "--no-renewal"]),
]
STEP_METHODS = ["1 steps", "2 steps", "4 steps", "5 steps", "10 steps"]
KEYS = ["epe", "bad1", "bad2", "bad3", "d1"]


# ---------------------------------------------------------------- machine
def machine(threads: list[int]) -> dict:
    """CPU name, cores, SIMD width and the derived peak f32 GFLOP/s per core."""
    flags, mhz = set(), None
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
            if line.startswith("cpu MHz") and mhz is None:
                mhz = float(line.split(":", 1)[1])
    except OSError:
        pass
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        m = re.search(r"CPU max MHz:\s*([\d.]+)", out)
        if m:
            mhz = float(m.group(1))
    except OSError:
        pass
    # f32 FLOP per cycle per core = 2 (FMA) × lanes × FMA units. Two FMA units is what server
    # cores with AVX-512 (Xeon Gold/Platinum) and AVX2 cores since Haswell have; an assumption.
    if "avx512f" in flags:
        simd, per_cycle = "AVX-512", 2 * 16 * 2
    elif "avx2" in flags and "fma" in flags:
        simd, per_cycle = "AVX2+FMA", 2 * 8 * 2
    elif "asimd" in flags:
        simd, per_cycle = "NEON", 2 * 4 * 2
    else:
        simd, per_cycle = "unknown", 8
    ghz = (mhz or 0) / 1000
    return {
        "cpu": ort_compare.cpu_name(),
        "arch": platform.machine(),
        "logical_cores": os.cpu_count(),
        "threads_measured": threads,
        "simd": simd,
        "ghz": ghz,
        "flop_per_cycle": per_cycle,
        "peak_gflops_per_core": ghz * per_cycle,
        "peak_note": f"{ghz:.2f} GHz x {per_cycle} f32 FLOP/cycle ({simd}: 2 x lanes x 2 FMA units, assumed)",
    }


# ---------------------------------------------------------------- accuracy
def dv_eval(dv: str, fmt: str, folder: str, args: list[str], limit: int | None) -> dict:
    """``dv eval --json`` for one method: mean metrics and mean time per frame."""
    cmd = [dv, "eval", "--format", fmt, folder, "--json", *args]
    if limit:
        cmd += ["--limit", str(limit)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed: {out.stderr.strip()}")
    m = json.loads(out.stdout)["methods"][0]
    times = [f["time_ms"] for f in m["frames"]]
    return {**{k: m["mean"][k] for k in KEYS}, "images": len(m["frames"]), "ms": statistics.median(times), "density": 1.0}


def read_image(path: str) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def kitti_gt(path: str) -> np.ndarray:
    from PIL import Image

    v = np.asarray(Image.open(path)).astype(np.float32)
    return np.where(v > 0, v / 256.0, np.inf)  # 0 = unknown


def pairs(fmt: str, folder: str, limit: int | None):
    """(name, left, right, gt) of a dataset folder, for SGBM (the layouts ``dv eval`` reads)."""
    found = []
    if fmt in ("synthetic", "middlebury", "eth3d"):
        names = ("left.png", "right.png", "disp.pfm") if fmt == "synthetic" else ("im0.png", "im1.png", "disp0GT.pfm")
        for d in sorted(os.listdir(folder)):
            p = [os.path.join(folder, d, n) for n in names]
            if all(os.path.exists(x) for x in p):
                found.append((d, *p, synth.read_pfm))
    elif fmt in ("kitti2012", "kitti2015"):
        li, ri, gd = ("colored_0", "colored_1", "disp_occ") if fmt == "kitti2012" else ("image_2", "image_3", "disp_occ_0")
        for n in sorted(os.listdir(os.path.join(folder, gd))):
            p = [os.path.join(folder, li, n), os.path.join(folder, ri, n), os.path.join(folder, gd, n)]
            if all(os.path.exists(x) for x in p):
                found.append((n, *p, kitti_gt))
    else:
        print(f"  (SGBM: the {fmt} layout is not read here; ours only)")
    for name, l, r, g, gt in found[:limit] if limit else found:
        yield name, read_image(l), read_image(r), gt(g)


def sgbm_eval(fmt: str, folder: str, params: dict, limit: int | None) -> dict | None:
    """SGBM on the same pairs: metrics, raw density before filling, time per frame (1 thread)."""
    import cv2

    cv2.setNumThreads(1)
    acc, times, dens = metrics.Mean(), [], []
    for _name, left, right, gt in pairs(fmt, folder, limit):
        t0 = time.perf_counter()
        raw = sgbm.run_sgbm(left, right, fill=False, **params)
        times.append((time.perf_counter() - t0) * 1e3)
        dens.append(float((raw >= 0).mean()))
        acc.add(metrics.evaluate(sgbm.fill_holes(raw, raw >= 0), gt))
    if not times:
        return None
    return {**acc.mean(), "ms": statistics.mean(times), "density": 1.0, "raw_density": statistics.mean(dens)}


def accuracy(a, params: dict) -> dict:
    """Every method on every dataset."""
    results = {}
    for fmt, folder in a.datasets:
        print(f"\n## accuracy: {fmt} {folder}", flush=True)
        rows = {}
        for label, args in METHODS:
            rows[label] = dv_eval(a.dv, fmt, folder, args, a.limit)
            print(f"  {label:<36} EPE {rows[label]['epe']:.2f}  bad-3 {100 * rows[label]['bad3']:.1f} %  {rows[label]['ms']:.0f} ms", flush=True)
        s = sgbm_eval(fmt, folder, params, a.limit)
        if s:
            rows["OpenCV SGBM (filled)"] = s
            print(f"  {'OpenCV SGBM':<36} EPE {s['epe']:.2f}  bad-3 {100 * s['bad3']:.1f} %  {s['ms']:.0f} ms", flush=True)
        results[f"{fmt}:{folder}"] = rows
    return results


# ---------------------------------------------------------------- speed
def gflop(w: int, h: int) -> dict:
    """GFLOP of each graph at the padded size (models.report's count: 2 x multiply-adds)."""
    import torch

    pw, ph = -(-w // net.PAD_MULTIPLE) * net.PAD_MULTIPLE, -(-h // net.PAD_MULTIPLE) * net.PAD_MULTIPLE
    x = torch.zeros(1, 3, ph, pw)
    e, _ = report.measure(net.Encoder().eval(), x, x)
    vol = torch.zeros(1, net.VOLUME_CHANNELS, net.LEVELS, ph // 4, pw // 4)
    g, _ = report.measure(net.Aggregator().eval(), vol, torch.zeros(1, 1, net.LEVELS, ph // 4, pw // 4))
    return {"encoder": 2 * e / 1e9, "base": 2 * g / 1e9, "pass": 2 * g / 1e9}


def dv_bench(a, size: str, precision: str, threads: int) -> dict:
    """One setting of ``dv bench``: called right before onnxruntime times the same setting, so
    a change in the host's load between the two skews the ratio less than minutes apart."""
    cmd = [a.dv, "bench", "--size", size, "--runs", str(a.runs), "--precision", precision]
    cmd += ["--threads", str(threads), "--retain", str(a.retain), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {out.stderr.strip()}")
    (row,) = json.loads(out.stdout)["results"]
    return row


def sgbm_ms(w: int, h: int, params: dict, threads: int, runs: int) -> float:
    import cv2

    cv2.setNumThreads(threads)
    s = synth.render(synth.SPLITS["test"][0], h, w)
    sgbm.run_sgbm(s.left, s.right, **params)  # warm-up
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sgbm.run_sgbm(s.left, s.right, **params)
        t.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(t)


def speed(a, params: dict, mach: dict) -> list[dict]:
    import tomllib

    manifest = tomllib.load(open(os.path.join(a.bundle, "model.toml"), "rb"))
    rows = []
    for size in a.sizes:
        w, h = (int(v) for v in size.split("x"))
        pw, ph = -(-w // 16) * 16, -(-h // 16) * 16
        precs = [p for p in a.precisions if p != "int8" or size in a.int8_sizes]
        print(f"\n## speed {size} ({', '.join(precs)}; threads {a.threads})", flush=True)
        flops = gflop(w, h)
        for prec, threads in ((p, t) for p in precs for t in a.threads):
            r = dv_bench(a, size, prec, threads)
            rng = np.random.default_rng(0)
            ort = {}
            suffix = ".int8.onnx" if r["precision"] == "int8" else ".onnx"
            for label, file, key in ort_compare.GRAPHS:
                if r["precision"] == "f16":
                    continue  # onnxruntime's CPU provider has no f16 kernels either
                f = file.replace(".onnx", suffix)
                if not os.path.exists(os.path.join(a.bundle, f)):
                    f = file  # no int8 variant: dv runs the f32 graph, and so does onnxruntime
                feed = ort_compare.feeds(file, pw, ph, manifest["channels"], manifest["levels"], rng)
                ort[label] = ort_compare.ort_ms(os.path.join(a.bundle, f), feed, r["threads"], a.runs)
            row = {
                **r,
                "ort_ms": ort,
                "ratio": {k: r[f"{k}_ms"] / v for k, v in ort.items()},
                "gflops": {k: flops[k] / (r[f"{k}_ms"] / 1e3) for k in ("encoder", "base", "pass")},
                "peak_gflops": mach["peak_gflops_per_core"] * r["threads"],
                "sgbm_ms": sgbm_ms(w, h, params, r["threads"], a.runs),
                "graph_gflop": flops,
            }
            rows.append(row)
            ratio = " ".join(f"{k} {v:.2f}" for k, v in row["ratio"].items())
            print(
                f"  {r['precision']:<5} x{r['threads']}  frame {r['frame_ms']:.0f} ms  outside graphs {r['outside_graphs_ms']:.0f} ms"
                f"  RSS {r['peak_rss_mb']:.0f} MB  tract/ort: {ratio}  SGBM {row['sgbm_ms']:.0f} ms",
                flush=True,
            )
    return rows


# ---------------------------------------------------------------- plots
def plot_accuracy_vs_time(acc: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = next(iter(acc.values()))
    fig, ax = plt.subplots(figsize=(6, 4))
    xs = [rows[m]["ms"] for m in STEP_METHODS]
    ax.plot(xs, [rows[m]["epe"] for m in STEP_METHODS], "o-", label="DiffuVolume, 1/2/4/5/10 steps")
    for m in STEP_METHODS:
        ax.annotate(m.split()[0], (rows[m]["ms"], rows[m]["epe"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    for label, mark in (("base", "s"), ("no-iteration", "^"), ("OpenCV SGBM (filled)", "D")):
        if label in rows:
            ax.plot(rows[label]["ms"], rows[label]["epe"], mark, label=label)
    ax.set_xlabel("time per frame, ms (1 thread)")
    ax.set_ylabel("EPE, px")
    ax.set_title("accuracy vs time, synthetic test split")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def steps_run(a, out: str) -> tuple[str, dict]:
    """``dv infer --save-steps`` on the dataset's first scene."""
    fmt, folder = a.datasets[0]
    scene = sorted(d for d in os.listdir(folder) if os.path.isdir(os.path.join(folder, d)))[0]
    d = os.path.join(folder, scene)
    sd = os.path.join(out, "steps")
    cmd = [a.dv, "infer", os.path.join(d, "left.png"), os.path.join(d, "right.png"), "-o", os.path.join(out, "steps_final.pfm"), "--save-steps", sd]
    subprocess.run(cmd, check=True, capture_output=True)
    return d, json.load(open(os.path.join(sd, "steps.json")))


def plot_steps(scene: str, doc: dict, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt = synth.read_pfm(os.path.join(scene, "disp.pfm"))
    n = len(doc["steps"])
    fig, axes = plt.subplots(n + 1, 2, figsize=(8, 1.35 * (n + 1)))
    vmax = float(np.nanmax(gt[np.isfinite(gt)]))
    axes[0, 0].imshow(read_image(os.path.join(scene, "left.png")))
    axes[0, 0].set_title("left", fontsize=8)
    axes[0, 1].imshow(gt, cmap="viridis", vmin=0, vmax=vmax)
    axes[0, 1].set_title("ground truth", fontsize=8)
    for k, st in enumerate(doc["steps"]):
        d = synth.read_pfm(os.path.join(out, "steps", f"step_{k}_disparity.pfm"))
        u = synth.read_pfm(os.path.join(out, "steps", f"step_{k}_uncertainty.pfm"))
        e = float(np.abs(d - gt)[np.isfinite(gt) & (gt > 0)].mean())
        axes[k + 1, 0].imshow(d, cmap="viridis", vmin=0, vmax=vmax)
        axes[k + 1, 0].set_title(f"step {k + 1} (t={st['t']}): disparity, EPE {e:.2f}", fontsize=8)
        axes[k + 1, 1].imshow(u, cmap="magma")
        axes[k + 1, 1].set_title(f"uncertainty (mean {u.mean():.2f} px)", fontsize=8)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "steps.png"), dpi=110)
    plt.close(fig)


def plot_entropy(doc: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = doc["steps"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    ks = [s["index"] + 1 for s in st]
    a1.plot(ks, [s["mean_entropy"] for s in st], "o-", label="mean over cells")
    a1.plot(ks, [s["probe_entropy"] for s in st], "s--", label=f"pixel {doc['probe']}")
    a1.axhline(np.log(net.LEVELS), color="gray", lw=0.8, ls=":", label=f"uniform (ln {net.LEVELS})")
    a1.set_xlabel("DDIM step")
    a1.set_ylabel("entropy of the filter, nats")
    a1.set_xticks(ks)
    a1.legend(fontsize=8)
    for s in st:
        f = np.asarray(s["probe_filter"])
        a2.plot(np.arange(len(f)) * 4 + 1.5, f / max(f.sum(), 1e-12), label=f"step {s['index'] + 1}: H={s['probe_entropy']:.2f}")
    a2.set_xlabel("disparity, px (bin k at 4k+1.5)")
    a2.set_ylabel("filter, normalised")
    a2.set_title(f"filter at pixel {doc['probe']}", fontsize=9)
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- tables
def tables(mach: dict, acc: dict, spd: list[dict]) -> str:
    pct = lambda v: f"{100 * v:.1f}"  # noqa: E731
    lines = [
        f"Machine: {mach['cpu']} ({mach['arch']}, {mach['logical_cores']} logical cores), threads measured: "
        f"{', '.join(map(str, mach['threads_measured']))}. Peak: {mach['peak_note']} = {mach['peak_gflops_per_core']:.0f} GFLOP/s per core.",
        "",
    ]
    for ds, rows in acc.items():
        lines += [f"### Accuracy: {ds}", "", "| method | EPE | bad-1 % | bad-2 % | bad-3 % | D1 % | density % | ms/frame |", "|---|---|---|---|---|---|---|---|"]
        for label, r in rows.items():
            dens = pct(r["density"]) + (f" ({pct(r['raw_density'])} before filling)" if "raw_density" in r else "")
            lines.append(f"| {label} | {r['epe']:.2f} | {pct(r['bad1'])} | {pct(r['bad2'])} | {pct(r['bad3'])} | {pct(r['d1'])} | {dens} | {r['ms']:.0f} |")
        lines.append("")
    lines += [
        "### Speed and memory (median ms; tract/ort = our graph time over onnxruntime's on the same ONNX graph and shape)",
        "",
        "| size | precision | threads | encoder | volume | base | pass | outside graphs | frame | peak RSS MB | tract/ort enc / base / pass | GFLOP/s enc / pass (peak) | SGBM ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in spd:
        ratio = " / ".join(f"{r['ratio'][k]:.2f}" for k in ("encoder", "base", "pass") if k in r["ratio"]) or "-"
        g = r["gflops"]
        lines.append(
            f"| {r['size']} | {r['precision']} | {r['threads']} | {r['encoder_ms']:.0f} | {r['volume_ms']:.0f} | {r['base_ms']:.0f} | {r['pass_ms']:.0f} | "
            f"{r['outside_graphs_ms']:.0f} ({100 * r['outside_graphs_ms'] / r['frame_ms']:.0f} %) | {r['frame_ms']:.0f} | {r['peak_rss_mb']:.0f} | {ratio} | "
            f"{g['encoder']:.1f} / {g['pass']:.1f} ({r['peak_gflops']:.0f}) | {r['sgbm_ms']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dv", default="target/release/dv", help="the dv binary (a release build)")
    p.add_argument("--bundle", default="models/bundle", help="the ONNX bundle onnxruntime runs (dv's built-in one)")
    p.add_argument("--out", default="bench/out")
    p.add_argument("--count", type=int, default=30, help="synthetic test scenes (written if missing)")
    p.add_argument("--dataset", action="append", default=[], metavar="FORMAT:DIR", help="also evaluate this folder (dv eval formats)")
    p.add_argument("--limit", type=int, help="frames per dataset")
    p.add_argument("--sizes", default="320x240,640x480,1280x720")
    p.add_argument("--int8-sizes", default="320x240,640x480", help="int8 runs 8x slower than f32 on x86: sizes to run it at")
    p.add_argument("--precisions", default="f32,int8")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--retain", default="auto", help="dv's --retain budget for the speed runs: MB or auto (its default)")
    p.add_argument("--skip-speed", action="store_true")
    a = p.parse_args()
    a.sizes, a.int8_sizes = a.sizes.split(","), a.int8_sizes.split(",")
    a.precisions, a.threads = a.precisions.split(","), [int(t) for t in a.threads.split(",")]
    if not os.access(a.dv, os.X_OK):
        sys.exit(f"{a.dv}: not an executable (build it: cargo build --release -p dv-cli)")
    os.makedirs(a.out, exist_ok=True)
    test_dir = os.path.join(ROOT, "data", "synthetic", "test")
    if len([d for d in os.listdir(test_dir)] if os.path.isdir(test_dir) else []) < a.count:
        print(f"writing {a.count} synthetic test scenes to {test_dir}", flush=True)
        synth.write_split("test", a.count, test_dir, 128, 320)
    a.datasets = [("synthetic", test_dir)] + [tuple(d.split(":", 1)) for d in a.dataset]
    if a.limit is None:
        a.limit = a.count
    mach = machine(a.threads)
    print(f"machine: {mach['cpu']}, {mach['logical_cores']} logical cores, threads {a.threads}; peak {mach['peak_note']}", flush=True)
    params = json.load(open(sgbm.PARAMS_FILE))

    acc = accuracy(a, params)
    plot_accuracy_vs_time(acc, os.path.join(a.out, "accuracy_vs_time.png"))
    scene, doc = steps_run(a, a.out)
    plot_steps(scene, doc, a.out)
    plot_entropy(doc, os.path.join(a.out, "entropy.png"))
    spd = [] if a.skip_speed else speed(a, params, mach)
    text = tables(mach, acc, spd)
    open(os.path.join(a.out, "tables.md"), "w").write(text)
    json.dump({"machine": mach, "accuracy": acc, "speed": spd, "steps": doc}, open(os.path.join(a.out, "results.json"), "w"), indent=1)
    print("\n" + text)
    print(f"wrote {a.out}/tables.md, results.json, accuracy_vs_time.png, steps.png, entropy.png")


if __name__ == "__main__":
    main()
