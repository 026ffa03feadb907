"""The PointNav policy: depth + point goal + previous action -> CNN + GRU -> STOP/FORWARD/LEFT/RIGHT.

The low-level controller that drives to each imagined waypoint, learnt by behaviour cloning from
``collect-demos --demonstrator shortest-path --task pointnav --noise p`` (DART-style: the expert's
label is recorded at every visited state while, with probability p, a random action is executed).

Inputs per step (habitat-baselines' PointNav design, scaled for a CPU):

* depth: the simulator's z-depth in metres, clipped to the sensor range 0.5-5 m, area-downscaled
  to ``depth_size`` x ``depth_size`` (64 by default), scaled to [0, 1] and quantised to 8 bits
  (training data and :class:`PointNavRunner` go through the same :func:`preprocess_depth`);
* the point goal in the agent's current frame, ``(dx right, dy forward)`` metres (from GPS+compass),
  encoded as ``rho / 4`` (clipped at 2), ``cos phi``, ``sin phi`` (``phi`` = bearing, +left) and
  ``exp(-rho / 0.25)`` (resolution near the goal, where STOP is decided);
* the previous action actually executed (an embedding; a start token at t = 0).

Output: logits over the action codes 0..3 of :mod:`imaginenav_data.schema`
(STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT).

Training (:func:`train_pointnav`): sequences of whole episodes, truncated back-propagation through
time over windows of ``bptt`` steps (the GRU state is carried, detached, from one window to the
next), class-weighted cross-entropy so the one STOP per episode is learnt, a mirror augmentation
(depth flipped left-right, goal bearing negated, LEFT and RIGHT swapped in labels and previous
actions), AdamW with a cosine schedule, seeded deterministic order, resumable after an
interruption, DistributedDataParallel under ``torchrun``.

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
from imaginenav_data.schema import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

KIND = "pointnav"
NUM_OUTPUTS = 4  # STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT (the schema's codes 0..3)
START_TOKEN = 4  # "no previous action" (the first step of an episode)
GOAL_FEATURES = 4
DEPTH_MIN, DEPTH_MAX = 0.5, 5.0
# mirror augmentation: LEFT <-> RIGHT, everything else (incl. the start token) unchanged
MIRROR_ACTION = np.array([STOP, MOVE_FORWARD, TURN_RIGHT, TURN_LEFT, START_TOKEN], np.int64)

DEFAULT_MODEL = {
    "kind": KIND,
    "depth_size": 64,
    "channels": [8, 16, 32, 32],
    "feature_dim": 128,
    "goal_embed": 32,
    "action_embed": 16,
    "hidden": 128,
}


# ------------------------------------------------------------------ inputs


def preprocess_depth(depth, size: int) -> np.ndarray:
    """Depth (H, W) or (T, H, W) float metres -> uint8 (…, size, size): clip 0.5-5 m, area resize, 0-255."""
    import cv2

    d = np.asarray(depth, np.float32)
    single = d.ndim == 2
    if single:
        d = d[None]
    if d.ndim != 3:
        raise ValueError(f"depth must be (H, W) or (T, H, W), got shape {d.shape}")
    d = np.nan_to_num(d, nan=DEPTH_MAX, posinf=DEPTH_MAX, neginf=DEPTH_MIN)
    d = np.clip(d, DEPTH_MIN, DEPTH_MAX)
    out = np.empty((len(d), size, size), np.uint8)
    for i, frame in enumerate(d):
        if frame.shape != (size, size):
            frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
        out[i] = np.rint((frame - DEPTH_MIN) * (255.0 / (DEPTH_MAX - DEPTH_MIN))).clip(0, 255).astype(np.uint8)
    return out[0] if single else out


def goal_features(goal_rel) -> np.ndarray:
    """(…, 2) goal (dx right, dy forward) metres in the agent's frame -> (…, 4) float32 features."""
    g = np.asarray(goal_rel, np.float64)
    dx, dy = g[..., 0], g[..., 1]
    rho = np.hypot(dx, dy)
    phi = np.arctan2(-dx, dy)  # bearing, positive to the left (like a left turn)
    cos = np.where(rho > 1e-6, np.cos(phi), 1.0)
    sin = np.where(rho > 1e-6, np.sin(phi), 0.0)
    return np.stack([np.minimum(rho / 4.0, 2.0), cos, sin, np.exp(-rho / 0.25)], -1).astype(np.float32)


def goal_in_frame(poses, goal_xy) -> np.ndarray:
    """(T, 3) floor-frame poses and a floor-frame goal point -> (T, 2) (dx right, dy forward)."""
    from imaginenav_data.poses import relative_pose

    p = np.asarray(poses, np.float64)
    g = np.zeros_like(p)
    g[:, 0], g[:, 1] = goal_xy[0], goal_xy[1]
    return relative_pose(p, g)[:, :2]


# ------------------------------------------------------------------ model


def _torch():
    import torch

    return torch


def build_policy(config: dict):
    """The policy network for a config (the checkpoint loader's builder for kind ``pointnav``)."""
    import torch
    from torch import nn

    cfg = {**DEFAULT_MODEL, **{k: v for k, v in (config or {}).items() if k in DEFAULT_MODEL}}
    size = int(cfg["depth_size"])
    if size < 16:
        raise UserError(f"depth_size {size}: the policy needs at least 16 pixels")

    class PointNavPolicy(nn.Module):
        def __init__(self):
            super().__init__()
            layers, c_in = [], 1
            for i, c in enumerate(cfg["channels"]):
                k = 5 if i == 0 else 3
                layers += [nn.Conv2d(c_in, int(c), k, stride=2, padding=k // 2), nn.ReLU(inplace=True)]
                c_in = int(c)
            self.cnn = nn.Sequential(*layers, nn.Flatten())
            with torch.no_grad():
                n = self.cnn(torch.zeros(1, 1, size, size)).shape[1]
            self.visual = nn.Sequential(nn.Linear(n, int(cfg["feature_dim"])), nn.ReLU(inplace=True))
            self.goal = nn.Sequential(nn.Linear(GOAL_FEATURES, int(cfg["goal_embed"])), nn.ReLU(inplace=True))
            self.prev = nn.Embedding(NUM_OUTPUTS + 1, int(cfg["action_embed"]))
            d = int(cfg["feature_dim"]) + int(cfg["goal_embed"]) + int(cfg["action_embed"])
            self.gru = nn.GRU(d, int(cfg["hidden"]), batch_first=True)
            self.head = nn.Linear(int(cfg["hidden"]) + int(cfg["goal_embed"]), NUM_OUTPUTS)
            self.depth_size = size
            self.hidden_size = int(cfg["hidden"])

        def forward(self, depth, goal, prev, h=None):
            """depth (B, T, S, S) uint8 or float in [0, 1]; goal (B, T, 4); prev (B, T) long; h (1, B, H).

            Returns logits (B, T, 4) and the GRU state."""
            b, t = depth.shape[:2]
            x = depth.reshape(b * t, 1, self.depth_size, self.depth_size)
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            v = self.visual(self.cnn(x)).reshape(b, t, -1)
            g = self.goal(goal.float())
            a = self.prev(prev.long())
            out, h = self.gru(torch.cat([v, g, a], -1), h)
            return self.head(torch.cat([out, g], -1)), h

    model = PointNavPolicy()
    model.policy_config = {k: cfg[k] for k in DEFAULT_MODEL}
    return model


# ------------------------------------------------------------------ the runner the agent uses


class PointNavRunner:
    """Stateful closed-loop controller around a trained policy.

        runner = PointNavRunner.from_checkpoint("runs/pointnav-pipeline")
        runner.reset()                               # new episode / new waypoint sequence
        action = runner.act(depth, (dx, dy))         # schema code: STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT

    ``depth``: (H, W) float32 metres, the simulator's z-depth clipped to 0.5-5 m (any size; it is
    area-downscaled like the training data). ``goal_rel``: the goal in the agent's CURRENT frame,
    (dx right, dy forward) metres. The runner feeds its own previous action back; if the caller
    executes something else (e.g. overrides a STOP), tell it with ``override_last_action``.
    """

    def __init__(self, model, config: dict, device="cpu"):
        import torch

        self.torch = torch
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = dict(config)
        self.depth_size = int(self.config.get("depth_size", DEFAULT_MODEL["depth_size"]))
        self.last_probs: np.ndarray | None = None
        self.reset()

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "PointNavRunner":
        from imaginenav_train.checkpoints import load_checkpoint

        model, config = load_checkpoint(path, kind=KIND, device=device)
        return cls(model, config, device=device)

    def reset(self) -> None:
        self.hidden = None
        self.prev_action = START_TOKEN
        self.steps = 0

    def override_last_action(self, action: int) -> None:
        if int(action) not in (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
            raise ValueError(f"action {action}: the policy knows STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT only")
        self.prev_action = int(action)

    def act(self, depth, goal_rel) -> int:
        torch = self.torch
        d = np.asarray(depth, np.float32)
        if d.ndim == 3 and d.shape[-1] == 1:
            d = d[..., 0]
        if d.ndim != 2:
            raise ValueError(f"depth must be (H, W) metres, got shape {d.shape}")
        g = np.asarray(goal_rel, np.float64).reshape(-1)
        if g.shape != (2,) or not np.isfinite(g).all():
            raise ValueError(f"goal_rel must be 2 finite numbers (dx right, dy forward), got {g.tolist()}")
        with torch.inference_mode():
            dt = torch.from_numpy(preprocess_depth(d, self.depth_size)).to(self.device)[None, None]
            gt = torch.from_numpy(goal_features(g)).to(self.device)[None, None]
            pt = torch.tensor([[self.prev_action]], device=self.device)
            logits, self.hidden = self.model(dt, gt, pt, self.hidden)
            p = torch.softmax(logits[0, -1].float(), -1).cpu().numpy()
        self.last_probs = p
        action = int(np.argmax(p))
        self.prev_action = action
        self.steps += 1
        return action


# ------------------------------------------------------------------ data


@dataclasses.dataclass
class PointNavData:
    """Preprocessed frames of many episodes, concatenated; episode e is rows offsets[e]:offsets[e+1]."""

    depth: np.ndarray  # (N, S, S) uint8
    goal_rel: np.ndarray  # (N, 2) float32, (dx right, dy forward)
    prev: np.ndarray  # (N,) int64, the previously EXECUTED action (START_TOKEN at t = 0)
    label: np.ndarray  # (N,) int64, the expert's action at the visited state
    offsets: np.ndarray  # (E + 1,)
    episode_ids: list
    scene_ids: list
    source: dict

    @property
    def num_episodes(self) -> int:
        return len(self.offsets) - 1

    def subset(self, episodes) -> "PointNavData":
        idx = [int(e) for e in episodes]
        rows = (np.concatenate([np.arange(self.offsets[e], self.offsets[e + 1]) for e in idx]) if idx
                else np.zeros(0, int))
        lens = np.array([self.offsets[e + 1] - self.offsets[e] for e in idx], np.int64)
        return PointNavData(self.depth[rows], self.goal_rel[rows], self.prev[rows], self.label[rows],
                            np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
                            [self.episode_ids[e] for e in idx], [self.scene_ids[e] for e in idx], self.source)


def _episode_arrays(ref, size: int):
    """One listed trajectory episode -> (depth uint8, goal_rel, prev, label, n)."""
    from imaginenav_data import parquet_trajectories
    from imaginenav_data.schema import TrajectoryError
    from imaginenav_data.trajectories import read_episode

    where = f"{ref.source}: episode {ref.episode_id!r}"
    goal = ref.goal or {}
    if goal.get("type") != "pointnav":
        raise UserError(f"{where}: goal type is {goal.get('type')!r}, not 'pointnav' (record PointNav data with "
                        "collect-demos --demonstrator shortest-path --task pointnav)")
    pos = goal.get("position")
    if not (isinstance(pos, (list, tuple)) and len(pos) == 2 and all(isinstance(v, (int, float)) for v in pos)
            and all(math.isfinite(v) for v in pos)):
        raise UserError(f"{where}: goal has no finite 'position' [x, y]")
    try:
        if ref.format == "parquet":
            d = parquet_trajectories.read_row_group(ref.source, ref.where["row_group"], ref.where["meta"], rgb="none")
            depth, pose, action, info = d["depth"], d["pose"], d["action"], dict(d.get("info") or {})
        else:
            ep = read_episode(ref)
            depth, pose, action, info = ep.depth, ep.pose, ep.action, ep.info
    except TrajectoryError:
        raise
    except (KeyError, ValueError) as exc:  # e.g. a parquet file without a column the reader needs
        raise UserError(f"{where}: unreadable "
                        f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    n = len(pose)
    if not np.isfinite(depth).all():
        raise UserError(f"{where}: depth has NaN or infinite values")
    label = np.asarray(action, np.int64)
    if ((label < 0) | (label >= NUM_OUTPUTS)).any():
        t = int(np.argmax((label < 0) | (label >= NUM_OUTPUTS)))
        raise UserError(f"{where}, frame {t}: action {int(label[t])} is not STOP/MOVE_FORWARD/TURN_LEFT/TURN_RIGHT")
    executed = info.get("executed_actions")
    if executed is None:
        if info.get("action_noise"):
            raise UserError(f"{where}: noisy demonstrations without 'executed_actions' in the episode info")
        executed = label  # noise-free: the labels are what was executed
    executed = np.asarray(executed, np.int64)
    if executed.shape != (n,):
        raise UserError(f"{where}: {len(executed)} executed actions for {n} frames")
    if ((executed < 0) | (executed >= NUM_OUTPUTS)).any():
        raise UserError(f"{where}: executed actions hold codes outside STOP/MOVE_FORWARD/TURN_LEFT/TURN_RIGHT")
    prev = np.concatenate([[START_TOKEN], executed[:-1]]).astype(np.int64)
    return preprocess_depth(depth, size), goal_in_frame(pose, pos).astype(np.float32), prev, label, n


def load_pointnav_data(paths, depth_size: int = 64, max_episodes: int | None = None, progress: bool = True,
                       workers: int = 1) -> PointNavData:
    """Read PointNav trajectory datasets (our parquet or LeRobot layout; one path or several) into memory."""
    from tqdm import tqdm

    from imaginenav_data.parallel import ordered_map
    from imaginenav_data.schema import TrajectoryError
    from imaginenav_data.trajectories import list_episodes

    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise UserError("--data: give at least one PointNav trajectory dataset")
    refs = []
    digests = []
    for path in paths:
        got = list_episodes(path)
        if not got:
            raise UserError(f"{path}: the dataset holds no episodes")
        refs += got
        card = path / "card.json" if path.is_dir() else None
        digests.append(hashlib.sha256(card.read_bytes()).hexdigest() if card is not None and card.is_file() else None)
    seen: set = set()
    for r in refs:
        if r.episode_id in seen:
            raise TrajectoryError(f"{r.source}: episode id {r.episode_id!r} appears in more than one --data input")
        seen.add(r.episode_id)
    if max_episodes is not None:
        refs = refs[:max_episodes]
    parts = []
    bar = tqdm(total=len(refs), desc="pointnav data", unit="ep", disable=not progress)
    for arrays in ordered_map(_load_one, [(r, depth_size) for r in refs], workers):
        parts.append(arrays)
        bar.update(1)
    bar.close()
    lens = np.array([p[4] for p in parts], np.int64)
    return PointNavData(
        depth=np.concatenate([p[0] for p in parts]),
        goal_rel=np.concatenate([p[1] for p in parts]),
        prev=np.concatenate([p[2] for p in parts]),
        label=np.concatenate([p[3] for p in parts]),
        offsets=np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
        episode_ids=[r.episode_id for r in refs],
        scene_ids=[r.scene_id for r in refs],
        source={"path": " + ".join(str(p) for p in paths), "paths": [str(p) for p in paths],
                "episodes": len(refs), "frames": int(lens.sum()), "card_sha256": digests},
    )


def _load_one(item):
    ref, size = item
    return _episode_arrays(ref, size)


def split_by_scene(data: PointNavData, val_fraction: float, seed: int):
    """(train episode indices, val episode indices), whole scenes to one side, seeded."""
    scenes = sorted(set(data.scene_ids))
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    order = [scenes[i] for i in rng.permutation(len(scenes))]
    n_val = int(round(len(scenes) * val_fraction))
    if val_fraction > 0 and len(scenes) >= 2:
        n_val = min(max(n_val, 1), len(scenes) - 1)
    val_scenes = set(order[:n_val])
    val = [e for e, s in enumerate(data.scene_ids) if s in val_scenes]
    train = [e for e, s in enumerate(data.scene_ids) if s not in val_scenes]
    return train, val


def class_weights(labels: np.ndarray, max_weight: float = 10.0) -> np.ndarray:
    """Balanced class weights (mean 1 over the samples), clipped to [0.25, max_weight]; absent classes weigh 0."""
    counts = np.bincount(labels, minlength=NUM_OUTPUTS).astype(np.float64)
    present = counts > 0
    w = np.zeros(NUM_OUTPUTS)
    w[present] = counts.sum() / (present.sum() * counts[present])
    w[present] = np.clip(w[present], 0.25, max_weight)
    w *= counts.sum() / max((w * counts).sum(), 1e-12)
    return w.astype(np.float32)


def epoch_batches(lengths: np.ndarray, episodes: list, batch_size: int, seed: int, epoch: int):
    """Deterministic batches of episode indices for one epoch, with per-episode mirror flags.

    Episodes are shuffled (seed, epoch), cut into groups of 8 batches that are sorted by length
    (less padding), and the batch order is shuffled again."""
    rng = np.random.default_rng([int(seed), int(epoch), 0xBA7C])
    eps = np.asarray(episodes, np.int64)[rng.permutation(len(episodes))]
    flips = rng.random(len(eps)) < 0.5
    batches = []
    group = 8 * batch_size
    for g0 in range(0, len(eps), group):
        ge, gf = eps[g0:g0 + group], flips[g0:g0 + group]
        order = np.argsort(-lengths[ge], kind="stable")
        ge, gf = ge[order], gf[order]
        for b0 in range(0, len(ge), batch_size):
            batches.append((ge[b0:b0 + batch_size], gf[b0:b0 + batch_size]))
    perm = rng.permutation(len(batches))
    return [batches[i] for i in perm]


def make_batch(data: PointNavData, episodes, flips, pad_to: int | None = None):
    """Padded numpy arrays (B, T, ...) for a list of episodes, mirrored where ``flips``; mask marks real steps."""
    lens = [int(data.offsets[e + 1] - data.offsets[e]) for e in episodes]
    t_max = max(lens) if pad_to is None else pad_to
    b = len(episodes)
    s = data.depth.shape[1]
    depth = np.zeros((b, t_max, s, s), np.uint8)
    goal = np.zeros((b, t_max, 2), np.float32)
    prev = np.full((b, t_max), START_TOKEN, np.int64)
    label = np.zeros((b, t_max), np.int64)
    mask = np.zeros((b, t_max), bool)
    for i, (e, f) in enumerate(zip(episodes, flips)):
        a, n = int(data.offsets[e]), lens[i]
        d, g, p, y = data.depth[a:a + n], data.goal_rel[a:a + n], data.prev[a:a + n], data.label[a:a + n]
        if f:
            d = d[:, :, ::-1]
            g = g * np.array([-1.0, 1.0], np.float32)
            p, y = MIRROR_ACTION[p], MIRROR_ACTION[y]
        depth[i, :n], goal[i, :n], prev[i, :n], label[i, :n], mask[i, :n] = d, g, p, y, True
    return depth, goal_features(goal), prev, label, mask


# ------------------------------------------------------------------ training


@dataclasses.dataclass
class PointNavTrainOptions:
    epochs: int = 10
    batch_size: int = 16  # episodes (sequences) per batch, over all processes
    lr: float = 1e-3
    weight_decay: float = 1e-4
    bptt: int = 32  # truncated BPTT window (steps)
    val_fraction: float = 0.05
    seed: int = 0
    max_stop_weight: float = 10.0
    grad_clip: float = 1.0
    depth_size: int = 64
    hidden: int = 128
    channels: tuple = (8, 16, 32, 32)
    feature_dim: int = 128
    goal_embed: int = 32
    action_embed: int = 16
    init: str | None = None  # start from this pointnav checkpoint's weights (same architecture)

    def validate(self) -> None:
        if self.epochs < 1:
            raise UserError(f"--epochs {self.epochs}: must be at least 1")
        if self.batch_size < 1:
            raise UserError(f"--batch-size {self.batch_size}: must be at least 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"--lr {self.lr}: must be a positive number")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise UserError(f"--weight-decay {self.weight_decay}: must be >= 0")
        if self.bptt < 1:
            raise UserError(f"--bptt {self.bptt}: must be at least 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise UserError(f"--val-fraction {self.val_fraction}: must be in [0, 1)")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")
        if not 16 <= self.depth_size <= 256:
            raise UserError(f"--depth-size {self.depth_size}: choose 16..256 pixels")
        if self.hidden < 1:
            raise UserError(f"--hidden {self.hidden}: must be at least 1")

    def model_config(self) -> dict:
        return {"kind": KIND, "depth_size": self.depth_size, "channels": list(self.channels),
                "feature_dim": self.feature_dim, "goal_embed": self.goal_embed, "action_embed": self.action_embed,
                "hidden": self.hidden}


def _lr_at(cfg: PointNavTrainOptions, epoch: int) -> float:
    """Cosine schedule over epochs with a one-epoch linear warm-up from 10 % (epochs counted from 0)."""
    if cfg.epochs > 2 and epoch == 0:
        return cfg.lr * 0.3
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * epoch / cfg.epochs)))


def _sequence_loss(model, batch, weights, bptt, device, optimizer=None, grad_clip=1.0, world=1, norm=None):
    """Run one padded batch through the GRU in BPTT windows; optimise when ``optimizer`` is given.

    Returns (summed weighted loss, weight sum, correct count, frames, per-class correct, per-class count)."""
    import torch
    import torch.nn.functional as F

    depth, goal, prev, label, mask = (torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in batch)
    b, t_max = mask.shape
    h = None
    tot_loss = tot_w = 0.0
    correct = frames = 0
    cls_ok = np.zeros(NUM_OUTPUTS)
    cls_n = np.zeros(NUM_OUTPUTS)
    w_all = weights[label] * mask.float()
    denom = float(w_all.sum().item()) if norm is None else norm
    for t0 in range(0, t_max, bptt):
        sl = slice(t0, min(t0 + bptt, t_max))
        logits, h = model(depth[:, sl], goal[:, sl], prev[:, sl], h)
        ce = F.cross_entropy(logits.reshape(-1, NUM_OUTPUTS), label[:, sl].reshape(-1), reduction="none")
        w = w_all[:, sl].reshape(-1)
        loss_sum = (ce * w).sum()
        if optimizer is not None:
            optimizer.zero_grad(set_to_none=True)
            (loss_sum * (world / max(denom, 1e-12))).backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            optimizer.step()
            h = h.detach()
        with torch.no_grad():
            m = mask[:, sl].reshape(-1)
            pred = logits.reshape(-1, NUM_OUTPUTS).argmax(-1)
            y = label[:, sl].reshape(-1)
            ok = (pred == y) & m
            tot_loss += float(loss_sum.item())
            tot_w += float(w.sum().item())
            correct += int(ok.sum().item())
            frames += int(m.sum().item())
            cls_ok += np.bincount(y[ok].cpu().numpy(), minlength=NUM_OUTPUTS)
            cls_n += np.bincount(y[m].cpu().numpy(), minlength=NUM_OUTPUTS)
    return tot_loss, tot_w, correct, frames, cls_ok, cls_n


def evaluate_data(model, data: PointNavData, weights, cfg: PointNavTrainOptions, device) -> dict:
    """Teacher-forced loss / accuracy / STOP recall on held-out episodes (no mirroring)."""
    import torch

    model.eval()
    tl = tw = 0.0
    ok = n = 0
    cls_ok = np.zeros(NUM_OUTPUTS)
    cls_n = np.zeros(NUM_OUTPUTS)
    eps = list(range(data.num_episodes))
    with torch.no_grad():
        for b0 in range(0, len(eps), 64):
            chunk = eps[b0:b0 + 64]
            batch = make_batch(data, chunk, [False] * len(chunk))
            l, w, c, f, co, cn = _sequence_loss(model, batch, weights, cfg.bptt, device)
            tl, tw, ok, n = tl + l, tw + w, ok + c, n + f
            cls_ok, cls_n = cls_ok + co, cls_n + cn
    model.train()
    recall = np.where(cls_n > 0, cls_ok / np.maximum(cls_n, 1), np.nan)
    return {"loss": tl / max(tw, 1e-12), "accuracy": ok / max(n, 1), "stop_recall": float(recall[STOP]),
            "recall": [float(r) for r in recall], "frames": n}


def describe_data(data: PointNavData) -> dict:
    counts = np.bincount(data.label, minlength=NUM_OUTPUTS)
    lens = np.diff(data.offsets)
    rel = data.goal_rel[data.offsets[:-1]]  # goal at the first frame of each episode
    behind = np.abs(np.degrees(np.arctan2(-rel[:, 0], rel[:, 1]))) > 90
    return {"episodes": data.num_episodes, "frames": int(len(data.label)), "scenes": len(set(data.scene_ids)),
            "label_counts": {n: int(c) for n, c in zip(("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"), counts)},
            "mean_episode_length": float(lens.mean()) if len(lens) else 0.0,
            "goal_behind_at_start_fraction": float(behind.mean()) if len(behind) else 0.0}


def train_pointnav(data_path, out, cfg: PointNavTrainOptions, *, device: str = "auto", workers: int = 1,
                   resume: bool = False, overwrite: bool = False, progress: bool = True,
                   data: PointNavData | None = None, stop_after_epochs: int | None = None, command: dict | None = None,
                   epochs_override: int | None = None, log=print) -> dict:
    """Train the policy into the run folder ``out``; returns a summary dict.

    With ``resume`` the run continues from its last finished epoch with the options stored in its
    ``config.json`` (``cfg`` is ignored; ``epochs_override`` may raise the epoch count).
    ``stop_after_epochs`` (tests): stop after that many epochs of this call as if interrupted
    (state saved, the run left resumable and marked running)."""
    import torch

    from imaginenav_train import runs
    from imaginenav_train.checkpoints import save_checkpoint

    run = runs.RunDir(out, overwrite=overwrite, resume=resume)
    if resume:
        stored = run.read_config()
        if stored.get("kind") != KIND:
            raise UserError(f"{out}: is a {stored.get('kind')!r} run, not a {KIND} one")
        train_cfg = dict(stored.get("train") or {})
        train_cfg["channels"] = tuple(train_cfg.get("channels", cfg.channels))
        try:
            cfg = PointNavTrainOptions(**{**train_cfg, **({"epochs": epochs_override} if epochs_override else {})})
        except TypeError as exc:
            raise UserError(f"{Path(out) / 'config.json'}: bad training options ({exc})") from None
        stored_data = (stored.get("data") or {}).get("paths")
        if data is None and not data_path:
            data_path = stored_data
    cfg.validate()
    dev = runs.resolve_device(device)
    rank, world = runs.ddp_setup(dev)
    runs.seed_everything(cfg.seed)
    if data is None:
        if not data_path:
            raise UserError("--data: give the PointNav trajectory dataset")
        data = load_pointnav_data(data_path, cfg.depth_size, progress=progress and runs.is_main(), workers=workers)
    if data.depth.shape[1] != cfg.depth_size:
        raise UserError(f"{data_path}: preprocessed depth is {data.depth.shape[1]} px, the run asks {cfg.depth_size}")
    train_eps, val_eps = split_by_scene(data, cfg.val_fraction, cfg.seed)
    if not train_eps:
        raise UserError(f"{data_path}: no training episodes left after the validation split")
    val = data.subset(val_eps) if val_eps else None
    train_labels = np.concatenate([data.label[data.offsets[e]:data.offsets[e + 1]] for e in train_eps])
    weights_np = class_weights(train_labels, cfg.max_stop_weight)
    if weights_np[STOP] == 0:
        raise UserError(f"{data_path}: no STOP label in the training episodes (episodes must end with STOP)")
    lengths = np.diff(data.offsets)

    model = build_policy(cfg.model_config()).to(dev)
    if cfg.init and not resume:
        from imaginenav_train.checkpoints import load_checkpoint

        init_model, init_cfg = load_checkpoint(cfg.init, kind=KIND)
        mine = cfg.model_config()
        diff = [k for k in mine if k != "kind" and init_cfg.get(k) != mine[k]]
        if diff:
            raise UserError(f"--init {cfg.init}: its model differs from this run's in {', '.join(diff)} "
                            f"({', '.join(f'{k}={init_cfg.get(k)}' for k in diff)})")
        model.load_state_dict(init_model.state_dict())
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights = torch.from_numpy(weights_np).to(dev)
    config = {**cfg.model_config(), "train": dataclasses.asdict(cfg), "data": data.source,
              "data_summary": describe_data(data), "class_weights": weights_np.tolist(),
              "split": {"train_episodes": len(train_eps), "val_episodes": len(val_eps),
                        "val_scenes": sorted({data.scene_ids[e] for e in val_eps})[:50]},
              "inputs": {"depth": "z-depth metres clipped to 0.5-5, area-resized, (d-0.5)/4.5 as uint8",
                         "goal": "(min(rho/4, 2), cos phi, sin phi, exp(-rho/0.25)); (dx right, dy forward) "
                                 "in the agent's current frame, phi = bearing, + left",
                         "prev_action": "the previously executed action; 4 = start of the episode"},
              "actions": ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"],
              "sensors": "depth + GPS+compass (noise-free in the simulator)",
              "device": str(dev), "world_size": world, **(command or {})}
    start_epoch = 0
    best = math.inf
    if resume:
        st = run.load_state(model=model, optimizer=optimizer)
        start_epoch = int(st["epoch"])
        best = float(st["extra"].get("best", math.inf))
        run.truncate_metrics(start_epoch)
    run.start(config)
    train_model = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        train_model = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    history = run.read_metrics() if resume else []
    t_run = time.perf_counter()
    step = 0
    for epoch in range(start_epoch, cfg.epochs):
        lr = _lr_at(cfg, epoch)
        for g in optimizer.param_groups:
            g["lr"] = lr
        batches = epoch_batches(lengths, train_eps, cfg.batch_size, cfg.seed, epoch)
        bar = runs.progress_bar(int(sum(lengths[b].sum() for b, _ in batches)),
                                f"pointnav {epoch + 1}/{cfg.epochs}", unit="frame",
                                enabled=bool(progress and runs.is_main()))
        tl = tw = 0.0
        ok = nf = 0
        t0 = time.perf_counter()
        model.train()
        for eps, flips in batches:
            t_max = int(lengths[eps].max())
            mine = np.array_split(np.arange(len(eps)), world)[rank]
            batch = (make_batch(data, eps[mine], flips[mine], pad_to=t_max) if len(mine)
                     else _empty_batch(data, t_max))
            norm = float(weights_np[np.concatenate([data.label[data.offsets[e]:data.offsets[e + 1]]
                                                    for e in eps])].sum())
            l, w, c, f, _, _ = _sequence_loss(train_model, batch, weights, cfg.bptt, dev, optimizer, cfg.grad_clip,
                                              world=world, norm=norm)
            tl, tw, ok, nf = tl + l, tw + w, ok + c, nf + f
            step += 1
            bar.update(int(lengths[eps].sum()))
            bar.set_postfix(loss=f"{tl / max(tw, 1e-12):.3f}", acc=f"{ok / max(nf, 1):.3f}")
        bar.close()
        if world > 1:
            sums = runs.all_reduce_sum(torch.tensor([tl, tw, ok, nf], dtype=torch.float64))
            tl, tw, ok, nf = (float(v) for v in sums)
        secs = time.perf_counter() - t0
        row = {"epoch": epoch + 1, "lr": lr, "train_loss": tl / max(tw, 1e-12), "train_accuracy": ok / max(nf, 1),
               "val_loss": math.nan, "val_accuracy": math.nan, "val_stop_recall": math.nan,
               "frames_per_s": nf / max(secs, 1e-9), "seconds": secs}
        if val is not None:
            v = evaluate_data(model, val, weights, cfg, dev)
            row.update(val_loss=v["loss"], val_accuracy=v["accuracy"], val_stop_recall=v["stop_recall"])
        history.append(row)
        score = row["val_loss"] if val is not None else row["train_loss"]
        if runs.is_main():
            run.append_metrics(row)
            save_checkpoint(run.path, "last", model, config)
            if score < best:
                best = score
                save_checkpoint(run.path, "best", model, config)
            run.save_state(model=model, optimizer=optimizer, epoch=epoch + 1, step=step, extra={"best": best})
            log(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['train_loss']:.4f}, acc {row['train_accuracy']:.3f}"
                + (f", val loss {row['val_loss']:.4f}, val acc {row['val_accuracy']:.3f}, "
                   f"val STOP recall {row['val_stop_recall']:.2f}" if val is not None else "")
                + f", {row['frames_per_s']:.0f} frames/s")
        runs.barrier()
        if stop_after_epochs is not None and epoch + 1 - start_epoch >= stop_after_epochs and epoch + 1 < cfg.epochs:
            run.close()
            return {"interrupted_after_epoch": epoch + 1, "run": str(run.path), "config": config}
    return {"epochs": cfg.epochs, "seconds": round(time.perf_counter() - t_run, 2), "best_score": best,
            "history": history, "run": str(run.path), "config": config, "run_dir": run,
            "train_episodes": len(train_eps), "val_episodes": len(val_eps)}


def _empty_batch(data: PointNavData, t_max: int):
    s = data.depth.shape[1]
    return (np.zeros((0, t_max, s, s), np.uint8), np.zeros((0, t_max, GOAL_FEATURES), np.float32),
            np.zeros((0, t_max), np.int64), np.zeros((0, t_max), np.int64), np.zeros((0, t_max), bool))
