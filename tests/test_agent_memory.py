"""Selective Foveation Memory: exact keyframes on synthetic embedding streams, incremental vs global,
the O(1) bound of the incremental variant, tier ordering, encoders, and ``memory calibrate``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from imaginenav_data.errors import UserError
from imaginenav_eval.agent.memory import (
    PAPER_THRESHOLDS,
    consecutive_similarities,
    keyframe_index,
    make_memory,
    segment_bounds,
)

POSE = np.zeros(3)


def stream_with_similarities(sims, dim=64, seed=0):
    """Unit embeddings whose consecutive cosine similarities are exactly ``sims``."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=dim)
    f /= np.linalg.norm(f)
    out = [f]
    for c in sims:
        u = rng.normal(size=dim)
        u -= u.dot(f) * f
        u /= np.linalg.norm(u)
        f = c * f + np.sqrt(1.0 - c * c) * u
        f /= np.linalg.norm(f)
        out.append(f)
    return np.asarray(out, np.float32)


def segmented_stream(lengths, dim=64, eps=0.05, seed=0):
    """Segments on orthonormal bases; within a segment frame k = base + eps*(k - m)*w, so the frame
    nearest the segment mean is its middle one (the earlier of the two middles for even lengths)."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(dim, len(lengths) + 1)))
    w = q[:, -1]
    frames, expected = [], []
    t = 0
    for j, n in enumerate(lengths):
        for k in range(n):
            frames.append(q[:, j] + eps * (k - n // 2) * w)
        expected.append((t, t + n - 1, t + (n - 1) // 2))
        t += n
    return np.asarray(frames, np.float32), expected


def feed(mem, emb, start_step=0):
    for i, e in enumerate(emb):
        mem.add(None, POSE + i, start_step + i, embedding=e)
    return mem


# ----------------------------------------------------------------------------------- the building blocks


def test_similarities_segments_and_keyframe_index():
    emb = stream_with_similarities([0.9, 0.5, 0.75, 0.99])
    np.testing.assert_allclose(consecutive_similarities(emb), [0.9, 0.5, 0.75, 0.99], atol=1e-6)
    sims = np.array([0.9, 0.5, 0.75, 0.99])
    assert segment_bounds(sims, 0.8, 0, 4) == [(0, 1), (2, 2), (3, 4)]
    assert segment_bounds(sims, 0.6, 0, 4) == [(0, 1), (2, 4)]
    assert segment_bounds(sims, 0.9, 0, 4) == [(0, 0), (1, 1), (2, 2), (3, 4)]  # s <= tau ends a segment
    assert segment_bounds(sims, 0.8, 2, 4) == [(2, 2), (3, 4)]
    pts = np.array([[0.0], [1.0], [5.0], [6.0]])  # mean 3: nearest are 1 (d=2) and 5 (d=2) -> the first
    assert keyframe_index(pts) == 1
    assert keyframe_index(np.array([[0.0], [10.0], [3.0]])) == 2


@pytest.mark.parametrize("kind", ["global", "incremental"])
def test_known_segments_give_exact_keyframes_and_tiers(kind):
    lengths = [5, 3, 7, 4, 6, 2, 5, 3, 4, 6, 3, 5, 4, 2, 7, 3]  # 16 segments
    emb, expected = segmented_stream(lengths)
    mem = feed(make_memory(kind, n_recent=4, n_medium=5), emb)
    segs = mem.segments()
    tiers = ["distant"] * 7 + ["medium"] * 5 + ["recent"] * 4
    assert segs == [(tier, s, e, k) for tier, (s, e, k) in zip(tiers, expected)]
    kfs = mem.keyframes()
    assert [k.step for k in kfs] == [k for _, _, k in expected]
    assert [k.tier for k in kfs] == tiers
    np.testing.assert_allclose(kfs[3].pose, POSE + expected[3][2])
    st = mem.stats()
    assert st["count"] == 16 and st["per_tier"] == {"distant": 7, "medium": 5, "recent": 4}
    assert st["frames"] == sum(lengths)


def test_global_tiers_use_their_own_thresholds():
    # similarities: 0.77 splits only at tau_r (0.8), 0.7 at tau_r and tau_m, 0.5 at all three
    pattern = [0.95, 0.77, 0.95, 0.7, 0.95, 0.5]
    sims = pattern * 6
    emb = stream_with_similarities(sims)
    mem = feed(make_memory("global", n_recent=3, n_medium=2), emb)
    segs = mem.segments()
    # walk back from frame 36 with tau_r: boundaries before frames 36 (0.5), 34 (0.7), 32 (0.77)
    assert [s[:3] for s in segs if s[0] == "recent"] == [("recent", 32, 33), ("recent", 34, 35), ("recent", 36, 36)]
    # then tau_m from frame 31 down: boundaries at 0.7 and 0.5 only -> (30, 31), (28, 29)
    assert [s[:3] for s in segs if s[0] == "medium"] == [("medium", 28, 29), ("medium", 30, 31)]
    # the rest with tau_d: only 0.5 splits -> segments of 6 frames ending at 27
    dist = [s[:3] for s in segs if s[0] == "distant"]
    assert dist == [("distant", 0, 5), ("distant", 6, 11), ("distant", 12, 17), ("distant", 18, 23),
                    ("distant", 24, 27)]
    # uniform = tau 0.8 everywhere: every 0.77/0.7/0.5 splits
    uni = feed(make_memory("uniform"), emb)
    assert all(t == "uniform" for t, *_ in uni.segments())
    assert len(uni.segments()) == 1 + sum(s <= 0.8 for s in sims)


def test_tier_ordering_and_density():
    rng = np.random.default_rng(3)
    sims = rng.choice([0.97, 0.9, 0.77, 0.7, 0.55], size=400, p=[0.4, 0.25, 0.15, 0.1, 0.1])
    emb = stream_with_similarities(sims, seed=3)
    for kind in ("global", "incremental"):
        mem = feed(make_memory(kind, n_recent=6, n_medium=6), emb)
        segs = mem.segments()
        order = {"distant": 0, "medium": 1, "recent": 2}
        ranks = [order[t] for t, *_ in segs]
        assert ranks == sorted(ranks), kind  # distant, then medium, then recent, in time order
        steps = [k for *_, k in segs]
        assert steps == sorted(steps) and len(set(steps)) == len(steps)
        firsts = [s for _, s, _, _ in segs]
        lasts = [e for _, _, e, _ in segs]
        assert firsts[0] == 0 and lasts[-1] == 400 and all(a == b + 1 for a, b in zip(firsts[1:], lasts[:-1]))

        def frames_per_kf(tier):
            sel = [(e - s + 1) for t, s, e, _ in segs if t == tier]
            return sum(sel) / len(sel)

        assert frames_per_kf("recent") < frames_per_kf("medium") < frames_per_kf("distant"), kind
        assert mem.stats()["per_tier"]["recent"] == 6 and mem.stats()["per_tier"]["medium"] == 6


def test_incremental_partitions_like_global_at_every_step():
    rng = np.random.default_rng(7)
    sims = rng.choice([0.97, 0.9, 0.77, 0.7, 0.55], size=300, p=[0.45, 0.2, 0.15, 0.1, 0.1])
    emb = stream_with_similarities(sims, seed=7)
    g = make_memory("global", n_recent=4, n_medium=3)
    inc = make_memory("incremental", n_recent=4, n_medium=3)
    for i, e in enumerate(emb):
        g.add(None, POSE, i, embedding=e)
        inc.add(None, POSE, i, embedding=e)
        assert [s[:3] for s in inc.segments()] == [s[:3] for s in g.segments()], f"step {i}"
    # representatives: identical for every tier entry made of one tau_r segment
    same = [a == b for a, b in zip(g.segments(), inc.segments())]
    assert sum(same) >= 7  # at least the recent tier (4) and medium entries of one segment
    for a, b in zip(g.segments(), inc.segments()):
        if a[0] == "recent":
            assert a == b


def test_incremental_is_bounded_over_10000_frames():
    rng = np.random.default_rng(11)
    # long stretches of near-identical frames (a wall stared at) force segment / group closures too
    sims = rng.choice([0.995, 0.9, 0.77, 0.7, 0.55], size=9999, p=[0.6, 0.15, 0.1, 0.08, 0.07])
    sims[2000:2400] = 0.999
    emb = stream_with_similarities(sims, dim=32, seed=11)
    mem = make_memory("incremental", n_recent=8, n_medium=8, max_segment=32, max_group=16, max_distant=24,
                      keep_history=False, keep_rgb=False)
    bound = mem.state_bound()
    sizes, work, counts = [], [], []
    for i, e in enumerate(emb):
        mem.add(None, POSE, i, embedding=e)
        sizes.append(mem.state_size())
        work.append(mem.last_update_work)
        if i % 500 == 0 or i == len(emb) - 1:
            counts.append(len(mem.keyframes()))
    assert max(sizes) <= bound
    work_bound = 32 + 16 + 16 + 24 + 3  # close a segment + a medium group + a distant group + a merge
    assert max(work) <= work_bound
    # neither grows with the history: the last 1000 steps are no worse than the first 2000
    assert max(sizes[-1000:]) <= max(sizes[:2000]) + 24 and max(work[-1000:]) <= work_bound
    assert max(counts) <= 8 + 8 + 24 + 1
    st = mem.stats()
    assert st["distant_merges"] > 0 and st["forced_boundaries"] > 0 and st["frames"] == 10000
    # the global variant keeps every frame
    g = feed(make_memory("global", keep_rgb=False), emb[:600])
    assert g.state_size() == 600


def test_full_none_history_and_encoder_path():
    from imaginenav_eval.agent.encoders import make_encoder

    enc = make_encoder("stats")
    # three scenes; within each the frame nearest the mean is the middle (the first of two on a tie)
    frames = [np.full((16, 16, 3), c, np.uint8) for c in (8, 10, 12, 198, 202, 88, 90, 92)]
    full, none = make_memory("full"), make_memory("none")
    glob = make_memory("global", enc, n_recent=2, n_medium=1)
    for i, f in enumerate(frames):
        for m in (full, none, glob):
            m.add(f, (i, 0, 0), i)
        glob.keyframes()  # the planner reads the memory every step here
    assert [k.step for k in full.keyframes()] == list(range(8)) and {k.tier for k in full.keyframes()} == {"full"}
    assert none.keyframes() == [] and none.stats()["count"] == 0
    kfs = glob.keyframes()
    assert [(k.tier, k.step) for k in kfs] == [("medium", 1), ("recent", 3), ("recent", 6)]
    assert np.array_equal(kfs[0].rgb, frames[1]) and kfs[0].embedding.shape == (enc.dim,)
    frames[1][:] = 0  # the memory kept its own copy (a simulator may reuse its buffers)
    assert kfs[0].rgb.max() == 10
    assert full.keyframes()[0].embedding is None  # no encoder: nothing to embed with
    assert make_memory("full", enc).keyframes() == []
    hist = glob.history()
    assert {(h["keyframe"].step, h["keyframe"].tier) for h in hist} >= {(1, "medium"), (3, "recent"), (6, "recent")}
    first = {(h["keyframe"].step, h["keyframe"].tier): h["first_seen_step"] for h in hist}
    assert first[(0, "recent")] == 0 and first[(3, "recent")] == 3
    fe = make_memory("full", enc)
    fe.add(frames[0], POSE, 0)
    assert fe.keyframes()[0].embedding.shape == (enc.dim,)  # with an encoder, full embeds too
    glob.reset()
    assert glob.keyframes() == [] and glob.history() == [] and glob.stats()["frames"] == 0
    with pytest.raises(ValueError):
        full.add(frames[0], POSE, 3)  # steps must increase


def test_thresholds_options_and_bad_input(tmp_path):
    mem = make_memory("global")
    assert mem.thresholds == PAPER_THRESHOLDS
    f = tmp_path / "th.json"
    f.write_text(json.dumps({"thresholds": {"tau_r": 0.9, "tau_m": 0.8, "tau_d": 0.5}, "encoder_kind": "stats"}))
    from imaginenav_eval.agent.encoders import make_encoder

    m = make_memory("incremental", make_encoder("stats"), thresholds=f)
    assert m.thresholds == {"tau_r": 0.9, "tau_m": 0.8, "tau_d": 0.5}
    assert make_memory("uniform", thresholds=f).thresholds == {"tau_r": 0.9, "tau_m": 0.9, "tau_d": 0.9}
    assert make_memory("global", make_encoder("stats"), thresholds="auto").thresholds == PAPER_THRESHOLDS

    class Other:
        kind = "dinov2"

    with pytest.raises(UserError, match="fitted for the 'stats' encoder"):
        make_memory("global", Other(), thresholds=f)
    with pytest.raises(UserError, match="--memory 'lru': choose one of"):
        make_memory("lru")
    with pytest.raises(UserError, match="takes no option"):
        make_memory("full", n_recent=3)
    with pytest.raises(UserError, match="n_recent"):
        make_memory("global", n_recent=0)
    with pytest.raises(UserError, match="tau_d <= tau_m <= tau_r"):
        make_memory("global", thresholds={"tau_r": 0.5, "tau_m": 0.7, "tau_d": 0.6})
    with pytest.raises(UserError, match="no such thresholds file"):
        make_memory("global", thresholds=tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UserError, match="not a readable thresholds JSON"):
        make_memory("global", thresholds=tmp_path / "bad.json")
    with pytest.raises(ValueError, match="no encoder"):
        make_memory("global").add(np.zeros((4, 4, 3), np.uint8), POSE, 0)


# ----------------------------------------------------------------------------------------- encoders


def test_stats_encoder_separates_scenes():
    from imaginenav_data.synthetic import render
    from imaginenav_eval.agent.encoders import make_encoder

    enc = make_encoder("stats")
    a, _ = render((0.0, 0.0, 0.0), 32, 32)
    b, _ = render((0.0, 0.0, 0.1), 32, 32)  # a small turn
    c, _ = render((3.0, 1.0, 2.5), 32, 32)  # elsewhere, facing another way
    e = enc.embed(np.stack([a, b, c]))
    assert e.shape == (3, enc.dim) and e.dtype == np.float32
    s = consecutive_similarities(np.stack([e[0], e[1], e[0], e[2]]))
    assert s[0] > 0.9 and s[2] < s[0] - 0.2
    np.testing.assert_array_equal(enc.embed(a[None]), enc.embed(a[None]))
    with pytest.raises(UserError, match="unknown encoder"):
        make_encoder("clip")


def test_w2i_encoder_from_a_checkpoint(tmp_path):
    import torch

    from imaginenav_eval.agent.encoders import make_encoder
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    torch.manual_seed(0)
    cfg = {"kind": "where2imagine", "arch": "resnet18", "input_size": 32}
    save_checkpoint(tmp_path / "run", "best", build_where2imagine(cfg), cfg)
    enc = make_encoder(f"w2i:{tmp_path / 'run'}")
    rgb = np.random.default_rng(0).integers(0, 256, (3, 24, 24, 3), dtype=np.uint8)
    e = enc.embed(rgb)
    assert e.shape == (3, 512) and e.dtype == np.float32 and np.isfinite(e).all()
    assert enc.kind == "w2i" and enc.thresholds_path == tmp_path / "run" / "best.memory_thresholds.json"
    from imaginenav_eval.agent.encoders import _is_w2i_checkpoint

    assert _is_w2i_checkpoint(tmp_path / "run") and _is_w2i_checkpoint(tmp_path / "run" / "best.safetensors")
    assert not _is_w2i_checkpoint(tmp_path)  # a bare path that is no Where2Imagine run goes to DINOv2
    shared = make_encoder("w2i", predictor=enc.predictor)  # the agent's loaded model, reused
    np.testing.assert_allclose(shared.embed(rgb), e, rtol=1e-5, atol=1e-6)
    with pytest.raises(UserError, match="needs a Where2Imagine checkpoint"):
        make_encoder("w2i")


def test_dinov2_encoder_from_local_weights(tmp_path):
    pytest.importorskip("timm")
    import torch
    from safetensors.torch import save_file
    from timm.models.vision_transformer import VisionTransformer

    from imaginenav_eval.agent.encoders import dinov2_arch, make_encoder

    torch.manual_seed(0)
    tiny = VisionTransformer(img_size=28, patch_size=14, embed_dim=64, depth=2, num_heads=1, init_values=1e-5,
                             num_classes=0)
    state = tiny.state_dict()
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "model.safetensors"))
    official = dict(state, mask_token=torch.zeros(1, 64))  # the layout of Meta's *_pretrain.pth files
    torch.save(official, tmp_path / "dinov2_tiny_pretrain.pth")
    assert dinov2_arch(state)["depth"] == 2 and dinov2_arch(state)["embed_dim"] == 64
    rgb = np.random.default_rng(1).integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    a = make_encoder(f"dinov2:{tmp_path / 'model.safetensors'}", image_size=28)
    b = make_encoder(str(tmp_path / "dinov2_tiny_pretrain.pth"), image_size=28)
    ea, eb = a.embed(rgb), b.embed(rgb)
    assert ea.shape == (2, 64) and a.kind == "dinov2" and a.dim == 64
    np.testing.assert_allclose(ea, eb, rtol=1e-5, atol=1e-5)
    # the class token of the model itself, at the same preprocessing
    x = torch.nn.functional.interpolate(torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255, size=(28, 28),
                                        mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
    x = ((x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
         / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
    with torch.inference_mode():
        np.testing.assert_allclose(ea, tiny.eval()(x).numpy(), rtol=1e-4, atol=1e-5)
    with pytest.raises(UserError, match="not a multiple of the patch"):
        make_encoder(f"dinov2:{tmp_path / 'model.safetensors'}", image_size=30)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="unreadable weights"):
        make_encoder(f"dinov2:{tmp_path / 'junk.pth'}")
    with pytest.raises(UserError, match="no such file"):
        make_encoder(f"dinov2:{tmp_path / 'missing'}")


# ---------------------------------------------------------------------------------- calibrate, bench


@pytest.fixture(scope="module")
def tiny_trajectories(tmp_path_factory):
    from imaginenav_data.synthetic import synthetic_episode
    from imaginenav_data.trajectories import open_trajectory_writer

    path = tmp_path_factory.mktemp("memcal") / "demos"
    with open_trajectory_writer(path, format="parquet") as w:
        for i in range(5):
            w.write(synthetic_episode(i, n_frames=60, height=32, width=32, seed=3))
    return path


def _cli(*args):
    from typer.testing import CliRunner

    from imaginenav_eval.cli.app import app

    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def _one_line_error(res, needle):
    assert res.exit_code == 2, res.output
    err = res.stderr if hasattr(res, "stderr") else res.output
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("imaginenav: error:") and needle in lines[0], err


def test_calibrate_fits_the_density_and_the_memory_loads_it(tiny_trajectories, tmp_path):
    out = tmp_path / "stats_thresholds.json"
    args = ["memory", "calibrate", "--trajectories", str(tiny_trajectories), "--encoder", "stats", "--out", str(out),
            "--n-recent", "4", "--n-medium", "4", "--episode-frames", "60", "--uniform-keyframes", "24",
            "--target-keyframes", "12", "--no-progress"]
    res = _cli(*args)
    assert res.exit_code == 0, res.output
    card = json.loads(out.read_text())
    assert out.with_suffix(".png").stat().st_size > 10_000
    th = card["thresholds"]
    assert th["tau_d"] < th["tau_m"] < th["tau_r"]
    w = card["fit"]["windows"]
    assert w["count"] == 5 and abs(w["mean_keyframes"] - 12) <= 1.0
    assert abs(w["uniform_keyframes_at_tau_r"] - 24) <= 1.5
    fpk = w["frames_per_keyframe"]
    assert fpk["recent"] < fpk["medium"] < fpk["distant"]
    assert card["encoder_kind"] == "stats" and card["data"]["frames"] == 300 and "objective" in card
    from imaginenav_eval.agent.encoders import make_encoder

    mem = make_memory("global", make_encoder("stats"), thresholds=out, n_recent=4, n_medium=4)
    assert mem.thresholds == th
    # the same memory on the same data reproduces the fitted count
    from imaginenav_data.trajectories import read_trajectories

    ep = next(iter(read_trajectories(tiny_trajectories)))
    for i in range(ep.num_frames):
        mem.add(ep.rgb[i], ep.pose[i], i)
    assert mem.stats()["per_tier"]["recent"] == 4
    # reproducible, and no silent replacement
    first = {k: v for k, v in card.items() if k != "created_utc"}
    _one_line_error(_cli(*args), "already exists")
    assert _cli(*args, "--overwrite").exit_code == 0
    again = {k: v for k, v in json.loads(out.read_text()).items() if k != "created_utc"}
    assert again == first


def test_calibrate_bad_input(tiny_trajectories, tmp_path):
    base = ["memory", "calibrate", "--trajectories", str(tiny_trajectories), "--no-progress"]
    _one_line_error(_cli(*base, "--encoder", "clip", "--out", str(tmp_path / "a.json")), "unknown encoder")
    _one_line_error(_cli(*base, "--encoder", "stats"), "give --out")
    _one_line_error(_cli(*base, "--encoder", "stats", "--out", str(tmp_path / "a.txt")), "must be a .json")
    _one_line_error(_cli(*base, "--encoder", "stats", "--out", str(tmp_path / "a.json"), "--episode-frames", "400"),
                    "fewer than one window")
    _one_line_error(_cli(*base, "--encoder", "stats", "--out", str(tmp_path / "a.json"), "--episode-frames", "60",
                         "--target-keyframes", "10"), "must exceed n_recent + n_medium")
    _one_line_error(_cli("memory", "calibrate", "--trajectories", str(tmp_path / "nope"), "--encoder", "stats",
                         "--out", str(tmp_path / "a.json")), "no such file")
    assert not (tmp_path / "a.json").exists() and not (tmp_path / "a.png").exists()


def test_bench_memory_reports_both_variants():
    from imaginenav_eval.agent.memory_bench import bench_memory, format_memory_bench

    r = bench_memory(steps=(10, 40), repeats=1, pin=False, kinds=("incremental", "global"))
    assert set(r["kinds"]) == {"incremental", "global"}
    for k in r["kinds"].values():
        assert set(k["latency_ms"]) == {10, 40} and k["ratio"] > 0
    assert r["kinds"]["global"]["stored_frames"] == 46 and r["kinds"]["incremental"]["stored_frames"] < 46
    assert "incremental" in format_memory_bench(r)
