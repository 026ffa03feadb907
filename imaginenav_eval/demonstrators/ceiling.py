"""How predictable is the Where2Imagine label? ``imaginenav eval label-ceiling``.

The label of a pair (O_t, P_t+T) is where the human-like demonstrator is T steps later, which depends on
what it looks for, where it has been and its own random choices. Two predictors no model can be given
bound what a model of O_t can learn, scored on the same sampled pairs (gains over predicting the mean
label, CIs resampling episodes):

1. **Pose neighbours**: many episodes are played in the same houses, and each scored pair is predicted
   by the median label (the most frequent Δθ class) of the pairs of *other* episodes of its house within
   ``radius_m`` and ``max_yaw_deg`` of its pose. In a static house the view is a function of the pose,
   so this estimates the best a model of the view alone can do.
2. **The state-aware ceiling**: ``draw_states`` pairs per episode are replayed with the same randomness
   up to t and fresh randomness after it, ``draws`` times (draws the pair rule would drop are left out);
   each draw is predicted by the median of the other draws of its pair, a predictor that knows
   everything the demonstrator knew at t.

With ``w2i`` a Where2Imagine model's prediction from O_t is scored on the same pairs and draws.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_data.pair_rule import DTHETA_TOLERANCE_RAD, PairOptions, select_pairs
from imaginenav_data.poses import relative_pose
from imaginenav_train.where2imagine import nearest_class

DIMS = ("dx", "dy", "dtheta")
_THETA_CLASSES = np.radians([-30.0, 0.0, 30.0])


@dataclasses.dataclass
class CeilingOptions:
    split: str = "grid-val"
    houses: int = 4  # the split's first houses
    episodes_per_house: int = 160  # many episodes per house, so that poses recur across episodes
    states: int = 10  # pairs scored per episode (among those the pair rule keeps)
    draw_states: int = 1  # of those, how many are replayed for the state-aware ceiling (0: none)
    draws: int = 6  # fresh continuations per replayed state (the recorded one is a draw too)
    radius_m: float = 0.25  # pose neighbours: within this distance ...
    max_yaw_deg: float = 15.0  # ... and heading difference, in other episodes of the same house
    min_neighbours: int = 3
    seed: int = 0
    size: int = 128
    horizon: int = 11
    max_steps: int = 500

    def validate(self) -> None:
        for name in ("houses", "episodes_per_house", "states", "horizon", "min_neighbours"):
            if getattr(self, name) < 1:
                raise UserError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at least 1")
        if self.draw_states < 0 or self.draw_states > self.states:
            raise UserError(f"--draw-states {self.draw_states}: must be in 0..--states ({self.states})")
        if self.draw_states and self.draws < 2:
            raise UserError(f"--draws {self.draws}: must be at least 2 (the ceiling compares draws of a state)")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise UserError(f"--radius {self.radius_m}: must be > 0 metres")
        if not 0 < self.max_yaw_deg <= 180:
            raise UserError(f"--max-yaw {self.max_yaw_deg}: must be in (0, 180] degrees")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")
        if not 16 <= self.size <= 1024:
            raise UserError(f"--size {self.size}: choose 16..1024 pixels")


class _Counter:
    n = 0


class _ForkedRng:
    """The base generator's stream while fewer than ``fork_at`` actions were taken, a fresh one after."""

    def __init__(self, base_seed, fork_seed, fork_at: int, counter: _Counter):
        self._base = np.random.default_rng(base_seed)
        self._fork = None if fork_seed is None else np.random.default_rng(fork_seed)
        self._fork_at = fork_at
        self._counter = counter

    def __getattr__(self, name):
        g = self._base if self._fork is None or self._counter.n < self._fork_at else self._fork
        return getattr(g, name)


class _Enough(Exception):
    pass


class _ReplayEnv:
    """The simulator, counting actions and recording poses; stops the demonstrator after ``stop_after`` actions."""

    def __init__(self, env, counter: _Counter, stop_after: int | None = None):
        self._env, self._counter, self._stop_after = env, counter, stop_after
        self.poses: list = []
        self.ended_early = False

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, episode, *a, **kw):
        obs = self._env.reset(episode, *a, **kw)
        self._counter.n = 0
        self.poses = [np.asarray(obs["pose"], np.float64)]
        return obs

    def step(self, action):
        obs, r, done, info = self._env.step(action)
        self._counter.n += 1
        self.poses.append(np.asarray(obs["pose"], np.float64))
        if self._stop_after is not None and self._counter.n >= self._stop_after:
            self.ended_early = bool(done)  # the frame t + T is not recorded when the episode ends on it
            raise _Enough
        return obs, r, done, info


_W: dict = {}


def _init(cfg: CeilingOptions, preset: str) -> None:
    import os

    os.environ.setdefault("LP_NUM_THREADS", "0")
    from imaginenav_eval.demonstrators import make_demonstrator
    from imaginenav_eval.sim.env import NavEnv

    _W.update(cfg=cfg, preset=preset, env=NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.max_steps),
              demo=make_demonstrator("human-like"), sampled={})


def _replay_draws(env, demo, ep, base_seed, t: int, pose_t, cfg: CeilingOptions, max_dtheta: float, key):
    """Fresh continuations from frame t: (kept labels, dropped count)."""
    draws, dropped = [], 0
    for d in range(cfg.draws):
        counter = _Counter()
        rep = _ReplayEnv(env, counter, stop_after=t + cfg.horizon)
        try:
            demo.run(rep, ep, _ForkedRng(base_seed, [*key, t, d, 0xF0C4], t, counter))
            ok = False  # the episode ended before t + T
        except _Enough:
            ok = not rep.ended_early
        if ok and not np.allclose(rep.poses[t], pose_t):
            raise RuntimeError(f"{ep.episode_id}: the replay left the recorded path before frame {t}")
        if ok:
            rel = relative_pose(rep.poses[t], rep.poses[t + cfg.horizon])
            ok = abs(float(rel[2])) <= max_dtheta
        if ok:
            draws.append([float(v) for v in rel])
        else:
            dropped += 1
    return draws, dropped


def _episode(unit):
    """Play one episode: its kept pairs (the neighbour pool), the sampled states, their replayed draws."""
    from imaginenav_eval.demonstrators.collect import demo_seed, house_episodes

    house_seed, k, episode_seed = unit
    cfg, env, demo = _W["cfg"], _W["env"], _W["demo"]
    eps = house_episodes(_W["sampled"], env, house_seed, _W["preset"], cfg.episodes_per_house, episode_seed,
                         "objectnav")
    if k >= len(eps):
        return None
    ep = eps[k]
    base_seed = demo_seed(cfg.seed, house_seed, k)  # as collect-demos seeds this episode's demonstrator
    counter = _Counter()
    res = demo.run(_ReplayEnv(env, counter), ep, _ForkedRng(base_seed, None, 0, counter))
    frames = res["frames"]
    pose = np.stack([f["pose"] for f in frames]).astype(np.float64)
    opts = PairOptions(horizon=cfg.horizon, rgb_output="none")
    sel = select_pairs(pose, np.stack([f["depth"] for f in frames]), opts)
    out = {"house": house_seed, "episode_id": ep.episode_id, "pool": np.zeros((0, 6)), "states": []}
    if len(sel.frames) == 0:
        return out
    out["pool"] = np.concatenate([pose[sel.frames], sel.targets], 1)  # x, y, yaw, dx, dy, dtheta
    rng = np.random.default_rng([cfg.seed, house_seed, k, 0xCE11])
    pick = np.sort(rng.choice(len(sel.frames), size=min(cfg.states, len(sel.frames)), replace=False))
    replay = set(rng.choice(pick, size=min(cfg.draw_states, len(pick)), replace=False).tolist())
    max_dtheta = math.radians(opts.max_dtheta_deg) + DTHETA_TOLERANCE_RAD
    for j in pick:
        t = int(sel.frames[j])
        st = {"t": t, "label": sel.targets[j].tolist(), "pose": pose[t].tolist(), "rgb": frames[t]["rgb"]}
        if int(j) in replay:
            draws, dropped = _replay_draws(env, demo, ep, base_seed, t, pose[t], cfg, max_dtheta,
                                           (cfg.seed, house_seed, k))
            st["draws"] = [st["label"]] + draws  # the recorded continuation is a draw too
            st["dropped"] = dropped
        out["states"].append(st)
    return out


def _loo(values: np.ndarray, how: str) -> np.ndarray:
    """Each value predicted from the others of its state: their median, or their mode (Δθ classes)."""
    return np.array([robust_centre(np.delete(values, i), how) for i in range(len(values))])


def robust_centre(values: np.ndarray, how: str) -> float:
    """The median, or (``mode``) the most frequent Δθ class in rad (ties: the class nearest 0, then the smaller)."""
    values = np.asarray(values, np.float64)
    if how == "median":
        return float(np.median(values))
    cls, counts = np.unique(theta_class(values), return_counts=True)
    best = cls[counts == counts.max()]
    return float(best[np.argmin(np.abs(best) + 1e-9 * best)]) * math.radians(30.0)


def theta_class(v) -> np.ndarray:
    """Δθ (rad) -> -1 / 0 / +1: the nearest of the pair rule's three values (-30°, 0, +30°)."""
    return (nearest_class(v, _THETA_CLASSES) - 1).astype(np.float64).reshape(np.shape(v))


def neighbour_predictions(states: list[dict], pools: dict, cfg: CeilingOptions):
    """For each state, from the pairs of *other* episodes of its house whose pose is within ``radius_m`` and
    ``max_yaw_deg`` of its own: the median label (the MAE-optimal value) and the most frequent Δθ class; NaN where
    fewer than ``min_neighbours``. Returns (medians (S, 3), Δθ class value in rad (S,), neighbour counts (S,)); each
    state gets its neighbours' labels as ``s["neighbour_labels"]`` (for the figure)."""
    pred = np.full((len(states), 3), np.nan)
    mode = np.full(len(states), np.nan)
    counts = np.zeros(len(states), np.int64)
    max_yaw = math.radians(cfg.max_yaw_deg)
    stacked = {h: (np.concatenate([p for _, p in rows]), np.concatenate([[e] * len(p) for e, p in rows]))
               for h, rows in pools.items()}
    for i, s in enumerate(states):
        pool, owner = stacked[s["house"]]
        x, y, yaw = s["pose"]
        dyaw = np.abs((pool[:, 2] - yaw + math.pi) % (2 * math.pi) - math.pi)
        near = ((np.hypot(pool[:, 0] - x, pool[:, 1] - y) <= cfg.radius_m) & (dyaw <= max_yaw)
                & (owner != s["episode_id"]))
        counts[i] = int(near.sum())
        if counts[i] >= cfg.min_neighbours:
            lab = pool[near, 3:]
            s["neighbour_labels"] = lab.tolist()
            pred[i] = np.median(lab, 0)
            mode[i] = robust_centre(lab[:, 2], "mode")
    return pred, mode, counts


def _ci_gain(num: np.ndarray, den: np.ndarray, boots: np.ndarray, groups: np.ndarray) -> list:
    """1 - sum(num) / sum(den) per dimension with a 95 % CI resampling episodes (``groups``)."""
    g = 1.0 - num.sum(0) / den.sum(0)
    nb, db = _group_sums(num, groups), _group_sums(den, groups)
    gb = 1.0 - nb[boots].sum(1) / db[boots].sum(1)
    lo, hi = np.percentile(gb, [2.5, 97.5], axis=0)
    return [{"value": round(float(g[k]), 4), "ci95": [round(float(lo[k]), 4), round(float(hi[k]), 4)]}
            for k in range(num.shape[1])]


def _group_sums(v: np.ndarray, groups: np.ndarray) -> np.ndarray:
    out = np.zeros((groups.max() + 1,) + v.shape[1:])
    np.add.at(out, groups, v)
    return out


def _acc_delta(acc: np.ndarray, base: np.ndarray, boots: np.ndarray, groups: np.ndarray) -> dict:
    """Accuracy minus the majority class's, in pp, with a CI resampling episodes."""
    a, b, n = _group_sums(acc, groups), _group_sums(base, groups), _group_sums(np.ones(len(acc)), groups)
    v = 100 * (a[boots].sum(1) - b[boots].sum(1)) / n[boots].sum(1)
    return {"value": round(100 * float(acc.mean() - base.mean()), 2),
            "ci95": [round(float(x), 2) for x in np.percentile(v, [2.5, 97.5])]}


def _table(errors: dict, accuracy: dict, majority_acc: np.ndarray, groups: np.ndarray, n_boot: int, seed: int) -> dict:
    """Per scored row (a state): MAE of each predictor per dimension and its gain over the mean baseline with a CI
    resampling episodes (``groups``); Δθ class accuracy and its lead over the majority class."""
    _, groups = np.unique(np.asarray(groups), return_inverse=True)
    boots = np.random.default_rng(seed).integers(0, groups.max() + 1, size=(n_boot, groups.max() + 1))
    out = {"states": int(len(groups)), "episodes": int(groups.max() + 1), "dims": {}}
    gains = {name: _ci_gain(e, errors["mean"], boots, groups) for name, e in errors.items() if name != "mean"}
    for k, dim in enumerate(DIMS):
        row = {f"mae_{name}": round(float(e[:, k].mean()), 4) for name, e in errors.items()}
        row.update({f"gain_{name}": g[k] for name, g in gains.items()})
        out["dims"][dim] = row
    acc = {"majority": round(float(majority_acc.mean()), 4)}
    for name, a in accuracy.items():
        a = np.asarray(a, np.float64)
        acc[name] = round(float(a.mean()), 4)
        acc[f"{name}_over_majority_pp"] = _acc_delta(a, majority_acc, boots, groups)
    out["dtheta_class_accuracy"] = acc
    return out


def score(states: list[dict], pools: dict, cfg: CeilingOptions, model_pred: np.ndarray | None = None,
          n_boot: int = 2000) -> dict:
    """The two studies: pose neighbours (every scored state with enough neighbours) and the state-aware ceiling (the
    replayed states). Baselines: the mean (and median) of the pool's labels; the pool's majority Δθ class."""
    pool = np.concatenate([p for rows in pools.values() for _, p in rows])
    mean, median = pool[:, 3:].mean(0), np.median(pool[:, 3:], 0)
    cls = theta_class(pool[:, 5])
    majority = max((-1.0, 0.0, 1.0), key=lambda c: ((cls == c).sum(), -abs(c)))
    gid = {e: i for i, e in enumerate(sorted({s["episode_id"] for s in states}))}
    out = {"pool_pairs": int(len(pool)), "label_mean": dict(zip(DIMS, np.round(mean, 4).tolist())),
           "label_median": dict(zip(DIMS, np.round(median, 4).tolist())), "majority_class": int(majority)}
    model_cls = None if model_pred is None else theta_class(model_pred[:, 2])

    # 1. pose neighbours: what position and heading alone tell about the label
    nb, nb_mode, counts = neighbour_predictions(states, pools, cfg)
    idx = np.nonzero(~np.isnan(nb[:, 0]))[0]
    out["neighbours"] = {"scored": int(len(states)), "covered": int(len(idx)),
                         "neighbours_median": float(np.median(counts[idx])) if len(idx) else 0.0}
    if len(idx):
        y = np.asarray([states[i]["label"] for i in idx])
        yc = theta_class(y[:, 2])
        errors = {"mean": np.abs(y - mean), "median": np.abs(y - median), "neighbours": np.abs(y - nb[idx])}
        accuracy = {"neighbours": theta_class(nb_mode[idx]) == yc}
        if model_pred is not None:
            errors["model"] = np.abs(y - model_pred[idx])
            accuracy["model"] = model_cls[idx] == yc
        out["neighbours"].update(_table(errors, accuracy, (yc == majority).astype(float),
                                        [gid[states[i]["episode_id"]] for i in idx], n_boot, cfg.seed))

    # 2. the state-aware ceiling: each draw predicted by the others of its state (one row per state: its draws' mean)
    rep = [i for i, s in enumerate(states) if len(s.get("draws", [])) >= 2]
    out["ceiling"] = {"replayed": int(sum("draws" in s for s in states)), "scored": len(rep),
                      "draws": int(sum(len(states[i]["draws"]) for i in rep)),
                      "dropped_draws": int(sum(s.get("dropped", 0) for s in states))}
    if rep:
        errors = {"mean": [], "median": [], "ceiling": []} | ({"model": []} if model_pred is not None else {})
        accuracy = {"ceiling": []} | ({"model": []} if model_pred is not None else {})
        maj = []
        for i in rep:
            d = np.asarray(states[i]["draws"], np.float64)
            dc = theta_class(d[:, 2])
            loo = np.stack([_loo(d[:, k], "median") for k in range(3)], 1)
            errors["mean"].append(np.abs(d - mean).mean(0))
            errors["median"].append(np.abs(d - median).mean(0))
            errors["ceiling"].append(np.abs(d - loo).mean(0))
            accuracy["ceiling"].append(float((theta_class(_loo(d[:, 2], "mode")) == dc).mean()))
            if model_pred is not None:
                errors["model"].append(np.abs(d - model_pred[i]).mean(0))
                accuracy["model"].append(float((model_cls[i] == dc).mean()))
            maj.append(float((dc == majority).mean()))
        out["ceiling"].update(_table({k: np.asarray(v) for k, v in errors.items()}, accuracy, np.asarray(maj),
                                     [gid[states[i]["episode_id"]] for i in rep], n_boot, cfg.seed))
    return out


def units_for(cfg: CeilingOptions, seeds, episode_seed: int) -> list[tuple]:
    """(house seed, episode index, episode seed) of ``cfg.episodes_per_house`` episodes in each of the split's first
    ``cfg.houses`` houses."""
    return [(int(s), k, episode_seed) for s in list(seeds)[:cfg.houses] for k in range(cfg.episodes_per_house)]


def label_ceiling(cfg: CeilingOptions, *, w2i=None, workers: int = 1, progress: bool = True) -> tuple[dict, list]:
    """Run the study; returns (result, scored states). ``w2i``: a Where2Imagine run or checkpoint to score beside
    it."""
    from tqdm import tqdm

    from imaginenav_data.parallel import ordered_map
    from imaginenav_eval.evaluation.splits import load_split

    cfg.validate()
    sp = load_split(cfg.split)
    sp.check_version()
    units = units_for(cfg, sp.seeds, sp.episode_seed)
    predictor = None
    if w2i is not None:
        from imaginenav_train.inference import Where2ImaginePredictor

        predictor = Where2ImaginePredictor.from_checkpoint(w2i)
    states, pools, episodes = [], {}, 0
    with tqdm(total=len(units), desc="label-ceiling", unit="ep", disable=not progress) as bar:
        for res in ordered_map(_episode, units, workers=workers, initializer=_init, initargs=(cfg, sp.preset)):
            bar.update(1)
            if res is None:
                continue
            episodes += 1
            pools.setdefault(res["house"], []).append((res["episode_id"], res["pool"]))
            for s in res["states"]:
                states.append({"episode_id": res["episode_id"], "house": res["house"], **s})
    if not states:
        raise UserError(f"{cfg.split}: the demonstrations gave no pairs to score")
    pred = None
    if predictor is not None:
        pred = np.concatenate([predictor.predict(np.stack([s["rgb"] for s in states[i:i + 256]]))
                               for i in range(0, len(states), 256)])
    result = {"episodes": episodes, "houses": len(pools), **score(states, pools, cfg, pred)}
    return result, states


def _pct(v) -> str:
    return f"{100 * v['value']:.1f} % [{100 * v['ci95'][0]:.1f}, {100 * v['ci95'][1]:.1f}]"


def _pp(v) -> str:
    return f"{v['value']:+.1f} pp [{v['ci95'][0]:+.1f}, {v['ci95'][1]:+.1f}]"


def _study_lines(study: dict, predictors: list[str]) -> list[str]:
    lines = ["| | MAE, predict the mean | MAE, predict the median | "
             + " | ".join(f"MAE, {p} | gain, {p}" for p in predictors) + " |",
             "| --- | ---: | ---: | " + " | ".join("---: | ---:" for _ in predictors) + " |"]
    for dim in DIMS:
        row = study["dims"][dim]
        f = (lambda v: f"{math.degrees(v):.1f}°") if dim == "dtheta" else (lambda v: f"{v:.3f} m")
        lines.append(f"| {dim} | {f(row['mae_mean'])} | {f(row['mae_median'])} | "
                     + " | ".join(f"{f(row[f'mae_{p}'])} | {_pct(row[f'gain_{p}'])}" for p in predictors) + " |")
    a = study["dtheta_class_accuracy"]
    lines += ["", f"Δθ class (−30° / 0 / +30°): majority class {100 * a['majority']:.1f} %; "
              + "; ".join(f"{p} {100 * a[p]:.1f} % ({_pp(a[f'{p}_over_majority_pp'])})" for p in predictors) + "."]
    return lines


def markdown(card: dict) -> str:
    r, cfg = card["result"], card["config"]
    model = ["model"] if card.get("w2i") else []
    lines = [f"# How predictable the Where2Imagine label is ({cfg['split']}, {r['houses']} houses, {r['episodes']} "
             f"human-like ObjectNav episodes, T = {cfg['horizon']})", "",
             f"Labels of {r['pool_pairs']} pairs the pair rule keeps. Gains are over predicting the mean label "
             f"(95 % CIs resampling episodes).", ""]
    nb = r["neighbours"]
    lines += ["## Pose neighbours: what the position and heading tell", "",
              f"Each scored pair is predicted by the median label of the pairs of other episodes in its house within "
              f"{cfg['radius_m']:g} m and {cfg['max_yaw_deg']:g}° of its pose (at least {cfg['min_neighbours']}; "
              f"{nb['covered']} of {nb['scored']} scored pairs have them, median {nb['neighbours_median']:g}). In a "
              f"static house the view is a function of the pose, so a model of O_t that knows nothing else (not the "
              f"goal, not the path so far) can do little better than this.", ""]
    if nb["covered"]:
        lines += _study_lines(nb, ["neighbours"] + model)
    ce = r["ceiling"]
    lines += ["", "## The demonstrator's own randomness: the state-aware ceiling", "",
              f"{ce['replayed']} pairs replayed with the demonstrator's randomness up to t and fresh randomness after "
              f"it, {cfg['draws']} times ({ce['draws']} draws kept, the recorded one included; {ce['dropped_draws']} "
              f"dropped by the pair rule). Each draw is predicted by the median of the other draws of its pair: a "
              f"predictor that knows the demonstrator's whole state at t (pose, plan, rooms visited, goal).", ""]
    if ce["scored"]:
        lines += _study_lines(ce, ["ceiling"] + model)
    lines += ["", f"Privileged: {card['privileged']}"]
    return "\n".join(lines) + "\n"


def plot(path, card: dict, states: list, n_examples: int = 4) -> None:
    """Gains of each predictor (bars with CIs) and, for a few pairs, their view with the labels of their pose
    neighbours (dots, coloured by Δθ) and their own label (star)."""
    from imaginenav_data.plots import _plt

    plt = _plt()
    r = card["result"]
    fig = plt.figure(figsize=(13, 4.6))
    cols = n_examples // 2
    gs = fig.add_gridspec(2, 1 + 2 * cols, width_ratios=[3.2] + [1, 1.1] * cols)
    ax = fig.add_subplot(gs[:, 0])
    bars = [("neighbours", r["neighbours"], "pose neighbours", "#4c72b0"),
            ("ceiling", r["ceiling"], "state-aware ceiling", "#55a868")]
    if card.get("w2i"):
        bars.append(("model", r["neighbours"], "Where2Imagine (neighbour pairs)", "#dd8452"))
    bars = [b for b in bars if b[1].get("dims")]
    x = np.arange(4)
    for j, (name, study, label, colour) in enumerate(bars):
        # MAE gains (fractions, shown in %) of the three dims, then the Δθ class lead (already in pp)
        shown = [(study["dims"][dim][f"gain_{name}"], 100) for dim in DIMS]
        shown.append((study["dtheta_class_accuracy"][f"{name}_over_majority_pp"], 1))
        vals = [f * v["value"] for v, f in shown]
        err = [[f * (v["value"] - v["ci95"][0]) for v, f in shown], [f * (v["ci95"][1] - v["value"]) for v, f in shown]]
        w = 0.8 / len(bars)
        ax.bar(x + (j - (len(bars) - 1) / 2) * w, vals, w * 0.95, yerr=err, color=colour, label=label, capsize=2)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(x, ["Δx MAE", "Δy MAE", "Δθ MAE", "Δθ class"], fontsize=8)
    ax.set_ylabel("gain over the mean (%) / over the majority class (pp)", fontsize=8)
    ax.legend(fontsize=7)
    ax.set_title("what the label allows", fontsize=9)
    pick = sorted((s for s in states if s.get("neighbour_labels")), key=lambda s: -len(s["neighbour_labels"]))
    pick = pick[:: max(1, len(pick) // (4 * n_examples))][:n_examples]
    for k, s in enumerate(pick):
        rr, cc = divmod(k, cols)
        axk = fig.add_subplot(gs[rr, 1 + 2 * cc])
        axk.imshow(s["rgb"])
        axk.set_axis_off()
        axk.set_title(f"{s['episode_id']} t={s['t']}", fontsize=6)
        axd = fig.add_subplot(gs[rr, 2 + 2 * cc])
        d = np.asarray(s["neighbour_labels"])
        axd.scatter(d[:, 0], d[:, 1], s=12, c=np.degrees(d[:, 2]), cmap="coolwarm", vmin=-30, vmax=30)
        axd.scatter([s["label"][0]], [s["label"][1]], s=50, marker="*", color="k")
        axd.scatter([0], [0], s=20, marker="^", color="green")
        axd.set_xlim(-2.8, 2.8)
        axd.set_ylim(-1.0, 3.0)
        axd.set_aspect("equal")
        axd.tick_params(labelsize=5)
        axd.set_title(f"{len(d)} neighbours", fontsize=6)
    fig.suptitle("Where2Imagine labels at nearly the same pose in other episodes (dots, coloured by Δθ: blue −30°, "
                 "red +30°; star: the pair's own label; triangle: the agent, facing up)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_ceiling(out, cfg: CeilingOptions, result: dict, states: list, *, w2i=None, seconds: float = 0.0,
                  overwrite: bool = False) -> dict:
    from imaginenav_data.cards import atomic_output_dir, make_card, write_json

    with atomic_output_dir(out, overwrite=overwrite) as tmp:
        card = make_card("label-ceiling", config=dataclasses.asdict(cfg), w2i=None if w2i is None else str(w2i),
                         demonstrator="human-like", result=result, seconds=round(seconds, 2),
                         privileged="the demonstrator sees the target through the simulator's semantic map "
                                    "(privileged semantics), as in collect-demos; the ceiling knows its internal state",
                         files=["summary.json", "summary.md", "ceiling.png"])
        plot(tmp / "ceiling.png", card, states)
        write_json(tmp / "summary.json", card)
        (tmp / "summary.md").write_text(markdown(card))
    return card
