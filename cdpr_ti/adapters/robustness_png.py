"""A PNG heat map of a robustness grid: one panel per driver, rows (rope-law reading, damping c), columns
(stiffness k, sensors, delay); colour = valid fraction, text = valid % over progress (m)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cdpr_ti.apps.robustness import Grid, meets  # noqa: E402
from cdpr_ti.atomic import atomic_write_bytes  # noqa: E402

READING_LABEL = {"geometric": "dL/dt", "elongation": "de/dt"}


def write_png(grid: Grid, path: str | Path) -> Path:
    """Heat maps of ``grid`` (cells failing the 95% valid / 0.4 m bar outlined in red) written atomically."""
    ax_ = grid.axes
    row_keys = [(r, c) for r in ax_.readings for c in ax_.damping]
    col_keys = [(k, s, d) for k in ax_.stiffness for s in ax_.sensors for d in ax_.delays]
    drivers = list(dict.fromkeys(r["driver"] for r in grid.rows))
    fig, axes = plt.subplots(len(drivers), 1, figsize=(max(6.0, 0.75 * len(col_keys) + 2.5),
                                                        (0.42 * len(row_keys) + 1.3) * len(drivers)), squeeze=False)
    for ax, label in zip(axes[:, 0], drivers):
        lookup = {(r["reading"], r["damping"], r["stiffness"], r["sensors"], r["delay"]): r
                  for r in grid.rows if r["driver"] == label}
        valid = np.full((len(row_keys), len(col_keys)), np.nan)
        for i, (reading, c) in enumerate(row_keys):
            for j, (k, s, d) in enumerate(col_keys):
                row = lookup[(reading, c, k, s, d)]
                valid[i, j] = row["valid_fraction"]
                ax.text(j, i, f"{row['valid_fraction']:.0%}\n{row['progress']:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if row["valid_fraction"] < 0.6 else "black")
                if not meets(row):
                    ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=1.2))
        image = ax.imshow(valid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_yticks(range(len(row_keys)), [f"{READING_LABEL[r]}, c={c:g}" for r, c in row_keys], fontsize=7)
        ax.set_xticks(range(len(col_keys)), [f"k={k:g}\n{s}\n{d} step" for k, s, d in col_keys], fontsize=6)
        ax.set_title(f"{label}: valid fraction / progress (m); red: below 95% valid or 0.4 m", fontsize=9)
        fig.colorbar(image, ax=ax, fraction=0.02, pad=0.01)
    fig.suptitle(f"robustness grid, {grid.config.evaluation.robots} robots (seed {grid.config.evaluation.seed})", fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())
