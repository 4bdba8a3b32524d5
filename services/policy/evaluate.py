"""Offline evaluation of policies on demonstrations (paper 000 sec. III.B, Fig. 6).

Each test run is fed whole, the LSTM state carried from its first step (as the paper fed
"the entire sequence of a demonstration"). Reported per model:

* manoeuvre: top-1 and top-5 accuracy over the 625 classes, and per axis the accuracy of the
  predicted class's cluster on that axis (surge, sway, heave, yaw);
* decision: the 2 x 2 confusion matrix (rows true servo / land, columns predicted), accuracy
  and balanced accuracy (the mean of the two rows' recalls: landings are few);
* per phase (approaching, landing): top-1 and decision accuracy.

``write_report`` puts the models side by side: ``report.md``, ``policy_eval.json`` and
``confusion.png`` (Fig. 6: one confusion matrix per model).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from services.policy import data as pd
from services.policy.discretise import AXES, CommandClasses
from shared import dataset as ds


def prepare(cfg, runs: list[pd.Run], classes: CommandClasses, depth: pd.DepthRange) -> dict[str, list[np.ndarray]]:
    """Per run, the arrays a model reads and is scored on."""
    out: dict[str, list[np.ndarray]] = {"classes": [classes.encode(r.action) for r in runs],
                                        "decision": [r.decision for r in runs],
                                        "phase": [r.phase for r in runs]}
    if cfg.encoder == "gaze":
        out["inputs"] = [pd.policy_inputs(r, depth) for r in runs]
    else:
        out["images"] = [pd.load_images(r, cfg.image_size) for r in runs]
        out["depth"] = [depth.normalise(r.depth_m)[:, None].astype(np.float32) for r in runs]
    return out


@torch.no_grad()
def predict_run(model, prepared: dict, i: int, norm: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """(manoeuvre logits T x classes, decision logits T x 2) of run ``i`` fed whole."""
    from services.policy.train import forward

    batch = {k: torch.from_numpy(v[i][None]) for k, v in prepared.items() if k in ("inputs", "images", "depth")}
    man, dec = forward(model, batch, norm)
    return man[0].numpy(), dec[0].numpy()


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(1, keepdims=True)
    return x - np.log(np.exp(x).sum(1, keepdims=True))


def evaluate_runs(model, prepared: dict, classes: CommandClasses, norm: dict | None = None) -> dict:
    model.eval()
    man, dec = zip(*(predict_run(model, prepared, i, norm) for i in range(len(prepared["classes"]))))
    man, dec = np.concatenate(man), np.concatenate(dec)
    y = np.concatenate(prepared["classes"])
    d = np.concatenate(prepared["decision"])
    phase = np.concatenate(prepared["phase"])
    loss = float(-_log_softmax(man)[np.arange(len(y)), y].mean() - _log_softmax(dec)[np.arange(len(d)), d].mean())
    top5 = np.argsort(-man, 1)[:, :5]
    pred = top5[:, 0]
    per_axis_true, per_axis_pred = classes.split(y), classes.split(pred)
    d_pred = dec.argmax(1)
    confusion = np.zeros((2, 2), np.int64)
    np.add.at(confusion, (d, d_pred), 1)
    recalls = [confusion[k, k] / confusion[k].sum() for k in range(2) if confusion[k].sum()]
    phases = {}
    for name in pd.POLICY_PHASES:
        sel = phase == ds.PHASE_INDEX[name]
        if sel.any():
            phases[name] = {"steps": int(sel.sum()), "top1": float((pred[sel] == y[sel]).mean()),
                            "decision_accuracy": float((d_pred[sel] == d[sel]).mean())}
    return {
        "steps": int(len(y)), "loss": loss,
        "manoeuvre": {"top1": float((pred == y).mean()), "top5": float((top5 == y[:, None]).any(1).mean()),
                      "per_axis": {a: float((per_axis_pred[:, i] == per_axis_true[:, i]).mean())
                                   for i, a in enumerate(AXES)}},
        "decision": {"confusion": confusion.tolist(), "accuracy": float((d_pred == d).mean()),
                     "balanced_accuracy": float(np.mean(recalls)) if recalls else 0.0},
        "phases": phases,
    }


def evaluate_checkpoint(path: Path, roots: list[Path], split: str = "test") -> dict:
    from services.policy.checkpoint import load_checkpoint, model_from_checkpoint

    ckpt = load_checkpoint(path)
    model, classes, depth = model_from_checkpoint(ckpt)
    runs, _, info = pd.load_datasets(roots, features=model.cfg.encoder == "gaze")
    trained_on = ckpt.get("gaze_encoder", {}).get("checkpoint_sha256")
    if trained_on and info and info.get("checkpoint_sha256") != trained_on:
        raise ds.DatasetError(f"the data's features come from {info.get('model')}, not the gaze model {path} "
                              "learned on: run `trepang encoder features` with that model")
    train, test = pd.split_runs(runs)
    chosen = test if split == "test" else train
    if not chosen:
        raise ds.DatasetError(f"{', '.join(map(str, roots))} has no {split} runs: export with test episodes (`trepang export --test-fraction`)")
    result = evaluate_runs(model, prepare(model.cfg, chosen, classes, depth), classes, ckpt["normalisation"])
    return {"model": str(path), "encoder": model.cfg.encoder, "epoch": int(ckpt.get("epoch", 0)), "split": split,
            "runs": len(chosen), **result}


def model_label(path: str) -> str:
    """A checkpoint as the report names it: its run folder too, since every run has a best.pt."""
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def markdown(rows: list[dict]) -> str:
    lines = ["| model | encoder | steps | top-1 | top-5 | surge | sway | heave | yaw | decision acc. | balanced | "
             "confusion [[servo→servo, servo→land], [land→servo, land→land]] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m, d = r["manoeuvre"], r["decision"]
        axes = " | ".join(f"{m['per_axis'][a]:.3f}" for a in AXES)
        lines.append(f"| {model_label(r['model'])} (epoch {r['epoch']}) | {r['encoder']} | {r['steps']} | "
                     f"{m['top1']:.3f} | {m['top5']:.3f} | {axes} | {d['accuracy']:.3f} | "
                     f"{d['balanced_accuracy']:.3f} | {d['confusion']} |")
    return "\n".join(lines)


def plot_confusions(rows: list[dict], path: Path) -> None:
    """Fig. 6: the decision confusion matrices side by side, rows normalised."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(rows), figsize=(3.6 * len(rows), 3.4), squeeze=False)
    for ax, r in zip(axs[0], rows):
        c = np.asarray(r["decision"]["confusion"], float)
        share = c / np.maximum(c.sum(1, keepdims=True), 1)
        ax.imshow(share, vmin=0, vmax=1, cmap="Blues")
        for i in range(2):
            for j in range(2):
                ax.text(j, i, f"{share[i, j]:.2f}\n({int(c[i, j])})", ha="center", va="center",
                        color="white" if share[i, j] > 0.5 else "black")
        ax.set_xticks([0, 1], ["servo", "land"])
        ax.set_yticks([0, 1], ["servo", "land"])
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"{r['encoder']} ({model_label(r['model'])})\n"
                     f"decision {r['decision']['accuracy']:.2f}, balanced {r['decision']['balanced_accuracy']:.2f}",
                     fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(rows: list[dict], folder: Path, json_path: Path | None = None) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    plot_confusions(rows, folder / "confusion.png")
    phases = ["", "| model | phase | steps | top-1 | decision acc. |", "|---|---|---|---|---|"]
    for r in rows:
        phases += [f"| {model_label(r['model'])} | {name} | {p['steps']} | {p['top1']:.3f} | {p['decision_accuracy']:.3f} |"
                   for name, p in r["phases"].items()]
    text = "# Policy evaluation on demonstrations\n\n" + markdown(rows) + "\n" + "\n".join(phases) + \
        "\n\n![decision confusion matrices](confusion.png)\n"
    (folder / "report.md").write_text(text)
    payload = json.dumps({"rows": rows}, indent=2) + "\n"
    (folder / "policy_eval.json").write_text(payload)
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(payload)
