"""Top-down maps of a house: rooms by type, walls, doors, objects, and optional paths/markers."""

from __future__ import annotations

import numpy as np

ROOM_COLORS = {  # BGR-free: RGB tuples
    "living_room": (236, 214, 170),
    "kitchen": (190, 222, 236),
    "bedroom": (214, 196, 236),
    "bathroom": (176, 224, 214),
    "hallway": (222, 222, 222),
    "office": (236, 236, 180),
    "dining_room": (240, 196, 180),
}
CATEGORY_COLORS = {
    "chair": (230, 120, 30),
    "bed": (150, 60, 190),
    "plant": (40, 150, 40),
    "toilet": (30, 140, 220),
    "tv_monitor": (20, 20, 20),
    "sofa": (200, 40, 60),
}
DISTRACTOR_COLOR = (130, 110, 90)


class MapCanvas:
    """An RGB image of the floor plan with helpers to draw world-coordinate things on it."""

    def __init__(self, house, px_per_m: float = 40.0, margin_m: float = 0.4, show_navigable: bool = True,
                 labels: bool = True):
        import cv2

        self.cv2 = cv2
        self.house = house
        self.s = float(px_per_m)
        bx0, by0, bx1, by1 = house.bounds
        self.x0, self.y0 = bx0 - margin_m, by0 - margin_m
        self.w = int(np.ceil((bx1 - bx0 + 2 * margin_m) * self.s))
        self.h = int(np.ceil((by1 - by0 + 2 * margin_m) * self.s))
        img = np.full((self.h, self.w, 3), 255, np.uint8)
        for r in house.rooms:
            self._rect(img, r.rect, ROOM_COLORS.get(r.type, (220, 220, 220)), -1)
        if show_navigable:
            g = house.navgrid
            rr, cc = np.nonzero(~g.navigable)
            xs, ys = g.cell_center(rr, cc)
            shade = np.zeros((self.h, self.w), bool)
            px, py = self.to_px(xs, ys)
            ok = (px >= 0) & (px < self.w) & (py >= 0) & (py < self.h)
            shade[py[ok], px[ok]] = True
            shade = cv2.dilate(shade.astype(np.uint8), np.ones((int(self.s * g.resolution) + 1,) * 2, np.uint8)) > 0
            img[shade] = (img[shade] * 0.82).astype(np.uint8)
        from imaginenav_eval.sim.house import wall_pieces

        for x0, y0, z0, x1, y1, z1, _ in wall_pieces(house):
            if z0 <= 1e-6:
                self._rect(img, (x0, y0, x1, y1), (40, 40, 40), -1)
        for o in house.objects:
            col = CATEGORY_COLORS.get(o.category, DISTRACTOR_COLOR)
            x0, y0, x1, y1, _ = o.bbox
            if o.support is None or o.category in CATEGORY_COLORS:
                self._rect(img, (x0, y0, x1, y1), col, -1 if o.category in CATEGORY_COLORS else 2)
        self._label_boxes: list = []
        if labels:
            for r in house.rooms:
                self.label(img, r.type.replace("_", " "), r.center, (70, 70, 70), scale=0.4)
            for o in house.objects:
                if o.category in CATEGORY_COLORS:
                    x0, y0, x1, y1, _ = o.bbox
                    cx, cy = o.center
                    # beside the object, never on it (a label on a box of its own colour vanishes)
                    spots = [(cx, y0 - 0.2), (cx, y1 + 0.2), (x0 - 0.1, cy), (x1 + 0.1, cy)]
                    self.label(img, f"{o.category}#{o.id}", spots, CATEGORY_COLORS[o.category], scale=0.33,
                               avoid=(x0, y0, x1, y1))
        self.img = img

    def to_px(self, x, y):
        px = np.floor((np.asarray(x) - self.x0) * self.s).astype(int)
        py = np.floor((self.h - 1) - (np.asarray(y) - self.y0) * self.s).astype(int)
        return px, py

    def _rect(self, img, rect, color, thickness):
        x0, y0, x1, y1 = rect
        p0 = self.to_px(x0, y1)
        p1 = self.to_px(x1, y0)
        self.cv2.rectangle(img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), tuple(int(c) for c in color),
                           thickness)

    def label(self, img, s, spots, color, scale=0.4, avoid=None):
        """Text with a white halo at the first of ``spots`` (world points, or one point) where it
        stays inside the image and clear of earlier labels and of ``avoid`` (a world rectangle)."""
        cv2 = self.cv2
        spots = [spots] if isinstance(spots[0], (int, float, np.floating)) else spots
        (tw, th), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        blocked = list(self._label_boxes)
        if avoid is not None:
            ax0, ay1 = self.to_px(avoid[0], avoid[1])
            ax1, ay0 = self.to_px(avoid[2], avoid[3])
            blocked.append((int(ax0), int(ay0), int(ax1), int(ay1)))
        choice = None
        for sx, sy in spots:
            px, py = self.to_px(sx, sy)
            box = (int(px - tw / 2) - 1, int(py - th / 2) - 1, int(px + tw / 2) + 1, int(py + th / 2 + base) + 1)
            inside = box[0] >= 0 and box[1] >= 0 and box[2] < self.w and box[3] < self.h
            free = all(box[2] < b[0] or box[0] > b[2] or box[3] < b[1] or box[1] > b[3] for b in blocked)
            if inside and free:
                choice = box
                break
        if choice is None:  # no free spot: clamp the first one into the image
            px, py = self.to_px(*spots[0])
            x = int(np.clip(px - tw / 2, 1, max(1, self.w - tw - 1)))
            y = int(np.clip(py - th / 2, 1, max(1, self.h - th - base - 1)))
            choice = (x - 1, y - 1, x + tw + 1, y + th + base + 1)
        org = (choice[0] + 1, choice[1] + 1 + th)
        cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 3, cv2.LINE_AA)
        dark = tuple(int(c * 0.75) for c in color)
        cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, dark, 1, cv2.LINE_AA)
        self._label_boxes.append(choice)

    def text(self, img, s, xy, color, scale=0.4, center=False):
        px, py = self.to_px(*xy)
        (tw, th), _ = self.cv2.getTextSize(s, self.cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        org = (int(px - tw / 2), int(py + th / 2)) if center else (int(px), int(py))
        self.cv2.putText(img, s, org, self.cv2.FONT_HERSHEY_SIMPLEX, scale, tuple(int(c) for c in color), 1,
                         self.cv2.LINE_AA)

    def path(self, xy, color=(0, 90, 255), thickness=2):
        xy = np.asarray(xy, float)
        if len(xy) < 2:
            return self
        px, py = self.to_px(xy[:, 0], xy[:, 1])
        pts = np.stack([px, py], 1).astype(np.int32).reshape(-1, 1, 2)
        self.cv2.polylines(self.img, [pts], False, tuple(int(c) for c in color), thickness, self.cv2.LINE_AA)
        return self

    def agent(self, pose, color=(0, 0, 255), radius_m=0.18):
        x, y, yaw = pose
        px, py = self.to_px(x, y)
        r = max(3, int(radius_m * self.s))
        self.cv2.circle(self.img, (int(px), int(py)), r, tuple(int(c) for c in color), 2, self.cv2.LINE_AA)
        ex, ey = self.to_px(x + np.cos(yaw) * radius_m * 2, y + np.sin(yaw) * radius_m * 2)
        self.cv2.line(self.img, (int(px), int(py)), (int(ex), int(ey)), tuple(int(c) for c in color), 2,
                      self.cv2.LINE_AA)
        return self

    def marker(self, xy, color=(255, 0, 0), radius_px=5, filled=True):
        px, py = self.to_px(*xy)
        self.cv2.circle(self.img, (int(px), int(py)), radius_px, tuple(int(c) for c in color), -1 if filled else 2,
                        self.cv2.LINE_AA)
        return self

    def mask(self, mask, color, alpha=0.45):
        """Tint navigation-grid cells of ``mask`` (e.g. view points)."""
        g = self.house.navgrid
        rr, cc = np.nonzero(mask)
        xs, ys = g.cell_center(rr, cc)
        px, py = self.to_px(xs, ys)
        ok = (px >= 0) & (px < self.w) & (py >= 0) & (py < self.h)
        m = np.zeros((self.h, self.w), np.uint8)
        m[py[ok], px[ok]] = 1
        m = self.cv2.dilate(m, np.ones((int(self.s * g.resolution) + 1,) * 2, np.uint8)) > 0
        self.img[m] = (self.img[m] * (1 - alpha) + np.asarray(color) * alpha).astype(np.uint8)
        return self

    def save(self, path):
        self.cv2.imwrite(str(path), self.img[:, :, ::-1])
        return path


def top_down_map(house, **kw) -> np.ndarray:
    return MapCanvas(house, **kw).img


def trajectory_panel(house, poses, title: str = "", goal_ids=(), px_per_m: float = 30.0, size=(360, 300),
                     goal_point=None):
    """A top-down map of ``house`` with one trajectory (start green, end red, goals in magenta)."""
    import cv2

    c = MapCanvas(house, px_per_m=px_per_m, labels=False)
    for gid in goal_ids:
        try:
            o = house.object(gid)
        except KeyError:
            continue
        x0, y0, x1, y1, _ = o.bbox
        c._rect(c.img, (x0 - 0.08, y0 - 0.08, x1 + 0.08, y1 + 0.08), (255, 0, 160), 2)
    if goal_point is not None:
        c.marker(goal_point, color=(255, 0, 160), radius_px=6, filled=False)
    poses = np.asarray(poses, float)
    c.path(poses[:, :2], color=(0, 90, 255), thickness=2)
    c.marker(poses[0, :2], color=(0, 170, 0), radius_px=5)
    c.agent(poses[-1], color=(220, 0, 0))
    img = c.img
    h, w = img.shape[:2]
    scale = min(size[0] / w, (size[1] - 22) / h)
    img = cv2.resize(img, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)
    panel = np.full((size[1], size[0], 3), 255, np.uint8)
    y0 = 22
    x0 = (size[0] - img.shape[1]) // 2
    panel[y0:y0 + img.shape[0], x0:x0 + img.shape[1]] = img
    cv2.putText(panel, title[:70], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    return panel


def panel_grid(panels, cols: int = 3) -> np.ndarray:
    rows = []
    h, w = panels[0].shape[:2]
    for i in range(0, len(panels), cols):
        row = list(panels[i:i + cols])
        row += [np.full((h, w, 3), 255, np.uint8)] * (cols - len(row))
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)
