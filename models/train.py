"""Training: the base network, then the DiffuVolume aggregator (DESIGN §1.6).

    python -m models.train --stage match --minutes 15 --lr 3e-3 --out runs/ref
    python -m models.train --stage base  --minutes 45 --out runs/ref
    python -m models.train --stage dv    --minutes 20 --lr 5e-4 --out runs/ref

Stage ``match`` trains the encoder alone so that its group-wise correlation *matches*: a
cross-entropy of softmax over the ``L`` levels of the raw correlation (mean over groups)
against the two-hot of the ground truth at bin ``d/4`` (level ``l`` of the volume compares
pixels ``4l`` apart). It is cheap (no 3-D network) and was what made the small encoder learn
to match at all: trained jointly from scratch (smooth-L1 through the aggregator, 4 800
iterations) its correlation stayed near chance — winner-take-all 88 % bad-3 at 1/4 on val,
worse than 3×3 SAD on raw pooled pixels (67 %) — while 200 ``match`` iterations from scratch
already reached 74 % and falling. Stage ``base`` starts its encoder from ``OUT/match.pt``.

Stage ``base`` trains encoder + base aggregator with smooth-L1 on ``0 < gt < maxdisp``, plus
(``--ce``, default 1.0) a cross-entropy term on the 1/4-resolution cost against the two-hot of
the ground truth placed where the regression puts it (bin ``(d − 1.5)/4``, DESIGN §1.2's
half-bin note). Smooth-L1 on a soft-argmin gives a wrong multimodal distribution only a weak
gradient; the dense per-bin term makes the net learn to *match* far sooner, which is what a
one-hour CPU budget needs. ``--corr-ce`` (default 1.0, base stage only) adds the same term on
the raw group-wise correlation (the mean over groups, before any aggregation): it hands the
encoder a direct matching signal, as ACVNet pre-trains its attention volume; without it the
small encoder's correlation stayed near chance (winner-take-all 87 % bad-3 at 1/4 after
4 000 iterations). ``--ce 0 --corr-ce 0`` is the plain DESIGN §1.6 loss.
Stage ``dv`` freezes the encoder, copies the base aggregator's weights into the DV aggregator
and trains it with the time MLP under the forward process: one ``t ~ U{0..T−1}`` per batch,
``x_t = sqrt(ᾱ_t)·(2·twohot(gt)−1) + sqrt(1−ᾱ_t)·ε``, ``W = filter(x_t, b(t))``. With
``--base-filter P`` a share ``P`` of the batches noise the frozen base network's own answer
instead of ``gt`` (the loss still targets ``gt``): at inference the filter comes from the base
(renewal's q-sample of its two-hot, and states built on it), not from the ground truth, and a
net trained only on noised ground truth learns to trust a filter that is then wrong.
Both stages stop after ``--iters`` iterations or ``--minutes`` minutes, whichever comes first,
checkpoint every ``--ckpt-every`` iterations, and resume from ``OUT/<stage>.pt`` if present.
Fixed seeds; the log is ``OUT/<stage>.log`` (one line per logging interval).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from . import net, synth


class Batches:
    """Deterministic training batches from the synthetic generator (seed = split start + index)."""

    def __init__(self, split: str, height: int, width: int, batch: int, pool: int):
        self.lo = synth.SPLITS[split][0]
        self.h, self.w, self.batch, self.pool = height, width, batch, pool
        self.cache: dict[int, synth.Scene] = {}

    def prerender(self, workers: int) -> None:
        """Renders the whole pool up front in ``workers`` processes (a GPU outruns one renderer)."""
        import multiprocessing as mp

        todo = [i for i in range(self.pool) if i not in self.cache]
        with mp.get_context("spawn").Pool(workers) as pool:
            args = [(self.lo + i, self.h, self.w) for i in todo]
            for i, sc in zip(todo, pool.starmap(synth.render, args, chunksize=16)):
                self.cache[i] = sc

    def scene(self, i: int) -> synth.Scene:
        i %= self.pool
        if i not in self.cache:
            self.cache[i] = synth.render(self.lo + i, self.h, self.w)
        return self.cache[i]

    def get(self, it: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # A permutation per epoch, seeded by the epoch: resumable and deterministic.
        per_epoch = self.pool // self.batch
        epoch, k = divmod(it, per_epoch)
        order = np.random.default_rng(epoch).permutation(self.pool)
        idx = order[k * self.batch : (k + 1) * self.batch]
        s = [self.scene(int(i)) for i in idx]
        left = torch.from_numpy(np.stack([x.left for x in s]))
        right = torch.from_numpy(np.stack([x.right for x in s]))
        disp = torch.from_numpy(np.stack([x.disparity for x in s]))
        return net.normalise(left), net.normalise(right), disp


def disparity_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 over 0 < gt < maxdisp (DESIGN §1.6)."""
    mask = (gt > 0) & (gt < net.MAXDISP)
    return F.smooth_l1_loss(pred[mask], gt[mask])


def ce_loss(cost: torch.Tensor, gt: torch.Tensor, offset: float = 1.5) -> torch.Tensor:
    """Cross-entropy of softmax(cost) over L against the two-hot of ``gt`` at bin (d − offset)/4.

    cost [B,L,h,w] logits, gt [B,H,W] full-resolution disparity. ``offset`` 1.5 is where the
    regression's upsampling puts bin k (4k + 1.5); 0 is the raw volume's own convention. Only
    1/4-res pixels whose 4×4 block is fully valid (``0 < gt < maxdisp``) count."""
    target = net.twohot(gt - offset)
    valid = ((gt > 0) & (gt < net.MAXDISP)).float().unsqueeze(1)
    keep = F.avg_pool2d(valid, 4)[:, 0] > 0.999
    nll = -(target * F.log_softmax(cost, dim=1)).sum(1)
    return nll[keep].mean() if bool(keep.any()) else cost.sum() * 0


def q_sample_filter(disp: torch.Tensor, t: int, tmlp: net.TimeMLP, ab: np.ndarray, gen: torch.Generator) -> torch.Tensor:
    """The forward process on the ground-truth two-hot, then the filter W(x_t, t).

    The noise is drawn on the CPU from ``gen`` so runs are identical on any device."""
    x0 = net.twohot(disp) * 2 - 1
    eps = torch.randn(x0.shape, generator=gen).to(disp.device)
    xt = float(np.sqrt(ab[t])) * x0 + float(np.sqrt(1 - ab[t])) * eps
    bias = tmlp(torch.full((disp.shape[0],), t, dtype=torch.long, device=disp.device))
    return net.diffusion_filter(xt, bias)


def main() -> None:
    """Command line (see module docs)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage", choices=["match", "base", "dv"], required=True)
    p.add_argument("--out", default="runs/ref")
    p.add_argument("--iters", type=int, default=100_000)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--pool", type=int, default=4000, help="distinct training scenes")
    p.add_argument("--pixels", type=int, default=8192, help="supervised pixels per image")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--ce", type=float, default=1.0, help="weight of the 1/4-res cross-entropy term (0: smooth-L1 only)")
    p.add_argument("--corr-ce", type=float, default=1.0, help="weight of the cross-entropy on the raw correlation (base stage)")
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument("--log-every", type=int, default=20)
    p.add_argument(
        "--base-filter",
        type=float,
        default=0.0,
        help="dv stage: share of batches whose filter noises the base network's answer instead of the ground truth",
    )
    p.add_argument("--val-every", type=int, default=250, help="log a validation row every N iterations (0: never)")
    p.add_argument("--val-count", type=int, default=16, help="validation scenes per row")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=1, help="processes that render the scene pool up front (1: render lazily)")
    p.add_argument("--device", default="cpu")
    a = p.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(a.threads)
    os.makedirs(a.out, exist_ok=True)
    dev = torch.device(a.device)
    enc, base_agg = net.Encoder().to(dev), net.Aggregator().to(dev)
    tmlp, dv_agg = net.TimeMLP().to(dev), net.Aggregator().to(dev)
    ckpt_path = os.path.join(a.out, f"{a.stage}.pt")
    start_it = 0
    match_path = os.path.join(a.out, "match.pt")
    if a.stage == "match":
        params = list(enc.parameters())
    elif a.stage == "base":
        params = list(enc.parameters()) + list(base_agg.parameters())
        if not os.path.exists(ckpt_path) and os.path.exists(match_path):
            enc.load_state_dict(torch.load(match_path, map_location=dev)["encoder"])
            print(f"encoder from {match_path}")
    else:
        base = torch.load(os.path.join(a.out, "base.pt"), map_location=dev)
        enc.load_state_dict(base["encoder"])
        base_agg.load_state_dict(base["aggregator"])
        dv_agg.load_state_dict(base["aggregator"])  # fine-tune from the base's weights
        enc.eval()
        base_agg.eval()  # frozen: only `--base-filter` runs it
        for q in enc.parameters():
            q.requires_grad_(False)
        params = list(dv_agg.parameters()) + list(tmlp.parameters())
    opt = torch.optim.Adam(params, lr=a.lr)
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location=dev)
        if a.stage == "dv" and any(not torch.equal(v, ck["encoder"][k]) for k, v in base["encoder"].items()):
            # The DV stage trains on a frozen base: resuming it over a base trained further since
            # would pair the old encoder with the new base aggregator.
            raise SystemExit(f"{ckpt_path} was trained on another base.pt; move it away to start the DV stage anew")
        enc.load_state_dict(ck["encoder"])
        if a.stage == "base":
            base_agg.load_state_dict(ck["aggregator"])
        elif a.stage == "dv":
            dv_agg.load_state_dict(ck["dv_aggregator"])
            tmlp.load_state_dict(ck["time_mlp"])
        opt.load_state_dict(ck["opt"])
        start_it = ck["iter"]
        print(f"resumed {ckpt_path} at iteration {start_it}")

    data = Batches("train", a.height, a.width, a.batch, a.pool)
    if a.workers > 1:
        data.prerender(a.workers)
    ab = net.cosine_alphas_cumprod()
    log = open(os.path.join(a.out, f"{a.stage}.log"), "a")
    t0 = time.time()
    run_loss, run_epe, run_ce, run_corr, n = 0.0, 0.0, 0.0, 0.0, 0

    def emit(text: str) -> None:
        """One log line, to stdout and the stage's log file."""
        line = f"{text} elapsed_s {time.time() - t0:.0f}"
        print(line, flush=True)
        log.write(line + "\n")
        log.flush()

    def save(it: int) -> None:
        state = {"iter": it, "encoder": enc.state_dict(), "opt": opt.state_dict()}
        if a.stage == "base":
            state["aggregator"] = base_agg.state_dict()
        elif a.stage == "dv":
            state.update(aggregator=base_agg.state_dict(), dv_aggregator=dv_agg.state_dict(), time_mlp=tmlp.state_dict())
        torch.save(state, ckpt_path + ".tmp")
        os.replace(ckpt_path + ".tmp", ckpt_path)

    def validate(it: int) -> None:
        """A validation-curve row: the stage's own output on the first val scenes."""
        if a.stage == "match" or not a.val_every:
            return
        from . import evaluate
        from .pipeline import Model

        save(it)
        method = "base" if a.stage == "base" else "bundle-default"
        r = evaluate.evaluate(Model(ckpt_path), [method], "val", a.val_count, a.height, a.width, False)[method]
        emit(f"val iter {it} {method} epe {r['epe']:.3f} bad2 {r['bad2']:.4f} bad3 {r['bad3']:.4f} scenes {a.val_count}")

    it = start_it
    validate(it)  # the curve's first point: where this run starts
    while it < a.iters and time.time() - t0 < a.minutes * 60:
        # Step decay: lr/4 for the last third of the iteration or time budget.
        late = it > 2 * a.iters // 3 or time.time() - t0 > a.minutes * 40
        for g in opt.param_groups:
            g["lr"] = a.lr * (0.25 if late else 1.0)
        left, right, disp = data.get(it)
        left, right, disp = left.to(dev), right.to(dev), disp.to(dev)
        gen = torch.Generator().manual_seed(it)
        if a.stage == "match":
            enc.train()
            corr = net.build_volume(*enc(left, right))[:, : net.GROUPS].mean(1)
            loss = ce_loss(corr, disp, offset=0.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            it += 1
            with torch.no_grad():
                # Winner-take-all bad-3 (0.75 bins) at 1/4 on in-frame pixels of the batch.
                gt4 = F.interpolate(disp.unsqueeze(1), scale_factor=0.25, mode="bilinear")[:, 0] / 4
                xs = torch.arange(gt4.shape[-1], device=dev).view(1, 1, -1)
                m = (gt4 > 0) & (gt4 < xs)
                run_epe += float(((corr.argmax(1).float() - gt4).abs()[m] > 0.75).float().mean())
            run_corr += float(loss.detach())
            run_loss += float(loss.detach())
            n += 1
            if it % a.log_every == 0:
                emit(f"iter {it} corr_ce {run_corr / n:.3f} wta_bad3 {run_epe / n:.3f}")
                run_loss, run_epe, run_ce, run_corr, n = 0.0, 0.0, 0.0, 0.0, 0
            if it % a.ckpt_every == 0:
                save(it)
            continue
        if a.stage == "base":
            enc.train()
            base_agg.train()
            vol = net.build_volume(*enc(left, right))
            cost = base_agg(vol)
            corr_ce = ce_loss(vol[:, : net.GROUPS].mean(1), disp, offset=0.0) if a.corr_ce > 0 else None
        else:
            corr_ce = None
            dv_agg.train()
            with torch.no_grad():
                vol = net.build_volume(*enc(left, right))
            t = int(torch.randint(0, net.T_STEPS, (1,), generator=gen))
            x0_from = disp
            # The draw is skipped at 0 so that the plain recipe's random stream is unchanged.
            if a.base_filter > 0 and float(torch.rand((1,), generator=gen)) < a.base_filter:
                with torch.no_grad():
                    x0_from = net.regress(base_agg(vol))[0]
            filt = q_sample_filter(x0_from, t, tmlp, ab, gen)
            cost = dv_agg(vol, filt)
        # The loss sees the exact regression at a random subset of pixels (regress_at), which
        # is ~30x cheaper than materialising the full maxdisp x H x W probability volume.
        ce = ce_loss(cost, disp) if a.ce > 0 else None
        b, hh, ww = disp.shape
        ys = torch.randint(0, hh, (b, a.pixels), generator=gen).to(dev)
        xs = torch.randint(0, ww, (b, a.pixels), generator=gen).to(dev)
        pred = net.regress_at(cost, ys, xs)
        disp = torch.gather(disp.reshape(b, -1), 1, ys * ww + xs)
        loss = disparity_loss(pred, disp)
        if ce is not None:
            loss = loss + a.ce * ce
        if corr_ce is not None:
            loss = loss + a.corr_ce * corr_ce
        opt.zero_grad()
        loss.backward()
        opt.step()
        it += 1
        with torch.no_grad():
            m = (disp > 0) & (disp < net.MAXDISP)
            run_epe += float((pred - disp).abs()[m].mean())
        run_loss += float(loss.detach())
        run_ce += float(ce.detach()) if ce is not None else 0.0
        run_corr += float(corr_ce.detach()) if corr_ce is not None else 0.0
        n += 1
        if it % a.log_every == 0:
            emit(f"iter {it} loss {run_loss / n:.4f} epe {run_epe / n:.3f} ce {run_ce / n:.3f} corr_ce {run_corr / n:.3f}")
            run_loss, run_epe, run_ce, run_corr, n = 0.0, 0.0, 0.0, 0.0, 0
        if it % a.ckpt_every == 0:
            save(it)
        if a.val_every and it % a.val_every == 0:
            validate(it)
    save(it)
    print(f"stopped at iteration {it}")


if __name__ == "__main__":
    main()
