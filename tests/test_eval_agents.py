"""The runner with the ImagineNav++ agent and the baselines: tiny end-to-end evals (64x64, a few
dozen steps), the VLM planner against the loopback fake server with --concurrency, per-episode
independence (an episode's result does not depend on what its worker ran before), videos."""

import json
import time

import pytest
from clitools import result_lines, run_cli
from typer.testing import CliRunner
from vlm_fake_server import FakeVLMServer

from imaginenav_eval.agent.types import PRIV_SEMANTIC_DETECTOR

runner = CliRunner()

TINY = ["--size", "64", "--max-steps", "30", "--no-progress", "--maps", "1"]
FRAMEWORK = ["--agent", "imaginenav", "--imagination", "uniform", "--nvs", "oracle", "--memory", "global",
             "--memory-encoder", "stats", "--controller", "oracle"]


@pytest.fixture(scope="module")
def episodes_file(tmp_path_factory):
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([3], {"objectnav": 2, "insinav": 1}, 0, progress=False)
    path = tmp_path_factory.mktemp("eval-agents") / "eps.json.gz"
    save_episodes(path, eps, houses)
    return path


def test_framework_end_to_end_with_trace_maps_and_video(episodes_file, tmp_path):
    out = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, "--planner", "offline", *TINY, "--video",
               "--out", out)
    assert res.exit_code == 0, res.output
    recs = result_lines(out)
    assert len(recs) == 3
    for r in recs:
        assert r["components"]["imagination"] == "uniform" and r["components"]["planner"] == "offline"
        assert r["planning_cycles"] >= 1 and r["planner_calls"] == r["planning_cycles"]
        cyc = r["trace"]["cycles"]
        assert len(cyc) == r["planning_cycles"] and all(len(c["options"]) == 6 for c in cyc)
        # the trace came back in the floor frame: the first cycle starts at the episode's start
        assert cyc[0]["pose"][:2] == pytest.approx(r["start_pose"][:2], abs=1e-3)
        assert r["keyframes"] == len(r["trace"]["keyframes"]) >= 1
        assert any("oracle-nvs" in p for p in r["privileged"])
        assert any("oracle-controller" in p for p in r["privileged"])
        assert any("offline-planner" in p for p in r["privileged"])
    s = json.loads((out / "summary.json").read_text())
    assert s["privileged"] == sorted({p for r in recs for p in r["privileged"]})
    assert "oracle-nvs" in (out / "summary.md").read_text()
    assert (out / "maps.png").exists()
    import cv2

    video = out / "videos" / f"00000_{recs[0]['episode_id']}.mp4"
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == recs[0]["steps"]
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 64 + 96  # observation + the options beside it


def test_an_episode_does_not_depend_on_what_ran_before(episodes_file, tmp_path):
    """The random planner's choices for an episode are the same whether its worker ran other episodes
    before it or not (resume, -j and shards rely on this)."""
    common = ["--episodes", episodes_file, *FRAMEWORK, "--planner", "random", *TINY, "--maps", "0"]
    assert run_cli("eval", *common, "--out", tmp_path / "all").exit_code == 0
    assert run_cli("eval", *common, "--shard", "1/2", "--out", tmp_path / "one").exit_code == 0
    alone = result_lines(tmp_path / "one")
    assert [r["index"] for r in alone] == [1]
    after_another = {r["index"]: r for r in result_lines(tmp_path / "all")}[1]
    for k in ("steps", "success", "spl", "path", "planning_cycles", "planner_calls"):
        assert alone[0][k] == after_another[k], k
    assert [c["choice"] for c in alone[0]["trace"]["cycles"]] == [c["choice"] for c in after_another["trace"]["cycles"]]


def test_vlm_planner_against_the_loopback_server_with_concurrency(episodes_file, tmp_path):
    from vlm_fake_server import FakeVLMServer, answer, prose

    with FakeVLMServer(script=[prose(2)], default=answer(1, "a door ahead")) as srv:
        out = tmp_path / "vlm"
        res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, "--planner", "vlm", "--vlm-url", srv.base_url,
                   "--vlm-model", "fake-vlm", "--vlm-rate", "200", "--concurrency", "2", *TINY, "--out", out)
        assert res.exit_code == 0, res.output
        n_requests = len(srv.chats())  # the chat requests (the run's check before it is a GET /models)
    recs = result_lines(out)
    assert len(recs) == 3
    calls = sum(r["planner_calls"] for r in recs)
    assert calls == sum(r["planning_cycles"] for r in recs) >= 3
    assert n_requests == calls  # every planning cycle asked the server once (all answers usable)
    assert sum(r["prompt_tokens"] for r in recs) == 120 * calls
    assert all(r["planner_fallbacks"] == 0 for r in recs)
    s = json.loads((out / "summary.json").read_text())
    assert s["extras"]["planner_calls_total"] == calls
    assert s["extras"]["prompt_tokens_total"] == 120 * calls and s["extras"]["completion_tokens_total"] == 30 * calls
    assert s["spec"]["vlm"] == {"base_url": srv.base_url, "model": "fake-vlm", "rate_limit": 200.0}
    reasons = [c["reason"] for r in recs for c in r["trace"]["cycles"]]
    assert "a door ahead" in reasons


def test_vlm_max_calls_is_the_whole_runs_budget_with_workers(episodes_file, tmp_path):
    """-j 2 splits --vlm-max-calls between the worker processes: the server never gets more requests
    than the budget, and the cycles past it are recorded fallbacks."""
    from vlm_fake_server import FakeVLMServer, answer

    with FakeVLMServer(default=answer(1)) as srv:
        out = tmp_path / "budget"
        res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, "--planner", "vlm", "--vlm-url", srv.base_url,
                   "--vlm-model", "fake-vlm", "--vlm-max-calls", "3", "-j", "2", *TINY, "--out", out)
        assert res.exit_code == 0, res.output
        n_requests = len(srv.chats())
    recs = result_lines(out)
    cycles = sum(r["planning_cycles"] for r in recs)
    assert cycles > 3 and n_requests <= 3
    assert sum(r["planner_fallbacks"] for r in recs) >= cycles - 3


def test_memory_thresholds_option(episodes_file, tmp_path):
    """--memory-thresholds reaches the memory and the spec (as values, so the digest covers them); a
    calibration JSON gives the same run as its values; bad values are one-line errors."""
    def run(name, value):
        out = tmp_path / name
        res = run_cli("eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, "--memory-thresholds", value,
                   *TINY, "--out", out)
        assert res.exit_code == 0, res.output
        return json.loads((out / "summary.json").read_text()), result_lines(out)[0]

    never, r_never = run("never", "-1,-1,-1")  # no frame starts a new segment: one keyframe
    always, r_always = run("always", "1,1,1")  # every frame does
    assert never["spec"]["memory_thresholds"] == "-1,-1,-1"
    assert r_never["keyframes"] == 1 < r_always["keyframes"]
    calib = tmp_path / "thr.json"
    calib.write_text(json.dumps({"thresholds": {"tau_r": 1.0, "tau_m": 1.0, "tau_d": 1.0}}))
    from_file, r_file = run("file", str(calib))
    assert from_file["spec"]["memory_thresholds"] == "1,1,1" and r_file["keyframes"] == r_always["keyframes"]
    default = run_cli("eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, *TINY, "--out", tmp_path / "d")
    assert default.exit_code == 0
    assert "memory_thresholds" not in json.loads((tmp_path / "d" / "summary.json").read_text())["spec"]
    for bad in ("0.8,0.7", "a,b,c", "2,0,0", str(tmp_path / "missing.json")):
        res = run_cli("eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, "--memory-thresholds", bad,
                   *TINY, "--out", tmp_path / "bad")
        assert res.exit_code == 2 and "--memory-thresholds" in res.output and len(res.output.strip().splitlines()) == 1


VLM = ["--planner", "vlm", "--vlm-model", "fake-vlm"]


def _one_line(res, code=2):
    lines = res.output.strip().splitlines()
    assert res.exit_code == code and len(lines) == 1, res.output
    assert lines[0].startswith("imaginenav: error:"), lines[0]
    return lines[0]


def test_vlm_key_goes_to_openai_only_named_keys_to_the_named_server_and_never_across_hosts(episodes_file, tmp_path,
                                                                                         monkeypatch):
    """--vlm-url at a lab server with $OPENAI_API_KEY set sends no key (it sent the OpenAI key); a named
    variable is sent to that server only, not to the host a redirect points at; the summary names the
    variable (never its value)."""
    monkeypatch.setenv("OPENAI_API_KEY", "sk-openai-SECRET")
    monkeypatch.setenv("LAB_KEY", "lab-SECRET")
    common = ["eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, *VLM, *TINY]
    with FakeVLMServer() as srv:
        res = run_cli(*common, "--vlm-url", srv.base_url, "--out", tmp_path / "lab")
        assert res.exit_code == 0, res.output
        assert srv.chats() and not any("authorization" in r.headers for r in srv.requests)
    s = json.loads((tmp_path / "lab" / "summary.json").read_text())
    assert s["vlm"]["api_key_env"] is None and "no API key sent" in (tmp_path / "lab" / "summary.md").read_text()
    assert result_lines(tmp_path / "lab")[0]["info"]["planner"]["client"]["api_key_env"] is None
    with FakeVLMServer(api_key="lab-SECRET") as srv:  # the lab server wants its own key: name it
        res = run_cli(*common, "--vlm-url", srv.base_url, "--vlm-api-key-env", "LAB_KEY", "--out", tmp_path / "named")
        assert res.exit_code == 0, res.output
        assert all(r.headers.get("authorization") == "Bearer lab-SECRET" for r in srv.requests)
    s = json.loads((tmp_path / "named" / "summary.json").read_text())
    assert s["vlm"]["api_key_env"] == "LAB_KEY" and s["extras"]["planner_fallbacks_total"] == 0
    assert "$LAB_KEY" in (tmp_path / "named" / "summary.md").read_text()
    for f in (tmp_path / "named").rglob("*"):
        if f.is_file() and f.suffix in (".json", ".jsonl", ".md"):
            assert "SECRET" not in f.read_text(), f
    with FakeVLMServer() as other, FakeVLMServer(redirect_to=other.base_url_native) as srv:
        res = run_cli(*common, "--vlm-url", srv.base_url, "--vlm-api-key-env", "LAB_KEY", "--out", tmp_path / "moved")
        assert res.exit_code == 0, res.output
        assert srv.requests and all(r.headers.get("authorization") == "Bearer lab-SECRET" for r in srv.requests)
        assert other.requests and not any("authorization" in r.headers for r in other.requests)
    bad = run_cli(*common, "--vlm-url", "http://127.0.0.1:9/v1", "--vlm-api-key-env", "sk-openai-SECRET",
               "--out", tmp_path / "bad")
    assert "--vlm-api-key-env" in _one_line(bad) and "SECRET" not in bad.output


@pytest.mark.parametrize("mode", ["key", "model"])
def test_vlm_wrong_key_or_model_fails_before_the_first_episode(episodes_file, tmp_path, mode):
    """A 401 (wrong key) or a 404 (wrong model) used to error every episode one by one; the check before
    the run exits 2 with one line naming the URL and the status, and writes no run folder."""
    srv = FakeVLMServer(api_key="lab-SECRET") if mode == "key" else FakeVLMServer(models=["served"],
                                                                                          list_models=False)
    with srv:
        out = tmp_path / "run"
        res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, *VLM, "--vlm-url", srv.base_url, *TINY,
                   "--out", out)
        line = _one_line(res)
        assert srv.base_url in line and ("HTTP 401" in line if mode == "key" else "HTTP 404" in line), line
        assert len(srv.chats()) <= 1  # the one-token check at most, no planning request
    assert not out.exists()


def _mixed_episodes(folder):
    """Eight ObjectNav episodes with one InsINav episode in second place (the server refuses InsINav's)."""
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([3, 4], {"objectnav": 4, "insinav": 1}, 0, progress=False)
    obj = [e for e in eps if e.task == "objectnav"]
    ins = [e for e in eps if e.task == "insinav"][0]
    path = folder / "mixed.json.gz"
    save_episodes(path, [obj[0], ins] + obj[1:], houses)
    return path, [(e.scene_id, e.episode_id) for e in [obj[0], ins] + obj[1:]]


@pytest.mark.parametrize("par", [["-j", "1"], ["--concurrency", "2"], ["-j", "2"]],
                         ids=["serial", "threads", "workers"])
def test_vlm_config_error_during_the_run_stops_it_with_a_partial_summary(tmp_path, par):
    """The server starts refusing (401) mid-run: the run stops at the first such episode instead of erroring
    every other one, keeps what finished with a valid summary that says why it stopped, and exits 2 with one
    line; with threads and worker processes too (nothing more is submitted, the rest is cancelled).

    In parallel the ObjectNav answers wait until the run has recorded the fatal error (errors.jsonl), so no
    ObjectNav episode can finish, and none can be submitted on its account, before the run knows; without
    the gate a worker that started first legitimately ran ahead of a late one (CI: five ObjectNav episodes
    had finished before the InsINav one was even asked)."""
    from vlm_fake_server import answer, status

    path, keys = _mixed_episodes(tmp_path)
    out = tmp_path / "run"
    parallel = par != ["-j", "1"]

    def fatal_recorded(timeout_s=30.0):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            errs = out / "errors.jsonl"
            lines = errs.read_text().splitlines() if errs.exists() else []
            if any(json.loads(x).get("fatal") for x in lines if x.endswith("}")):
                return
            time.sleep(0.02)

    def respond(rec):  # the InsINav episode's requests (they carry a goal image) are refused
        if any("goal image" in t.lower() for t in rec.texts()):
            return status(401)
        if parallel and rec.images():
            fatal_recorded()
        return answer(1)

    with FakeVLMServer(default=respond) as srv:
        res = run_cli("eval", "--episodes", path, *FRAMEWORK, *VLM, "--vlm-url", srv.base_url, *par, *TINY,
                   "--maps", "0", "--out", out)
    line = _one_line(res)
    assert "HTTP 401" in line and "the run stopped" in line and "summary.md" in line
    s = json.loads((out / "summary.json").read_text())
    done = {(r["scene_id"], r["episode_id"]) for r in result_lines(out)}
    errs = [json.loads(l) for l in (out / "errors.jsonl").read_text().splitlines()]
    assert "HTTP 401" in s["stopped"] and not s["complete"] and s["episodes"]["finished"] == len(done) >= 1
    assert any(e["fatal"] and (e["scene_id"], e["episode_id"]) == keys[1] for e in errs)
    ran = done | {(e["scene_id"], e["episode_id"]) for e in errs}
    if parallel:  # only the first 2 x workers (or K threads + queue) were ever submitted
        assert keys[0] in done and not ran & set(keys[4:]), "episodes after the stop were run"
    else:
        assert ran == set(keys[:2]), "episodes after the stop were run"
    assert "stopped: VLMConfigError" in (out / "summary.md").read_text()


def test_one_image_server_adapts_and_the_single_image_option(episodes_file, tmp_path):
    """A server that takes one image per request, with --vlm-server auto: every episode errored (the
    hint named a setting the CLI lacked); now the planner re-sends one stitched image and keeps that,
    recorded; --vlm-single-image on|off|auto is an option."""
    common = ["eval", "--episodes", episodes_file, *FRAMEWORK, *VLM, *TINY]
    with FakeVLMServer(max_images=1) as srv:
        res = run_cli(*common, "--vlm-url", srv.base_url, "--out", tmp_path / "auto")
        assert res.exit_code == 0, res.output
        chats = srv.chats()
    refused = [r for r in chats if len(r.images()) > 1]
    assert len(refused) == 1 and len(chats) > 1 and all(len(r.images()) == 1 for r in chats if r not in refused)
    recs = result_lines(tmp_path / "auto")
    assert len(recs) == 3 and sum(r["planner_fallbacks"] for r in recs) == 0
    assert all(r["info"]["planner"]["single_image"] for r in recs)
    s = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert s["vlm"]["single_image"] and "At most 1 image" in s["vlm"]["single_image_adapted"]
    assert "adapted after the server refused several" in (tmp_path / "auto" / "summary.md").read_text()
    assert "goal-image" in s["planner_inputs"] and "imagined-depth" not in s["planner_inputs"]
    with FakeVLMServer(max_images=1) as srv:
        res = run_cli(*common, "--limit", "1", "--vlm-url", srv.base_url, "--vlm-single-image", "on",
                   "--out", tmp_path / "on")
        assert res.exit_code == 0, res.output
        assert all(len(r.images()) == 1 for r in srv.chats())
    assert json.loads((tmp_path / "on" / "summary.json").read_text())["spec"]["vlm"]["single_image"] is True
    with FakeVLMServer(max_images=1) as srv:
        res = run_cli(*common, "--vlm-url", srv.base_url, "--vlm-single-image", "off", "--out", tmp_path / "off")
        assert "--vlm-single-image" in _one_line(res) and len(srv.chats()) == 1  # stopped at the first refusal
    for bad in (["--vlm-single-image", "yes"], ["--vlm-single-image", "on", "--vlm-images", "separate"]):
        res = run_cli(*common, "--vlm-url", "http://127.0.0.1:9/v1", *bad, "--out", tmp_path / "bad")
        assert "--vlm-single-image" in _one_line(res)
    assert not (tmp_path / "bad").exists()
    assert "--vlm-single-image" in run_cli("eval", "--help").output


def test_planner_inputs_are_recorded_and_the_offline_planner_can_take_the_vlms(episodes_file, tmp_path):
    common = ["eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, *TINY]
    assert run_cli(*common, "--out", tmp_path / "full").exit_code == 0
    s = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert "planner_inputs" not in s["spec"]  # the default keeps existing run digests
    assert s["planner_inputs"] == ["imagined-rgb", "imagined-semantic", "imagined-depth", "option-waypoints",
                                   "keyframe-poses", "keyframe-embeddings(all)",
                                   "checked-targets(own choices, insinav)", "goal-category-text"]
    assert result_lines(tmp_path / "full")[0]["info"]["planner"]["inputs"] == s["planner_inputs"]
    md = (tmp_path / "full" / "summary.md").read_text()
    assert "planner inputs: imagined-rgb, imagined-semantic, imagined-depth" in md
    res = run_cli(*common, "--planner-inputs", "vlm", "--out", tmp_path / "vlm")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "vlm" / "summary.json").read_text())
    assert s["spec"]["planner_inputs"] == "vlm"
    assert s["planner_inputs"] == ["imagined-rgb", "imagined-semantic", "keyframe-rgb(<=12)", "goal-category-text"]
    assert "with the VLM's inputs" in (tmp_path / "vlm" / "summary.md").read_text()
    res = run_cli(*common, "--planner-inputs", "vlm", "--out", tmp_path / "full")  # another spec: refused, not mixed
    assert res.exit_code == 2 and "planner_inputs" in res.output
    for bad in (["--planner-inputs", "some"], ["--planner", "random", "--planner-inputs", "vlm"]):
        assert "--planner-inputs" in _one_line(run_cli(*common, *bad, "--out", tmp_path / "bad"))


def test_vlm_endpoint_down_is_recorded_as_fallbacks(episodes_file, tmp_path):
    import socket

    with socket.socket() as sk:  # a port nobody listens on
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    out = tmp_path / "down"
    res = run_cli("eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, "--planner", "vlm",
               "--vlm-url", f"http://127.0.0.1:{port}/v1", "--vlm-model", "x", "--vlm-timeout", "1",
               "--vlm-max-calls", "2", *TINY, "--out", out)
    assert res.exit_code == 0, res.output
    (r,) = result_lines(out)
    assert r["planning_cycles"] >= 1 and r["planner_fallbacks"] == r["planning_cycles"]


def _fresh_w2i(folder):
    """A freshly initialised Where2Imagine checkpoint (32x32 input): the runner only needs the format."""
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    cfg = {"kind": "where2imagine", "arch": "resnet18", "input_size": 32, "target_mean": [0.0, 2.0, 0.0],
           "target_std": [0.5, 0.3, 0.3]}
    save_checkpoint(folder, "best", build_where2imagine(cfg), cfg)
    return folder


def test_checkpoints_are_checked_before_anything_starts(episodes_file, tmp_path):
    w2i = _fresh_w2i(tmp_path / "w2i")
    out = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, "--controller", "learned", "--pointnav", w2i,
               *TINY, "--out", out)
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith("imaginenav: error:") and "is a where2imagine checkpoint, not a pointnav one" in lines[0]
    res = run_cli("eval", "--episodes", episodes_file, *FRAMEWORK, "--imagination", "where2imagine", "--w2i",
               tmp_path / "nothing", *TINY, "--out", out)
    assert res.exit_code == 2 and "--w2i" in res.output and "no such checkpoint" in res.output
    assert not out.exists()


def test_resume_after_the_checkpoint_changed_is_refused(episodes_file, tmp_path):
    """The run folder records the SHA-256 of the checkpoint file it reads; a retrained checkpoint at the
    same path makes the finished episodes stale: refused in one line, kept with --accept-stale."""
    import hashlib

    import torch

    torch.manual_seed(0)
    w2i = _fresh_w2i(tmp_path / "w2i")
    out = tmp_path / "run"
    args = ["eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK, "--imagination", "where2imagine",
            "--memory", "none", "--w2i", w2i, *TINY, "--out", out]
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    entry = json.loads((out / "config.json").read_text())["provenance"]["inputs"]["--w2i"]
    old = hashlib.sha256((w2i / "best.safetensors").read_bytes()).hexdigest()
    assert entry["file"] == str(w2i / "best.safetensors") and entry["sha256"] == old  # the file it loads
    assert run_cli(*args).exit_code == 0  # the same checkpoint: resumed (nothing left to do)
    torch.manual_seed(1)
    _fresh_w2i(w2i)  # retrained into the same folder
    new = hashlib.sha256((w2i / "best.safetensors").read_bytes()).hexdigest()
    assert new != old
    res = run_cli(*args)
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert f"its 1 finished episode was made by other code/checkpoints (--w2i sha256 {old[:12]} -> {new[:12]})" \
        in lines[0] and "--overwrite" in lines[0] and "--accept-stale" in lines[0]
    res = run_cli(*args, "--accept-stale")
    assert res.exit_code == 0, res.output
    (kept,) = json.loads((out / "summary.json").read_text())["stale_accepted"]
    assert kept["what"] == f"--w2i sha256 {old[:12]} -> {new[:12]}" and kept["episodes"] == 1
    assert "STALE: 1 episode made by other code/checkpoints (--w2i sha256" in (out / "summary.md").read_text()


def test_ablation_rows_share_episodes_and_sit_beside_the_paper(episodes_file, tmp_path, monkeypatch):
    w2i = _fresh_w2i(tmp_path / "w2i")
    out = tmp_path / "ablation"
    res = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-none", "--row", "memory-global", "--size", "64",
               "--max-steps", "15", "--no-progress", "--out", out)
    assert res.exit_code == 0, res.output
    md = (out / "ablation.md").read_text()
    assert "(56.0)" in md and "(67.0)" in md and "privileged:" in md  # the paper's numbers beside ours
    rows = [json.loads((out / "rows" / r / "summary.json").read_text()) for r in ("memory-none", "memory-global")]
    assert rows[0]["episode_keys_sha256"] == rows[1]["episode_keys_sha256"]
    assert rows[0]["spec"]["memory"] == "none" and rows[1]["spec"]["memory"] == "global"
    assert rows[0]["extras"]["keyframes_mean"] == 0 and rows[1]["extras"]["keyframes_mean"] >= 1
    assert (out / "ablation.png").exists() and (out / "card.json").exists()
    assert "| memory-global | memory-none |" in md and "(+6.1)" in md  # paired difference, the paper's beside it
    (out / "ablation.md").unlink()
    res = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-none", "--row", "memory-global", "--size", "64",
               "--max-steps", "15", "--no-progress", "--out", out, "--report-only")
    assert res.exit_code == 0, res.output
    assert (out / "ablation.md").read_text() == md  # the same table from the finished rows, nothing run
    bad = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--out", tmp_path / "none",
               "--report-only")
    assert bad.exit_code == 2 and "no ablation here" in bad.output
    bad = run_cli("eval", "ablation", "--preset", "horizon", "--episodes", episodes_file, "--out", tmp_path / "h")
    assert bad.exit_code == 2 and "--demos" in bad.output
    bad = run_cli("eval", "ablation", "--preset", "tabel2", "--episodes", episodes_file, "--out", tmp_path / "h")
    assert bad.exit_code == 2 and "--preset" in bad.output and "horizon" in bad.output

    # --reuse: a row with the same options takes the finished results instead of running them again
    again = tmp_path / "again"
    res = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-global", "--size", "64", "--max-steps", "15",
               "--no-progress", "--out", again, "--reuse", out)
    assert res.exit_code == 0, res.output
    got = result_lines(again / "rows" / "memory-global")
    assert len(got) == 1 and got[0]["reused_from"].endswith("memory-global")
    theirs = result_lines(out / "rows" / "memory-global")[0]
    assert {k: v for k, v in got[0].items() if k != "reused_from"} == theirs
    s_again = json.loads((again / "rows" / "memory-global" / "summary.json").read_text())
    assert s_again["overall"] == rows[1]["overall"]
    card = json.loads((again / "card.json").read_text())
    assert card["rows"]["memory-global"]["reused"]["episodes"] == 1
    # other options (here the step limit) are not reused: the row runs
    other = tmp_path / "other"
    res = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-global", "--size", "64", "--max-steps", "12",
               "--no-progress", "--out", other, "--reuse", out)
    assert res.exit_code == 0, res.output
    assert "reused_from" not in result_lines(other / "rows" / "memory-global")[0]
    # rows run with other thresholds are labelled with them, not with the paper's (and are not reused)
    cal = tmp_path / "cal"
    res = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-uniform", "--row", "memory-global", "--size", "64",
               "--max-steps", "15", "--memory-thresholds", "0.9,0.85,0.7", "--no-progress", "--out", cal,
               "--reuse", out)
    assert res.exit_code == 0, res.output
    md_cal = (cal / "ablation.md").read_text()
    assert "| Uniform 0.900/0.900/0.900 (--memory-thresholds) |" in md_cal
    assert "| Selective (Global) 0.900/0.850/0.700 (--memory-thresholds) |" in md_cal
    assert "0.8/0.73/0.6" not in md_cal and "0.8/0.8/0.8" not in md_cal
    assert "reused_from" not in result_lines(cal / "rows" / "memory-global")[0]
    # --task all: the memory table on both tasks; an ObjectNav-only run seeds its ObjectNav episodes
    common = ["eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--w2i", w2i, "--controller",
              "oracle", "--row", "memory-global", "--size", "64", "--max-steps", "15", "--no-progress"]
    on = tmp_path / "objectnav-only"
    assert run_cli(*common, "--out", on).exit_code == 0
    both = tmp_path / "both"
    res = run_cli(*common, "--task", "all", "--out", both, "--reuse", on)
    assert res.exit_code == 0, res.output
    got = result_lines(both / "rows" / "memory-global")
    assert sorted(r["task"] for r in got) == ["insinav", "objectnav", "objectnav"]
    assert sorted(r["task"] for r in got if "reused_from" in r) == ["objectnav", "objectnav"]
    md_both = (both / "ablation.md").read_text()
    assert "| ObjectNav SR (paper) | ObjectNav SPL (paper) | InsINav SR | InsINav SPL |" in md_both
    bad = run_cli(*common, "--task", "both", "--out", tmp_path / "t")
    assert bad.exit_code == 2 and "--task" in bad.output
    bad = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--out", tmp_path / "x",
               "--reuse", tmp_path / "nowhere")
    assert bad.exit_code == 2 and "--reuse" in bad.output

    # after a code change, --reuse of a run the old code made is refused before any row runs ...
    from imaginenav_eval.evaluation import provenance

    real = provenance.code_digest()
    monkeypatch.setattr(provenance, "code_digest", lambda: "e" * 64)
    stale = tmp_path / "stale"
    reuse_args = ["eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
                  "--controller", "oracle", "--row", "memory-none", "--row", "memory-global", "--size", "64",
                  "--max-steps", "15", "--no-progress", "--out", stale, "--reuse", out]
    bad = run_cli(*reuse_args)
    lines = bad.output.strip().splitlines()
    assert bad.exit_code == 2 and len(lines) == 1, bad.output
    assert f"--reuse {out / 'rows' / 'memory-none'}: its 1 finished episode was made by other code" in lines[0]
    assert f"code digest {real[:12]} -> eeeeeeeeeeee" in lines[0] and "--accept-stale" in lines[0]
    assert not (stale / "rows").exists()
    # ... and so is resuming the ablation's own rows
    bad = run_cli("eval", "ablation", "--preset", "memory", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
               "--controller", "oracle", "--row", "memory-none", "--row", "memory-global", "--size", "64",
               "--max-steps", "15", "--no-progress", "--out", out)
    assert bad.exit_code == 2 and "memory-none: its 1 finished episode was made by other code" in bad.output
    # --accept-stale takes them, and the row's summary, ablation.md and the card say so
    res = run_cli(*reuse_args, "--accept-stale")
    assert res.exit_code == 0, res.output
    assert result_lines(stale / "rows" / "memory-global")[0]["reused_from"] == str(out / "rows" / "memory-global")
    (kept,) = json.loads((stale / "rows" / "memory-global" / "summary.json").read_text())["stale_accepted"]
    assert kept["from"] == str(out / "rows" / "memory-global") and "code digest" in kept["what"]
    md = (stale / "ablation.md").read_text()
    assert "STALE rows" in md and "memory-global: 1 episode from" in md and "memory-none: 1 episode from" in md
    card = json.loads((stale / "card.json").read_text())
    assert "code digest" in card["rows"]["memory-global"]["reused"]["stale"][str(out / "rows" / "memory-global")]


def test_horizon_preset_rebuilds_retrains_and_evaluates(episodes_file, tmp_path, monkeypatch):
    """--preset horizon: pairs rebuilt with --horizon T, Where2Imagine retrained, the memory-free framework
    with oracle views and --cycle-steps T evaluated, for every T; a rerun reuses every stage."""
    demos = tmp_path / "demos"
    res = run_cli("collect-demos", "--out", demos, "-n", "6", "--episodes-per-house", "3", "--size", "32",
               "--no-progress")
    assert res.exit_code == 0, res.output
    out = tmp_path / "horizon"
    args = ["eval", "ablation", "--preset", "horizon", "--demos", demos, "--horizons", "6,9", "--pair-size", "32",
            "--w2i-epochs", "1", "--w2i-image-size", "32", "--episodes", episodes_file, "--limit", "1",
            "--controller", "oracle", "--size", "64", "--max-steps", "15", "--no-progress", "--out", out]
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    for T in (6, 9):
        pairs = json.loads((out / "pairs" / f"T{T}" / "card.json").read_text())
        assert pairs["config"]["pair_rule"]["horizon"] == T
        w2i = json.loads((out / "w2i" / f"T{T}" / "card.json").read_text())
        assert str(out / "pairs" / f"T{T}") in json.dumps(w2i)
        s = json.loads((out / "rows" / f"T{T}" / "summary.json").read_text())
        assert s["complete"] and s["spec"]["cycle_steps"] == T
        assert s["spec"]["nvs"] == "oracle" and s["spec"]["memory"] == "none"
        assert s["spec"]["w2i"] == str(out / "w2i" / f"T{T}")
    md = (out / "horizon.md").read_text()
    assert "| 6 |" in md and "| 9 |" in md and "T = 11" in md and "privileged:" in md
    assert (out / "horizon.png").exists()
    mtime = (out / "w2i" / "T6" / "best.safetensors").stat().st_mtime_ns
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    assert (out / "w2i" / "T6" / "best.safetensors").stat().st_mtime_ns == mtime  # reused, not retrained
    card = json.loads((out / "card.json").read_text())
    assert {st["status"] for st in card["stages"] if st["stage"].startswith(("pairs", "train"))} == {"reused"}
    # the same study named with relative paths and another -j still reuses every stage (it redid them)
    monkeypatch.chdir(tmp_path)
    rel = [a for a in args if a not in (out, demos)]
    rel[rel.index("--demos") + 1:rel.index("--demos") + 1] = ["demos"]
    rel[rel.index("--out") + 1:rel.index("--out") + 1] = ["horizon"]
    res = run_cli(*rel, "-j", "2")
    assert res.exit_code == 0, res.output
    assert (out / "w2i" / "T6" / "best.safetensors").stat().st_mtime_ns == mtime
    # an eval row whose episodes another checkpoint made is redone; the trained stages stay
    cfg_path = out / "rows" / "T9" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["provenance"]["inputs"]["--w2i"]["sha256"] = "0" * 64
    cfg_path.write_text(json.dumps(cfg))
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    assert "horizon: eval T=9: made by other code/checkpoints (--w2i sha256 000000000000 ->" in res.output
    stages = {st["stage"]: st["status"] for st in json.loads((out / "card.json").read_text())["stages"]}
    assert stages["eval T=9"].startswith("redone") and stages["eval T=6"] == "reused"
    assert {stages[f"{k} T={T}"] for k in ("pairs", "train") for T in (6, 9)} == {"reused"}
    # after a code change the stages are redone, not reused (the log line says why)
    from imaginenav_eval.evaluation import provenance

    real = provenance.code_digest()
    monkeypatch.setattr(provenance, "code_digest", lambda: "d" * 64)
    only6 = list(args)
    only6[only6.index("--horizons") + 1] = "6"
    res = run_cli(*only6)
    assert res.exit_code == 0, res.output
    assert f"horizon: pairs T=6: made by other code or demos (code digest {real[:12]} -> dddddddddddd)" in res.output
    assert (out / "w2i" / "T6" / "best.safetensors").stat().st_mtime_ns != mtime  # retrained
    stages = {st["stage"]: st["status"] for st in json.loads((out / "card.json").read_text())["stages"]}
    assert stages["pairs T=6"].startswith("redone") and stages["train T=6"] == "ran"
    assert json.loads((out / "rows" / "T6" / "config.json").read_text())["provenance"]["code_digest"] == "d" * 64
    bad = run_cli("eval", "ablation", "--preset", "horizon", "--demos", demos, "--horizons", "9..6",
               "--episodes", episodes_file, "--out", tmp_path / "h2")
    assert bad.exit_code == 2 and "--horizons" in bad.output


@pytest.mark.parametrize("agent", ["random", "fbe"])
def test_baselines_end_to_end(episodes_file, tmp_path, agent):
    out = tmp_path / agent
    res = run_cli("eval", "--episodes", episodes_file, "--agent", agent, "--controller", "geometric", *TINY,
                  "--out", out)
    assert res.exit_code == 0, res.output
    recs = result_lines(out)
    assert len(recs) == 3 and all(r["components"] for r in recs)
    assert all(len(r["path"]) == r["steps"] + 1 <= 31 for r in recs)
    s = json.loads((out / "summary.json").read_text())
    assert s["agent"] == agent and s["complete"]
    assert sorted(r["task"] for r in recs) == ["insinav", "objectnav", "objectnav"]
    # random actions use nothing a robot lacks; fbe only its detector, which is --detector auto here:
    # the ground-truth semantic sensor on ObjectNav, sift (not privileged) on InsINav
    for r in recs:
        want = [PRIV_SEMANTIC_DETECTOR] if agent == "fbe" and r["task"] == "objectnav" else []
        assert r["privileged"] == want, (r["task"], r["privileged"])
    want = [PRIV_SEMANTIC_DETECTOR] if agent == "fbe" else []
    assert s["privileged"] == want
    md = (out / "summary.md").read_text()
    assert md.count(f"privileged: {PRIV_SEMANTIC_DETECTOR if want else 'none'}") >= 2  # the line, the table


def test_table2_controls_are_paired_with_where2imagine(episodes_file, tmp_path):
    """The issue-17 controls run as Table 2 rows on the same episodes as row 3 and get their own paired block;
    uniform-w2i takes its distance from the checkpoint, and one without it is refused before anything runs."""
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    w2i = tmp_path / "w2i"
    cfg = {"kind": "where2imagine", "arch": "resnet18", "input_size": 32, "target_mean": [0.0, 1.25, 0.0],
           "target_std": [0.5, 0.3, 0.3], "val": {"val_pred_distance_m": 1.625}}
    save_checkpoint(w2i, "best", build_where2imagine(cfg), cfg)
    out = tmp_path / "t2"
    args = ["eval", "ablation", "--preset", "table2", "--episodes", episodes_file, "--limit", "1", "--w2i", w2i,
            "--controller", "oracle", "--row", "w2i-oracle", "--row", "mean-oracle", "--row", "uniform-w2i-oracle",
            "--size", "64", "--max-steps", "15", "--no-progress"]
    res = run_cli(*args, "--out", out)
    assert res.exit_code == 0, res.output
    md = (out / "ablation.md").read_text()
    assert "Controls (not in the paper)" in md and "| w2i-oracle | mean-oracle |" in md
    assert "Paired differences (the row minus" not in md  # no row here adds a component to another
    assert "| w2i-oracle | uniform-w2i-oracle |" in md and "(1.62 m)" in md
    rows = {r: json.loads((out / "rows" / r / "summary.json").read_text())
            for r in ("w2i-oracle", "mean-oracle", "uniform-w2i-oracle")}
    assert len({s["episode_keys_sha256"] for s in rows.values()}) == 1
    assert rows["mean-oracle"]["spec"]["imagination"] == "train-mean"
    assert rows["mean-oracle"]["privileged"] == rows["w2i-oracle"]["privileged"]  # a control adds no privilege
    old = tmp_path / "old"
    cfg.pop("val")
    save_checkpoint(old, "best", build_where2imagine(cfg), cfg)
    bad = run_cli(*args[:9], old, *args[10:], "--out", tmp_path / "bad")
    lines = bad.output.strip().splitlines()
    assert bad.exit_code == 2 and len(lines) == 1 and "val_pred_distance_m" in lines[0], bad.output
    assert not (tmp_path / "bad" / "rows").exists()


def test_learned_controller_without_pointnav_drives_with_the_bundled_policy(episodes_file, tmp_path):
    """`--controller learned` (the default) with no --pointnav loads the policy that ships with the package:
    its card names every command that made it, its weights match the digest, and the run records the file."""
    import hashlib

    from imaginenav_eval.models import bundled_pointnav
    from imaginenav_train.checkpoints import read_checkpoint_meta

    folder = bundled_pointnav()
    weights, meta = read_checkpoint_meta(folder, kind="pointnav")
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    assert meta["weights"]["sha256"] == digest
    card = json.loads((folder / "card.json").read_text())
    assert card["weights_sha256"] == digest and card["privileged"] is None
    assert [s["step"] for s in card["recipe"]["steps"]][-1] == "dagger3-ft"
    out = tmp_path / "run"
    assert FRAMEWORK[-2] == "--controller"
    res = run_cli("eval", "--episodes", episodes_file, "--limit", "1", *FRAMEWORK[:-2], *TINY,
                  "--out", out)  # no --controller: the default
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    spec = cfg["config"]["spec"]
    assert spec["controller"] == "learned" and spec["pointnav"] == str(folder)
    assert cfg["provenance"]["inputs"]["--pointnav"]["sha256"] == digest
