"""Trained weights that ship with the toolkit (package data), so the default agent runs without a training step.

``pointnav-grid-v1/`` — the PointNav policy that ``--controller learned`` (the default controller of ``eval``,
``eval ablation``, ``bench eval`` and the quickstart's framework rows) uses when no ``--pointnav`` is given:
a wide CNN + GRU (16-32-64-64 channels, 256-d features, GRU 256; 0.76 M parameters) behaviour-cloned on
1,600 shortest-path demonstrations in grid-train houses 1000-1799, then three aggregated DAgger rounds in
houses 1800-1999. It sees depth and GPS+compass only (no privileged information). Its ``card.json`` lists
every command that made it, each step's grid-val point-goal SR/SPL and the framework comparison that made it
the default; ``scripts/pointnav_recipe.sh`` reruns the recipe (~1.5 h on 2 CPU cores).
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
POINTNAV = "pointnav-grid-v1"


def bundled_pointnav() -> Path:
    """The folder of the bundled PointNav checkpoint (best.safetensors + best.json + card.json), or a one-line
    error when this installation lacks it."""
    p = HERE / POINTNAV
    if not (p / "best.safetensors").is_file():
        from imaginenav_data.errors import UserError

        raise UserError(f"{p}: the bundled PointNav policy is missing from this installation (reinstall "
                        "imaginenav, or pass --pointnav CKPT, or --controller geometric)")
    return p
