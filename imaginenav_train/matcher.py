"""The InsINav instance matcher: a metric embedding of object crops, trained from scratch on simulator crops.

Data: an instance-crops dataset (``imaginenav collect-instances``, :mod:`imaginenav_data.instances`):
square crops (RGB + the instance's mask) of every ObjectNav-category instance, cut from its goal
image and from views toward it. Crops are split by house (:func:`imaginenav_data.pairs.split_scenes`).

Network (``arch = "resnet-small"``, from scratch): a 4-channel input (RGB standardised, the mask as
0/1), a 3x3 stem of ``width`` channels at stride 2, four residual stages (``width``, 2x, 4x, 8x
channels; strides 1, 2, 2, 2; one basic block each), global average pooling and a linear layer to
``embedding_dim``, L2-normalised. With the defaults (width 16, 128-d, 64x64 crops) 0.32 M parameters:
measured on one busy CPU core, width 16 trains at ~150 crops/s and width 32 (1.3 M) at ~47.

Loss: the supervised contrastive loss (Khosla et al. 2020) over a batch, temperature
``temperature``: crops of the same instance (same house, same object id) attract, every other crop
repels — except the instance's identical twins (same house, category and ``look``: the chairs around one
table share their material variant), which are left out of the negatives since no appearance separates
them. Batches are built so that the negatives are hard: a batch takes whole groups (the instances
of one category in one house, e.g. the three chairs of a house), up to ``instances_per_group``
instances of a group and ``crops_per_instance`` crops of each (the goal crop first when the
instance has one and a coin says so). Augmentation: horizontal flips, a random resized crop (scale
0.8-1), mild brightness / contrast jitter (colour is much of an instance's identity: no hue
changes), and the mask eroded or dilated by a pixel (the agent's masks come from the segmenter,
not from ground truth). AdamW, warm-up then cosine, seeded, resumable.

Validation (held-out houses): every instance's goal crop against every view crop of its category in
its house (twins left out), by cosine similarity: ``val_auc`` (the same instance's views against the other
instances' views), ``val_recall_at_2fa`` (recall at the threshold that passes 2 % of the other
instances' views) and ``val_top1`` (for each view crop, whether its own instance's goal crop is the
most similar of the house's goal crops of that category).

This module imports ``imaginenav_data`` and the shared training plumbing, never the simulator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError

KIND = "matcher"
ARCHS = ("resnet-small",)
RGB_MEAN = (0.5, 0.5, 0.5)
RGB_STD = (0.25, 0.25, 0.25)
FA_TARGET = 0.02


# ------------------------------------------------------------------ model


def build_matcher(config: dict):
    """The embedding network for a config (the checkpoint loader's builder for kind ``matcher``)."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    arch = config.get("arch", "resnet-small")
    if arch not in ARCHS:
        raise UserError(f"arch {arch!r}: choose {' or '.join(ARCHS)}")
    w = int(config.get("width", 16))
    dim = int(config.get("embedding_dim", 128))
    size = int(config.get("input_size", 64))
    if not 8 <= w <= 256 or not 8 <= dim <= 1024 or not 16 <= size <= 256:
        raise UserError(f"matcher width {w} / embedding_dim {dim} / input_size {size}: out of range")

    class Block(nn.Module):
        def __init__(self, i, o, stride):
            super().__init__()
            self.c1 = nn.Conv2d(i, o, 3, stride, 1, bias=False)
            self.b1 = nn.BatchNorm2d(o)
            self.c2 = nn.Conv2d(o, o, 3, 1, 1, bias=False)
            self.b2 = nn.BatchNorm2d(o)
            self.skip = (nn.Sequential(nn.Conv2d(i, o, 1, stride, bias=False), nn.BatchNorm2d(o))
                         if stride != 1 or i != o else nn.Identity())

        def forward(self, x):
            y = F.relu(self.b1(self.c1(x)), inplace=True)
            return F.relu(self.b2(self.c2(y)) + self.skip(x), inplace=True)

    class Matcher(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = nn.Sequential(nn.Conv2d(4, w, 3, 2, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
            self.stages = nn.Sequential(Block(w, w, 1), Block(w, 2 * w, 2), Block(2 * w, 4 * w, 2),
                                        Block(4 * w, 8 * w, 2))
            self.head = nn.Linear(8 * w, dim)
            self.register_buffer("mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("std", torch.tensor(RGB_STD).view(1, 3, 1, 1), persistent=False)
            self.input_size, self.embedding_dim = size, dim

        def forward(self, rgb, mask):
            """rgb (B, 3, S, S) uint8 or float in [0, 1]; mask (B, 1, S, S) 0/1. Returns (B, D) unit vectors."""
            x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
            x = torch.cat([(x - self.mean) / self.std, mask.float()], 1)
            z = self.stages(self.stem(x)).mean(dim=(2, 3))
            return F.normalize(self.head(z), dim=1)

    return Matcher()


# ------------------------------------------------------------------ data


@dataclasses.dataclass
class CropData:
    rgb: np.ndarray  # (N, S, S, 3) uint8
    mask: np.ndarray  # (N, S, S) uint8 0/1
    instance: np.ndarray  # (N,) int64: one id per (scene, object)
    group: np.ndarray  # (N,) int64: one id per (scene, category)
    is_goal: np.ndarray  # (N,) bool
    scene_ids: list
    categories: list
    source: dict
    look: np.ndarray | None = None  # (N,) int64: one id per (scene, category, look); twins share it

    def subset(self, idx) -> "CropData":
        idx = np.asarray(idx, np.int64)
        return CropData(self.rgb[idx], self.mask[idx], self.instance[idx], self.group[idx], self.is_goal[idx],
                        [self.scene_ids[i] for i in idx], [self.categories[i] for i in idx], self.source,
                        None if self.look is None else self.look[idx])

    def looks(self) -> np.ndarray:
        """The look ids (each instance its own when the dataset records no look)."""
        return self.instance if self.look is None else self.look

    def __len__(self) -> int:
        return len(self.instance)


def _resize(rgb, mask, size):
    import cv2

    if rgb.shape[1] == size:
        return rgb, mask
    r = np.stack([cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA) for x in rgb])
    m = np.stack([cv2.resize(x, (size, size), interpolation=cv2.INTER_NEAREST) for x in mask])
    return r, m


def load_crop_data(path, size: int, progress: bool = False) -> CropData:
    from imaginenav_data.instances import load_crops

    d = load_crops(path, progress=progress)
    rgb, mask = _resize(d["rgb"], d["mask"], size)
    keys = [f"{s}#{o}" for s, o in zip(d["scene_id"], d["object_id"])]
    gkeys = [f"{s}#{c}" for s, c in zip(d["scene_id"], d["category"])]
    lkeys = [f"{g}#{lk}" for g, lk in zip(gkeys, d["look"])]
    inst = np.unique(keys, return_inverse=True)[1].astype(np.int64)
    grp = np.unique(gkeys, return_inverse=True)[1].astype(np.int64)
    look = np.unique(lkeys, return_inverse=True)[1].astype(np.int64)
    card = Path(d["file"]).parent / "card.json"
    digest = hashlib.sha256(card.read_bytes()).hexdigest() if card.is_file() else None
    src = {"path": str(path), "crops": len(keys), "card_sha256": digest}
    return CropData(rgb, mask.astype(np.uint8), inst, grp, np.array([s == "goal" for s in d["source"]]),
                    d["scene_id"], d["category"], src, look)


# ------------------------------------------------------------------ the runner the agent / eval use


class MatcherRunner:
    """A trained matcher: ``embed(rgb_crops, mask_crops)`` -> (N, D) float32 unit vectors (one forward pass)."""

    def __init__(self, model, config: dict, device="cpu"):
        import torch

        self.torch = torch
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = dict(config)
        self.input_size = int(config["input_size"])
        self.crop_size = int(config.get("crop_size", self.input_size))
        self.crop_margin = float(config.get("crop_margin", 0.15))

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "MatcherRunner":
        from imaginenav_train.checkpoints import load_checkpoint

        model, config = load_checkpoint(path, kind=KIND, device=device)
        return cls(model, config, device=device)

    def embed(self, rgb, mask) -> np.ndarray:
        torch = self.torch
        rgb = np.asarray(rgb, np.uint8)
        mask = np.asarray(mask)
        if rgb.ndim == 3:
            rgb, mask = rgb[None], mask[None]
        if len(rgb) == 0:
            return np.zeros((0, self.model.embedding_dim), np.float32)
        rgb, mask = _resize(rgb, (mask > 0).astype(np.uint8), self.input_size)
        with torch.inference_mode():
            rt = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device).permute(0, 3, 1, 2)
            mt = torch.from_numpy(np.ascontiguousarray(mask)).to(self.device)[:, None]
            return self.model(rt, mt).float().cpu().numpy()


# ------------------------------------------------------------------ training


@dataclasses.dataclass
class MatcherTrainOptions:
    arch: str = "resnet-small"
    width: int = 16
    embedding_dim: int = 128
    input_size: int = 64
    epochs: int = 10
    batch_size: int = 64
    instances_per_group: int = 4
    crops_per_instance: int = 2
    temperature: float = 0.1
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_epochs: float = 0.5
    val_fraction: float = 0.1
    seed: int = 0
    augment: bool = True

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise UserError(f"--arch {self.arch!r}: choose {' or '.join(ARCHS)}")
        if not 8 <= self.width <= 256:
            raise UserError(f"--width {self.width}: choose 8..256 channels")
        if not 8 <= self.embedding_dim <= 1024:
            raise UserError(f"--embedding-dim {self.embedding_dim}: choose 8..1024")
        if not 16 <= self.input_size <= 256:
            raise UserError(f"--input-size {self.input_size}: choose 16..256 pixels")
        if self.epochs < 1:
            raise UserError(f"--epochs {self.epochs}: must be at least 1")
        if self.batch_size < 4:
            raise UserError(f"--batch-size {self.batch_size}: must be at least 4 (pairs of crops)")
        if self.instances_per_group < 1 or self.crops_per_instance < 2:
            raise UserError("--instances-per-group must be >= 1 and --crops-per-instance >= 2")
        if not (math.isfinite(self.temperature) and 0 < self.temperature <= 1):
            raise UserError(f"--temperature {self.temperature}: must be in (0, 1]")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"--lr {self.lr}: must be a positive number")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise UserError(f"--weight-decay {self.weight_decay}: must be >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise UserError(f"--val-fraction {self.val_fraction}: must be in [0, 1)")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")
        if not (math.isfinite(self.warmup_epochs) and self.warmup_epochs >= 0):
            raise UserError(f"--warmup {self.warmup_epochs}: must be >= 0")


def _lr_at(cfg, step: int, total: int, per_epoch: int) -> float:
    warm = int(cfg.warmup_epochs * per_epoch)
    if step < warm:
        return cfg.lr * (0.1 + 0.9 * step / max(warm, 1))
    t = (step - warm) / max(total - warm, 1)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0))))


def epoch_batches(data: CropData, cfg: MatcherTrainOptions, rng) -> list[np.ndarray]:
    """One epoch of batches (see the module docstring): about ``len(data)`` crops in all, seeded by ``rng``."""
    by_inst: dict[int, np.ndarray] = {}
    for i, k in enumerate(data.instance):
        by_inst.setdefault(int(k), []).append(i)
    by_inst = {k: np.asarray(v) for k, v in by_inst.items() if len(v) >= 2}
    if not by_inst:
        raise UserError("the training crops have no instance with two crops or more (record more views)")
    groups: dict[int, list[int]] = {}
    for k, v in by_inst.items():
        groups.setdefault(int(data.group[v[0]]), []).append(k)
    gkeys = np.array(sorted(groups))
    batches, used = [], 0
    while used < len(data):
        batch: list[int] = []
        for g in rng.permutation(gkeys):
            insts = np.asarray(groups[int(g)])
            for k in rng.permutation(insts)[:cfg.instances_per_group]:
                idx = by_inst[int(k)]
                goal = idx[data.is_goal[idx]]
                take = rng.permutation(idx)[:cfg.crops_per_instance]
                if len(goal) and goal[0] not in take and rng.random() < 0.5:
                    take = np.concatenate([goal[:1], take[:cfg.crops_per_instance - 1]])
                batch += [int(i) for i in take]
            if len(batch) >= cfg.batch_size:
                break
        batches.append(np.asarray(batch, np.int64))
        used += len(batch)
    return batches


def _augment(rgb, mask, rng):
    """Flips, a random resized crop (scale 0.8-1), brightness / contrast jitter, the mask grown or shrunk a pixel."""
    import cv2

    n, s = rgb.shape[:2]
    r_out, m_out = np.empty_like(rgb), np.empty_like(mask)
    kernel = np.ones((3, 3), np.uint8)
    for i in range(n):
        r, m = rgb[i], mask[i]
        if rng.random() < 0.5:
            r, m = r[:, ::-1], m[:, ::-1]
        scale = rng.uniform(0.8, 1.0)
        side = max(8, int(round(s * scale)))
        y0, x0 = rng.integers(0, s - side + 1, 2)
        r = cv2.resize(np.ascontiguousarray(r[y0:y0 + side, x0:x0 + side]), (s, s), interpolation=cv2.INTER_LINEAR)
        m = cv2.resize(np.ascontiguousarray(m[y0:y0 + side, x0:x0 + side]), (s, s), interpolation=cv2.INTER_NEAREST)
        u = rng.random()
        if u < 0.25:
            m = cv2.erode(m, kernel)
        elif u < 0.5:
            m = cv2.dilate(m, kernel)
        r_out[i], m_out[i] = r, m
    gain = rng.uniform(0.85, 1.15, (n, 1, 1, 1))
    bias = rng.uniform(-0.05, 0.05, (n, 1, 1, 1)) * 255.0
    mean = r_out.reshape(n, -1).mean(1).reshape(n, 1, 1, 1)
    r_out = np.clip((r_out - mean) * gain + mean + bias, 0, 255).astype(np.uint8)
    return r_out, m_out


def _tensors(rgb, mask, device):
    import torch

    rt = torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(0, 3, 1, 2)
    mt = torch.from_numpy(np.ascontiguousarray(mask)).to(device)[:, None]
    return rt, mt


def supcon_loss(z, labels, temperature: float, looks=None):
    """The supervised contrastive loss of unit vectors ``z`` (B, D) with integer ``labels`` (B,). With ``looks``
    (B,), other instances of the same look (identical twins) are left out of the negatives: no appearance can
    push them apart."""
    import torch

    sim = z @ z.t() / temperature
    b = z.shape[0]
    eye = torch.eye(b, dtype=torch.bool, device=z.device)
    pos = (labels[:, None] == labels[None, :]) & ~eye
    drop = eye if looks is None else eye | ((looks[:, None] == looks[None, :]) & ~pos)
    sim = sim.masked_fill(drop, -1e9)
    logp = sim - torch.logsumexp(sim, dim=1, keepdim=True)
    n_pos = pos.sum(1)
    keep = n_pos > 0
    loss = -(logp * pos).sum(1)[keep] / n_pos[keep]
    return loss.mean()


def embed_all(model, data: CropData, device, batch: int = 256) -> np.ndarray:
    import torch

    out = []
    model.eval()
    with torch.no_grad():
        for b0 in range(0, len(data), batch):
            rt, mt = _tensors(data.rgb[b0:b0 + batch], data.mask[b0:b0 + batch], device)
            out.append(model(rt, mt).float().cpu().numpy())
    model.train()
    return np.concatenate(out) if out else np.zeros((0, 1), np.float32)


def verification(z: np.ndarray, data: CropData, fa_target: float = FA_TARGET) -> dict:
    """Goal crop vs the views of its category in its house (see the module docstring): AUC, recall at
    ``fa_target`` false alarms, top-1 accuracy, and the threshold. Identical twins (another instance of the same
    look) are neither positives nor negatives."""
    pos, neg = [], []
    top1 = []
    looks = data.looks()
    goals = np.flatnonzero(data.is_goal)
    by_group: dict[int, list[int]] = {}
    for g in goals:
        by_group.setdefault(int(data.group[g]), []).append(int(g))
    for g, gl in by_group.items():
        views = np.flatnonzero((data.group == g) & ~data.is_goal)
        if not len(views):
            continue
        s = z[views] @ z[np.asarray(gl)].T  # (views, goals)
        ginst = data.instance[np.asarray(gl)]
        glook = looks[np.asarray(gl)]
        for j, vi in enumerate(views):
            same = ginst == data.instance[vi]
            other = glook != looks[vi]
            pos += list(s[j][same])
            neg += list(s[j][other])
            if same.any() and other.any():
                cand = same | other
                top1.append(bool(ginst[cand][int(np.argmax(s[j][cand]))] == data.instance[vi]))
    pos, neg = np.asarray(pos), np.asarray(neg)
    res = {"positives": int(len(pos)), "negatives": int(len(neg)), "auc": math.nan, "recall_at_fa": math.nan,
           "threshold": math.nan, "top1": float(np.mean(top1)) if top1 else math.nan}
    if len(pos) and len(neg):
        order = np.argsort(np.concatenate([pos, neg]), kind="stable")
        ranks = np.empty(len(order))
        ranks[order] = np.arange(1, len(order) + 1)
        res["auc"] = float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))
        thr = float(np.quantile(neg, 1.0 - fa_target))
        res["threshold"] = thr
        res["recall_at_fa"] = float(np.mean(pos > thr))
    return res


def train_matcher(data_path, out, cfg: MatcherTrainOptions, *, device: str = "auto", resume: bool = False,
                  overwrite: bool = False, progress: bool = True, command: dict | None = None,
                  epochs_override: int | None = None, stop_after_epochs: int | None = None, log=print) -> dict:
    """Train the matcher into the run folder ``out``; returns a summary (``run_dir``, ``history``, ...)."""
    import torch

    from imaginenav_data.instances import CROP_MARGIN
    from imaginenav_data.pairs import split_scenes
    from imaginenav_train import runs
    from imaginenav_train.checkpoints import save_checkpoint

    run = runs.RunDir(out, overwrite=overwrite, resume=resume)
    if resume:
        stored = run.read_config()
        if stored.get("kind") != KIND:
            raise UserError(f"{out}: is a {stored.get('kind')!r} run, not a {KIND} one")
        try:
            cfg = MatcherTrainOptions(**{**(stored.get("train") or {}),
                                         **({"epochs": epochs_override} if epochs_override else {})})
        except TypeError as exc:
            raise UserError(f"{Path(out) / 'config.json'}: bad training options ({exc})") from None
        data_path = data_path or (stored.get("data") or {}).get("path")
    cfg.validate()
    if not data_path:
        raise UserError("--data: give the instance-crops dataset (imaginenav collect-instances)")
    dev = runs.resolve_device(device)
    runs.seed_everything(cfg.seed)
    data = load_crop_data(data_path, cfg.input_size, progress=progress)
    train_scenes, val_scenes = split_scenes(data.scene_ids, cfg.val_fraction, cfg.seed)
    vset = set(val_scenes)
    tr_idx = np.array([i for i, s in enumerate(data.scene_ids) if s not in vset], np.int64)
    va_idx = np.array([i for i, s in enumerate(data.scene_ids) if s in vset], np.int64)
    if len(tr_idx) < 4:
        raise UserError(f"{data_path}: fewer than 4 training crops after the validation split")
    train, val = data.subset(tr_idx), (data.subset(va_idx) if len(va_idx) else None)
    from imaginenav_data.instances import read_crops_meta

    rec = read_crops_meta(data_path)["meta"].get("config") or {}
    crop_size = int(rec.get("crop_size", data.rgb.shape[1]))
    model_cfg = {"kind": KIND, "arch": cfg.arch, "width": cfg.width, "embedding_dim": cfg.embedding_dim,
                 "input_size": cfg.input_size, "crop_size": crop_size,
                 "crop_margin": float(rec.get("margin", CROP_MARGIN)),
                 "frame_size": int(rec["size"]) if rec.get("size") else None,
                 "inputs": "rgb + instance mask", "rgb_mean": list(RGB_MEAN), "rgb_std": list(RGB_STD)}
    model = build_matcher(model_cfg).to(dev)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    config = {**model_cfg, "train": dataclasses.asdict(cfg), "data": data.source,
              "data_summary": {"crops": len(data), "scenes": len(set(data.scene_ids)),
                               "instances": int(len(np.unique(data.instance))),
                               "goal_crops": int(data.is_goal.sum())},
              "split": {"train_crops": len(tr_idx), "val_crops": len(va_idx), "val_scenes": val_scenes[:50]},
              "parameters": int(sum(p.numel() for p in model.parameters())), "device": str(dev), **(command or {})}
    start_epoch, step, best = 0, 0, -math.inf
    if resume:
        st = run.load_state(model=model, optimizer=optimizer)
        start_epoch, step = int(st["epoch"]), int(st["step"])
        best = float(st["extra"].get("best", -math.inf))
        run.truncate_metrics(start_epoch)
    run.start(config)
    history = run.read_metrics() if resume else []
    per_epoch = len(epoch_batches(train, cfg, np.random.default_rng([cfg.seed, 0, 0xA7C])))
    total = per_epoch * cfg.epochs
    t_run = time.perf_counter()
    model.train()
    lr = cfg.lr
    for epoch in range(start_epoch, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch, 0xA7C])
        batches = epoch_batches(train, cfg, rng)
        bar = runs.progress_bar(sum(len(b) for b in batches), f"matcher {epoch + 1}/{cfg.epochs}",
                                enabled=bool(progress))
        tl = tw = 0.0
        t0 = time.perf_counter()
        for b in batches:
            lr = _lr_at(cfg, step, total, per_epoch)
            for g in optimizer.param_groups:
                g["lr"] = lr
            rgb, mask = train.rgb[b], train.mask[b]
            if cfg.augment:
                rgb, mask = _augment(rgb, mask, rng)
            rt, mt = _tensors(rgb, mask, dev)
            labels = torch.from_numpy(train.instance[b]).to(dev)
            looks = torch.from_numpy(train.looks()[b]).to(dev)
            loss = supcon_loss(model(rt, mt), labels, cfg.temperature, looks)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            tl += float(loss.detach()) * len(b)
            tw += len(b)
            bar.update(len(b))
            bar.set_postfix(loss=f"{tl / tw:.3f}")
        bar.close()
        secs = time.perf_counter() - t0
        row = {"epoch": epoch + 1, "lr": lr, "train_loss": tl / max(tw, 1), "val_auc": math.nan,
               "val_recall_at_2fa": math.nan, "val_top1": math.nan, "val_threshold": math.nan,
               "samples_per_s": tw / max(secs, 1e-9), "seconds": secs}
        if val is not None:
            v = verification(embed_all(model, val, dev), val)
            row.update(val_auc=v["auc"], val_recall_at_2fa=v["recall_at_fa"], val_top1=v["top1"],
                       val_threshold=v["threshold"])
        history.append(row)
        score = row["val_auc"] if val is not None and math.isfinite(row["val_auc"]) else -row["train_loss"]
        run.append_metrics(row)
        save_checkpoint(run.path, "last", model, config)
        if score > best:
            best = score
            save_checkpoint(run.path, "best", model, config)
        run.save_state(model=model, optimizer=optimizer, epoch=epoch + 1, step=step, extra={"best": best})
        log(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['train_loss']:.4f}"
            + (f", val AUC {row['val_auc']:.3f}, recall at 2 % FA {row['val_recall_at_2fa']:.3f}, top-1 "
               f"{row['val_top1']:.3f}" if val is not None else "")
            + f", {row['samples_per_s']:.1f} samples/s")
        if stop_after_epochs is not None and epoch + 1 - start_epoch >= stop_after_epochs and epoch + 1 < cfg.epochs:
            run.close()
            return {"interrupted_after_epoch": epoch + 1, "run": str(run.path), "config": config}
    return {"epochs": cfg.epochs, "seconds": round(time.perf_counter() - t_run, 2), "best_score": best,
            "history": history, "run": str(run.path), "config": config, "run_dir": run, "val": val,
            "model": model, "device": dev}


def plot_curves(path, history: list[dict]) -> None:
    from imaginenav_train.plots import plot_class_curves

    plot_class_curves(history, path, held_out="held-out houses",
                      right=[("val_auc", "AUC, same instance vs same-category others"),
                             ("val_recall_at_2fa", "recall at 2 % false alarms"), ("val_top1", "top-1")],
                      title="instance matcher (held-out houses of the crops dataset)", metadata={"Software": None},
                      loss_label="supervised contrastive loss")


def similarity_panel(path, model, val: CropData, device, n: int = 6) -> None:
    """Rows: a goal crop, then the views of its category in its house, most similar first, each framed green
    (same instance) or red (another), with the cosine similarity written under it."""
    import cv2

    goals = np.flatnonzero(val.is_goal)
    rows = []
    z = embed_all(model, val, device)
    seen_groups = set()
    for g in goals:
        grp = int(val.group[g])
        views = np.flatnonzero((val.group == grp) & ~val.is_goal)
        if grp in seen_groups or len(np.unique(val.instance[views])) < 2:
            continue
        seen_groups.add(grp)
        s = z[views] @ z[g]
        order = views[np.argsort(-s)][:7]
        tiles = [cv2.copyMakeBorder(val.rgb[g], 3, 14, 3, 3, cv2.BORDER_CONSTANT, value=(255, 255, 255))]
        for v, sv in zip(order, np.sort(s)[::-1][:7]):
            col = (0, 170, 0) if val.instance[v] == val.instance[g] else (200, 0, 0)
            t = cv2.copyMakeBorder(val.rgb[v], 3, 14, 3, 3, cv2.BORDER_CONSTANT, value=col)
            cv2.putText(t, f"{sv:.2f}", (4, t.shape[0] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
            tiles.append(t)
        tiles += [np.zeros_like(tiles[0])] * (8 - len(tiles))
        rows.append(np.concatenate(tiles, axis=1))
        if len(rows) >= n:
            break
    if rows:
        cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def finish_run(res: dict, log=print) -> dict:
    """After the last epoch: curves, the similarity panel, the card; marks the run complete."""
    from imaginenav_data.cards import make_card

    run, config, history = res["run_dir"], res["config"], res["history"]
    files = ["config.json", "metrics.csv", "best.safetensors", "best.json", "last.safetensors", "last.json"]
    plot_curves(run.path / "loss_curves.png", history)
    files.append("loss_curves.png")
    val = res.get("val")
    if val is not None and len(val):
        similarity_panel(run.path / "val_matches.png", res["model"], val, res["device"])
        if (run.path / "val_matches.png").is_file():
            files.append("val_matches.png")
    final = history[-1]
    card = make_card("matcher-run", config=config.get("train", {}), data=config.get("data"),
                     data_summary=config.get("data_summary"), split=config.get("split"), final_epoch=final,
                     parameters=config.get("parameters"),
                     best_val_auc=res["best_score"] if res["best_score"] > -math.inf else None,
                     seconds_this_process=res["seconds"], files=files + ["card.json"])
    run.finish(config, card)
    line = f"matcher: {len(history)} epochs, train loss {final['train_loss']:.4f}"
    if math.isfinite(final["val_auc"]):
        line += (f", val AUC {final['val_auc']:.3f}, recall at 2 % FA {final['val_recall_at_2fa']:.3f}, "
                 f"top-1 {final['val_top1']:.3f}")
    log(f"{line} -> {run.path}")
    return card
