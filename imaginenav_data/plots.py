"""Dataset-card figures: the target distribution (like the paper's Fig. 7) and example pairs.

matplotlib is imported lazily with the Agg backend (no display needed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from imaginenav_data import camera, encoding


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_target_distribution(targets: np.ndarray, path, *, total: int | None = None, title: str = "") -> Path:
    """Scatter of Δx (right) vs Δy (forward), coloured by Δθ in degrees; the agent sits at (0, 0)."""
    plt = _plt()
    t = np.asarray(targets, np.float64).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(5.6, 5.0), dpi=110)
    if len(t):
        sc = ax.scatter(t[:, 0], t[:, 1], c=np.degrees(t[:, 2]), s=4, cmap="coolwarm", vmin=-30, vmax=30,
                        alpha=0.6, linewidths=0)
        fig.colorbar(sc, ax=ax, label="Δθ (degrees, + left)")
        lim = max(1.0, float(np.percentile(np.abs(t[:, :2]), 99.5)) * 1.1)
    else:
        lim = 1.0
        ax.text(0.5, 0.5, "no pairs", transform=ax.transAxes, ha="center")
    ax.plot([0], [0], marker="^", color="black", markersize=9)
    ax.annotate("agent (facing +Δy)", (0, 0), textcoords="offset points", xytext=(6, -12), fontsize=8)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim * 0.4, lim * 1.6)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("Δx lateral (m, + right)")
    ax.set_ylabel("Δy forward (m)")
    shown = len(t) if total is None or total == len(t) else f"{len(t)} of {total}"
    ax.set_title(title or f"Where2Imagine targets P_t+T ({shown} pairs)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def plot_examples(examples: list[dict], path, *, hfov_deg: float = camera.HFOV_DEG,
                  camera_height: float = camera.CAMERA_HEIGHT_M, pitch_deg: float = 0.0) -> Path:
    """A grid of observations with their waypoint drawn (or an arrow at the border if off-screen).

    Each example: ``rgb`` (array or PNG bytes), ``target`` (dx, dy, dtheta), ``src_size``
    (src_width, src_height), ``label``, and optionally ``pitch_deg`` (the frame's own camera
    pitch, + up, e.g. from Habitat-Web LOOK_UP/LOOK_DOWN; default ``pitch_deg``).
    """
    plt = _plt()
    n = max(1, len(examples))
    cols = min(4, n)
    rows = int(math.ceil(n / cols))
    legend_h = 0.75  # inches under the grid for the legend
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.8 * rows + legend_h), dpi=110, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, ex in zip(axes.ravel(), examples):
        img = ex["rgb"]
        if isinstance(img, (bytes, bytearray)):
            img = encoding.decode_png_rgb(img)
        h, w = img.shape[:2]
        dx, dy, dth = (float(v) for v in ex["target"])
        pitch = float(ex.get("pitch_deg", pitch_deg))
        ax.imshow(img, extent=(0, w, h, 0), interpolation="nearest")
        u, v, front = camera.project_ground_point(dx, dy, w, h, hfov_deg=float(ex.get("hfov_deg", hfov_deg)),
                                                  camera_height=camera_height,
                                                  pitch_deg=pitch, src_size=ex.get("src_size"))
        inside = front and 0 <= u <= w and 0 <= v <= h
        if inside:
            ax.plot([u], [v], marker="o", markersize=9, markerfacecolor="none", markeredgecolor="yellow", mew=2)
            ax.plot([u], [v], marker="+", markersize=9, color="red", mew=1.5)
            # heading change as a short tick: straight up = unchanged heading, tilted left = turned left
            L = 0.08 * w
            ax.plot([u, u - L * math.sin(dth)], [v, v - L * math.cos(dth)], color="red", lw=2)
        else:
            tu, tv, du, dv = camera.border_arrow(dx, dy, w, h, u if front else None, v if front else None)
            L = 0.12 * min(w, h)
            ax.annotate("", xy=(tu, tv), xytext=(tu - du * L, tv - dv * L),
                        arrowprops=dict(arrowstyle="-|>", color="yellow", lw=2.5))
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(f"{ex.get('label', '')}\nΔx={dx:+.2f} Δy={dy:+.2f} Δθ={math.degrees(dth):+.0f}°"
                     + (f" pitch {pitch:+.0f}°" if pitch != pitch_deg else "")
                     + ("" if inside else " (off-screen)"), fontsize=7)
    fig.suptitle(f"example pairs: waypoint projected with HFOV {hfov_deg:g}°, camera {camera_height:g} m, "
                 f"pitch {pitch_deg:g}°" + (" (or the frame's own where shown)"
                                           if any(float(e.get("pitch_deg", pitch_deg)) != pitch_deg for e in examples)
                                           else ""), fontsize=8)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], marker="o", markersize=9, markerfacecolor="none", markeredgecolor="yellow", mew=2, ls="none",
               label="waypoint P_t+T: the floor point (Δx, Δy) where the agent is T steps later"),
        Line2D([], [], color="red", lw=2,
               label="its heading change Δθ (tick straight up = same heading, tilted left = turned left)"),
        Line2D([], [], marker=r"$\rightarrow$", markersize=12, color="yellow", markeredgecolor="black", mew=0.3,
               ls="none", label="arrow at the border: the waypoint is off-screen (behind or beside the camera), "
                                "in this direction"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=1, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, legend_h / (3.8 * rows + legend_h), 1, 1))
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path
