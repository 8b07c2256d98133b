"""Pictures of a replay (matplotlib, Agg backend): the quality-latency frontier and per-exit histograms."""
from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from calibration.replay import Policy  # noqa: E402


def plot_frontier(path, fixed: list[Policy], adaptive: list[Policy], stat: str = "mean",
                  chosen: Policy | None = None, budget_ms: float | None = None, title: str = "") -> None:
    """Mean true score (x100) against the latency `stat` for fixed exits, the full path, the eta sweep,
    the chosen eta and the budget line; writes a PNG."""
    fig, ax = plt.subplots(figsize=(9.5, 5.0), dpi=120)
    pts = sorted(((p.stat_ms(stat), 100 * p.mean_score, p) for p in adaptive), key=lambda t: (t[0], t[1]))
    ax.plot([t[0] for t in pts], [t[1] for t in pts], "-", color="tab:blue", lw=1.2, alpha=0.6, zorder=1)
    ax.scatter([t[0] for t in pts], [t[1] for t in pts], s=14, color="tab:blue", zorder=2,
               label=f"adaptive, eta sweep ({len(pts)} values)")
    for p in fixed:
        x, y = p.stat_ms(stat), 100 * p.mean_score
        marker, color = ("*", "black") if p.kind == "full" else ("s", "tab:orange")
        ax.scatter([x], [y], marker=marker, s=90 if p.kind == "full" else 40, color=color, zorder=3,
                   label="full path" if p.kind == "full" else None)
        ax.annotate(p.name.replace("fixed ", ""), (x, y), textcoords="offset points", xytext=(5, -11), fontsize=8)
    ax.scatter([], [], marker="s", color="tab:orange", label="fixed exit")
    for k, eta in enumerate((70.0, 80.0, 90.0, 95.0)):
        near = [t for t in pts if t[2].eta == eta]
        if near:
            ax.annotate(f"eta={eta:g}", (near[0][0], near[0][1]), textcoords="offset points",
                        xytext=(-38, 4 + 8 * (k % 2)), fontsize=7, color="tab:blue")
    if chosen is not None:
        eta = "inf" if chosen.eta is None or math.isinf(chosen.eta) else f"{chosen.eta:.4g}"
        ax.scatter([chosen.stat_ms(stat)], [100 * chosen.mean_score], s=160, facecolors="none",
                   edgecolors="tab:red", linewidths=2, zorder=4, label=f"chosen eta={eta}")
    if budget_ms is not None:
        ax.axvline(budget_ms, color="tab:red", ls="--", lw=1, label=f"budget {budget_ms:g} ms ({stat})")
    ax.set_xlabel(f"latency, {stat} over scenes (ms)")
    ax.set_ylabel("mean true score (x100)")
    ax.set_title(title or "quality-latency frontier")
    ax.grid(True, alpha=0.3)
    ax.margins(x=0.08, y=0.12)  # room inside the frame for the point labels
    for text in ax.texts:  # labels stay on the canvas: drawn inside the axes, clipped at its edge otherwise
        text.set_clip_on(True)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # off the data
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_exit_histograms(path, exits: list[int], policies: list[Policy], title: str = "",
                         chosen: Policy | None = None) -> None:
    """Grouped bars: share of scenes stopping at each exit, one group per exit and one bar per policy
    (ordered by eta; the chosen one is marked in the legend)."""
    policies = sorted(policies, key=lambda p: math.inf if p.eta is None else p.eta)
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    J, k = len(exits), max(len(policies), 1)
    width = 0.8 / k
    x = np.arange(J)
    for i, p in enumerate(policies):
        share = 100 * np.bincount(p.stop, minlength=J) / max(len(p.stop), 1)
        ax.bar(x - 0.4 + width * (i + 0.5), share, width, label=p.name + (" (chosen)" if p is chosen else ""),
               edgecolor="tab:red" if p is chosen else None, linewidth=1.5 if p is chosen else 0)
    ax.set_xticks(x, [f"B{e}" for e in exits])
    ax.set_xlabel("exit where the planner stopped")
    ax.set_ylabel("share of scenes (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title or "exit histogram")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
