"""Draw the figures of `cmarl bench --json FILE`: rounds/s and peak memory against N.

    python3 -m lab.prototypes.plot_bench bench.json docs/bench.png
"""

from __future__ import annotations

import json
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__.strip().split("\n")[-1], file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(argv[0]) as fh:
        data = json.load(fh)
    rows = [r for r in data["rows"] if "error" not in r["fast"] and "error" not in r["loopback"]]
    n = [r["agents"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.loglog(n, [r["fast"]["rounds_per_s"] for r in rows], "o-", label="fast path")
    ax1.loglog(n, [r["loopback"]["rounds_per_s"] for r in rows], "s-",
               label="per-agent loopback runtime")
    zen = ((data.get("zenoh") or {}).get("runs")) or []
    zen = [z for z in zen if "rounds_per_s" in z]
    if zen:
        ax1.loglog([z["agents"] for z in zen], [z["rounds_per_s"] for z in zen], "^-",
                   label="Zenoh, one process per role")
    ax1.axhline(10000, color="k", ls=":", lw=0.8, label="10,000 rounds/s")
    ax1.set_xlabel("agents N")
    ax1.set_ylabel("rounds per second (wall, run loop only)")
    ax1.set_xticks(n, [str(x) for x in n])
    ax1.minorticks_off()
    ax1.grid(alpha=0.3, which="both")
    ax1.legend(fontsize=8)
    ax2.plot(n, [r["fast"]["peak_rss_mb"] for r in rows], "o-", label="fast path")
    ax2.plot(n, [r["loopback"]["peak_rss_mb"] for r in rows], "s-", label="loopback runtime")
    ax2.set_xlabel("agents N")
    ax2.set_ylabel("peak RSS of the run's process (MB)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(argv[1], dpi=110)
    print(argv[1])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
