"""Make the README's figures and the pipeline numbers quoted in the docs from the output of
scripts/pipeline.sh (run that first).

    .venv/bin/python scripts/make_readme_figures.py [OUT]              # OUT defaults to out/
    .venv/bin/python scripts/make_readme_figures.py [OUT] --text-only  # only the quoted numbers

The numbers go between the ``<!-- figures:NAME -->`` markers of README.md and docs/data.md
(imaginenav_data/figures.py computes them from OUT/where2imagine's card.json and pair files;
tests/test_data_figures.py fails when the docs and the pipeline output disagree).
"""

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from imaginenav_data import figures  # noqa: E402

args = [a for a in sys.argv[1:] if not a.startswith("--")]
out = Path(args[0] if args else "out")
blocks = figures.pipeline_paragraphs(figures.pipeline_figures(out / "where2imagine"))
for doc in (Path("README.md"), Path("docs/data.md")):
    text, found = figures.replace_blocks(doc.read_text(encoding="utf-8"), blocks)
    doc.write_text(text, encoding="utf-8")
    print(f"{doc}: updated {', '.join(found) or 'nothing (no figures markers)'}")
if "--text-only" in sys.argv:
    sys.exit(0)

import cv2  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

img_dir = Path("docs/images")
img_dir.mkdir(parents=True, exist_ok=True)


def rgb(path):
    return cv2.imread(str(path))[..., ::-1]


stages = [
    ("grid-mesh simulator", "seeded houses, 6 ObjectNav\ncategories, RGB-D + semantics\n`sim show / episodes`",
     rgb(out / "house-0" / "map.png")),
    ("demonstrations", "human-like explorer or\nnoisy shortest-path expert\n`collect-demos`",
     (lambda im: im[:, : im.shape[1] // 2])(rgb(out / "house-0" / "panorama.png"))),
    ("trajectories", "LeRobot v3.0 or parquet\n(+ Habitat-Web replays,\nyour own LeRobot data)", None),
    ("(O_t, P_t+T) pairs", "T=11, mean depth ≥ 0.3,\n|Δθ| ≤ 30°, split by scene\n`build-dataset`",
     rgb(out / "where2imagine" / "target_distribution.png")),
    ("Where2Imagine → VLM", "ResNet-18 waypoints, NVS,\nmemory, VLM planner, PointNav\n`train`, `eval` (next)", None),
]
fig = plt.figure(figsize=(15, 4.6), dpi=110)
ax = fig.add_axes([0, 0, 1, 1])
ax.set_xlim(0, 15)
ax.set_ylim(0, 4.6)
ax.axis("off")
w, gap = 2.55, 0.45
for i, (title, text, thumb) in enumerate(stages):
    x = 0.25 + i * (w + gap)
    later = i == len(stages) - 1
    ax.add_patch(FancyBboxPatch((x, 3.0), w, 1.35, boxstyle="round,pad=0.04,rounding_size=0.12",
                                fc="#eef3fb" if not later else "#f4f4f4", ec="#3a66a8" if not later else "#999999",
                                lw=1.6, ls="-" if not later else "--"))
    ax.text(x + w / 2, 4.05, title, ha="center", va="center", fontsize=11.5, weight="bold")
    ax.text(x + w / 2, 3.45, text, ha="center", va="center", fontsize=8.6, family="DejaVu Sans")
    if i < len(stages) - 1:
        ax.add_patch(FancyArrowPatch((x + w + 0.04, 3.67), (x + w + gap - 0.04, 3.67), arrowstyle="-|>",
                                     mutation_scale=16, lw=1.6, color="#3a66a8"))
    if thumb is not None:
        h, wi = thumb.shape[:2]
        tw = w
        th = min(2.7, tw * h / wi)
        tw = th * wi / h
        ax.imshow(thumb, extent=(x + (w - tw) / 2, x + (w + tw) / 2, 2.85 - th, 2.85), zorder=2)
ax.set_aspect("auto")
fig.savefig(img_dir / "pipeline.png")
for src, dst in ((out / "house-0" / "map.png", "house_map.png"), (out / "house-0" / "panorama.png", "panorama.png"),
                 (out / "where2imagine" / "target_distribution.png", "target_distribution.png"),
                 (out / "where2imagine" / "examples.png", "examples.png"),
                 (out / "demos" / "trajectories.png", "trajectories.png")):
    shutil.copy(src, img_dir / dst)
print("wrote", sorted(p.name for p in img_dir.iterdir()))
