"""The heat map of a two-knob sweep: one cell per grid point, coloured by a metric.

Cells the guard refused (no run) are grey with a ×; cells whose run ended in the safe state carry
a ! (the cause is in the table). The axes show the knobs' values in grid order (categorical, so a
knob of strings works too).
"""

from __future__ import annotations

import io
import math
from typing import Any
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def heatmap_png(body: Mapping[str, Any], metric: str) -> bytes:
    """PNG bytes of the sweep `body` (SweepManager.get) coloured by `metric`; ValueError unless 2 knobs."""
    knobs = list(body["grid"])
    if len(knobs) != 2:
        raise ValueError(f"a heat map needs a grid of exactly two knobs, this one has {len(knobs)}")
    xk, yk = knobs
    xs, ys = body["grid"][xk], body["grid"][yk]
    values = np.full((len(ys), len(xs)), np.nan)
    refused = np.zeros_like(values, dtype=bool)
    tripped = np.zeros_like(values, dtype=bool)
    for row in body["rows"]:
        i, j = ys.index(row[yk]), xs.index(row[xk])
        v = row.get(metric)
        if isinstance(v, (int, float)) and math.isfinite(v):
            values[i, j] = v
        refused[i, j] = not row.get("ran", False)
        tripped[i, j] = bool(row.get("safe_state_entered"))
    fig, ax = plt.subplots(figsize=(1.2 + 0.7 * len(xs), 1.2 + 0.5 * len(ys)), dpi=100)
    masked = np.ma.masked_invalid(values)
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("#d0d0d0")
    image = ax.imshow(masked, cmap=cmap, origin="lower", aspect="auto")
    fig.colorbar(image, ax=ax, label=metric)
    for i in range(len(ys)):
        for j in range(len(xs)):
            if refused[i, j]:
                ax.text(j, i, "×", ha="center", va="center", color="#555555", fontsize=12)
            elif tripped[i, j]:
                ax.text(j, i, "!", ha="center", va="center", color="#cc0000", fontsize=12, fontweight="bold")
    ax.set_xticks(range(len(xs)), [str(v) for v in xs], rotation=45, ha="right")
    ax.set_yticks(range(len(ys)), [str(v) for v in ys])
    ax.set_xlabel(xk)
    ax.set_ylabel(yk)
    ax.set_title(f"sweep {body['id']}: {metric}\n× refused by the guard (not run), ! ended in the safe state", fontsize=8)
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png")
    plt.close(fig)
    return out.getvalue()
