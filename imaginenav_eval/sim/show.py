"""``imaginenav sim show``: pictures of one house (map, panorama, RGB/depth/semantic) and its .glb."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from imaginenav_eval.sim.objects import CATEGORIES


def semantic_palette() -> np.ndarray:
    """RGB colour per category index (0 = background is dark grey)."""
    from imaginenav_eval.sim.topdown import CATEGORY_COLORS, DISTRACTOR_COLOR

    pal = np.zeros((len(CATEGORIES), 3), np.uint8)
    pal[0] = (60, 60, 60)
    rng = np.random.default_rng(7)
    for i, c in enumerate(CATEGORIES[1:], start=1):
        col = CATEGORY_COLORS.get(c)
        if col is None:
            col = (np.asarray(DISTRACTOR_COLOR) * 0.5 + rng.integers(60, 200, 3) * 0.5).astype(int)
        pal[i] = col
    return pal


def colorize_depth(depth: np.ndarray, depth_range=(0.5, 5.0)) -> np.ndarray:
    import cv2

    lo, hi = depth_range
    d = np.clip((depth - lo) / (hi - lo), 0, 1)
    return cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]


def colorize_semantic(sem: np.ndarray) -> np.ndarray:
    return semantic_palette()[np.clip(sem, 0, len(CATEGORIES) - 1)]


def _save(path, rgb):
    import cv2

    cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def panorama_strip(views: dict, depth_range=(0.5, 5.0), gap: int = 2) -> np.ndarray:
    """Rows RGB / depth / semantic of a 6-view panorama, views left to right in turning order."""
    rows = []
    for key in ("rgb", "depth", "semantic"):
        if key not in views:
            continue
        imgs = views[key]
        if key == "depth":
            imgs = [colorize_depth(v, depth_range) for v in imgs]
        elif key == "semantic":
            imgs = [colorize_semantic(v) for v in imgs]
        h, w = imgs[0].shape[:2]
        row = np.full((h, len(imgs) * (w + gap) - gap, 3), 255, np.uint8)
        for i, im in enumerate(imgs):
            row[:, i * (w + gap): i * (w + gap) + w] = im
        rows.append(row)
    out = np.full((sum(r.shape[0] for r in rows) + gap * (len(rows) - 1), rows[0].shape[1], 3), 255, np.uint8)
    y = 0
    for r in rows:
        out[y:y + r.shape[0]] = r
        y += r.shape[0] + gap
    return out


def panorama_figure(views: dict, path, *, depth_range=(0.5, 5.0), heading_deg: float | None = None,
                    title: str = "") -> Path:
    """The 6-view panorama as a labelled figure: view numbers and headings over the columns, row
    labels (RGB / depth / semantic), a depth colour bar in metres and a legend of the semantic
    categories that appear. Same colours as :func:`panorama_strip`."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    keys = [k for k in ("rgb", "depth", "semantic") if k in views]
    n = len(views[keys[0]])
    names = {"rgb": "RGB", "depth": "depth", "semantic": "semantic"}
    fig, axes = plt.subplots(len(keys), n, figsize=(1.55 * n + 1.9, 1.6 * len(keys) + 0.9), dpi=110,
                             squeeze=False)
    for r, key in enumerate(keys):
        for i in range(n):
            ax = axes[r, i]
            v = views[key][i]
            img = colorize_depth(v, depth_range) if key == "depth" else colorize_semantic(v) if key == "semantic" else v
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                turn = f"+{60 * i}°" if i else "0°"
                ax.set_title(f"view {i}: {turn}" + (f"\n(heading {(heading_deg + 60 * i + 180) % 360 - 180:.0f}°)"
                                                    if heading_deg is not None else ""), fontsize=7.5)
            if i == 0:
                ax.set_ylabel(names[key], fontsize=9)
    right = 0.80
    handles = []
    if "semantic" in keys:
        pal = semantic_palette()
        present = sorted(set(np.unique(np.asarray(views["semantic"])).tolist()))
        for c in present:
            if 0 <= c < len(CATEGORIES):
                handles.append(Patch(color=pal[c] / 255.0, label=CATEGORIES[c].replace("_", " ")
                                     if c else "background (walls, floor)"))
    fig.suptitle(title or "panorama: 6 views turning left by 60° (view i looks i·60° left of view 0)", fontsize=8.5)
    fig.tight_layout(rect=(0, 0, right, 0.95))
    if "depth" in keys:
        pos = axes[keys.index("depth"), -1].get_position()
        cax = fig.add_axes([right + 0.01, pos.y0, 0.012, pos.height])
        sm = plt.cm.ScalarMappable(norm=Normalize(*depth_range), cmap="inferno_r")
        cb = fig.colorbar(sm, cax=cax)
        cb.set_label("depth (m, z-depth)", fontsize=7)
        cb.ax.tick_params(labelsize=6)
    if handles:
        pos = axes[keys.index("semantic"), -1].get_position()
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(right + 0.005, pos.y1), fontsize=6.5,
                   frameon=False, title="semantic", title_fontsize=7)
    path = Path(path)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return path


def noisy_beside_clean(view: dict, noisy: dict, depth_range=(0.5, 5.0), gap: int = 2) -> np.ndarray:
    """A picture of the sensor noise: rows RGB / depth, the clean view left, the noisy one right
    (dropped depth readings, 0, in black)."""
    def depth_img(d):
        img = colorize_depth(d, depth_range)
        img[np.asarray(d) <= 0] = 0
        return img

    rows = [(view["rgb"], noisy["rgb"]), (depth_img(view["depth"]), depth_img(noisy["depth"]))]
    h, w = rows[0][0].shape[:2]
    out = np.full((2 * h + gap, 2 * w + gap, 3), 255, np.uint8)
    for r, (a, b) in enumerate(rows):
        out[r * (h + gap):r * (h + gap) + h, :w] = a
        out[r * (h + gap):r * (h + gap) + h, w + gap:] = b
    return out


def show_house(seed: int, out, width: int = 128, height: int = 128, overwrite: bool = False,
               sample_seed: int = 0, preset: str = "standard", noise=None) -> dict:
    """The house's pictures; ``noise`` (:class:`~imaginenav_eval.sim.noise.NoiseOptions`) with sensor noise
    also writes noise.png: the level view clean beside the same view as the agent's noisy camera sees it."""
    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.renderer import Renderer
    from imaginenav_eval.sim.topdown import MapCanvas

    house = generate_house(seed, preset)
    grid = house.navgrid
    rng = np.random.default_rng([seed, sample_seed])
    # a viewpoint in the living room (or anywhere navigable), looking towards the room's centre
    living = [r for r in house.rooms if r.type == "living_room"]
    region = grid.main_region().copy()
    if living:
        x0, y0, x1, y1 = living[0].interior(0.3)
        r0, c0 = grid.to_cell(x0, y0)
        r1, c1 = grid.to_cell(x1, y1)
        sub = np.zeros_like(region)
        sub[max(r0, 0):r1, max(c0, 0):c1] = True
        if (region & sub).any():
            region &= sub
    x, y = grid.sample_navigable(rng, 1, region)[0]
    cx, cy = living[0].center if living else house.rooms[0].center
    yaw = math.atan2(cy - y, cx - x) if math.hypot(cx - x, cy - y) > 0.3 else 0.0
    renderer = Renderer(house.mesh, width=width, height=height)
    try:
        pano = renderer.render_panorama(x, y, yaw, pitch=0.0)
        samples = {p: renderer.render(x, y, yaw, pitch=math.radians(p)) for p in (-30, 0, 30)}
        device = getattr(renderer, "device_info", "")
        noisy = None
        if noise is not None and noise.sensors:
            from imaginenav_eval.sim.noise import episode_streams, sensor_noise

            rng = episode_streams(sample_seed, house.scene_id, "sim-show")["sensors"]
            v = samples[0]
            noisy = sensor_noise({"rgb": v["rgb"], "depth": v["depth"]}, noise, rng, far=renderer.depth_range[1])
    finally:
        renderer.close()
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        tmp = Path(tmp)
        canvas = MapCanvas(house)
        for i in range(6):
            h = yaw + i * math.pi / 3
            canvas.path([(x, y), (x + 0.9 * math.cos(h), y + 0.9 * math.sin(h))], color=(90, 90, 255), thickness=1)
            canvas.text(canvas.img, str(i), (x + 1.1 * math.cos(h), y + 1.1 * math.sin(h)), (40, 40, 200), scale=0.4,
                        center=True)
        canvas.agent((x, y, yaw))
        canvas.save(tmp / "map.png")
        panorama_figure(pano, tmp / "panorama.png", heading_deg=math.degrees(yaw),
                        title=f"{house.scene_id}: panorama from ({x:.2f}, {y:.2f}), 6 views turning left by 60°")
        for p, v in samples.items():
            tag = {-30: "down", 0: "level", 30: "up"}[p]
            _save(tmp / f"rgb_{tag}.png", v["rgb"])
            _save(tmp / f"depth_{tag}.png", colorize_depth(v["depth"]))
            _save(tmp / f"semantic_{tag}.png", colorize_semantic(v["semantic"]))
        if noisy is not None:
            _save(tmp / "noise.png", noisy_beside_clean(samples[0], noisy))
        house.mesh.export_glb(tmp / f"house_{seed:06d}.glb")
        summary = house.summary()
        write_json(tmp / "house.json", summary)
        card = make_card(
            "house-preview",
            config={"seed": seed, "width": width, "height": height, "sample_seed": sample_seed,
                    **({"preset": preset} if preset != "standard" else {})},
            scene_id=house.scene_id,
            generator_version=house.generator_version,
            rooms=len(house.rooms),
            doors=len(house.doors),
            objects=len(house.objects),
            triangles=house.mesh.num_triangles,
            camera_pose=[x, y, yaw],
            renderer=device,
            **({"noise": noise.to_json()} if noise is not None and not noise.is_none else {}),
            files=sorted(p.name for p in tmp.iterdir()) + ["card.json"],
        )
        write_json(tmp / "card.json", card)
    return card


def export_houses(seeds, out, overwrite: bool = False, progress: bool = True, preset: str = "standard") -> dict:
    """Write ``house_NNNNNN.glb``, a top-down ``house_NNNNNN_map.png`` and ``house_NNNNNN.json`` per seed."""
    from tqdm import tqdm

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.topdown import MapCanvas

    seeds = list(seeds)
    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        tmp = Path(tmp)
        tris = 0
        for s in tqdm(seeds, desc="export", unit="house", disable=not progress):
            h = generate_house(s, preset)
            h.mesh.export_glb(tmp / f"house_{s:06d}.glb")
            MapCanvas(h).save(tmp / f"house_{s:06d}_map.png")
            write_json(tmp / f"house_{s:06d}.json", h.summary())
            tris += h.mesh.num_triangles
        config = {"seeds": [min(seeds), max(seeds)], "count": len(seeds), **({"preset": preset} if preset != "standard"
                                                                          else {})}
        card = make_card("house-export", config=config,
                         houses=len(seeds), triangles=tris,
                         glb={"up_axis": "+y (glTF)", "units": "metres", "world_to_glb": "(x, y, z) -> (x, z, -y)"})
        write_json(tmp / "card.json", card)
    return card


def render_views(seed: int, pose, pitch_deg: float, size: int, out, panorama: bool = False,
                 preset: str = "standard") -> Path:
    """Render RGB | depth | semantic at any pose of house ``seed`` into one PNG."""
    from imaginenav_data.cards import atomic_output_file
    from imaginenav_data.errors import UserError
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.renderer import Renderer

    house = generate_house(seed, preset)
    x, y, yaw_deg = pose
    bx0, by0, bx1, by1 = house.bounds
    if not (bx0 <= x <= bx1 and by0 <= y <= by1):
        raise UserError(f"--pose: ({x}, {y}) is outside {house.scene_id}'s bounds x∈[{bx0:.1f}, {bx1:.1f}], "
                        f"y∈[{by0:.1f}, {by1:.1f}]")
    if not -90.0 <= pitch_deg <= 90.0:
        raise UserError(f"--pitch {pitch_deg}: must be within ±90 degrees")
    with Renderer(house.mesh, width=size, height=size) as r:
        if panorama:
            views = r.render_panorama(x, y, math.radians(yaw_deg), pitch=math.radians(pitch_deg))
        else:
            v = r.render(x, y, math.radians(yaw_deg), pitch=math.radians(pitch_deg))
            views = {k: [v[k]] for k in ("rgb", "depth", "semantic")}
    img = panorama_strip(views)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UserError(f"{out}: the output must be a .png file")
    with atomic_output_file(out) as tmp:
        import cv2

        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
        tmp.write_bytes(buf.tobytes())
    return out
