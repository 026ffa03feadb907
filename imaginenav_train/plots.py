"""Training figures: loss curves and predicted-vs-true waypoints on validation images (Fig. 7 style)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from imaginenav_data import camera, encoding


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(metrics: list[dict], path, *, title: str = "") -> Path:
    """Train loss and val MSE (standardised) per epoch with the mean baseline; val MAE gains per component."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    ep = [r["epoch"] for r in metrics]
    if metrics:
        a.plot(ep, [r["train_loss"] for r in metrics], "o-", label="train loss (augmented)")
        a.plot(ep, [r["val_mse"] for r in metrics], "s-", label="val MSE")
        a.axhline(metrics[0]["baseline_val_mse"], color="grey", ls="--", label="val MSE, predict train mean")
        for comp, lab in (("dx", "Δx"), ("dy", "Δy"), ("dtheta", "Δθ")):
            b.plot(ep, [100 * r[f"gain_{comp}"] for r in metrics], "o-", label=lab)
    a.set_xlabel("epoch")
    a.set_ylabel("MSE (standardised targets)")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    b.axhline(30, color="grey", ls=":", label="goal: 30 % (Δx, Δθ)")
    b.axhline(0, color="black", lw=0.8)
    b.set_xlabel("epoch")
    b.set_ylabel("val MAE improvement over mean baseline (%)")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def plot_class_curves(history: list[dict], path, *, held_out: str, right: list[tuple[str, str]], title: str,
                      metadata=None, loss_label: str = "class-weighted cross-entropy") -> Path:
    """The classifiers' loss curves (PointNav, perception, matcher): left, the loss on train and (where
    ``history`` has ``val_loss``) on the ``held_out`` split; right, the ``(key, label)`` series of ``history``
    on a 0-1 axis."""
    plt = _plt()
    ep = [r["epoch"] for r in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].plot(ep, [r["train_loss"] for r in history], "o-", label="train")
    if any("val_loss" in r for r in history):
        ax[0].plot(ep, [r.get("val_loss", float("nan")) for r in history], "s-", label=held_out)
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel(loss_label)
    ax[0].legend()
    for (key, label), marker in zip(right, ("o-", "s-", "^-", "d-")):
        ax[1].plot(ep, [r[key] for r in history], marker, label=label)
    ax[1].set_xlabel("epoch")
    ax[1].set_ylim(0, 1.02)
    ax[1].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110, **({} if metadata is None else {"metadata": metadata}))
    plt.close(fig)
    return path


def _draw(ax, dx, dy, dth, w, h, colour, marker, src_size):
    u, v, front = camera.project_ground_point(dx, dy, w, h, src_size=src_size)
    if front and 0 <= u <= w and 0 <= v <= h:
        ax.plot([u], [v], marker=marker, markersize=9, markerfacecolor="none", markeredgecolor=colour, mew=2)
        L = 0.1 * w
        ax.plot([u, u - L * math.sin(dth)], [v, v - L * math.cos(dth)], color=colour, lw=2)
        return True
    tu, tv, du, dv = camera.border_arrow(dx, dy, w, h, u if front else None, v if front else None)
    L = 0.12 * min(w, h)
    ax.annotate("", xy=(tu, tv), xytext=(tu - du * L, tv - dv * L),
                arrowprops=dict(arrowstyle="-|>", color=colour, lw=2.5))
    return False


def plot_waypoints(examples: list[dict], path, *, title: str = "") -> Path:
    """Each example's image with the true waypoint (yellow) and the predicted one (cyan).

    Example keys: ``rgb`` (array or PNG bytes), ``target`` and ``pred`` (dx, dy, dtheta), ``src_size``
    (src_width, src_height) or None, ``label``. A circle is the waypoint on the floor, its tick the
    heading there (straight up = unchanged, tilted left = turned left); an arrow at the border marks
    an off-screen waypoint.
    """
    plt = _plt()
    n = max(1, len(examples))
    cols = min(4, n)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.7 * rows), dpi=110, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, ex in zip(axes.ravel(), examples):
        img = ex["rgb"]
        if isinstance(img, (bytes, bytearray)):
            img = encoding.decode_png_rgb(img)
        h, w = img.shape[:2]
        ax.imshow(img, extent=(0, w, h, 0), interpolation="nearest")
        t, p = np.asarray(ex["target"], float), np.asarray(ex["pred"], float)
        _draw(ax, *t, w, h, "yellow", "o", ex.get("src_size"))
        _draw(ax, *p, w, h, "cyan", "D", ex.get("src_size"))
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(f"{ex.get('label', '')}\ntrue {t[0]:+.2f} {t[1]:+.2f} m {math.degrees(t[2]):+.0f}°\n"
                     f"pred {p[0]:+.2f} {p[1]:+.2f} m {math.degrees(p[2]):+.0f}°", fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def plot_scatter(true: np.ndarray, pred: np.ndarray, path, *, mean=None, title: str = "") -> Path:
    """Predicted vs true per component (dx m, dy m, dtheta deg), with the mean baseline's MAE and the model's.

    dtheta of the pipeline's pairs takes three values (0 and +-30 deg: net turns in T steps), so its panel is
    a strip per true value: how well the view tells the demonstrator's coming net turn.
    """
    plt = _plt()
    true, pred = np.asarray(true, float), np.asarray(pred, float)
    mean = np.asarray(mean if mean is not None else true.mean(0), float)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.9), dpi=110)
    names, scale = ("Δx (m)", "Δy (m)", "Δθ (deg)"), (1.0, 1.0, 180.0 / math.pi)
    for j, ax in enumerate(axes):
        t, p = true[:, j] * scale[j], pred[:, j] * scale[j]
        mae, base = np.abs(p - t).mean(), np.abs(mean[j] * scale[j] - t).mean()
        jitter = np.random.default_rng(0).normal(0, 0.01 * (np.ptp(t) or 1), len(t)) if j == 2 else 0
        ax.scatter(t + jitter, p, s=5, alpha=0.35)
        lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
        ax.plot([lo, hi], [lo, hi], color="black", lw=0.8)
        ax.axhline(mean[j] * scale[j], color="grey", ls="--", lw=0.8)
        ax.set_xlabel(f"true {names[j]}")
        ax.set_ylabel(f"predicted {names[j]}")
        ax.set_title(f"{names[j]}: MAE {mae:.3g} vs mean baseline {base:.3g} ({100 * (1 - mae / base):+.0f} %)",
                     fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path
