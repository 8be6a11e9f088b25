"""Training of the gesture MLP on synthetic hands (plus any recorded rows), with torch on one thread.

Saves the weights as plain arrays for the numpy forward pass of `core.Classifier`, the training curves and
the confusion matrix as PNG, and a model card.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.messages import GestureLabel
from services.gesture import handmodel
from services.gesture.core import LABELS, Classifier, features, mirror_features


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, title: str, width: int = 30, stream=sys.stderr):
        self.total = max(1, total)
        self.title = title
        self.width = width
        self.stream = stream
        self.t0 = time.monotonic()
        self.done = 0

    def update(self, step: int = 1, note: str = "") -> None:
        self.done = min(self.total, self.done + step)
        frac = self.done / self.total
        bar = "#" * int(frac * self.width)
        elapsed = time.monotonic() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        self.stream.write(f"\r{self.title} [{bar:<{self.width}}] {self.done}/{self.total} "
                          f"{elapsed:5.1f}s eta {eta:4.0f}s {note}   ")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


@dataclass
class TrainConfig:
    n_synthetic: int = 120_000
    hidden: tuple[int, ...] = (128, 64)
    epochs: int = 40
    batch: int = 512
    lr: float = 2e-3
    weight_decay: float = 1e-4
    dropout: float = 0.1
    seed: int = 0
    val_fraction: float = 0.1
    extra: list[Path] = field(default_factory=list)  # folders of recorded omnirace-csv rows


@dataclass
class TrainResult:
    classifier: Classifier
    history: dict[str, list[float]]
    confusion: np.ndarray  # validation, rows = truth, columns = prediction, in LABELS order
    per_class: dict[GestureLabel, float]
    n_train: int
    n_val: int
    seconds: float
    counts: dict[GestureLabel, int]


def label_index(labels: Iterable[GestureLabel | str]) -> np.ndarray:
    pos = {lab: i for i, lab in enumerate(LABELS)}
    return np.array([pos[GestureLabel(v)] for v in labels], dtype=np.int64)


def build_dataset(cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    from services.gesture.datasets import read_omnirace_csv

    rng = np.random.default_rng(cfg.seed)
    syn = handmodel.synthesize_dataset(cfg.n_synthetic, rng)
    x = [features(syn["px"], syn["handedness"])]
    y = [label_index(syn["label"])]
    for folder in cfg.extra:
        rows = read_omnirace_csv(folder)
        assert rows.px is not None
        x.append(features(rows.px))
        y.append(label_index(rows.labels))
    return np.concatenate(x), np.concatenate(y)


def confusion_matrix(truth: np.ndarray, pred: np.ndarray, k: int = len(LABELS)) -> np.ndarray:
    cm = np.zeros((k, k), dtype=np.int64)
    np.add.at(cm, (truth, pred), 1)
    return cm


def train(cfg: TrainConfig, progress: bool = True) -> TrainResult:
    import torch
    from torch import nn

    torch.set_num_threads(1)  # two cores shared with the other services and helpers
    torch.manual_seed(cfg.seed)
    t0 = time.monotonic()
    if progress:
        sys.stderr.write(f"synthesising {cfg.n_synthetic} hands...\n")
    x, y = build_dataset(cfg)
    rng = np.random.default_rng(cfg.seed + 1)
    order = rng.permutation(len(y))
    n_val = int(len(y) * cfg.val_fraction)
    val_idx, tr_idx = order[:n_val], order[n_val:]
    xt, yt = torch.from_numpy(x[tr_idx]), torch.from_numpy(y[tr_idx])
    xv, yv = torch.from_numpy(x[val_idx]), torch.from_numpy(y[val_idx])
    xt_m = torch.from_numpy(mirror_features(x[tr_idx]))

    layers: list[nn.Module] = []
    prev = x.shape[1]
    for h in cfg.hidden:
        layers += [nn.Linear(prev, h), nn.ReLU(), nn.Dropout(cfg.dropout)]
        prev = h
    layers.append(nn.Linear(prev, len(LABELS)))
    model = nn.Sequential(*layers)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = (len(yt) + cfg.batch - 1) // cfg.batch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=0.05)
    history: dict[str, list[float]] = {"train_loss": [], "val_loss": [], "train_acc": [], "val_acc": []}
    bar = Progress(cfg.epochs, "training") if progress else None
    for _epoch in range(cfg.epochs):
        model.train()
        perm = torch.randperm(len(yt))
        # mirror half of every batch: a mirrored right hand is a left one, or a right one seen from the back
        flip = torch.rand(len(yt)) < 0.5
        tot_loss = 0.0
        correct = 0
        for s in range(steps_per_epoch):
            idx = perm[s * cfg.batch : (s + 1) * cfg.batch]
            xb = torch.where(flip[idx, None], xt_m[idx], xt[idx])
            yb = yt[idx]
            out = model(xb)
            loss = loss_fn(out, yb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot_loss += float(loss.detach()) * len(idx)
            correct += int((out.argmax(1) == yb).sum())
        model.eval()
        with torch.no_grad():
            outv = model(xv)
            vloss = float(loss_fn(outv, yv))
            vacc = float((outv.argmax(1) == yv).float().mean())
        history["train_loss"].append(tot_loss / len(yt))
        history["train_acc"].append(correct / len(yt))
        history["val_loss"].append(vloss)
        history["val_acc"].append(vacc)
        if bar:
            bar.update(note=f"loss {tot_loss / len(yt):.3f} val acc {vacc:.4f}")
    if bar:
        bar.close()
    linears = [m for m in model if isinstance(m, nn.Linear)]
    clf = Classifier([m.weight.detach().numpy().T.copy() for m in linears],
                     [m.bias.detach().numpy().copy() for m in linears], LABELS,
                     meta={"trained": time.strftime("%Y-%m-%d %H:%M:%S"), "n_train": str(len(yt)),
                           "hidden": ",".join(map(str, cfg.hidden)), "seed": str(cfg.seed)})
    pred = clf.probabilities(x[val_idx]).argmax(1)
    cm = confusion_matrix(y[val_idx], pred)
    per_class = {lab: float(cm[i, i] / max(1, cm[i].sum())) for i, lab in enumerate(LABELS)}
    counts = {lab: int((y == i).sum()) for i, lab in enumerate(LABELS)}
    return TrainResult(clf, history, cm, per_class, len(yt), n_val, time.monotonic() - t0, counts)


# ---------------------------------------------------------------------------------------------------------
# Artefacts


def plot_curves(history: dict[str, list[float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    ep = np.arange(1, len(history["train_loss"]) + 1)
    a.plot(ep, history["train_loss"], label="train")
    a.plot(ep, history["val_loss"], label="validation")
    a.set_xlabel("epoch")
    a.set_ylabel("cross-entropy")
    a.legend()
    b.plot(ep, history["train_acc"], label="train")
    b.plot(ep, history["val_acc"], label="validation")
    b.set_xlabel("epoch")
    b.set_ylabel("accuracy")
    b.legend()
    fig.suptitle("gesture MLP on synthetic hands")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_confusion(cm: np.ndarray, labels: Iterable[GestureLabel], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [lab.value for lab in labels]
    norm = cm / np.maximum(1, cm.sum(axis=1, keepdims=True))
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            if cm[i, j]:
                ax.text(j, i, str(cm[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def model_card(res: TrainResult, cfg: TrainConfig, extra_sections: str = "") -> str:
    sizes = res.classifier.layer_sizes
    n_params = sum(w.size + b.size for w, b in zip(res.classifier.weights, res.classifier.biases, strict=True))
    lines = [
        "# Gesture classifier — model card",
        "",
        f"- Architecture: MLP {' → '.join(map(str, sizes))} (ReLU, dropout {cfg.dropout}), {n_params} parameters; "
        "the paper's baseline is 42 → 168 → 546 → 8 (about 100 k parameters, no `none` class).",
        "- Inputs: 21 (x, y) pixel landmarks, relative to the wrist, divided by the largest wrist-to-landmark "
        "distance, left hands mirrored (`services.gesture.core.features`).",
        "- Outputs: softmax over " + ", ".join(f"`{lab.value}`" for lab in LABELS) + ".",
        f"- Training data: {res.n_train + res.n_val} hands from the parametric hand model "
        "(`services.gesture.handmodel`), no one else's data"
        + (f", plus recorded rows from {', '.join(map(str, cfg.extra))}" if cfg.extra else "")
        + f". Mirrored at random during training. Seed {cfg.seed}; {cfg.epochs} epochs, Adam "
        f"(one-cycle, max lr {cfg.lr}), batch {cfg.batch}, label smoothing 0.05; {res.seconds:.0f} s on one CPU thread.",
        "- Class counts: " + ", ".join(f"{lab.value} {n}" for lab, n in res.counts.items()) + ".",
        "",
        "## Synthetic validation (held-out synthetic hands)",
        "",
        "| class | accuracy |",
        "|---|---|",
        *[f"| {lab.value} | {acc * 100:.1f} % |" for lab, acc in res.per_class.items()],
        f"| **overall** | **{np.trace(res.confusion) / max(1, res.confusion.sum()) * 100:.2f} %** |",
        "",
        "Plots: `training_curves.png`, `confusion_synthetic.png`.",
        "",
        "## What the synthetic hands cover",
        "",
        "- People: overall size, palm width, finger and thumb lengths and every bone vary; right and left hands.",
        "- Poses: any in-plane roll; the palm turned up to 140 degrees from the camera axis towards any side; and a "
        "share of hands reaching towards the camera (fingers at the lens, palm down; every shape but `one` also "
        "palm up): a pointing index then hangs below its knuckles and curled fingers look long, the view of most "
        "real pointing hands the first model missed.",
        "- Thumbs: a pointing hand's thumb tucked, along the index or hanging away (following a downward index); "
        "`gun` only when the camera sees an L (thumb and index long, more than 60 degrees apart), and a pointing "
        "hand never does; `thumbs_up` only as a fist seen from its side, the thumb across the wrist-to-knuckle "
        "line within 45 degrees of up; the same fist facing the camera with the thumb along that line "
        "(`thumb_along`) and a `call` held thumb up are `none`.",
        "- MediaPipe's errors: per-landmark, per-finger and fingertip jitter scaled to the hand's size in the image.",
        "",
        "## Limits",
        "",
        "- Only as good as the hand model: shapes, poses and MediaPipe's landmark errors are simulated, not learned "
        "from people. Real rows the simulation still misses (an open hand seen from its edge with the thumb drawn "
        "across the palm, fists whose index knuckle MediaPipe draws as a short finger, frames caught between two "
        "gestures) are where it errs; record your own rows (`omnirace gesture record`) and retrain with `--extra` "
        "to close the gap for your hand and camera.",
        "- `one` and `five` are recognised at any in-plane roll (people point and open their hand at every angle); "
        "`thumbs_up` only with the thumb within about 45 degrees of up, so a thumb held down or sideways is `none`.",
        "- Handedness is used (left hands mirrored) but not needed: training mirrors half of every batch.",
    ]
    return "\n".join(lines) + "\n" + extra_sections


def save_artefacts(res: TrainResult, cfg: TrainConfig, out_dir: Path, extra_sections: str = "") -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = out_dir / "weights.npz"
    res.classifier.save(weights)
    plot_curves(res.history, out_dir / "training_curves.png")
    plot_confusion(res.confusion, LABELS, out_dir / "confusion_synthetic.png", "synthetic validation")
    (out_dir / "MODEL_CARD.md").write_text(model_card(res, cfg, extra_sections), encoding="utf-8")
    return weights
