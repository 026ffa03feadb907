"""The README figure docs/images/house_presets.png: a standard and a large house, top-down at the same scale.

    .venv/bin/python scripts/house_presets_figure.py
"""

import cv2
import numpy as np

from imaginenav_eval.sim.house_generator import generate_house
from imaginenav_eval.sim.topdown import MapCanvas

FONT = cv2.FONT_HERSHEY_SIMPLEX
panels = []
for seed, preset in ((0, "standard"), (212, "large")):  # grid-val's first house; a typical grid-val-large one
    h = generate_house(seed, preset)
    img = MapCanvas(h, px_per_m=28).img
    nav = h.navgrid.navigable.sum() * h.navgrid.resolution ** 2
    head = np.full((40, img.shape[1], 3), 255, np.uint8)
    cv2.putText(head, f"{preset}: {h.scene_id}", (4, 16), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    t = f"{len(h.rooms)} rooms, {len(h.objects)} objects, {nav:.0f} m2 navigable"
    cv2.putText(head, t, (4, 34), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    panels.append(np.concatenate([head, img], 0))
H = max(p.shape[0] for p in panels)
panels = [np.pad(p, ((0, H - p.shape[0]), (0, 16), (0, 0)), constant_values=255) for p in panels]
out = np.concatenate(panels, 1)
foot = np.full((22, out.shape[1], 3), 255, np.uint8)
cv2.putText(foot, "same scale: 28 px per metre; grey = not navigable for the 0.18 m agent", (4, 15), FONT, 0.4,
            (80, 80, 80), 1, cv2.LINE_AA)
out = np.concatenate([out, foot], 0)
cv2.imwrite("docs/images/house_presets.png", out[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
print("docs/images/house_presets.png", out.shape)
