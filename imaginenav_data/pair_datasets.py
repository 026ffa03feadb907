"""Where2Imagine pair datasets on disk: one folder per split, parquet (default) or LeRobot.

Parquet split folder ``<OUT>/<split>/pairs.parquet``, one row per (O_t, P_t+T) pair, written in
input order in row groups of 1,024 rows, fixed writer settings, no timestamps (same input +
options + seed → the same bytes):

    column              type     meaning
    pair_index          int64    0, 1, ... within the split
    episode_id          string   source episode
    scene_id            string   source scene (each scene is in exactly one split)
    frame_index         int32    t, the frame of O_t in its episode
    target_frame_index  int32    t + T
    rgb                 binary   PNG of O_t (resized if --image-size)
    height, width       int32    size of the stored image
    src_height, src_width int32  size of the source frame (for the camera model: HFOV spans the width)
    dx, dy, dtheta      float32  target P_t+T: dx lateral (+ right, m), dy forward (m), dtheta (+ left, rad)
    mean_depth          float32  mean normalised depth of O_t (see pair_rule.mean_normalised_depth)
    target_rgb          binary   PNG of O_t+T, same size as rgb — ONLY with --with-target-image (the last
                                 column; files without it are read as before)

Footer key-value metadata: ``imaginenav.format`` = "imaginenav-pairs-parquet/1" and
``imaginenav.pairs`` = the JSON build options of the pair rule.

LeRobot split folder ``<OUT>/<split>/`` is a LeRobot v3.0 dataset (image mode), one frame per pair,
one LeRobot episode per source episode with at least one pair, task = the goal text:

    observation.images.rgb     image (H, W, 3)
    action                     float32 (3,) names [dx, dy, dtheta]   (the target P_t+T)
    observation.mean_depth     float32 (1,)
    source.frame_index         int64 (1,)   t in the source episode
    source.target_frame_index  int64 (1,)   t + T
    observation.images.target_rgb  image (H, W, 3)  O_t+T — only with --with-target-image
    meta/imaginenav.json, meta/imaginenav_episodes.jsonl (episode_id, scene_id, goal, ... per episode_index)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from imaginenav_data import encoding
from imaginenav_data.errors import UserError
from imaginenav_data.schema import goal_text

PAIRS_FORMAT = "imaginenav-pairs-parquet/1"
PAIRS_LEROBOT_FORMAT = "imaginenav-pairs-lerobot/1"
PAIRS_FILE = "pairs.parquet"
ROW_GROUP_ROWS = 1024
TARGET_NAMES = ("dx", "dy", "dtheta")
LEROBOT_TARGET_IMAGE_KEY = "observation.images.target_rgb"

PAIR_SCHEMA = pa.schema(
    [
        ("pair_index", pa.int64()),
        ("episode_id", pa.string()),
        ("scene_id", pa.string()),
        ("frame_index", pa.int32()),
        ("target_frame_index", pa.int32()),
        ("rgb", pa.binary()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("src_height", pa.int32()),
        ("src_width", pa.int32()),
        ("dx", pa.float32()),
        ("dy", pa.float32()),
        ("dtheta", pa.float32()),
        ("mean_depth", pa.float32()),
    ]
)
TARGET_IMAGE_COLUMN = "target_rgb"
PAIR_SCHEMA_WITH_TARGET = PAIR_SCHEMA.append(pa.field(TARGET_IMAGE_COLUMN, pa.binary()))
PAIR_WRITER_OPTIONS = dict(
    compression={name: ("NONE" if name in ("rgb", TARGET_IMAGE_COLUMN) else "ZSTD")
                 for name in PAIR_SCHEMA_WITH_TARGET.names},
    use_dictionary=["episode_id", "scene_id"],
    write_statistics=["pair_index", "frame_index", "dx", "dy", "dtheta", "mean_depth"],
    version="2.6",
)


class ParquetPairWriter:
    """Buffer pairs and write fixed-size row groups to ``<folder>/pairs.parquet``."""

    def __init__(self, folder, build_config: dict, *, with_target_image: bool = False):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / PAIRS_FILE
        self.schema = PAIR_SCHEMA_WITH_TARGET if with_target_image else PAIR_SCHEMA
        opts = dict(PAIR_WRITER_OPTIONS)
        opts["compression"] = {n: c for n, c in opts["compression"].items() if n in self.schema.names}
        self._writer = pq.ParquetWriter(str(self.path), self.schema, **opts)
        self._config = build_config
        self._buf: dict[str, list] = {name: [] for name in self.schema.names}
        self.num_pairs = 0
        self.num_episodes = 0

    def add(self, result) -> None:
        k = len(result.frames)
        if k == 0:
            return
        b = self._buf
        b["pair_index"].extend(range(self.num_pairs, self.num_pairs + k))
        b["episode_id"].extend([result.episode_id] * k)
        b["scene_id"].extend([result.scene_id] * k)
        b["frame_index"].extend(result.frames.tolist())
        b["target_frame_index"].extend(result.target_frames.tolist())
        b["rgb"].extend(result.images)
        b["height"].extend([result.size[0]] * k)
        b["width"].extend([result.size[1]] * k)
        b["src_height"].extend([result.src_size[0]] * k)
        b["src_width"].extend([result.src_size[1]] * k)
        for j, name in enumerate(TARGET_NAMES):
            b[name].extend(result.targets[:, j].tolist())
        b["mean_depth"].extend(result.mean_depth.tolist())
        if TARGET_IMAGE_COLUMN in b:
            b[TARGET_IMAGE_COLUMN].extend(result.target_images)
        self.num_pairs += k
        self.num_episodes += 1
        while len(b["pair_index"]) >= ROW_GROUP_ROWS:
            self._flush(ROW_GROUP_ROWS)

    def _flush(self, rows: int) -> None:
        b = self._buf
        sch = self.schema
        chunk = {name: b[name][:rows] for name in sch.names}
        for name in sch.names:
            del b[name][:rows]
        table = pa.table({name: pa.array(chunk[name], sch.field(name).type) for name in sch.names}, schema=sch)
        self._writer.write_table(table, row_group_size=rows)

    def close(self) -> None:
        if self._writer is None:
            return
        if self._buf["pair_index"]:
            self._flush(len(self._buf["pair_index"]))
        self._writer.add_key_value_metadata(
            {"imaginenav.format": PAIRS_FORMAT, "imaginenav.pairs": json.dumps(self._config, sort_keys=True)}
        )
        self._writer.close()
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                self._writer = None


class LeRobotPairWriter:
    """One LeRobot frame per pair; one LeRobot episode per source episode that has pairs."""

    def __init__(self, folder, build_config: dict, fps: int = 10, repo_id: str = "imaginenav/where2imagine-pairs",
                 *, with_target_image: bool = False):
        self.with_target_image = bool(with_target_image)
        self.folder = Path(folder)
        self._config = build_config
        self.fps = int(fps)
        self.repo_id = repo_id
        self._ds = None
        self._size = None
        self._episodes: list[dict] = []
        self._closed = False
        self.num_pairs = 0
        self.num_episodes = 0

    def _create(self, h: int, w: int) -> None:
        from imaginenav_data.lerobot_trajectories import import_lerobot

        LeRobotDataset = import_lerobot()
        features = {
            "observation.images.rgb": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
            "action": {"dtype": "float32", "shape": (3,), "names": list(TARGET_NAMES)},
            "observation.mean_depth": {"dtype": "float32", "shape": (1,), "names": ["mean_depth"]},
            "source.frame_index": {"dtype": "int64", "shape": (1,), "names": ["frame_index"]},
            "source.target_frame_index": {"dtype": "int64", "shape": (1,), "names": ["target_frame_index"]},
        }
        if self.with_target_image:
            features[LEROBOT_TARGET_IMAGE_KEY] = {"dtype": "image", "shape": (h, w, 3),
                                                  "names": ["height", "width", "channels"]}
        self._ds = LeRobotDataset.create(repo_id=self.repo_id, fps=self.fps, features=features, root=self.folder,
                                         use_videos=False)
        self._size = (h, w)

    def add(self, result) -> None:
        k = len(result.frames)
        if k == 0:
            return
        h, w = result.size
        if self._ds is None:
            self._create(h, w)
        elif (h, w) != self._size:
            raise UserError(
                f"episode {result.episode_id!r}: image size {w}x{h} differs from {self._size[1]}x{self._size[0]}; "
                f"LeRobot output needs one image size (pass --image-size)"
            )
        task = goal_text(result.goal) if result.goal else "navigate"
        for i in range(k):
            img = result.images[i]
            if isinstance(img, (bytes, bytearray)):
                img = encoding.decode_png_rgb(img)
            extra = {}
            if self.with_target_image:
                timg = result.target_images[i]
                extra[LEROBOT_TARGET_IMAGE_KEY] = (encoding.decode_png_rgb(timg)
                                                   if isinstance(timg, (bytes, bytearray)) else timg)
            self._ds.add_frame(
                {
                    **extra,
                    "observation.images.rgb": img,
                    "action": result.targets[i].astype(np.float32),
                    "observation.mean_depth": np.array([result.mean_depth[i]], np.float32),
                    "source.frame_index": np.array([result.frames[i]], np.int64),
                    "source.target_frame_index": np.array([result.target_frames[i]], np.int64),
                    "task": task,
                }
            )
        self._ds.save_episode()
        self._episodes.append(
            {
                "episode_index": len(self._episodes),
                "episode_id": result.episode_id,
                "scene_id": result.scene_id,
                "goal": result.goal,
                "success": bool(result.success),
                "num_pairs": k,
                "source_num_frames": int(result.num_frames),
            }
        )
        self.num_pairs += k
        self.num_episodes += 1

    def close(self) -> None:
        self._closed = True
        if self._ds is None:
            return  # no pairs: no LeRobot dataset is created for this split
        self._ds.finalize()
        from imaginenav_data.lerobot_trajectories import _remove_empty_dirs, canonicalise_lerobot_files, write_sidecars

        _remove_empty_dirs(self.folder / "images")
        canonicalise_lerobot_files(self.folder)
        write_sidecars(self.folder, PAIRS_LEROBOT_FORMAT, self._episodes,
                       keys={"rgb": "observation.images.rgb", "target": "action", "target_names": list(TARGET_NAMES),
                             **({"target_rgb": LEROBOT_TARGET_IMAGE_KEY} if self.with_target_image else {})},
                       meta=self._config)


    def abort(self) -> None:
        """Close lerobot's writer before the caller deletes the folder (its ``__del__`` would
        otherwise write into the deleted folder later)."""
        if self._ds is None or self._closed:
            return
        import contextlib

        with contextlib.suppress(Exception):
            if self._ds.has_pending_frames():
                self._ds.clear_episode_buffer()
        with contextlib.suppress(Exception):
            self._ds.finalize()
        self._ds = None


def read_pair_table(path, columns=None) -> pa.Table:
    """The pairs of a parquet split folder (or its ``pairs.parquet``) as a pyarrow Table.

    Decode an image with :func:`imaginenav_data.encoding.decode_png_rgb`. Datasets built with
    ``--with-target-image`` have one more column, ``target_rgb`` (PNG of O_t+T); ``columns=None``
    reads every column the file has, so older files (without it) read as before.
    """
    path = Path(path)
    if path.is_dir():
        path = path / PAIRS_FILE
    return pq.read_table(str(path), columns=columns)
