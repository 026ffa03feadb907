"""Planners: offline scoring (target, co-occurrence, open space, novelty), seeded random, and the VLM
client against a real HTTP server on loopback (retries, timeouts, repairs, request shapes, budget)."""

import json
import math

import cv2
import numpy as np
import pytest
from vlm_fake_server import (
    FakeVLMServer,
    answer,
    decode_image,
    fenced,
    option_text,
    prose,
    raw,
    reply,
    single_quoted,
    slow,
    status,
    truncated,
)

from imaginenav_data.errors import UserError
from imaginenav_eval.agent import cooccurrence as co
from imaginenav_eval.agent.planners import OfflinePlanner, PromptTemplate, make_planner
from imaginenav_eval.agent.types import PRIV_OFFLINE_PLANNER, Goal, Keyframe, Option
from imaginenav_eval.agent.vlm import VLMConfigError, choice_schema, detect_server, parse_answer, parse_retry_after
from imaginenav_eval.sim.objects import CATEGORY_INDEX

H = W = 32


@pytest.fixture(autouse=True)
def _fresh_budgets():
    """max_calls budgets are shared per process by (base URL, model, limit): ports get reused between tests."""
    from imaginenav_eval.agent.vlm import reset_request_budgets

    reset_request_budgets()
    yield


def _goal(cat="toilet", task="objectnav", image=None):
    return Goal(task=task, category=cat, category_index=CATEGORY_INDEX[cat], image=image)


def _options(n=6, depth=2.0, seed=0, indices=None):
    rng = np.random.default_rng(seed)
    out = []
    for k, i in enumerate(indices if indices is not None else range(n)):
        out.append(Option(index=i, rel=np.zeros(3), pose=np.zeros(3),
                          rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                          depth=np.full((H, W), depth, np.float32), semantic=np.zeros((H, W), np.int32)))
    return out


def _paint(opt, cat, share):
    """Mark the first ``share`` of ``opt``'s pixels as ``cat``."""
    flat = opt.semantic.reshape(-1)
    flat[: int(round(share * flat.size))] = CATEGORY_INDEX[cat]


def _keyframes(n=2):
    rng = np.random.default_rng(5)
    return [Keyframe(step=3 * i, pose=np.zeros(3), tier=("recent", "medium", "distant")[i % 3],
                     rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8)) for i in range(n)]


# ------------------------------------------------------------------------------------ offline

def test_offline_picks_the_view_showing_the_target_over_priors_and_open_space():
    opts = _options(depth=3.0)
    _paint(opts[3], "toilet", 0.01)
    for i in (0, 1, 2):
        _paint(opts[i], "sink", 0.3)
    opts[5].depth[:] = 5.0  # wide open elsewhere
    p = make_planner("offline", seed=0)
    d = p.choose(opts, [], _goal("toilet"), step=0)
    assert d.choice == 3
    assert "toilet visible" in d.reason and "decided by target" in d.reason
    assert p.privileged == [PRIV_OFFLINE_PLANNER]
    # a bigger share of the target wins among views that show it
    _paint(opts[1], "toilet", 0.04)
    assert p.choose(opts, [], _goal("toilet"), step=1).choice == 1


def test_offline_on_a_rendered_panorama_picks_a_view_showing_the_goal_category():
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    h = generate_house(0)
    ep = generate_episodes(h, 3, seed=0, task="insinav")[0]
    env = NavEnv(width=64, height=64)
    try:
        env.reset(ep)
        x, y, yaw = ep.goal_image_pose
        views = [env.render_at((x, y, yaw + (i - 2) * math.pi / 3)) for i in range(6)]  # view 2 faces the goal
    finally:
        env.close()
    opts = [Option(index=i, rel=np.zeros(3), pose=np.zeros(3), rgb=v["rgb"], depth=v["depth"], semantic=v["semantic"])
            for i, v in enumerate(views)]
    goal = _goal(ep.object_category, task="insinav", image=views[2]["rgb"])
    shows = [float((v["semantic"] == goal.category_index).mean()) for v in views]
    assert shows[2] > 0.02 and min(shows) == 0.0  # view 2 shows the goal category, some views do not
    p = make_planner("offline")
    d = p.choose(opts, [], goal, step=0)
    assert shows[d.choice] > 0.001 and f"{ep.object_category} visible" in d.reason
    total = p.score(opts, [], goal)["total"]
    assert min(total[i] for i in range(6) if shows[i] > 0.001) > max(total[i] for i in range(6) if shows[i] == 0)


def test_cooccurrence_ordering_follows_the_prior():
    p = OfflinePlanner(w_open=0.0, w_novel=0.0)
    for target, ranked in (("toilet", ["sink", "bathtub", "cabinet", "sofa"]),
                           ("tv_monitor", ["sofa", "desk", "cabinet", "toilet"]),
                           ("bed", ["wardrobe", "cabinet", "desk", "counter"])):
        opts = _options(len(ranked), depth=3.0)
        for o, cat in zip(opts, ranked):
            _paint(o, cat, 0.1)
        sc = p.score(opts, [], _goal(target))
        total = sc["total"]
        assert all(total[i] > total[i + 1] for i in range(len(ranked) - 2)), (target, total)
        assert total[-1] <= total[-2]
        d = p.choose(opts, [], _goal(target), step=0)
        assert d.choice == 0 and "decided by cooccurrence" in d.reason and ranked[0] in d.reason
    # several related objects add up (noisy-or) and stay within [0, 1]
    opts = _options(2, depth=3.0)
    _paint(opts[0], "sink", 0.1)
    opts[1].semantic.reshape(-1)[:300] = CATEGORY_INDEX["sink"]
    opts[1].semantic.reshape(-1)[300:600] = CATEGORY_INDEX["bathtub"]
    t = p.score(opts, [], _goal("toilet"))["terms"][:, 1]
    assert t[1] > t[0] and 0 < t[1] <= 1
    # only objects seen at least cooc_min_depth away count: nearer ones are in the room already in view
    opts[0].depth[:] = 1.0
    t = p.score(opts, [], _goal("toilet"))["terms"][:, 1]
    assert t[0] == 0.0 and t[1] > 0
    assert OfflinePlanner(cooc_min_depth=0.0).score(opts, [], _goal("toilet"))["terms"][0, 1] > 0
    opts[0].depth = None  # no depth: every pixel counts
    assert p.score(opts, [], _goal("toilet"))["terms"][0, 1] > 0


def test_prior_table_is_valid_and_a_user_table_replaces_it(tmp_path):
    assert co.check_prior(co.PRIOR) == co.PRIOR
    assert set(co.PRIOR) == {"chair", "bed", "plant", "toilet", "tv_monitor", "sofa"}
    f = tmp_path / "prior.json"
    f.write_text(json.dumps({"toilet": {"sofa": 1.0}}))
    opts = _options(2, depth=3.0)
    _paint(opts[0], "sink", 0.1)
    _paint(opts[1], "sofa", 0.1)
    assert make_planner("offline", cooccurrence=str(f)).choose(opts, [], _goal("toilet"), step=0).choice == 1
    assert make_planner("offline").choose(opts, [], _goal("toilet"), step=0).choice == 0
    f.write_text(json.dumps({"toilet": {"spaceship": 0.5}}))
    with pytest.raises(UserError, match="unknown category 'spaceship'"):
        make_planner("offline", cooccurrence=str(f))
    f.write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        make_planner("offline", cooccurrence=str(f))


def test_open_space_from_depth_ignores_holes():
    opts = _options(3, depth=1.0)
    opts[1].depth[:, W // 3: W - W // 3] = 4.5
    opts[2].depth[:] = 0.0  # all holes: unknown, neutral 0.5
    opts[2].depth[0, W // 2] = 5.0
    p = OfflinePlanner()
    sc = p.score(opts, [], _goal("chair"))
    assert sc["terms"][1, 2] == pytest.approx((4.5 - 0.5) / 4.5)
    assert sc["terms"][2, 2] == pytest.approx(1.0)  # the one known pixel
    opts[2].depth[:] = np.nan
    assert p.score(opts, [], _goal("chair"))["terms"][2, 2] == 0.5
    d = p.choose(opts, [], _goal("chair"), step=0)
    assert d.choice == 1 and "decided by open space" in d.reason


def _embed(rgb):
    a = np.asarray(rgb, np.float64)
    return a.reshape(len(a), -1)[:, :96] - 127.5  # random images: nearly orthogonal embeddings


def test_novelty_prefers_views_unlike_the_memory_keyframes():
    opts = _options()
    kfs = [Keyframe(step=i, pose=np.zeros(3), tier="recent", embedding=_embed(opts[i].rgb[None])[0]) for i in range(5)]
    p = OfflinePlanner()
    d = p.choose(opts, kfs, _goal("plant"), step=0, embed=_embed)
    assert d.choice == 5 and "decided by novelty" in d.reason
    nov = p.score(opts, kfs, _goal("plant"), embed=_embed)["terms"][:, 3]
    assert np.allclose(nov[:5], 0.0, atol=1e-9) and nov[5] > 0.5
    # keyframes without embeddings are embedded from their rgb
    kfs_rgb = [Keyframe(step=i, pose=np.zeros(3), tier="recent", rgb=opts[i].rgb) for i in range(5)]
    assert p.choose(opts, kfs_rgb, _goal("plant"), step=1, embed=_embed).choice == 5
    # mismatched dimensions are an error, not a silent zero
    bad = [Keyframe(step=0, pose=np.zeros(3), tier="recent", embedding=np.ones(3))]
    with pytest.raises(ValueError, match="dims"):
        p.choose(opts, bad, _goal("plant"), step=2, embed=_embed)


def test_offline_planner_restricted_to_the_vlm_planners_inputs():
    """inputs="vlm": no depth (open space off, co-occurrence counts every pixel), no keyframe poses (no
    unexplored term), novelty only against the keyframes the VLM planner would be shown."""
    from imaginenav_eval.agent.planners import memory_subset

    opts = _options()
    for i, o in enumerate(opts):
        o.depth[:] = 1.0 + 0.5 * i  # the deeper, the more open
        o.pose = np.array([float(i), 0.0, 0.0])
    kfs = [Keyframe(step=i, pose=np.array([5.0, 0.0, 0.0]), tier="recent", rgb=opts[0].rgb if i == 3 else
                    np.random.default_rng(100 + i).integers(0, 255, (H, W, 3), dtype=np.uint8)) for i in range(14)]
    for k in kfs:
        k.embedding = _embed(k.rgb[None])[0]
    shown = memory_subset(kfs, 12)
    assert len(shown) == 12 and kfs[3] not in shown  # the keyframe that looks like option 0 is not shown
    full, vlm = OfflinePlanner(), OfflinePlanner(inputs="vlm")
    f = full.score(opts, kfs, _goal("plant"), embed=_embed)
    v = vlm.score(opts, kfs, _goal("plant"), embed=_embed)
    assert f["terms"][:, 2].tolist() == sorted(f["terms"][:, 2].tolist()) and f["terms"][5, 2] > f["terms"][0, 2]
    assert np.all(v["terms"][:, 2] == 0.0)  # open space off
    assert f["unexplored_used"] and not v["unexplored_used"] and np.all(v["terms"][:, 4] == 0.0)
    assert f["terms"][0, 3] == pytest.approx(0.0, abs=1e-9) and v["terms"][0, 3] > 0.5  # novelty vs the shown ones
    assert full.inputs() == ["imagined-rgb", "imagined-semantic", "imagined-depth", "option-waypoints",
                             "keyframe-poses", "keyframe-embeddings(all)",
                             "checked-targets(own choices, insinav)"]
    assert vlm.inputs() == ["imagined-rgb", "imagined-semantic", "keyframe-rgb(<=12)"]
    vlm.choose(opts, kfs, _goal("plant"), step=1, embed=_embed)  # a goal with its category as text
    assert vlm.inputs()[-1] == "goal-category-text"
    assert vlm.stats()["inputs"] == vlm.inputs()
    # the default is today's planner: the same scores as before the option
    assert np.array_equal(OfflinePlanner(inputs="full").score(opts, kfs, _goal("plant"), embed=_embed)["total"],
                          f["total"])
    with pytest.raises(UserError, match="inputs"):
        make_planner("offline", inputs="some")
    with FakeVLMServer() as srv:
        p = _vlm(srv, max_memory=4)
        assert p.inputs() == ["imagined-rgb", "option-directions", "keyframe-rgb(<=4)"]
        p.choose(_options(), [], _goal("chair", task="insinav", image=np.zeros((H, W, 3), np.uint8)), step=0)
        assert "goal-image" in p.stats()["inputs"]


def _block(opt, cat, depth, rows=(10, 20), cols=(13, 19)):
    """A compact object: a block of ``cat`` pixels at ``depth`` in the middle of ``opt``'s view."""
    opt.semantic[rows[0]:rows[1], cols[0]:cols[1]] = CATEGORY_INDEX[cat]
    opt.depth[rows[0]:rows[1], cols[0]:cols[1]] = depth


def _lure_options():
    """View 3 shows a chair 2 m ahead; view 5 is the most open (5 m) and shows none."""
    opts = _options(depth=2.5)
    _block(opts[3], "chair", 2.0)
    opts[5].depth[:] = 5.0
    return opts


def test_offline_checked_targets_stop_luring_on_insinav_only():
    """A goal-category object the agent walked up to without the detector firing stops counting on InsINav (one goal
    instance: it is a look-alike); on ObjectNav (any instance is a goal) and with --planner-checked off it keeps
    luring; ``on`` applies it to ObjectNav too."""
    ins, obj = _goal("chair", task="insinav"), _goal("chair")
    for checked, goal, lured in (("auto", ins, False), ("auto", obj, True), ("off", ins, True), ("on", obj, False)):
        p = make_planner("offline", seed=0, checked=checked)
        p.reset(seed=0)
        assert p.choose(_lure_options(), [], goal, step=0).choice == 3  # the chair in view: go and look
        second = p.choose(_lure_options(), [], goal, step=11)
        assert (second.choice == 3) == lured, (checked, goal.task, second.reason)
        if not lured:
            assert second.choice == 5 and "already checked skipped" in p.log[-1]["reason"]
            assert p.log[-1]["checked"] == 1
    # a new episode forgets what was checked
    p.reset(seed=1)
    assert p.choose(_lure_options(), [], obj, step=0).choice == 3


def test_offline_checked_targets_keep_other_objects_and_far_ones():
    """Only pixels near a checked centre are skipped: a chair elsewhere (view 1 faces the other way) still lures; an
    object beyond check_distance when chosen is not recorded (the agent did not get close enough to judge it)."""
    goal = _goal("chair", task="insinav")
    p = make_planner("offline", seed=0)
    p.reset(seed=0)
    assert p.choose(_lure_options(), [], goal, step=0).choice == 3
    opts = _lure_options()
    opts[1].pose = np.array([0.0, 0.0, math.pi])  # from the same spot, facing the other way: another chair
    _block(opts[1], "chair", 2.0)
    assert p.choose(opts, [], goal, step=11).choice == 1
    far = make_planner("offline", seed=0, check_distance=1.5)
    far.reset(seed=0)
    assert far.choose(_lure_options(), [], goal, step=0).choice == 3
    assert far.choose(_lure_options(), [], goal, step=11).choice == 3  # 2 m > 1.5 m: never judged
    # the planner restricted to the VLM's inputs has no depth nor waypoints: the rule is off
    vlm = make_planner("offline", seed=0, inputs="vlm")
    assert not vlm.checks(goal) and not any(i.startswith("checked") for i in vlm.inputs())
    with pytest.raises(UserError, match="checked: expected auto, on or off"):
        make_planner("offline", checked="sometimes")


def test_offline_ties_are_broken_by_a_seeded_draw():
    opts = _options()  # all identical scores
    picks = [make_planner("offline", seed=s).choose(opts, [], _goal("sofa"), step=7) for s in range(12)]
    again = [make_planner("offline", seed=s).choose(opts, [], _goal("sofa"), step=7) for s in range(12)]
    assert [d.choice for d in picks] == [d.choice for d in again]
    assert len({d.choice for d in picks}) > 1
    assert "seeded tie-break" in picks[0].reason


def test_random_planner_is_seeded_and_uniform():
    opts = _options()
    a = make_planner("random", seed=3)
    b = make_planner("random", seed=3)
    ca = [a.choose(opts, [], _goal(), step=s).choice for s in range(120)]
    cb = [b.choose(opts, [], _goal(), step=s).choice for s in range(120)]
    cc = [make_planner("random", seed=4).choose(opts, [], _goal(), step=s).choice for s in range(120)]
    assert ca == cb and ca != cc
    counts = np.bincount(ca, minlength=6)
    assert counts.min() >= 8, counts
    assert a.stats()["calls"] == 120 and a.privileged == []


def test_make_planner_rejects_bad_kinds_and_options():
    with pytest.raises(UserError, match="--planner"):
        make_planner("oracle")
    with pytest.raises(UserError, match="unexpected keyword"):
        make_planner("offline", colour="red")
    with pytest.raises(UserError, match="w_target"):
        make_planner("offline", w_target=-1)
    with pytest.raises(UserError, match="images"):
        make_planner("vlm", base_url="http://127.0.0.1:9/v1", images="mosaic", api_key_env=None)
    with pytest.raises(UserError, match="base_url"):
        make_planner("vlm", base_url="localhost:8000", api_key_env=None)


# ------------------------------------------------------------------------------------ answers

@pytest.mark.parametrize("text,choice,repair", [
    ('{"Reason": "a sink", "Choice": 3}', 3, None),
    ('```json\n{"Reason": "r", "Choice": 2}\n```', 2, "code-fence"),
    ("{'Reason': 'python', 'Choice': 4}", 4, "python-literal"),
    ('{"Reason": "t", "Choice": "Option 5"}', 5, "choice-text"),
    ('I choose this. {"Reason": "p", "Choice": 1} Hope it helps.', 1, "prose-around"),
    ('{"reason": "lower", "choice": "2",}', 2, "python-literal"),
    ('{reason: \u201cbare keys\u201d, choice: 2,}', 2, "quotes-commas"),
    ("<think>option 6 maybe {x}</think>\n{\"Reason\": \"q\", \"Choice\": 6}", 6, "think-block"),
    ('"Choice": 3, "Reason": "broken', 3, "regex"),
    ("Option 2", 2, "bare-number"),
    ('{"Reason": "f", "Choice": 4.0}', 4, "choice-float"),
])
def test_parse_answer_repairs_real_vlm_answers(text, choice, repair):
    a = parse_answer(text, 6)
    assert a.choice == choice and a.error is None
    assert (repair in a.repairs) if repair else a.repairs == []


@pytest.mark.parametrize("text,err", [
    ('{"Reason": "x", "Choice": 9}', "out of range"),
    ('{"Reason": "x", "Choice": 0}', "out of range"),
    ('{"Reason": "x", "Choice": "left"}', "not an option number"),
    ("I would go left.", "no choice"),
    ("", "empty"),
    ('{"Reason": "x", "Choice": true}', "not an option number"),
    ('<think>Option 3 has a sink, so "Choice": 3 would', "cut off inside its <think>"),
])
def test_parse_answer_refuses_unusable_answers(text, err):
    a = parse_answer(text, 6)
    assert a.choice is None and err in a.error


def test_retry_after_parsing_and_server_detection():
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == pytest.approx(10.0)
    assert parse_retry_after("soon") is None and parse_retry_after(None) is None
    assert detect_server("https://api.openai.com/v1") == "openai"
    assert detect_server("http://localhost:11434/v1") == "ollama"
    assert detect_server("http://gpu:8000/v1") == "vllm"
    assert detect_server("http://gpu:30000/v1") == "sglang"
    assert detect_server("http://gpu:1234/v1") == "openai"


# ------------------------------------------------------------------------------------ VLM over HTTP

def _vlm(srv, **kw):
    kw.setdefault("api_key_env", None)
    kw.setdefault("backoff_s", 0.01)
    kw.setdefault("tile", 64)
    kw.setdefault("memory_tile", 48)
    return make_planner("vlm", base_url=kw.pop("base_url", srv.base_url), model=kw.pop("model", "fake"), **kw)


def test_vlm_retries_429_honouring_retry_after_and_500_then_answers():
    with FakeVLMServer([status(429, retry_after=1), status(503), answer(3, "a sink is there")]) as srv:
        p = _vlm(srv)
        d = p.choose(_options(), _keyframes(), _goal(), step=4)
        assert len(srv.requests) == 3
    assert d.choice == 2 and d.reason == "a sink is there" and not d.fallback
    rec = p.log[-1]
    assert rec["retries"] == 2 and rec["requests"] == 3 and rec["label"] == 3
    assert any("HTTP 429" in e for e in rec["errors"]) and any("HTTP 503" in e for e in rec["errors"])
    s = p.stats()
    assert s["wait_s"] >= 1.0  # Retry-After: 1 beat the 0.01 s backoff
    assert s["retries"] == 2 and s["requests"] == 3 and s["vlm_decisions"] == 1 and s["fallbacks"] == 0
    assert d.latency_s > 0 and s["latency_s_sum"] == pytest.approx(d.latency_s)


def test_vlm_timeout_and_malformed_bodies_are_retried():
    with FakeVLMServer([slow(1.5), raw("<html>bad gateway</html>"), raw('{"choices": []}'), answer(5)]) as srv:
        p = _vlm(srv, timeout_s=0.3)
        d = p.choose(_options(), [], _goal(), step=0)
    errs = p.log[-1]["errors"]
    assert d.choice == 4 and not d.fallback
    assert any("timed out" in e for e in errs) and any("not JSON" in e for e in errs)
    assert any("no message content" in e for e in errs)


def test_vlm_falls_back_to_a_seeded_random_choice_when_all_fails():
    def run(seed):
        with FakeVLMServer(default=status(500)) as srv:
            p = _vlm(srv, retries=2, seed=seed)
            d = p.choose(_options(), [], _goal(), step=9)
            return p, d, len(srv.requests)

    p, d, n = run(1)
    assert n == 3 and d.fallback and d.reason.startswith("fallback (seeded random choice)") and "HTTP 500" in d.reason
    s = p.stats()
    assert s["fallbacks"] == 1 and s["failures"] == 1 and s["vlm_decisions"] == 0
    assert p.log[-1]["fallback_kind"] == "random" and p.privileged == []
    assert run(1)[1].choice == d.choice


def test_vlm_offline_fallback_is_declared_privileged_and_uses_the_semantics():
    opts = _options()
    _paint(opts[4], "toilet", 0.05)
    with FakeVLMServer(default=reply("I cannot decide.")) as srv:
        p = _vlm(srv, fallback="offline", reask=1)
        d = p.choose(opts, [], _goal("toilet"), step=0)
        assert len(srv.requests) == 2  # the answer, then one re-ask
    assert p.privileged == [PRIV_OFFLINE_PLANNER]
    assert d.fallback and d.choice == 4 and "offline planner" in d.reason and "no choice found" in d.reason


@pytest.mark.parametrize("resp,repair", [(fenced(2), "code-fence"), (single_quoted(2), "python-literal"),
                                         (option_text(2), "choice-text"), (prose(2), "prose-around")])
def test_vlm_repairs_broken_answers_from_the_server(resp, repair):
    with FakeVLMServer([resp]) as srv:
        p = _vlm(srv)
        d = p.choose(_options(indices=[0, 2, 4]), [], _goal(), step=0)
    assert d.choice == 2 and not d.fallback  # label 2 = the second option = view 2
    assert repair in p.log[-1]["repairs"] and p.stats()["repaired"] == 1


def test_vlm_reasks_after_an_out_of_range_choice():
    with FakeVLMServer([answer(9), answer(6, "open door")]) as srv:
        p = _vlm(srv)
        d = p.choose(_options(), [], _goal(), step=0)
        second = srv.requests[1].body["messages"]
    assert d.choice == 5 and d.reason == "open door"
    assert second[-2] == {"role": "assistant", "content": json.dumps({"Reason": "it looks promising", "Choice": 9})}
    assert "out of range 1..6" in second[-1]["content"]
    assert p.stats()["reasks"] == 1 and p.stats()["prompt_tokens"] == 240


def _constraint_keys(body):
    return {k for k in ("response_format", "structured_outputs", "format", "guided_json") if k in body}


def test_request_shapes_per_server_and_json_mode():
    schema = choice_schema(6)
    assert schema["properties"]["Choice"]["enum"] == [1, 2, 3, 4, 5, 6]
    with FakeVLMServer() as srv:
        for server, key in (("openai", "response_format"), ("vllm", "structured_outputs"),
                            ("sglang", "response_format"), ("ollama", "response_format")):
            _vlm(srv, server=server).choose(_options(), [], _goal(), step=0)
            body = srv.requests[-1].body
            assert srv.requests[-1].path == "/v1/chat/completions"
            assert _constraint_keys(body) == {key}, server
            if key == "response_format":
                rf = body["response_format"]
                assert rf["type"] == "json_schema" and rf["json_schema"]["schema"] == schema
                assert rf["json_schema"].get("strict") is (True if server in ("openai", "ollama") else None)
            else:
                assert body["structured_outputs"] == {"json": schema}
        _vlm(srv, server="vllm", json_mode="none").choose(_options(), [], _goal(), step=0)
        assert _constraint_keys(srv.requests[-1].body) == set()
        # Ollama's native API: /api/chat, format = schema, raw base64 images on the message
        p = _vlm(srv, server="ollama", base_url=srv.base_url_native)
        d = p.choose(_options(), _keyframes(), _goal(), step=0)
        r = srv.requests[-1]
        assert r.path == "/api/chat" and r.body["format"] == schema and r.body["stream"] is False
        user = r.body["messages"][-1]
        assert isinstance(user["content"], str) and len(user["images"]) == 1  # ollama: one stitched image
        assert decode_image(user["images"][0])[:2] == b"\xff\xd8"
        assert d.choice == 0 and p.stats()["prompt_tokens"] == 120


def test_image_layouts_stitched_single_and_separate():
    goal = _goal("chair", task="insinav", image=np.full((H, W, 3), 200, np.uint8))
    kfs = _keyframes(3)
    with FakeVLMServer() as srv:
        cases = [(dict(), 3), (dict(single_image=True), 1), (dict(server="vllm"), 1),
                 (dict(images="separate"), 1 + 6 + 3), (dict(images="separate", max_memory=2), 1 + 6 + 2)]
        for opts, n_images in cases:
            _vlm(srv, **opts).choose(_options(), kfs, goal, step=0)
            r = srv.requests[-1]
            urls = r.images()
            assert len(urls) == n_images, opts
            assert all(u.startswith("data:image/jpeg;base64,") for u in urls)
            assert "goal image" in " ".join(r.texts()).lower()
        # the stitched options strip: 6 labelled tiles side by side
        _vlm(srv, image_format="png").choose(_options(), kfs, goal, step=0)
        strip = cv2.imdecode(np.frombuffer(decode_image(srv.requests[-1].images()[0]), np.uint8), cv2.IMREAD_COLOR)
        assert srv.requests[-1].images()[0].startswith("data:image/png;base64,")
        assert strip.shape[1] == 6 * 64 + 5 * 4 and strip.shape[0] > 64
        # no memory yet: no memory image, and the prompt says so
        _vlm(srv).choose(_options(), [], _goal(), step=0)
        assert len(srv.requests[-1].images()) == 1 and "no memory keyframes yet" in srv.requests[-1].texts()[-1]
    with pytest.raises(UserError, match="separate images"):
        _vlm(srv, images="separate", single_image=True)


def test_json_auto_downgrades_once_when_the_server_refuses_the_schema():
    with FakeVLMServer([status(400, body='{"error": {"message": "unknown field response_format"}}'),
                        answer(2), answer(4)]) as srv:
        p = _vlm(srv, json_mode="auto")
        d1 = p.choose(_options(), [], _goal(), step=0)
        d2 = p.choose(_options(), [], _goal(), step=1)
        bodies = [r.body for r in srv.requests]
    assert [d1.choice, d2.choice] == [1, 3]
    assert "response_format" in bodies[0] and "response_format" not in bodies[1] and "response_format" not in bodies[2]
    assert p.stats()["json_downgraded"] is True
    with FakeVLMServer([status(400, body='{"error": {"message": "maximum context length exceeded"}}')]) as srv:
        p = _vlm(srv, json_mode="auto")  # a 400 about something else is no reason to drop the schema
        d = p.choose(_options(), [], _goal(), step=0)
        assert len(srv.requests) == 1 and d.fallback and p.stats()["json_downgraded"] is False
    with FakeVLMServer([status(400, body='{"error": {"message": "response_format is not supported"}}')]) as srv:
        # schema mode: refusing it is a failure, not a silent downgrade
        p = _vlm(srv, json_mode="schema")
        d = p.choose(_options(), [], _goal(), step=0)
        assert len(srv.requests) == 1
    assert d.fallback and "HTTP 400" in d.reason


def test_api_key_read_from_the_environment_never_recorded(monkeypatch):
    secret = "sk-test-SECRET-123456"
    monkeypatch.setenv("H5_TEST_KEY", secret)
    with FakeVLMServer() as srv:
        p = _vlm(srv, api_key_env="H5_TEST_KEY")
        d = p.choose(_options(), [], _goal(), step=0)
        assert srv.requests[-1].headers["authorization"] == "Bearer " + secret
        _vlm(srv, api_key_env=None).choose(_options(), [], _goal(), step=0)
        assert "authorization" not in srv.requests[-1].headers
    blob = json.dumps([p.stats(), p.log, d.reason, d.raw], default=str) + repr(p.client.__dict__)
    assert secret not in blob and "H5_TEST_KEY" in blob
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(UserError, match="OPENAI_API_KEY is not set"):
        make_planner("vlm", base_url="https://api.openai.com/v1", model="gpt-4o-mini")


def test_too_many_images_is_a_configuration_error_with_a_hint():
    body = '{"object": "error", "message": "At most 1 image(s) may be provided in one request.", "code": 400}'
    with FakeVLMServer([status(400, body=body)]) as srv:
        p = _vlm(srv, server="vllm", images="separate")
        with pytest.raises(VLMConfigError, match="--vlm-single-image on"):
            p.choose(_options(), _keyframes(), _goal(), step=0)
        assert p.client.json_downgraded is False


def test_single_image_auto_adapts_on_the_first_refusal_of_several_images():
    """A one-image server (vLLM's default, Llama-3.2-Vision or Gemma 3 on Ollama) behind an URL that auto
    does not recognise: the refused request is re-sent as one stitched image, and every later one is."""
    goal = _goal("chair", task="insinav", image=np.full((H, W, 3), 200, np.uint8))
    with FakeVLMServer(max_images=1, default=answer(4)) as srv:
        p = _vlm(srv)  # server auto on a random port: the OpenAI shape, several images
        assert p.single_image is False
        d = p.choose(_options(), _keyframes(), goal, step=0)
        first, again = srv.requests
        assert len(first.images()) == 3 and len(again.images()) == 1
        assert d.choice == 3 and not d.fallback and p.log[-1]["single_image_adapted"] and p.log[-1]["requests"] == 2
        p.choose(_options(), _keyframes(), goal, step=1)
        assert len(srv.requests) == 3 and len(srv.requests[-1].images()) == 1  # no second refusal
        st = p.stats()
        assert st["single_image"] is True and "At most 1 image" in st["single_image_adapted"]
        assert st["single_image_adaptations"] == 1 and st["fallbacks"] == 0
        # single_image given explicitly: no adaptation, the refusal is a configuration error
        off = _vlm(srv, single_image=False)
        with pytest.raises(VLMConfigError, match="--vlm-single-image"):
            off.choose(_options(), _keyframes(), goal, step=0)
        assert off.stats()["single_image_adapted"] is None


def test_api_key_goes_to_openai_by_default_and_to_other_servers_only_when_named(monkeypatch):
    from imaginenav_eval.agent.vlm import default_api_key_env

    assert default_api_key_env("https://api.openai.com/v1") == "OPENAI_API_KEY"
    for url in ("http://api.openai.com/v1", "https://api.openai.com:8443/v1", "https://api.openai.com.evil.org/v1",
                "https://evil-api.openai.com.example/v1", "http://localhost:8000/v1", "https://lab.example.edu/v1"):
        assert default_api_key_env(url) is None, url
    monkeypatch.setenv("OPENAI_API_KEY", "sk-openai-SECRET")
    monkeypatch.setenv("LAB_KEY", "lab-SECRET")
    with FakeVLMServer() as srv:
        p = make_planner("vlm", base_url=srv.base_url, model="fake", tile=64, memory_tile=48)  # api_key_env auto
        p.choose(_options(), [], _goal(), step=0)
        assert "authorization" not in srv.requests[-1].headers
        assert p.stats()["api_key_env"] is None and p.stats()["client"]["api_key_sent"] is False
        named = _vlm(srv, api_key_env="LAB_KEY")
        named.choose(_options(), [], _goal(), step=0)
        assert srv.requests[-1].headers["authorization"] == "Bearer lab-SECRET"
        assert named.stats()["api_key_env"] == "LAB_KEY"
    assert make_planner("vlm", model="gpt-4o-mini").client.api_key_env == "OPENAI_API_KEY"
    with pytest.raises(UserError, match="NAME of an environment variable") as exc:
        _vlm(srv, api_key_env="sk-openai-SECRET")  # the key itself by mistake: refused, never echoed
    assert "SECRET" not in str(exc.value)


def test_authorization_is_not_forwarded_on_a_redirect_to_another_host(monkeypatch):
    monkeypatch.setenv("LAB_KEY", "lab-SECRET")
    with FakeVLMServer() as other, FakeVLMServer(redirect_to=other.base_url_native, redirect_code=307) as srv:
        p = _vlm(srv, api_key_env="LAB_KEY", model="fake-vlm")
        assert p.preflight()["ok"] is True  # GET /v1/models -> 307 -> the other host's listing
        (first,) = srv.requests
        (moved,) = other.requests
        assert first.headers["authorization"] == "Bearer lab-SECRET"
        assert moved.method == "GET" and moved.path == "/v1/models" and "authorization" not in moved.headers
        srv.redirect_code = 302  # a POST answered 302: urllib follows it as a GET, still without the key
        p.choose(_options(), [], _goal(), step=0)
        assert other.requests[-1].path == "/v1/chat/completions" and "authorization" not in other.requests[-1].headers


def test_preflight_names_the_url_and_status_of_a_wrong_key_model_or_path():
    with FakeVLMServer(api_key="lab-secret") as srv:
        with pytest.raises(VLMConfigError, match=r"/v1/models: HTTP 401.*--vlm-api-key-env") as exc:
            _vlm(srv).preflight()
        assert srv.requests[-1].method == "GET" and "\n" not in str(exc.value)
    with FakeVLMServer(models=["served-model"], list_models=False) as srv:  # no /models: a one-token request
        with pytest.raises(VLMConfigError, match=r"/v1/chat/completions: HTTP 404.*model"):
            _vlm(srv, model="wrong-model").preflight()
        got = _vlm(srv, model="served-model").preflight()
        assert got["ok"] is True and got["via"] == "chat"
        assert srv.requests[-1].body["max_tokens"] == 1 and srv.requests[-1].images() == []
    with FakeVLMServer(models=["served-model"]) as srv:  # listed: no chat request at all
        assert _vlm(srv, model="served-model").preflight()["via"] == "models"
        assert [r.method for r in srv.requests] == ["GET"]
    with FakeVLMServer(default=status(503), list_models=False) as srv:
        got = _vlm(srv).preflight()  # a 503 proves nothing about the configuration: the run goes on
        assert got["ok"] is None and "HTTP 503" in got["detail"]
    assert make_planner("offline").preflight() is None and make_planner("random").preflight() is None


def test_unauthorised_is_a_configuration_error_not_a_fallback():
    with FakeVLMServer([status(401)]) as srv:
        p = _vlm(srv, api_key_env="H5_UNSET_KEY")
        with pytest.raises(VLMConfigError, match="401") as exc:
            p.choose(_options(), [], _goal(), step=0)
        assert isinstance(exc.value, UserError)  # the CLI prints it as one line, exit 2
        assert len(srv.requests) == 1


def test_max_calls_budget_then_recorded_fallback():
    with FakeVLMServer([status(500), answer(2), answer(3)]) as srv:
        p = _vlm(srv, max_calls=2)
        d1 = p.choose(_options(), [], _goal(), step=0)  # 500 then the answer: 2 requests
        d2 = p.choose(_options(), [], _goal(), step=1)
        assert len(srv.requests) == 2
    assert d1.choice == 1 and not d1.fallback
    assert d2.fallback and "max_calls budget spent (2 requests)" in d2.reason
    s = p.stats()
    assert s["budget_exhausted"] == 1 and s["fallbacks"] == 1 and s["failures"] == 0 and s["requests"] == 2
    assert p.log[-1]["budget_exhausted"] is True


def test_token_and_cost_tally():
    with FakeVLMServer([answer(1, prompt_tokens=1000, completion_tokens=100),
                        answer(2, prompt_tokens=3000, completion_tokens=50), answer(1, usage=False)]) as srv:
        p = _vlm(srv, model="gpt-4o-mini")
        for s in range(3):
            p.choose(_options(), [], _goal(), step=s)
        q = _vlm(srv, model="qwen3-vl-8b", price_prompt_per_mtok=1.0, price_completion_per_mtok=2.0)
        q.choose(_options(), [], _goal(), step=0)
    s = p.stats()
    assert (s["prompt_tokens"], s["completion_tokens"]) == (4000, 150)
    assert s["est_cost_usd"] == pytest.approx((4000 * 0.15 + 150 * 0.60) / 1e6)
    assert s["price_per_mtok"]["source"] == "table" and s["usage_missing"] == 1
    assert [r["prompt_tokens"] for r in p.log] == [1000, 3000, 0]
    assert q.stats()["est_cost_usd"] == pytest.approx((120 * 1.0 + 30 * 2.0) / 1e6)


def test_prompt_templates_packaged_and_user_files(tmp_path):
    for task in ("objectnav", "insinav"):
        system, user = PromptTemplate.load(task).render(target="chair", goal_image="G", n=6, labels="1, 2",
                                                        options="O", memory="M", step=1)
        assert "robot" in system and '"Reason"' in user and '"Choice"' in user and "chair" in user
    f = tmp_path / "mine.txt"
    f.write_text("# my prompt\n[user]\nFind the $target among $n options, costs $$0. Reply JSON.\n")
    with FakeVLMServer() as srv:
        _vlm(srv, prompt=str(f)).choose(_options(), [], _goal("bed"), step=0)
        msgs = srv.requests[-1].body["messages"]
    assert len(msgs) == 1 and msgs[0]["content"][0]["text"] == "Find the bed among 6 options, costs $0. Reply JSON."
    f.write_text("[user]\nFind the $targett\n")
    with pytest.raises(UserError, match=r"unknown placeholder \$targett"):
        _vlm(srv, prompt=str(f))
    f.write_text("Find it\n")
    with pytest.raises(UserError, match="before the first"):
        _vlm(srv, prompt=str(f))
    with pytest.raises(UserError, match="cannot read the prompt template"):
        _vlm(srv, prompt=str(tmp_path / "missing.txt"))


def test_same_inputs_send_the_same_bytes():
    with FakeVLMServer() as srv:
        for _ in range(2):
            _vlm(srv, seed=0).choose(_options(), _keyframes(), _goal("sofa"), step=3)
        assert srv.requests[0].raw == srv.requests[1].raw


def test_rate_limiter_is_asked_before_every_request_and_prompt_file_alias(tmp_path):
    from imaginenav_eval.agent.vlm import shared_rate_limiter

    class Counting:
        def __init__(self):
            self.n = 0

        def acquire(self):
            self.n += 1
            return 0.25

    f = tmp_path / "p.txt"
    f.write_text("[user]\nFind a $target. $options\n")
    lim = Counting()
    with FakeVLMServer([status(500), answer(1), answer(2)]) as srv:
        p = _vlm(srv, rate_limiter=lim, prompt_file=str(f))
        for s in range(2):
            p.choose(_options(), [], _goal("bed"), step=s)
        text = srv.requests[-1].texts()[0]
        assert lim.n == len(srv.requests) == 3  # retries pass the limiter too
    assert p.stats()["rate_wait_s"] == pytest.approx(0.75)
    assert text.startswith("Find a bed. Image 1 shows 6 imagined views")
    # rate_limit=N: one limiter per rate for the whole process (threads share it), N requests/s
    q = _vlm(srv, rate_limit=12.5)
    assert q.client.limiter is shared_rate_limiter(12.5) and q.client.limiter.interval == pytest.approx(0.08)
    assert q.stats()["client"]["rate_limit"] == 12.5
    with pytest.raises(UserError, match="rate_limit"):
        _vlm(srv, rate_limit=0)
    with pytest.raises(UserError, match="rate_limiter"):
        _vlm(srv, rate_limiter=object())


def test_holes_of_warped_views_are_unknown_for_scores_and_named_in_the_prompt():
    opts = _options(2, depth=3.0)
    opts[0].semantic[:] = -1  # a warped view: mostly holes
    opts[0].semantic.reshape(-1)[:20] = CATEGORY_INDEX["sink"]
    opts[0].hole_fraction = 0.98
    _paint(opts[1], "sink", 0.1)
    sc = OfflinePlanner().score(opts, [], _goal("toilet"))
    assert sc["info"][0]["seen"][0][1] == pytest.approx(1.0)  # share among the known pixels
    with FakeVLMServer() as srv:
        _vlm(srv).choose(opts, [], _goal("toilet"), step=0)
        assert "magenta areas" in srv.requests[-1].texts()[-1]


def test_connection_refused_and_dropped_connections_are_retried_then_fall_back():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    p = make_planner("vlm", base_url=f"http://127.0.0.1:{port}/v1", model="m", api_key_env=None, retries=1,
                     backoff_s=0.01)
    d = p.choose(_options(), [], _goal(), step=0)
    assert d.fallback and "connection failed" in d.reason and p.log[-1]["requests"] == 2
    # a server that closes the connection mid-body
    with FakeVLMServer([truncated(), answer(2)]) as srv:
        q = _vlm(srv)
        d = q.choose(_options(), [], _goal(), step=0)
    assert d.choice == 1 and not d.fallback and q.log[-1]["retries"] == 1
    assert "IncompleteRead" in q.log[-1]["errors"][0]


def test_stats_count_the_episode_since_reset_and_the_run():
    with FakeVLMServer([answer(1, prompt_tokens=100, completion_tokens=10)] * 3) as srv:
        p = _vlm(srv, model="gpt-4o-mini")
        p.reset(seed=1)
        p.choose(_options(), [], _goal(), step=0)
        p.choose(_options(), [], _goal(), step=1)
        p.reset(seed=2)
        p.choose(_options(), [], _goal(), step=0)
    s = p.stats()
    assert (s["calls"], s["prompt_tokens"], s["requests"]) == (1, 100, 1)
    assert (s["run"]["calls"], s["run"]["prompt_tokens"], s["run"]["requests"], s["run"]["episodes"]) == (3, 300, 3, 2)
    assert s["est_cost_usd"] == pytest.approx((100 * 0.15 + 10 * 0.6) / 1e6)
    assert s["run"]["est_cost_usd"] == pytest.approx(3 * s["est_cost_usd"])
    assert s["latency_s_sum"] <= s["run"]["latency_s_sum"]
    r = make_planner("random", seed=0)
    r.choose(_options(), [], _goal(), step=0)
    r.reset(seed=5)
    assert r.stats()["calls"] == 0 and r.stats()["run"]["calls"] == 1


def test_max_calls_is_shared_by_the_planners_of_a_process():
    import threading

    from imaginenav_eval.agent.vlm import reset_request_budgets

    with FakeVLMServer() as srv:
        planners = [_vlm(srv, max_calls=5) for _ in range(3)]  # one per thread of a concurrent run
        out = []

        def work(p):
            for s in range(4):
                out.append(p.choose(_options(), [], _goal(), step=s))

        ts = [threading.Thread(target=work, args=(p,)) for p in planners]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        assert len(srv.requests) == 5
        assert sum(not d.fallback for d in out) == 5 and sum(d.fallback for d in out) == 7
        assert planners[0].stats()["budget"] == {"max_calls": 5, "used": 5}
        own = _vlm(srv, max_calls=5, budget="own")  # its own cap
        assert not own.choose(_options(), [], _goal(), step=0).fallback
        reset_request_budgets()  # a new run in the same process
        assert not _vlm(srv, max_calls=5).choose(_options(), [], _goal(), step=0).fallback


def test_an_episode_does_not_depend_on_earlier_episodes():
    opts = _options()
    fresh = make_planner("random", seed=0)
    fresh.reset(seed=11)
    want = [fresh.choose(opts, [], _goal(), step=s).choice for s in (0, 0, 5, 9)]
    used = make_planner("random", seed=0)
    used.reset(seed=3)
    for s in range(7):
        used.choose(opts, [], _goal(), step=s)
    used.reset(seed=11)
    assert [used.choose(opts, [], _goal(), step=s).choice for s in (0, 0, 5, 9)] == want
    # the offline planner's tie-breaks too
    a, b = make_planner("offline"), make_planner("offline")
    b.choose(opts, [], _goal(), step=0)
    a.reset(seed=4)
    b.reset(seed=4)
    assert a.choose(opts, [], _goal(), step=2).choice == b.choose(opts, [], _goal(), step=2).choice
