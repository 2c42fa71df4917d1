"""EPE / bad-1/2/3 / D1 on the DESIGN §6 mask (0 < gt < maxdisp, finite), per image then mean."""

from __future__ import annotations

import numpy as np

MAXDISP = 192


def evaluate(pred: np.ndarray, gt: np.ndarray, maxdisp: float = MAXDISP) -> dict:
    """Metrics of one image (shares are fractions)."""
    m = np.isfinite(gt) & (gt > 0) & (gt < maxdisp)
    e = np.abs(pred[m].astype(np.float64) - gt[m])
    if e.size == 0:
        return {"epe": 0.0, "bad1": 0.0, "bad2": 0.0, "bad3": 0.0, "d1": 0.0, "count": 0}
    return {
        "epe": float(e.mean()),
        "bad1": float((e > 1).mean()),
        "bad2": float((e > 2).mean()),
        "bad3": float((e > 3).mean()),
        "d1": float(((e > 3) & (e > 0.05 * gt[m])).mean()),
        "count": int(e.size),
    }


class Mean:
    """Average of per-image metrics over images with at least one valid pixel."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, m: dict) -> None:
        if m["count"]:
            self.rows.append(m)

    def mean(self) -> dict:
        if not self.rows:
            return {}
        keys = ["epe", "bad1", "bad2", "bad3", "d1"]
        return {k: float(np.mean([r[k] for r in self.rows])) for k in keys} | {"images": len(self.rows)}
