"""A search seen from above: ``trepang servo eval --plot DIR`` draws one PNG per episode from the
episode's trace (``run_episode(trace=True)``): the work area and the net, the true track and
the track the servo planned with (the position estimate, or dead reckoning without one), the
organisms, the sightings it remembered and the captures."""

from __future__ import annotations

from pathlib import Path


def plot_search(trace: dict, path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=100)
    half = trace["cage_half_m"]
    dn, de = trace.get("offset", (0.0, 0.0))   # a dead-reckoned frame, drawn from the true start
    ax.plot([-half, half, half, -half, -half], [-half, -half, half, half, -half], color="0.3", lw=2.0, label="net cage")
    # the area the vehicle keeps to: the work area less its margin (the DVL-less bound has none)
    inner = trace["area_inner"] + trace["area_inner"][:1]
    label = "work area, less its margin" if trace["margin_m"] > 0 else "dead-reckoned bound"
    ax.plot([v[1] + de for v in inner], [v[0] + dn for v in inner], color="tab:green", lw=1.0, ls="--", label=label)
    organisms = trace["organisms"]
    if organisms:
        ax.scatter([p[1] for p in organisms], [p[0] for p in organisms], s=6, color="0.7", label="organisms (truth)")
    true_track = trace["true_track"]
    if true_track:
        ax.plot([p[2] for p in true_track], [p[1] for p in true_track], color="tab:blue", lw=1.2, label="true track")
        ax.plot(true_track[0][2], true_track[0][1], "o", color="tab:blue", ms=6)
    planned = trace["planned_track"]
    if planned:
        frame = planned[-1][3]
        ax.plot([p[2] + de for p in planned], [p[1] + dn for p in planned], color="tab:orange", lw=1.0, ls=":",
                label="estimated track" if frame == "estimate" else "dead-reckoned track")
    sightings = trace["sightings"]
    pending = [s for s in sightings if not s["captured"]]
    taken = [s for s in sightings if s["captured"]]
    if pending:
        ax.scatter([s["east"] + de for s in pending], [s["north"] + dn for s in pending], s=28, facecolors="none",
                   edgecolors="tab:purple", label="sightings")
    if taken:
        ax.scatter([s["east"] + de for s in taken], [s["north"] + dn for s in taken], s=28, marker="s", facecolors="none",
                   edgecolors="tab:red", label="sightings marked captured")
    captures = trace["captures"]
    if captures:
        ax.scatter([c[2] for c in captures], [c[1] for c in captures], s=90, marker="*", color="tab:red",
                   label="captures (truth)", zorder=5)
        for i, c in enumerate(captures, 1):
            ax.annotate(f"{i}: {c[0]:.0f} s", (c[2], c[1]), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    lim = half + 1.0
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
