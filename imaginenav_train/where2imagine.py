"""Where2Imagine training: pair datasets in, a ResNet-18 waypoint regressor out.

Data: the ``train/`` and ``val/`` splits of a ``build-dataset`` output, parquet
(``<split>/pairs.parquet``) or LeRobot (``<split>/meta/info.json`` + data parquet files), read
into memory as encoded images + targets (unknown columns are ignored). Training decodes each image
once, while checking the split, into a uint8 cache (``--cache-mb``; images beyond the cap are
decoded from PNG each time they are used, and the log says so), and makes whole batches:
augmentation parameters are drawn per epoch, crops resized per image, colour jitter applied to the
batch at once. Targets are standardised with the train split's mean/std from the dataset card
(computed from the train targets when the folder has no card; the config says which); the
statistics go into every checkpoint.

Augmentation (train only; the parameters of an epoch are drawn from a generator seeded by
(seed, epoch) and indexed by sample, so they do not depend on the number of workers, on resuming,
or on DDP): a small crop (side 90-100 % of the stored image, random position) resized to the input
size, colour jitter (brightness, contrast, saturation +-20 %), and a horizontal flip (p = 0.5) that
negates dx and dtheta: a mirrored view of a waypoint to the right is a view of the mirrored waypoint
to the left, reached by the mirrored turn.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError, first_line

KIND = "where2imagine"
TARGET_NAMES = ("dx", "dy", "dtheta")
MIN_SIDE = 16
CROP_MIN = 0.9
JITTER = 0.2
CACHE_MB = 2048  # default cap on decoded images kept in memory (train + val); ~43k pairs at 128x128
MAX_DTHETA_CLASSES = 9  # more distinct train dtheta values than this: no classes (dtheta is continuous)
DTHETA_BIN = 1e-3  # rad: train dtheta values this close are one class


# ------------------------------------------------------------------------------------------- data


@dataclass
class PairSplit:
    """One split in memory: encoded images, raw targets (metres, radians) and, with a cache, the first
    ``len(decoded)`` images decoded."""

    path: Path
    images: list
    targets: np.ndarray  # (N, 3) float32
    size: tuple[int, int]  # stored (height, width)
    src_size: tuple[int, int] | None = None  # (src_width, src_height) for the camera model
    decoded: np.ndarray | None = None  # (K, H, W, 3) uint8: images[:K] decoded (K <= N; None: no cache)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def cached(self) -> int:
        return 0 if self.decoded is None else len(self.decoded)

    def rgb(self, i: int) -> np.ndarray:
        """Image ``i`` as uint8 (H, W, 3) RGB: from the cache, else decoded from its PNG."""
        if i < self.cached:
            return self.decoded[i]
        from imaginenav_data.encoding import decode_png_rgb

        return decode_png_rgb(self.images[i])


@dataclass
class PairData:
    path: Path
    format: str
    train: PairSplit
    val: PairSplit
    target_mean: np.ndarray
    target_std: np.ndarray
    stats_source: str
    card: dict | None
    card_digest: str | None


def _split_format(folder: Path) -> str | None:
    if (folder / "pairs.parquet").is_file():
        return "parquet"
    if (folder / "meta" / "info.json").is_file():
        return "lerobot"
    return None


def _check_targets(t: np.ndarray, where: Path) -> np.ndarray:
    bad = ~np.isfinite(t).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise UserError(f"{where}: {int(bad.sum())} pairs have NaN or infinite targets (first: row {i})")
    return t.astype(np.float32)


def _check_images(images: list, where: Path, heights=None, widths=None, keep_bytes: int = 0):
    """All images decodable with one size >= MIN_SIDE that matches the stored height/width.

    Returns (size, decoded): the first images that fit in ``keep_bytes`` are decoded to RGB (the
    decode is the check) and kept as one uint8 array (None when none fit); the rest are only checked."""
    from imaginenav_data.encoding import DecodeError, check_png, decode_png_rgb

    size, decoded, keep = None, None, 0
    for i, data in enumerate(images):
        try:
            if i < keep or (i == 0 and keep_bytes > 0):
                rgb = decode_png_rgb(data)
                hw = rgb.shape[:2]
            else:
                hw = check_png(data)
        except DecodeError as exc:
            raise UserError(f"{where}: row {i}: {first_line(exc)}") from None
        if heights is not None and (hw[0] != heights[i] or hw[1] != widths[i]):
            raise UserError(f"{where}: row {i}: image is {hw[1]}x{hw[0]} but its height/width columns say "
                            f"{widths[i]}x{heights[i]}")
        if size is None:
            size = hw
            if min(hw) < MIN_SIDE:
                raise UserError(f"{where}: images are {hw[1]}x{hw[0]}, smaller than {MIN_SIDE}x{MIN_SIDE}")
            keep = min(len(images), int(keep_bytes) // (hw[0] * hw[1] * 3))
            decoded = np.empty((keep, hw[0], hw[1], 3), np.uint8) if keep else None
        elif hw != size:
            raise UserError(f"{where}: row {i}: image is {hw[1]}x{hw[0]}, row 0's is {size[1]}x{size[0]} "
                            f"(a split needs one image size; rebuild with build-dataset --image-size)")
        if i < keep:
            decoded[i] = rgb
    return size, decoded


def _read_parquet_split(folder: Path, keep_bytes: int = 0) -> PairSplit:
    import pyarrow.parquet as pq

    f = folder / "pairs.parquet"
    try:
        schema = pq.read_schema(str(f))
    except Exception:  # noqa: BLE001 - ArrowInvalid, OSError, ...
        raise UserError(f"{f}: corrupt or truncated parquet file") from None
    missing = [c for c in ("rgb", *TARGET_NAMES) if c not in schema.names]
    if missing:
        raise UserError(f"{f}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                        f"(not a Where2Imagine pair file)")
    cols = ["rgb", *TARGET_NAMES] + [c for c in ("height", "width", "src_height", "src_width") if c in schema.names]
    try:
        t = pq.read_table(str(f), columns=cols)
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{f}: unreadable ({first_line(exc)})") from None
    images = t.column("rgb").to_pylist()
    if any(v is None for v in images):
        raise UserError(f"{f}: null images in column rgb")
    targets = np.stack([t.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in TARGET_NAMES], 1)
    targets = _check_targets(targets, f)
    hw = (None, None)
    if "height" in t.column_names and "width" in t.column_names:
        hw = (t.column("height").to_pylist(), t.column("width").to_pylist())
    size, decoded = _check_images(images, f, *hw, keep_bytes=keep_bytes) if images else (None, None)
    src = None
    if "src_width" in t.column_names and "src_height" in t.column_names and t.num_rows:
        src = (int(t.column("src_width")[0].as_py()), int(t.column("src_height")[0].as_py()))
    return PairSplit(f, images, targets, size, src, decoded)


def _read_lerobot_split(folder: Path, keep_bytes: int = 0) -> PairSplit:
    import pyarrow.parquet as pq

    from imaginenav_data.lerobot_trajectories import check_lerobot_files, read_sidecar

    info = check_lerobot_files(folder)
    try:
        meta, _ = read_sidecar(folder)
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{folder}: unreadable sidecar ({first_line(exc)})") from None
    keys = (meta or {}).get("keys") or {}
    rgb_key, tgt_key = keys.get("rgb", "observation.images.rgb"), keys.get("target", "action")
    feats = info["features"]
    info_path = folder / "meta" / "info.json"
    for k in (rgb_key, tgt_key):
        if k not in feats:
            raise UserError(f"{info_path}: missing feature {k!r} (not a Where2Imagine pair dataset)")
    if feats[rgb_key].get("dtype") == "video":
        raise UserError(f"{info_path}: {rgb_key!r} is stored as video; build the pairs in image mode")
    if tuple(feats[tgt_key].get("shape", ())) != (3,):
        raise UserError(f"{info_path}: feature {tgt_key!r} has shape {feats[tgt_key].get('shape')}, "
                        "expected (3,) = dx, dy, dtheta")
    images, targets = [], []
    for f in sorted((folder / "data").glob("**/*.parquet")):
        try:
            t = pq.read_table(str(f), columns=[rgb_key, tgt_key, "index"])
        except Exception as exc:  # noqa: BLE001
            raise UserError(f"{f}: unreadable ({first_line(exc)})") from None
        order = np.argsort(t.column("index").to_numpy(), kind="stable")
        for cell in (t.column(rgb_key).to_pylist()[i] for i in order):
            data = cell.get("bytes") if isinstance(cell, dict) else None
            if not data:
                raise UserError(f"{f}: an image of {rgb_key!r} has no embedded bytes")
            images.append(data)
        tv = t.column(tgt_key).to_pylist()
        targets.extend(tv[i] for i in order)
    tarr = np.asarray(targets, dtype=np.float64).reshape(-1, 3) if targets else np.zeros((0, 3))
    tarr = _check_targets(tarr, folder)
    size, decoded = _check_images(images, folder, keep_bytes=keep_bytes) if images else (None, None)
    return PairSplit(folder, images, tarr, size, (size[1], size[0]) if size else None, decoded)


def load_pair_data(data, cache_mb: float = 0) -> PairData:
    """Read a pair dataset folder (parquet or LeRobot) and its card; every problem is a UserError.

    ``cache_mb``: keep up to that many MiB of decoded images (train first, then val) in the splits'
    ``decoded`` arrays; 0 keeps only the encoded images."""
    root = Path(data)
    if not root.exists():
        raise UserError(f"{root}: no such pair dataset")
    if not root.is_dir():
        raise UserError(f"{root}: not a pair dataset folder (expected train/ and val/ from build-dataset)")
    splits = {}
    fmt = None
    budget = int(max(0.0, float(cache_mb)) * 2**20)
    for name in ("train", "val"):
        folder = root / name
        f = _split_format(folder) if folder.is_dir() else None
        if f is None:
            if name == "val" and not folder.exists():
                raise UserError(f"{root}: empty val split (no val/ folder: build-dataset found no val scenes; "
                                f"rebuild with a larger --val-fraction or more scenes)")
            raise UserError(f"{root}: not a Where2Imagine pair dataset "
                            f"(no {name}/pairs.parquet or {name}/meta/info.json)")
        if fmt is not None and f != fmt:
            raise UserError(f"{root}: train is {fmt} but val is {f}")
        fmt = f
        read = _read_parquet_split if f == "parquet" else _read_lerobot_split
        splits[name] = read(folder, keep_bytes=budget)
        if splits[name].cached:
            budget -= splits[name].decoded.nbytes
        if len(splits[name]) == 0:
            raise UserError(f"{splits[name].path}: empty {name} split (no pairs)")
    card, digest = None, None
    card_path = root / "card.json"
    if card_path.is_file():
        raw = card_path.read_bytes()
        try:
            card = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise UserError(f"{card_path}: unreadable card ({first_line(exc)})") from None
        digest = hashlib.sha256(raw).hexdigest()
    stats = ((card or {}).get("splits") or {}).get("train", {}).get("target_stats") if isinstance(card, dict) else None
    tr = splits["train"].targets.astype(np.float64)
    if stats and len(stats.get("mean", [])) == 3 and len(stats.get("std", [])) == 3:
        mean, std = np.asarray(stats["mean"], np.float64), np.asarray(stats["std"], np.float64)
        source = f"{card_path} splits.train.target_stats"
        if int(stats.get("count", len(tr))) != len(tr):
            raise UserError(f"{card_path}: train target_stats count {stats.get('count')} != {len(tr)} train pairs "
                            f"(card and data disagree)")
    else:
        mean, std = tr.mean(0), tr.std(0)
        source = (f"computed from the {len(tr)} train targets "
                  f"({'no card.json' if card is None else 'card has no train target_stats'})")
    if not (np.isfinite(mean).all() and np.isfinite(std).all()):
        raise UserError(f"{card_path}: non-finite train target statistics")
    std = np.where(std > 1e-6, std, 1.0)
    return PairData(root, fmt, splits["train"], splits["val"], mean, std, source, card, digest)


# ------------------------------------------------------------------------------------ augmentation


def flip_pair(rgb: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
    """Mirror a view left-right and its target: (dx, dy, dtheta) -> (-dx, dy, -dtheta)."""
    t = np.asarray(target, dtype=np.float64).copy()
    t[0], t[2] = -t[0], -t[2]
    return np.ascontiguousarray(rgb[:, ::-1]), t


@dataclass
class AugmentParams:
    """Per-sample augmentation parameters for images of one stored size (arrays of length N)."""

    flip: np.ndarray  # (N,) bool: mirror left-right (the crop is taken from the mirrored image)
    y0: np.ndarray  # (N,) crop top row
    x0: np.ndarray  # (N,) crop left column
    ch: np.ndarray  # (N,) crop height
    cw: np.ndarray  # (N,) crop width
    jitter: np.ndarray  # (N, 3) brightness, contrast, saturation factors in 1 +- JITTER


def draw_augment(n: int, height: int, width: int, rng: np.random.Generator) -> AugmentParams:
    """Draw ``n`` samples' augmentation: flip p = 0.5; one crop scale s ~ U(CROP_MIN, 1) for both sides
    (side round(s * H) x round(s * W), position uniform over the image); jitter factors ~ U(1 +- JITTER)."""
    flip = rng.random(n) < 0.5
    s = rng.uniform(CROP_MIN, 1.0, n)
    ch = np.maximum(1, np.round(height * s)).astype(np.int64)
    cw = np.maximum(1, np.round(width * s)).astype(np.int64)
    y0 = rng.integers(0, height - ch + 1)
    x0 = rng.integers(0, width - cw + 1)
    jitter = rng.uniform(1 - JITTER, 1 + JITTER, (n, 3))
    return AugmentParams(flip, y0, x0, ch, cw, jitter)


def resize_to(rgb: np.ndarray, size: int) -> np.ndarray:
    """uint8 (h, w, 3) (a view is fine) -> (size, size, 3): INTER_AREA when shrinking, INTER_LINEAR when growing."""
    import cv2

    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    interp = cv2.INTER_AREA if rgb.shape[0] >= size else cv2.INTER_LINEAR
    return cv2.resize(rgb, (size, size), interpolation=interp)


def crop_resize(rgb: np.ndarray, size: int, p: AugmentParams | None = None, k: int = 0) -> np.ndarray:
    """Sample ``k``'s flip + crop of ``p`` applied to ``rgb`` (None: the whole image), resized to size.

    The flip mirrors the image before the crop is taken; it is computed as the crop at the mirrored position,
    resized, then mirrored (the same pixels: area resizing is mirror-symmetric, and this way only the small
    result is flipped and the crop needs no copy)."""
    if p is None:
        return resize_to(rgb, size)
    y0, x0, ch, cw = int(p.y0[k]), int(p.x0[k]), int(p.ch[k]), int(p.cw[k])
    if p.flip[k]:
        x0 = rgb.shape[1] - cw - x0
    out = resize_to(rgb[y0:y0 + ch, x0:x0 + cw], size)
    return out[:, ::-1] if p.flip[k] else out


_GREY = (0.299, 0.587, 0.114)


def jitter_batch(x, factors: np.ndarray):
    """Colour jitter of a batch: uint8 tensor (B, H, W, 3) and factors (B, 3) = (brightness b, contrast c,
    saturation s) -> uint8 tensor. Per image: x * b; then contrast around the image mean; then saturation
    around the per-pixel grey (0.299 R + 0.587 G + 0.114 B); rounded and clipped to 0..255. The three steps
    are linear, so they are applied at once: out = s c b x + (1 - s) c b grey(x) + (1 - c) b mean(x)."""
    import torch

    f = torch.from_numpy(np.ascontiguousarray(factors, dtype=np.float64))
    b, c, s = f[:, 0], f[:, 1], f[:, 2]
    xf = x.float()
    mean = xf.mean(dim=(1, 2, 3)).double()
    grey = xf @ torch.tensor(_GREY, dtype=torch.float32)  # (B, H, W)
    alpha = (s * c * b).float().view(-1, 1, 1, 1)
    beta = ((1 - s) * c * b).float().view(-1, 1, 1)
    gamma = ((1 - c) * b * mean + 0.5).float().view(-1, 1, 1)
    out = torch.addcmul(grey.mul_(beta).add_(gamma).unsqueeze(-1), xf, alpha)
    return out.clamp_(0.0, 255.0).to(torch.uint8)  # truncation of values >= 0: floor(v + 0.5), i.e. rounding


def augment(rgb: np.ndarray, target, size: int, rng: np.random.Generator):
    """The train-time augmentation of one pair -> (uint8 (size, size, 3), raw target (3,)); the batch
    path (:meth:`PairTorchDataset.batch`) applies the same steps to many pairs at once."""
    import torch

    p = draw_augment(1, rgb.shape[0], rgb.shape[1], rng)
    target = np.asarray(target, np.float64).copy()
    if p.flip[0]:
        target[0], target[2] = -target[0], -target[2]
    x = torch.from_numpy(np.ascontiguousarray(crop_resize(rgb, size, p, 0))[None])
    return jitter_batch(x, p.jitter)[0].numpy(), target


class PairTorchDataset:
    """Batches over a :class:`PairSplit`: ``batch(indices)`` -> (uint8 tensor (B, 3, S, S), channels-last
    strides; standardised float32 (B, 3)); ``ds[i]`` is one sample of it.

    ``augment=True``: the train-time augmentation, drawn for the whole split from a generator seeded by
    (seed, epoch) (set ``epoch`` before each epoch); images come from the split's cache where it has one.
    """

    def __init__(self, split: PairSplit, size: int, mean, std, *, augment: bool, seed: int = 0):
        self.split, self.size, self.augment, self.seed, self.epoch = split, int(size), augment, int(seed), 0
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self._params: tuple[int, AugmentParams] | None = None

    def __len__(self) -> int:
        return len(self.split)

    def decode(self, i: int) -> np.ndarray:
        return self.split.rgb(int(i))

    def params(self) -> AugmentParams:
        """This epoch's augmentation of every sample (drawn once per epoch)."""
        if self._params is None or self._params[0] != self.epoch:
            h, w = self.split.size
            rng = np.random.default_rng([self.seed, self.epoch])
            self._params = (self.epoch, draw_augment(len(self), h, w, rng))
        return self._params[1]

    def batch(self, indices):
        import torch

        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        s = self.size
        out = np.empty((len(idx), s, s, 3), np.uint8)
        t = self.split.targets[idx].astype(np.float64)
        p = self.params() if self.augment else None
        for k, i in enumerate(idx):
            out[k] = crop_resize(self.split.rgb(int(i)), s, p, int(i))
        x = torch.from_numpy(out)
        if p is not None:
            flip = p.flip[idx]
            t[flip, 0] *= -1
            t[flip, 2] *= -1
            x = jitter_batch(x, p.jitter[idx])
        z = ((t - self.mean) / self.std).astype(np.float32)
        return x.permute(0, 3, 1, 2), torch.from_numpy(z)

    def __getitem__(self, i: int):
        x, z = self.batch([int(i)])
        return x[0], z[0]


class _EpochBatches:
    """torch Dataset whose items are whole batches (the loader's workers make batches, no collation)."""

    def __init__(self, ds: PairTorchDataset, batches: list):
        self.ds, self.batches = ds, batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, k: int):
        return self.ds.batch(self.batches[k])


def epoch_batches(sampler, batch_size: int, drop_last: bool = True) -> list:
    """The sampler's indices (call its ``set_epoch`` first) cut into batches, as a DataLoader would."""
    order = np.fromiter(iter(sampler), dtype=np.int64)
    n = len(order) // batch_size * batch_size if drop_last else len(order)
    return [order[lo:lo + batch_size] for lo in range(0, n, batch_size)]


def _worker_init(_):
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def iterate_batches(ds: PairTorchDataset, batches: list, *, workers: int = 0, pin: bool = False):
    """(x, z) for each batch in order: made in this process (``workers=0``) or by DataLoader workers."""
    if not workers:
        return (ds.batch(b) for b in batches)
    from torch.utils.data import DataLoader

    return iter(DataLoader(_EpochBatches(ds, batches), batch_size=None, shuffle=False, num_workers=workers,
                           pin_memory=pin, worker_init_fn=_worker_init, persistent_workers=False,
                           prefetch_factor=2))


# ------------------------------------------------------------------------------------------ options


@dataclass
class Where2ImagineTrainOptions:
    data: str
    out: str
    epochs: int = 6
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 0.05
    warmup_epochs: float = 0.5
    image_size: int = 64
    workers: int | None = None  # loader processes (None: 0 on CPU, 2 on CUDA/MPS)
    seed: int = 0
    device: str = "auto"
    init: str | None = None
    augment: bool = True
    amp: bool = True
    examples: int = 12
    threads: int = 0  # torch intra-op threads (0: torch's default)
    cache_mb: float = CACHE_MB  # decoded images kept in memory (0: decode every image each time it is used)
    dtheta_head: str = "mse"  # "mse": the paper's regression of dtheta; "classes": one logit per dtheta value


# Options that define the run (fixed on --resume; the others may change between sessions).
RUN_DEFINING = ("data", "epochs", "batch_size", "lr", "weight_decay", "warmup_epochs", "image_size", "seed",
                "init", "augment", "dtheta_head")


def check_options(o: Where2ImagineTrainOptions) -> None:
    def bad(opt, why):
        raise UserError(f"{opt}: {why}")

    if o.epochs < 1:
        bad("--epochs", f"must be >= 1, got {o.epochs}")
    if o.batch_size < 1:
        bad("--batch-size", f"must be >= 1, got {o.batch_size}")
    if not (o.lr > 0 and math.isfinite(o.lr)):
        bad("--lr", f"must be a positive number, got {o.lr}")
    if not (o.weight_decay >= 0 and math.isfinite(o.weight_decay)):
        bad("--weight-decay", f"must be >= 0, got {o.weight_decay}")
    if not (0 <= o.warmup_epochs <= o.epochs):
        bad("--warmup", f"must be between 0 and --epochs ({o.epochs}), got {o.warmup_epochs}")
    if not (MIN_SIDE <= o.image_size <= 1024):
        bad("--image-size", f"must be between {MIN_SIDE} and 1024, got {o.image_size}")
    if o.workers is not None and o.workers < 0:
        bad("--workers", f"must be >= 0, got {o.workers}")
    if not (o.cache_mb >= 0 and math.isfinite(o.cache_mb)):
        bad("--cache-mb", f"must be >= 0, got {o.cache_mb}")
    if o.seed < 0:
        bad("--seed", f"must be >= 0, got {o.seed}")
    if o.examples < 0:
        bad("--examples", f"must be >= 0, got {o.examples}")
    from imaginenav_train.models import DTHETA_HEADS

    if o.dtheta_head not in DTHETA_HEADS:
        bad("--dtheta-head", f"must be one of {', '.join(DTHETA_HEADS)}, got {o.dtheta_head!r}")
    if o.init is not None:
        if "://" in o.init:
            bad("--init", f"{o.init}: a local file is needed (nothing is downloaded)")
        p = Path(o.init)
        if not p.exists():
            bad("--init", f"{o.init}: no such file")


def lr_lambda(step: int, total: int, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    if total <= warmup:
        return 1.0
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * p))


def _load_init(model, path: str) -> str:
    """Start from local weights: a Where2Imagine checkpoint, or any safetensors ResNet-18 state dict."""
    from imaginenav_train.checkpoints import load_checkpoint

    p = Path(path)
    if p.is_dir() or p.with_suffix(".json").is_file():
        src, _ = load_checkpoint(p, kind=KIND)
        model.load_state_dict(src.state_dict())
        return f"where2imagine checkpoint {p}"
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(p))
    except (SafetensorError, OSError, ValueError) as exc:
        raise UserError(f"{p}: --init needs a checkpoint or a .safetensors state dict ({first_line(exc)})") from None
    own = model.state_dict()
    use = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not any(k.startswith("layer") for k in use):
        raise UserError(f"{p}: --init: no ResNet-18 backbone weights fit the model")
    model.load_state_dict(use, strict=False)
    return f"safetensors {p}: {len(use)}/{len(own)} tensors"


# ------------------------------------------------------------------------------------------ dtheta classes


def dtheta_classes(train_targets: np.ndarray, symmetric: bool) -> list[float] | None:
    """The distinct dtheta values (rad) of the train targets, sorted: values within DTHETA_BIN are one class,
    whose value is their mean; with ``symmetric`` (the flip augmentation negates dtheta) each value's negation
    too. None when there are more than MAX_DTHETA_CLASSES (dtheta is then not a few discrete turns)."""
    v = np.asarray(train_targets, np.float64)[:, 2]
    if symmetric:
        v = np.concatenate([v, -v])
    if len(v) == 0:
        return None
    keys = np.round(v / DTHETA_BIN).astype(np.int64)
    uniq = np.unique(keys)
    if len(uniq) > MAX_DTHETA_CLASSES:
        return None
    return [float(v[keys == k].mean()) + 0.0 for k in uniq]


def nearest_class(values, classes) -> np.ndarray:
    """Index of the nearest of ``classes`` for each value (rad)."""
    c = np.asarray(classes, np.float64)
    return np.abs(np.asarray(values, np.float64).reshape(-1, 1) - c.reshape(1, -1)).argmin(axis=1)


def head_to_standardised(out, classes_z):
    """The model's head output -> (B, 3) standardised (dx, dy, dtheta): unchanged for the MSE head; for a
    classification head (2 + K columns) dtheta is the standardised value of the most likely class."""
    import torch

    if classes_z is None:
        return out
    return torch.cat([out[:, :2], classes_z[out[:, 2:].argmax(dim=1)].unsqueeze(1).to(out.dtype)], dim=1)


def make_loss(head: str, classes, mean, std, device):
    """loss(out, z) for standardised targets z: the paper's MSE over (dx, dy, dtheta); for the classification
    head, MSE over (dx, dy) and cross-entropy over dtheta's classes (the nearest class of the target), weighted
    2 : 1 like the three components of the MSE."""
    import torch

    mse = torch.nn.MSELoss()
    if head != "classes":
        return mse
    classes_t = torch.tensor(classes, dtype=torch.float32, device=device).view(1, -1)
    ce = torch.nn.CrossEntropyLoss()
    m2, s2 = float(mean[2]), float(std[2])

    def loss(out, z):
        lab = ((z[:, 2:3] * s2 + m2) - classes_t).abs().argmin(dim=1)
        return (2 * mse(out[:, :2], z[:, :2]) + ce(out[:, 2:], lab)) / 3

    return loss


# ------------------------------------------------------------------------------------------ loop


@dataclass
class ValSums:
    """Sums over val (all-reduced across ranks): standardised squared and absolute (raw units) errors per
    component, the number of pairs, predicted waypoint distance, dtheta class hits (nearest class of the
    prediction == nearest class of the target; 0 without classes) and, for a classification head, the
    cross-entropy of dtheta's logits against the target's nearest class."""

    sse: np.ndarray
    sae: np.ndarray
    n: int
    dist: float
    hits: float
    ce: float
    preds: np.ndarray  # (n, 3) de-standardised predictions of this process's pairs


def _evaluate(model, ds, device, batch_size: int, mean, std, channels_last: bool, autocast, reduce: bool = True,
              head: str = "mse", classes=None) -> ValSums:
    """Sums over this rank's shard of val, all-reduced (:class:`ValSums`). ``head``/``classes``: the dtheta head
    and class values (rad; None: no classes, no accuracy).

    ``reduce=False``: the whole of ``ds`` on this process, no collectives (predictions for figures)."""
    import torch

    from imaginenav_train import runs

    idx = list(runs.shard(len(ds))) if reduce else list(range(len(ds)))
    model.eval()
    sse = torch.zeros(3, dtype=torch.float64)
    sae = torch.zeros(3, dtype=torch.float64)
    dist = torch.zeros(1, dtype=torch.float64)
    hits = torch.zeros(1, dtype=torch.float64)
    ce = torch.zeros(1, dtype=torch.float64)
    preds = np.zeros((len(idx), 3))
    std_t = torch.tensor(std, dtype=torch.float64)
    cls = None if classes is None else np.asarray(classes, np.float64)
    classes_z = None if head != "classes" else torch.tensor((cls - mean[2]) / std[2], dtype=torch.float64)
    with torch.inference_mode():
        for lo in range(0, len(idx), batch_size):
            x, z = ds.batch(idx[lo:lo + batch_size])
            x = _normalise(x.to(device), channels_last)
            z = z.to(torch.float64)
            with autocast():
                out = model(x)
            out = out.float().cpu().to(torch.float64)
            if classes_z is not None:
                lab = ((z[:, 2:3] * std[2] + mean[2]) - torch.from_numpy(cls).view(1, -1)).abs().argmin(dim=1)
                ce += torch.nn.functional.cross_entropy(out[:, 2:], lab, reduction="sum")
            out = head_to_standardised(out, classes_z)
            sse += ((out - z) ** 2).sum(0)
            sae += ((out - z).abs() * std_t).sum(0)
            p = out.numpy() * std + mean
            preds[lo:lo + len(z)] = p
            dist += float(np.hypot(p[:, 0], p[:, 1]).sum())
            if cls is not None:
                true = z[:, 2].numpy() * std[2] + mean[2]
                hits += float((nearest_class(p[:, 2], cls) == nearest_class(true, cls)).sum())
    n = torch.tensor([len(idx)], dtype=torch.float64)
    tot = torch.cat([sse, sae, n, dist, hits, ce])
    if reduce:
        tot = runs.all_reduce_sum(tot)
    model.train()
    return ValSums(tot[:3].numpy(), tot[3:6].numpy(), int(tot[6].item()), float(tot[7]), float(tot[8]),
                   float(tot[9]), preds)


def _normalise(x, channels_last: bool):
    """uint8 (B, 3, H, W) -> ImageNet-normalised float32, channels-last or contiguous NCHW memory."""
    import torch

    from imaginenav_train.inference import IMAGE_MEAN, IMAGE_STD

    m = torch.tensor(IMAGE_MEAN, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(IMAGE_STD, device=x.device).view(1, 3, 1, 1)
    x = (x.float().div_(255.0) - m) / s
    return x.contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)


def baseline_metrics(train_targets: np.ndarray, val_targets: np.ndarray, mean, std, classes=None) -> dict:
    """Predict-the-train-mean baseline on val: standardised MSE and MAE per component (m, m, deg); with dtheta
    ``classes``, the majority class's accuracy (the train split's most frequent class, on val); and the mean
    predictor's waypoint distance (m)."""
    err = val_targets.astype(np.float64) - np.asarray(mean)
    z = err / np.asarray(std)
    mae = np.abs(err).mean(0)
    out = {"mse": float((z ** 2).mean()), "mse_per": (z ** 2).mean(0).tolist(),
           "mae_dx_m": float(mae[0]), "mae_dy_m": float(mae[1]), "mae_dtheta_deg": float(np.degrees(mae[2])),
           "distance_m": float(np.hypot(mean[0], mean[1]))}
    if classes is not None and len(val_targets):
        lab_train = nearest_class(train_targets[:, 2], classes)
        major = int(np.bincount(lab_train, minlength=len(classes)).argmax())
        out["dtheta_majority_class_deg"] = float(np.degrees(classes[major]))
        out["dtheta_acc"] = float((nearest_class(val_targets[:, 2], classes) == major).mean())
    return out


def run_config(o: Where2ImagineTrainOptions, data: PairData, device) -> dict:
    from imaginenav_data import __version__
    from imaginenav_train.inference import IMAGE_MEAN, IMAGE_STD

    return {
        "kind": KIND,
        "arch": "resnet18",
        "input_size": int(o.image_size),
        "image_mean": list(IMAGE_MEAN),
        "image_std": list(IMAGE_STD),
        "target_names": list(TARGET_NAMES),
        "target_units": ["m", "m", "rad"],
        "target_mean": [float(v) for v in data.target_mean],
        "target_std": [float(v) for v in data.target_std],
        "target_stats_source": data.stats_source,
        "data": str(o.data),
        "data_abs": str(Path(o.data).resolve()),
        "data_format": data.format,
        "data_card_sha256": data.card_digest,
        "pairs": {"train": len(data.train), "val": len(data.val)},
        "stored_image_size": list(data.train.size),
        "dtheta_head": o.dtheta_head,
        "dtheta_classes": dtheta_classes(data.train.targets, symmetric=bool(o.augment)),
        "options": asdict(o),
        "seed": int(o.seed),
        "toolkit_version": __version__,
    }


def train(o: Where2ImagineTrainOptions, *, resume: bool = False, overwrite: bool = False) -> dict:
    """Train (or resume) a Where2Imagine run; returns the final summary dict."""
    import sys

    import torch

    from imaginenav_data.cards import check_output_not_input
    from imaginenav_train import runs
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine, cpu_training_layout

    rundir = runs.RunDir(o.out, overwrite=overwrite, resume=resume)
    if resume:
        stored = rundir.read_config()
        so = stored.get("options") or {}
        if stored.get("kind") != KIND:
            raise UserError(f"{rundir.path / 'config.json'}: a {stored.get('kind')} run, not a where2imagine one")
        for k in RUN_DEFINING:
            setattr(o, k, so.get(k, getattr(o, k)))
        if not Path(o.data).exists() and stored.get("data_abs"):
            o.data = stored["data_abs"]  # the run was started from another working directory
        o.out = str(rundir.path)
    check_options(o)
    check_output_not_input(o.out, [o.data], option="--out")
    device = runs.resolve_device(o.device)
    if o.workers is None:  # on CPU a batch costs a few % of a step, and workers would compete for the cores
        o.workers = 0 if device.type == "cpu" else 2
    rank, world_size = runs.ddp_setup(device)
    if o.batch_size % world_size:
        raise UserError(f"--batch-size: {o.batch_size} is not divisible by the {world_size} processes "
                        "(it is the global batch)")
    if o.threads:
        torch.set_num_threads(o.threads)
    data = load_pair_data(o.data, cache_mb=o.cache_mb)
    if resume and stored.get("data_card_sha256") != data.card_digest:
        raise UserError(f"{o.data}: its card.json changed since the run started (digest differs); start a new run")
    config = run_config(o, data, device)
    classes = config["dtheta_classes"]
    if o.dtheta_head == "classes" and classes is None:
        raise UserError(f"{o.data}: --dtheta-head classes: the train pairs' dtheta takes more than "
                        f"{MAX_DTHETA_CLASSES} distinct values, not a few discrete turns (use --dtheta-head mse)")
    config["command"] = " ".join(["imaginenav", *sys.argv[1:]])
    config["world_size"] = world_size
    if resume:
        config["command_started"] = stored.get("command_started", stored.get("command"))
    else:
        config["command_started"] = config["command"]

    runs.seed_everything(o.seed)
    model = build_where2imagine(config)
    init_note = _load_init(model, o.init) if o.init else None
    config["init_note"] = init_note
    cuda = device.type == "cuda"
    channels_last = device.type in ("cuda", "cpu")
    model.to(device)
    if device.type == "cpu":
        cpu_training_layout(model)  # channels-last + tap-wise GEMMs for the 3x3 convolutions on small maps
    elif channels_last:
        model = model.to(memory_format=torch.channels_last)
    amp = bool(o.amp and cuda)
    amp_dtype = torch.bfloat16 if amp and torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=amp and amp_dtype == torch.float16)

    def autocast():
        return torch.autocast(device_type="cuda", dtype=amp_dtype, enabled=amp) if cuda else _nullctx()

    ddp_model = model
    if world_size > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(model, device_ids=[device.index] if cuda else None)
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": o.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=o.lr,
                            fused=True if device.type in ("cuda", "cpu") else None)
    per_rank = o.batch_size // world_size
    train_ds = PairTorchDataset(data.train, o.image_size, data.target_mean, data.target_std, augment=o.augment,
                                seed=o.seed)
    val_ds = PairTorchDataset(data.val, o.image_size, data.target_mean, data.target_std, augment=False)
    sampler = runs.make_sampler(len(train_ds), shuffle=True, seed=o.seed, drop_last=True)
    steps_per_epoch = len(sampler) // per_rank
    if steps_per_epoch == 0:
        raise UserError(f"--batch-size: {o.batch_size} is larger than the {len(train_ds)} train pairs")
    total = steps_per_epoch * o.epochs
    warmup = int(round(o.warmup_epochs * steps_per_epoch))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_lambda(s, total, warmup))
    base = baseline_metrics(data.train.targets, data.val.targets, data.target_mean, data.target_std, classes)
    config["baseline_val"] = base
    config["schedule"] = {"steps_per_epoch": steps_per_epoch, "total_steps": total, "warmup_steps": warmup,
                          "per_rank_batch": per_rank}

    start_epoch, step, best = 1, 0, {"val_loss": math.inf, "val_mse": math.inf, "epoch": 0}
    if resume:
        st = rundir.load_state(model=model, optimizer=opt, scheduler=sched, scaler=scaler)
        start_epoch, step = st["epoch"] + 1, st["step"]
        best = st["extra"].get("best", best)
        rundir.truncate_metrics(st["epoch"])
        if start_epoch > o.epochs and (rundir.path / "card.json").is_file():
            raise UserError(f"{rundir.path}: already complete ({o.epochs} epochs); nothing to resume")
    rundir.start(config)
    runs.barrier()
    if runs.is_main():
        print(cache_note(data, o.cache_mb), file=sys.stderr, flush=True)

    ckpt_config = {k: config[k] for k in ("kind", "arch", "input_size", "image_mean", "image_std", "target_names",
                                         "target_units", "target_mean", "target_std", "target_stats_source",
                                         "data", "data_format", "data_card_sha256", "seed", "toolkit_version",
                                         "command_started", "options", "baseline_val", "dtheta_head",
                                         "dtheta_classes")}
    ckpt_config["command"] = ckpt_config.pop("command_started")
    loss_fn = make_loss(o.dtheta_head, classes, data.target_mean, data.target_std, device)
    t_start = time.perf_counter()
    samples_done = 0
    ddp_model.train()
    for epoch in range(start_epoch, o.epochs + 1):
        sampler.set_epoch(epoch)
        train_ds.epoch = epoch
        batches = epoch_batches(sampler, per_rank, drop_last=True)
        loader = iterate_batches(train_ds, batches, workers=o.workers, pin=cuda)
        bar = runs.progress_bar(steps_per_epoch * o.batch_size, f"epoch {epoch}/{o.epochs}")
        t0 = time.perf_counter()
        loss_sum, n_batches = 0.0, 0
        for x, z in loader:
            x = _normalise(x.to(device, non_blocking=True), channels_last)
            z = z.to(device, non_blocking=True)
            with autocast():
                out = ddp_model(x)
            loss = loss_fn(out.float(), z)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            sched.step()
            step += 1
            lv = float(loss.detach())
            loss_sum += lv
            n_batches += 1
            bar.update(o.batch_size)
            bar.set_postfix(loss=f"{lv:.3f}", refresh=False)
        bar.close()
        train_loss = runs.all_reduce_mean(loss_sum / max(1, n_batches))
        secs = time.perf_counter() - t0
        samples_done += n_batches * o.batch_size
        vs = _evaluate(model, val_ds, device, max(per_rank, 64), data.target_mean, data.target_std,
                       channels_last, autocast, head=o.dtheta_head, classes=classes)
        mse_per = vs.sse / vs.n
        mae = vs.sae / vs.n
        row = {
            "epoch": epoch, "step": step, "lr": float(sched.get_last_lr()[0]), "train_loss": float(train_loss),
            "val_loss": (float(mse_per.mean()) if o.dtheta_head == "mse"
                         else (float(mse_per[0] + mse_per[1]) + vs.ce / vs.n) / 3),
            "val_mse": float(mse_per.mean()), "val_mse_dx": float(mse_per[0]), "val_mse_dy": float(mse_per[1]),
            "val_mse_dtheta": float(mse_per[2]), "baseline_val_mse": base["mse"],
            "val_mae_dx_m": float(mae[0]), "val_mae_dy_m": float(mae[1]),
            "val_mae_dtheta_deg": float(np.degrees(mae[2])),
            "baseline_mae_dx_m": base["mae_dx_m"], "baseline_mae_dy_m": base["mae_dy_m"],
            "baseline_mae_dtheta_deg": base["mae_dtheta_deg"],
            "gain_dx": 1 - float(mae[0]) / base["mae_dx_m"] if base["mae_dx_m"] else 0.0,
            "gain_dy": 1 - float(mae[1]) / base["mae_dy_m"] if base["mae_dy_m"] else 0.0,
            "gain_dtheta": 1 - float(np.degrees(mae[2])) / base["mae_dtheta_deg"] if base["mae_dtheta_deg"] else 0.0,
            "val_dtheta_acc": vs.hits / vs.n if classes is not None else None,
            "baseline_dtheta_acc": base.get("dtheta_acc"),
            "val_pred_distance_m": vs.dist / vs.n,
            "train_seconds": round(secs, 3),
            "train_samples_per_s": round(n_batches * o.batch_size / max(secs, 1e-9), 2),
        }
        if rundir.writer:
            if row["val_loss"] < best.get("val_loss", best["val_mse"]):  # the training objective on val
                best = {"val_loss": row["val_loss"], "val_mse": row["val_mse"], "epoch": epoch}
                save_checkpoint(rundir.path, "best", model, dict(ckpt_config, epoch=epoch, val=row))
            save_checkpoint(rundir.path, "last", model, dict(ckpt_config, epoch=epoch, val=row))
            rundir.append_metrics(row)
            rundir.save_state(model=model, optimizer=opt, scheduler=sched, scaler=scaler, epoch=epoch, step=step,
                              extra={"best": best})
            print(f"epoch {epoch}/{o.epochs}: train loss {row['train_loss']:.4f}  val MSE {row['val_mse']:.4f} "
                  f"(mean baseline {base['mse']:.4f})  MAE dx {row['val_mae_dx_m']:.3f} m, "
                  f"dy {row['val_mae_dy_m']:.3f} m, "
                  f"dtheta {row['val_mae_dtheta_deg']:.1f} deg{_acc_text(row)}  "
                  f"({row['train_samples_per_s']:.0f} samples/s)",
                  file=sys.stderr, flush=True)
        _maybe_kill_for_test(epoch)
        runs.barrier()
    summary = _finish(rundir, o, config, data, model, val_ds, device, channels_last, autocast, best, base,
                      time.perf_counter() - t_start, samples_done)
    runs.ddp_cleanup()
    return summary


def _acc_text(row: dict) -> str:
    if not isinstance(row.get("val_dtheta_acc"), (int, float)) or not isinstance(row.get("baseline_dtheta_acc"),
                                                                                 (int, float)):
        return ""
    acc, major = 100 * row["val_dtheta_acc"], 100 * row["baseline_dtheta_acc"]
    return f", dtheta class accuracy {acc:.1f} % (majority {major:.1f} %)"


def cache_note(data: PairData, cache_mb: float) -> str:
    """One log line: how many images the cache holds and what the rest costs."""
    tr, va = data.train, data.val
    need = sum(len(sp) * sp.size[0] * sp.size[1] * 3 for sp in (tr, va)) / 2**20
    held = sum(sp.cached * sp.size[0] * sp.size[1] * 3 for sp in (tr, va)) / 2**20
    head = f"image cache: {tr.cached}/{len(tr)} train + {va.cached}/{len(va)} val pairs decoded in memory " \
           f"({held:.0f} MiB; --cache-mb {cache_mb:g})"
    if tr.cached == len(tr) and va.cached == len(va):
        return head
    return (f"{head}; the other {len(tr) - tr.cached + len(va) - va.cached} are decoded from PNG each time "
            f"they are used (slower; all of them need --cache-mb {math.ceil(need)})")


def _maybe_kill_for_test(epoch: int) -> None:
    """Test hook: IMAGINENAV_TEST_KILL_AFTER_EPOCH=e sends SIGKILL to this process after epoch e's state is saved
    (tests check that ``--resume`` after a kill -9 reaches the same weights)."""
    import os
    import signal

    v = os.environ.get("IMAGINENAV_TEST_KILL_AFTER_EPOCH")
    if v and int(v) == epoch and os.environ.get("IMAGINENAV_TEST_KILL_ARMED") == "1":
        os.kill(os.getpid(), signal.SIGKILL)


class _nullctx:
    def __enter__(self):
        return None

    def __exit__(self, *a):
        return False


def _finish(rundir, o, config, data, model, val_ds, device, channels_last, autocast, best, base, seconds, samples):
    import sys

    from imaginenav_data.cards import make_card
    from imaginenav_train import plots

    metrics = rundir.read_metrics() if rundir.writer else []
    summary = {"epochs": o.epochs, "best_epoch": best["epoch"], "best_val_mse": best["val_mse"],
               "best_val_loss": best.get("val_loss", best["val_mse"]),
               "final": metrics[-1] if metrics else None, "baseline_val": base,
               "session_seconds": round(seconds, 1), "session_samples": samples}
    if not rundir.writer:
        return summary
    plots.plot_curves(metrics, rundir.path / "loss_curves.png", title=f"Where2Imagine {rundir.path.name}")
    if o.examples:
        from imaginenav_train.inference import Where2ImaginePredictor

        # the best checkpoint through the agent's own inference path (main rank only: no collectives here)
        pred = Where2ImaginePredictor.from_checkpoint(rundir.path, device=device)
        k = min(o.examples, len(val_ds))
        pick = np.linspace(0, len(val_ds) - 1, k).round().astype(int) if k else []
        preds = pred.predict(np.stack([val_ds.decode(int(i)) for i in pick])) if k else []
        exs = [{"rgb": val_ds.split.images[i], "target": val_ds.split.targets[i], "pred": preds[j],
                "src_size": val_ds.split.src_size, "label": f"val #{i}"} for j, i in enumerate(pick)]
        plots.plot_waypoints(exs, rundir.path / "val_waypoints.png",
                             title=f"validation: true (yellow) vs predicted (cyan), best epoch {best['epoch']}")
        all_pred = _evaluate(pred.model, val_ds, device, 64, data.target_mean, data.target_std, channels_last,
                             autocast, reduce=False, head=o.dtheta_head, classes=config["dtheta_classes"]).preds
        plots.plot_scatter(val_ds.split.targets, all_pred, rundir.path / "val_scatter.png", mean=data.target_mean,
                           title=f"validation, best checkpoint (epoch {best['epoch']}): predicted vs true")
    card = make_card("where2imagine-run", config, metrics_final=summary["final"], best=best, baseline_val=base,
                     files=sorted(p.name for p in rundir.path.iterdir() if not p.name.startswith(".")),
                     privileged=False)
    rundir.finish(config, card)
    f = summary["final"]
    loss_text = "" if o.dtheta_head == "mse" else f"val loss {best.get('val_loss', best['val_mse']):.4f}, "
    print(f"trained {rundir.path}: {o.epochs} epochs, best {loss_text}val MSE {best['val_mse']:.4f} (epoch "
          f"{best['epoch']}; mean baseline {base['mse']:.4f}); last MAE dx {f['val_mae_dx_m']:.3f} m "
          f"(baseline {base['mae_dx_m']:.3f}), "
          f"dy {f['val_mae_dy_m']:.3f} m ({base['mae_dy_m']:.3f}), dtheta {f['val_mae_dtheta_deg']:.1f} deg "
          f"({base['mae_dtheta_deg']:.1f}){_acc_text(f)}", file=sys.stderr)
    return summary
