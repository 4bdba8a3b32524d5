"""``policy eval --plot``: each episode's time to capture, per controller, seed by seed."""

from __future__ import annotations

from pathlib import Path


def plot_times(records: dict[str, list], max_time_s: float, path: Path) -> Path:
    """Times to capture by seed (a cross at ``max_time_s`` for no capture, a ring round the
    episodes where a push took the target out of view)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(8, 3.6))
    for (name, rows), colour in zip(records.items(), ("tab:blue", "tab:orange", "tab:green")):
        ok = [r for r in rows if r.success]
        failed = [r for r in rows if not r.success]
        ax.scatter([r.seed for r in ok], [r.time_to_capture_s for r in ok], color=colour, label=name, zorder=3)
        ax.scatter([r.seed for r in failed], [max_time_s] * len(failed), color=colour, marker="x", zorder=3)
        pushed = [r for r in rows if r.out_of_view_pushes]
        ax.scatter([r.seed for r in pushed], [r.time_to_capture_s or max_time_s for r in pushed], s=140,
                   facecolors="none",
                   edgecolors=colour, linewidths=0.8)
    ax.axhline(max_time_s, color="grey", lw=0.6, ls="--")
    ax.set_ylim(0, max_time_s * 1.05)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("seed")
    ax.set_ylabel("time to capture (simulated s)")
    ax.set_title("time to capture (x: none within the limit; ring: target pushed out of view)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
