"""The paper's two figures, drawn from metrics.csv (so `cmarl plot DIR` redraws them any time):
the local multipliers of every agent over training, and J with G - b over training."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from .metrics import multiplier_columns


def read_metrics(path: str) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ValueError(f"{path} is empty")
    header, body = rows[0], rows[1:]
    cols = {}
    for i, name in enumerate(header):
        cols[name] = np.array([float(r[i]) if i < len(r) and r[i] != "" else np.nan for r in body])
    return cols


def draw_figures(run_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = read_metrics(os.path.join(run_dir, "metrics.csv"))
    b = lp = None
    summary_path = os.path.join(run_dir, "summary.json")
    if os.path.exists(summary_path):
        with open(summary_path) as fh:
            summary = json.load(fh)
        b = summary.get("b")
        lp = summary.get("lp_bound") or {}
    t = cols["round"]
    written = []

    # lambda_<n> with one constraint, lambda_<n>_<k> with several: a panel per constraint
    lam_cols = multiplier_columns(cols)
    K = max([k + 1 for _n, k in lam_cols], default=1)
    lam_star = (lp or {}).get("lambda_star")
    fig, axes = plt.subplots(K + 1, 1, figsize=(7, 3 + 3 * K), sharex=True,
                             gridspec_kw={"height_ratios": [3] * K + [2]})
    for k, ax in enumerate(axes[:K]):
        for (n, kk), c in sorted(lam_cols.items()):
            if kk != k or np.all(np.isnan(cols[c])):
                continue
            line, = ax.plot(t, cols[c], lw=1.0, label=f"agent {n}")
            eff = cols.get("eff_" + c)
            if eff is not None and not np.all(np.isnan(eff)):  # what step 1 uses (PID)
                ax.plot(t, eff, lw=0.6, ls=":", color=line.get_color())
        if lam_star is not None:
            # the LP multiplier on the scale, whether or not the curves come near it
            ax.axhline(lam_star[k], color="k", ls="--", lw=0.8,
                       label=rf"LP $\lambda^*$ = {lam_star[k]:.4g}")
        ax.set_ylabel(r"local multiplier $\lambda_n^t$" + (f" (constraint {k + 1})" if K > 1
                                                          else ""))
        if any("eff_" + c in cols for c in lam_cols.values()):
            ax.set_title("solid: gossiped; dotted: effective (what step 1 uses)", fontsize=8)
        ax.legend(fontsize=8, ncol=3)
        ax.grid(alpha=0.3)
    axs = axes[-1]
    spread = cols["lambda_spread"]
    axs.semilogy(t, np.where(spread > 0, spread, np.nan), lw=1.0, color="C3")
    axs.set_ylabel(r"spread $\max_n \lambda_n - \min_n \lambda_n$")
    axs.set_xlabel("round t")
    axs.grid(alpha=0.3, which="both")
    if "live" in cols and np.nanmin(cols["live"]) != np.nanmax(cols["live"]):
        axl = axs.twinx()
        axl.step(t, cols["live"], where="post", color="0.5", lw=0.8)
        axl.set_ylabel("live agents", color="0.4")
    fig.suptitle("Consensus of the local multipliers")
    fig.tight_layout()
    path = os.path.join(run_dir, "multipliers.png")
    _save(fig, path)
    written.append(path)
    plt.close(fig)

    g_cols = [c for c in cols if c == "G" or c.startswith("G_")]
    fig, axes = plt.subplots(1 + len(g_cols), 1, figsize=(7, 3 + 3 * len(g_cols)), sharex=True)
    ax1 = axes[0]
    ev = ~np.isnan(cols["J"])
    ax1.plot(t[ev], cols["J"][ev], marker=".", lw=1.2, label="J of the joint policy")
    if lp and lp.get("J_star") is not None:
        ax1.axhline(lp["J_star"], color="k", ls="--", lw=0.8, label="LP bound J*")
    ax1.set_ylabel("global objective cost J")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    for k, (c, ax2) in enumerate(zip(g_cols, axes[1:])):
        bk = b[k] if isinstance(b, list) else (b if b is not None else 0.0)
        name = "G - b" if len(g_cols) == 1 else f"G{k + 1} - b{k + 1}"
        ax2.plot(t[ev], cols[c][ev] - bk, marker=".", lw=1.2, color=f"C{k + 1}", label=name)
        ax2.axhline(0.0, color="k", ls="--", lw=0.8)
        ax2.set_ylabel(f"constraint violation {name}")
        ax2.legend(fontsize=8)
        ax2.grid(alpha=0.3)
    axes[-1].set_xlabel("round t")
    fig.suptitle("Global objective and constraint during training")
    fig.tight_layout()
    path = os.path.join(run_dir, "objective.png")
    _save(fig, path)
    written.append(path)
    plt.close(fig)
    return written


def _save(fig, path: str) -> None:
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
