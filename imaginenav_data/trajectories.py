"""Trajectory datasets: one writer API and one streaming reader over every supported layout.

Writing (the simulator's ``collect-demos`` calls this)::

    with open_trajectory_writer("demos/", format="parquet", fps=10, meta={"demonstrator": "oracle"}) as w:
        for episode in episodes:
            w.write(episode)            # an imaginenav_data.schema.Episode

The folder appears under its final name only when the ``with`` block ends without an exception
(it is built in a temporary sibling and renamed); it holds the data and a ``card.json``.

Reading (streaming, one episode in memory at a time)::

    for episode in read_trajectories("demos/"):           # our parquet or LeRobot layout, auto-detected
        ...
    read_trajectories("foreign_lerobot/", rgb_key="observation.images.front", pose_key="observation.odometry")
    read_trajectories("habitat_web/objectnav_mp3d/", habitat_frames="frames/")

``list_episodes(path, ...)`` lists episodes and scenes without decoding any image.
Formats: ``parquet`` (:mod:`imaginenav_data.parquet_trajectories`), ``lerobot``
(:mod:`imaginenav_data.lerobot_trajectories`), ``habitat_web`` (:mod:`imaginenav_data.habitat_web`).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from imaginenav_data import habitat_web, parquet_trajectories
from imaginenav_data.cards import atomic_output_dir, make_card, write_json
from imaginenav_data.errors import UserError
from imaginenav_data.lerobot_trajectories import LeRobotKeys  # light: lerobot itself loads lazily
from imaginenav_data.schema import Episode, TrajectoryError

FORMATS = ("parquet", "lerobot", "habitat_web")


# ------------------------------------------------------------------------------------- writing


class TrajectoryWriter:
    """Writes episodes to a temporary folder; ``close()`` finalises and renames it to ``out_dir``.

    Use it as a context manager (an exception inside the block discards everything), or call
    ``close()`` / ``abort()`` yourself.
    """

    def __init__(self, out_dir, format: str = "parquet", *, fps: int = 10, video: bool = False,
                 meta: dict | None = None, overwrite: bool = False):
        if format not in ("parquet", "lerobot"):
            raise UserError(f"unknown trajectory format {format!r} (choose parquet or lerobot)")
        if video and format != "lerobot":
            raise UserError("video=True needs format='lerobot'")
        self.out_dir = Path(out_dir)
        self.format = format
        self.fps = int(fps)
        self.video = bool(video)
        self.meta = dict(meta or {})
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_output_dir(self.out_dir, overwrite=overwrite))
        self._closed = False
        self._scenes: set[str] = set()
        self._successes = 0
        try:
            if format == "parquet":
                self._backend = parquet_trajectories.ParquetTrajectoryWriter(
                    self._tmp / parquet_trajectories.FILE_NAME, meta={"fps": self.fps, **self.meta}
                )
            else:
                from imaginenav_data.lerobot_trajectories import LeRobotTrajectoryWriter

                self._tmp.rmdir()  # LeRobotDataset.create() insists on making the root itself
                self._backend = LeRobotTrajectoryWriter(self._tmp, fps=self.fps, video=self.video, meta=self.meta)
        except BaseException:
            self.abort()
            raise

    @property
    def path(self) -> Path:
        """The temporary folder being written (renamed to ``out_dir`` by ``close()``)."""
        return self._tmp

    @property
    def num_episodes(self) -> int:
        return len(self._backend.episodes)

    @property
    def num_frames(self) -> int:
        return self._backend.num_frames

    def write(self, episode: Episode) -> None:
        if self._closed:
            raise RuntimeError("writer is closed")
        self._backend.write(episode)
        self._scenes.add(episode.scene_id)
        self._successes += bool(episode.success)

    def close(self) -> Path:
        """Finalise the data, write ``card.json`` and rename the folder to ``out_dir``."""
        if self._closed:
            return self.out_dir
        try:
            # meta may have been extended after opening (e.g. a collection summary): use it as it is now
            self._backend.meta = {"fps": self.fps, **self.meta} if self.format == "parquet" else dict(self.meta)
            self._backend.close()
            self._tmp.mkdir(exist_ok=True)
            eps = self._backend.episodes
            card = make_card(
                "trajectories",
                config={"format": self.format, "fps": self.fps, "video": self.video},
                format=self.format,
                meta=self.meta,
                counts={
                    "episodes": len(eps),
                    "frames": self._backend.num_frames,
                    "scenes": len(self._scenes),
                    "successes": self._successes,
                },
                image_sizes=sorted({f"{e.get('width', '?')}x{e.get('height', '?')}" for e in eps})
                if self.format == "parquet" else None,
                depth={"unit": "m", "dtype": "float32",
                       "encoding": "float32-le" if self.format == "parquet" else
                       ("lerobot video (lossy, ~12-bit)" if self.video else "lerobot image (lossless)")},
            )
            write_json(self._tmp / "card.json", card)
        except BaseException as exc:
            self._closed = True
            self._stack.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._closed = True
        self._stack.close()  # renames the temporary folder to out_dir
        return self.out_dir

    def abort(self) -> None:
        """Discard everything written; nothing with the final name remains."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            if hasattr(self, "_backend"):
                self._backend.abort()
        err = RuntimeError("trajectory writer aborted")
        with contextlib.suppress(RuntimeError):
            self._stack.__exit__(RuntimeError, err, None)

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def open_trajectory_writer(out_dir, format: str = "parquet", fps: int = 10, video: bool = False,
                           meta: dict | None = None, *, overwrite: bool = False) -> TrajectoryWriter:
    """Open a trajectory dataset writer (see :class:`TrajectoryWriter`).

    ``format``: ``"parquet"`` (fast, our schema) or ``"lerobot"`` (LeRobot v3.0 via
    ``LeRobotDataset``; ``video=True`` stores RGB and depth as lossy videos). ``meta``: JSON-able
    dict stored in the card (and the parquet footer / LeRobot ``meta/imaginenav.json``); the
    writer's ``.meta`` may still be extended before ``close()``.
    ``overwrite``: replace an existing ``out_dir`` (only once the new one is complete).
    """
    return TrajectoryWriter(out_dir, format, fps=fps, video=video, meta=meta, overwrite=overwrite)


# ------------------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class ReadOptions(LeRobotKeys):
    """Input options shared by ``read_trajectories``, ``list_episodes`` and ``build-dataset``.

    The LeRobot key options (``rgb_key``, ``depth_key``, ``pose_key``, ``pose_layout``,
    ``depth_unit``, ``scene_key``, ``action_key``) are those of
    :class:`imaginenav_data.lerobot_trajectories.LeRobotKeys`, which this class extends with
    ``format`` (``auto`` | ``parquet`` | ``lerobot`` | ``habitat_web``) and ``habitat_frames``
    (the frames folder of a Habitat-Web input; its depth files are float ``.npy`` metres or
    16-bit PNG millimetres, whatever ``depth_unit`` says).
    """

    format: str = "auto"
    habitat_frames: str | None = None

    def lerobot_keys(self) -> LeRobotKeys:
        return LeRobotKeys(**{f.name: getattr(self, f.name) for f in dataclasses.fields(LeRobotKeys)})


@dataclass
class EpisodeRef:
    """One episode of a trajectory dataset, listed without decoding images; ``read_episode`` loads it."""

    format: str
    source: str
    episode_id: str
    scene_id: str
    num_frames: int
    goal: dict = field(default_factory=dict)
    success: bool = False
    where: dict = field(default_factory=dict)  # format-specific address (file/row group/index)


_DESCRIPTIONS = {
    "parquet": "an imaginenav parquet trajectory dataset (trajectories.parquet)",
    "lerobot": "a LeRobot dataset (meta/info.json)",
    "habitat_web": "a Habitat-Web episode folder (*.json.gz)",
}


def detect_format(path) -> str:
    """``parquet`` | ``lerobot`` | ``habitat_web`` for a local path, or :class:`UserError`."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix == ".parquet":
            parquet_trajectories.check_parquet_footer(path)
            if parquet_trajectories.is_our_parquet(path):
                return "parquet"
            raise UserError(f"{path}: not an imaginenav trajectory parquet (unknown format)")
        if path.name.endswith((".json.gz", ".json")):
            return "habitat_web"
        raise UserError(f"{path}: unknown input format (expected a trajectory folder, .parquet or .json.gz)")
    if (path / "meta" / "info.json").is_file():
        return "lerobot"
    candidates = sorted(p for p in path.glob("*.parquet") if p.is_file())
    for p in candidates:  # a truncated trajectories.parquet must not pass for "some other parquet file"
        parquet_trajectories.check_parquet_footer(p)
    if parquet_trajectories.parquet_files(path):
        return "parquet"
    if candidates:
        raise UserError(f"{path}: holds parquet files but none is an imaginenav trajectory file (unknown format)")
    if habitat_web.looks_like_habitat_web(path):
        return "habitat_web"
    raise UserError(
        f"{path}: unknown input format (no trajectories.parquet, no LeRobot meta/info.json, no *.json.gz)"
    )


def resolve_format(path, asked: str = "auto") -> str:
    """The format to read ``path`` as. An explicit ``asked`` format must agree with what the
    path looks like when that is clear (else a :class:`UserError` saying what it looks like)."""
    if asked not in ("auto", *FORMATS):
        raise UserError(f"unknown input format {asked!r} (choose auto, {', '.join(FORMATS)})")
    if asked == "auto":
        return detect_format(path)
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file or folder")
    try:
        seen = detect_format(path)
    except UserError:
        return asked  # nothing recognisable: let the format's own reader say what is wrong
    if seen != asked:
        raise UserError(
            f"{path}: --input-format {asked}, but this looks like {_DESCRIPTIONS[seen]}; "
            f"pass --input-format {seen} or auto"
        )
    return asked


_LEROBOT_SOURCES: dict[tuple, Any] = {}


def _lerobot_source(path: str, opts: ReadOptions):
    from imaginenav_data.lerobot_trajectories import LeRobotSource

    key = (str(Path(path).resolve()), opts.lerobot_keys())
    src = _LEROBOT_SOURCES.get(key)
    if src is None:
        _LEROBOT_SOURCES.clear()
        src = _LEROBOT_SOURCES[key] = LeRobotSource(path, opts.lerobot_keys())
    return src


def list_episodes(path, options: ReadOptions | None = None, **kw) -> list[EpisodeRef]:
    """All episodes of ``path`` (no images decoded): ids, scene ids, frame counts, goals.

    Keyword arguments are :class:`ReadOptions` fields (``rgb_key=...``, ``habitat_frames=...``).
    """
    opts = _options(options, kw)
    path = Path(path)
    fmt = resolve_format(path, opts.format)
    refs: list[EpisodeRef] = []
    if fmt == "parquet":
        files = parquet_trajectories.parquet_files(path)
        if not files:
            raise UserError(f"{path}: no imaginenav trajectory parquet files")
        for file in files:
            for ep in parquet_trajectories.list_file_episodes(file):
                refs.append(
                    EpisodeRef("parquet", str(file), str(ep["episode_id"]), str(ep["scene_id"]),
                               int(ep["num_frames"]), dict(ep.get("goal") or {}), bool(ep.get("success", False)),
                               {"row_group": ep["row_group"], "meta": ep})
                )
    elif fmt == "lerobot":
        src = _lerobot_source(str(path), opts)
        for ep in src.list_episodes():
            refs.append(
                EpisodeRef("lerobot", str(path), ep["episode_id"], ep["scene_id"], ep["num_frames"],
                           ep["goal"], ep["success"], {"entry": ep})
            )
    else:
        for ep in habitat_web.list_episodes(path):
            refs.append(
                EpisodeRef("habitat_web", ep["file"], ep["episode_id"], ep["scene_id"], ep["num_frames"],
                           {}, False, {"entry": ep})
            )
    seen: set[str] = set()
    for r in refs:
        if r.episode_id in seen:
            raise TrajectoryError(f"{r.source}: episode id {r.episode_id!r} appears more than once")
        seen.add(r.episode_id)
    return refs


def read_episode(ref: EpisodeRef, options: ReadOptions | None = None, **kw) -> Episode:
    """Load and validate one listed episode (raises :class:`TrajectoryError` on bad data)."""
    opts = _options(options, kw)
    if ref.format == "parquet":
        return parquet_trajectories.read_episode(ref.source, ref.where["row_group"], ref.where["meta"])
    if ref.format == "lerobot":
        return _lerobot_source(ref.source, opts).read_episode(ref.where["entry"])
    if ref.format == "habitat_web":
        return habitat_web.read_episode(ref.where["entry"], opts.habitat_frames)
    raise UserError(f"unknown format {ref.format!r}")


def read_trajectories(path, options: ReadOptions | None = None, **kw) -> Iterator[Episode]:
    """Stream the episodes of a trajectory dataset (our parquet, any LeRobot dataset, Habitat-Web).

    Keyword arguments are :class:`ReadOptions` fields (``format=``, ``rgb_key=``,
    ``pose_layout=``, ``habitat_frames=``, ...). One episode is decoded at a time. Each is
    validated (:meth:`Episode.validate`); bad data raises :class:`TrajectoryError` naming the
    file, episode and frame.
    """
    opts = _options(options, kw)
    for ref in list_episodes(path, opts):
        yield read_episode(ref, opts)


def _options(options: ReadOptions | None, kw: dict) -> ReadOptions:
    opts = options or ReadOptions()
    if kw:
        if "habitat_frames" in kw and kw["habitat_frames"] is not None:
            kw["habitat_frames"] = str(kw["habitat_frames"])
        opts = dataclasses.replace(opts, **kw)
    return opts
