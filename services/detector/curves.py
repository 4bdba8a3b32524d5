"""Learning curves: validation mAP against training steps, from ``log.jsonl`` files.

``train`` writes ``learning_curve.png`` beside its checkpoints when it ends;
``trepang detector curve --log RUN/log.jsonl ... --out FILE.png`` draws one or more runs (and,
with ``--points FILE.json``, measured points of earlier runs whose logs are gone:
``[{"label": ..., "step": ..., "map50": ..., "map50_all": ...}]``) on one figure.
Each run's curve is drawn at its checkpoint's own step count, so a run started from another
(``--init`` / ``--resume``) continues where that one ended when its ``step_offset`` is given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence


def read_log(path: Path) -> list[dict]:
    """The validation records of a ``log.jsonl`` (lines without ``val_mAP50`` are skipped)."""
    records = []
    for line in Path(path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("val_mAP50") is not None:
            records.append(rec)
    return records


def plot_learning_curve(runs: Sequence[tuple[str, list[dict], int]], out: Path, points: Sequence[dict] = (),
                        title: str = "mAP@0.5 against training steps", targets: Sequence[float] = ()) -> Path:
    """``runs``: (label, validation records, step offset). Solid: map50 (difficult ignored);
    dashed: map50_all (difficult scored), where the records have it. ``targets``: grey lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.2))
    for label, records, offset in runs:
        if not records:
            continue
        steps = [r["step"] + offset for r in records]
        line, = ax.plot(steps, [r["val_mAP50"] for r in records], marker=".", label=f"{label}: map50")
        if any(r.get("val_mAP50_all") is not None for r in records):
            ax.plot(steps, [r.get("val_mAP50_all", float("nan")) for r in records], ls="--", marker=".",
                    color=line.get_color(), label=f"{label}: map50_all")
    groups: dict[str, list[dict]] = {}
    for p in sorted(points, key=lambda p: p["step"]):
        groups.setdefault(p["label"], []).append(p)
    markers = iter("osD^v<>")
    for label, pts in groups.items():
        marker = next(markers, "o")
        line, = ax.plot([p["step"] for p in pts], [p["map50"] for p in pts], ls=":", marker=marker,
                        label=f"{label}: map50")
        alls = [p for p in pts if p.get("map50_all") is not None]
        if alls:
            ax.plot([p["step"] for p in alls], [p["map50_all"] for p in alls], ls="none", marker=marker,
                    mfc="none", color=line.get_color(), label=f"{label}: map50_all")
    for target in targets:
        ax.axhline(target, color="0.5", lw=0.8, ls="--")
        ax.text(ax.get_xlim()[0], target + 0.01, f"target {target:g}", fontsize=7, color="0.4")
    ax.set_xlabel("training steps (batches of 16)")
    ax.set_ylabel("mAP@0.5")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
