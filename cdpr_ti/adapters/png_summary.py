"""A PNG summary of an evaluation (Figure 7a/b and the valid-fraction / progress trade-off), for people who want a
picture without opening the Rerun viewer."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cdpr_ti.apps.evaluate import DriveSet, Evaluation  # noqa: E402
from cdpr_ti.atomic import atomic_write_bytes  # noqa: E402

COLORS = ["#e69f00", "#56b4e9", "#009e73", "#cc79a7", "#d55e00", "#0072b2", "#f0e442", "#787878"]


def view_axes(evaluation: Evaluation) -> tuple[tuple[int, int], str]:
    """The two position axes the trajectories are drawn in (x-y from above; x-z for a planar robot) and a caption."""
    return ((0, 2), "in the x-z plane") if evaluation.config.mechanism.dof == "planar" else ((0, 1), "from above")


def _trajectory_view(ax, evaluation: Evaluation, sets: list[DriveSet], title: str) -> None:
    mech = evaluation.config.mechanism
    pose0, bounds = np.asarray(mech.initial_pose), np.asarray(mech.pose_bounds)
    (i, j), _ = view_axes(evaluation)
    labels = list(dict.fromkeys(s.label for s in evaluation.sets))
    for s in sets:
        color = COLORS[labels.index(s.label) % len(COLORS)]
        d = s.drives
        for r, k in enumerate(d.valid_steps):
            ax.plot(d.positions[r, : k + 1, i], d.positions[r, : k + 1, j], color=color, lw=0.6, alpha=0.6)
        ax.plot(s.target[i], s.target[j], marker="*", ms=12, color=color, mec="k", label=f"{s.label}")
    corner = pose0[[i, j]] - bounds[[i, j]]
    ax.add_patch(plt.Rectangle(corner, 2 * bounds[i], 2 * bounds[j], fill=False, ls="--", color="0.6"))
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[i] + " (m)")
    ax.set_ylabel("xyz"[j] + " (m)")
    ax.set_title(title, fontsize=10)


def write_png(evaluation: Evaluation, path: str | Path) -> Path:
    """Views of the trajectories (agents; a second group), valid points per drive, valid fraction vs progress."""
    groups = list(evaluation.groups)
    by_group = {g: [s for s in evaluation.sets if s.group == g] for g in groups}
    main = groups[0]
    others = [g for g in groups if g != main]
    second = next((g for g in others if "rotated" in g), None) or next((g for g in others if g.startswith("nominal")), None)
    fig, axes = plt.subplots(2, 2, figsize=(12, 11))
    g0 = evaluation.groups[main]
    _, caption = view_axes(evaluation)
    _trajectory_view(axes[0, 0], evaluation, by_group[main],
                     f"(a) {main}: valid trajectories {caption}\nvalid {g0['valid_fraction']:.1%}, progress {g0['progress']:.3f} m")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    if second:
        g1 = evaluation.groups[second]
        _trajectory_view(axes[0, 1], evaluation, by_group[second],
                         f"(b) {second}\nvalid {g1['valid_fraction']:.1%}, progress {g1['progress']:.3f} m")
    else:
        axes[0, 1].axis("off")
    ax = axes[1, 0]
    T = by_group[main][0].drives.max_steps
    bins = np.linspace(0, T, 21)
    ax.hist([s.drives.valid_steps for s in by_group[main]], bins=bins, label=[s.label for s in by_group[main]],
            color=[COLORS[k % len(COLORS)] for k in range(len(by_group[main]))])
    ax.axvline(0.75 * T, color="0.4", ls="--", lw=1)
    ax.set_xlabel(f"valid points per drive (of {T})")
    ax.set_ylabel("drives")
    ax.set_title(f"(c) {main}: valid points per drive", fontsize=10)
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    for kind, marker in (("nominal", "o"), ("true", "s")):
        pts = [(evaluation.groups[g]["progress"], evaluation.groups[g]["valid_fraction"], g) for g in groups if g.startswith(kind)]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=marker, ls="-", label=f"{kind}-model baseline (speeds)")
            for x, y, g in pts:
                ax.annotate(g.split(", ")[-1], (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    for g in groups:
        if not (g.startswith("nominal") or g.startswith("true")):
            m = evaluation.groups[g]
            ax.plot(m["progress"], m["valid_fraction"], marker="*", ms=14, ls="none", label=g)
    ax.set_xlabel("mean progress toward the target (m)")
    ax.set_ylabel("valid-point fraction")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title("(d) valid fraction against progress, same robots", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    ev = evaluation.config.evaluation
    fig.suptitle(f"{ev.robots} robots with unknown anchors (d_rnd {evaluation.config.randomization.cube_edge:g} m, seed {ev.seed})")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
