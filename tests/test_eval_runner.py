"""The eval runner as a user runs it: end to end, resume after kill -9 and Ctrl-C, shards and merge,
compare, and one-line errors for bad options. Tiny: 64x64 views, short step limits, the privileged
shortest-path ``oracle`` agent (an upper bound that makes the expected outcome known)."""

import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from clitools import one_line_error, result_lines, run_cli
from typer.testing import CliRunner

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-c", "import sys; sys.argv[0] = 'imaginenav'; from imaginenav_eval.cli.app import main; main()"]


@pytest.fixture(scope="module")
def episodes_file(tmp_path_factory):
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([0, 1], {"objectnav": 3, "insinav": 2}, 0, progress=False)
    path = tmp_path_factory.mktemp("eval") / "eps.json.gz"
    save_episodes(path, eps, houses)
    return path


BASE = ["--agent", "oracle", "--size", "64", "--max-steps", "120", "--no-progress"]


def test_end_to_end_oracle_run(episodes_file, tmp_path):
    out = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "2", "--out", out)
    assert res.exit_code == 0, res.output
    assert "10/10 episodes" in res.output and "privileged: oracle-agent" in res.output
    recs = result_lines(out)
    assert len(recs) == 10 and sorted(r["index"] for r in recs) == list(range(10))
    for r in recs:  # the metric definitions hold on every line
        assert r["success"] == float(r["called_stop"] and r["distance_to_goal"] <= 0.1)
        assert r["spl"] <= r["success"] + 1e-9 and 0 <= r["soft_spl"] <= 1
        assert r["privileged"] == ["oracle-agent (simulator shortest path to the goal)"]
        assert len(r["path"]) == r["steps"] + 1 and r["steps"] <= 120
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["episodes"] == {"selected": 10, "finished": 10, "errors": 0, "missing": 0}
    sr = sum(r["success"] for r in recs) / 10
    assert s["overall"]["success"]["mean"] == pytest.approx(sr)
    assert sr >= 0.8  # the shortest path reaches almost every goal within 120 steps
    assert s["overall"]["spl"]["ci_low"] <= s["overall"]["spl"]["mean"] <= s["overall"]["spl"]["ci_high"]
    assert set(s["per_task"]) == {"objectnav", "insinav"}
    assert sum(m["episodes"] for m in s["per_category"].values()) == 10
    md = (out / "summary.md").read_text()
    assert md.count("privileged: oracle-agent") >= 2  # the line and the table header
    for f in ("summary.png", "maps.png", "card.json", "config.json", "episodes.json.gz"):
        assert (out / f).stat().st_size > 0, f
    assert len(list((out / "maps").glob("*.png"))) == 2
    card = json.loads((out / "card.json").read_text())
    assert card["artifact"] == "eval-run" and card["privileged"] == s["privileged"]
    # a rerun of the same command has nothing left to do and leaves the summary as it was
    before = (out / "summary.json").read_bytes()
    res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "2", "--out", out)
    assert res.exit_code == 0 and (out / "summary.json").read_bytes() == before
    assert len(result_lines(out)) == 10


def test_resume_after_kill_gives_the_uninterrupted_summary(episodes_file, tmp_path):
    ref = tmp_path / "ref"
    assert run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--out", ref).exit_code == 0
    run = tmp_path / "killed"
    cmd = EXE + ["eval", "--episodes", str(episodes_file), *BASE, "--maps", "0", "--max-steps", "120",
                 "--out", str(run)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = run / "results.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= 2:
            break
        time.sleep(0.02)
    alive = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if alive:
        assert len(results.read_bytes().splitlines()) < 10  # it really was killed mid-run
    # a torn last line, as a kill in the middle of a write leaves it
    with open(results, "ab") as fh:
        fh.write(b'{"index": 9, "scene_id": "grid/hou')
    res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--out", run)
    assert res.exit_code == 0, res.output
    assert (run / "summary.json").read_bytes() == (ref / "summary.json").read_bytes()
    recs = result_lines(run)  # every line parses again, no episode twice
    assert len(recs) == 10 and len({r["episode_id"] + r["scene_id"] for r in recs}) == 10


# The CLI with a hook: the first env step after the first result line is on disk sends HOOK_SIGNAL to the
# run itself, so the signal always lands in the middle of an episode with episodes left to run (a
# signal sent from outside can lose the race against a run that finishes first).
HOOKED_EXE = [sys.executable, "-c", """
import os, signal, sys, threading, time
from pathlib import Path
from imaginenav_eval.sim.env import NavEnv

sig, results, step = int(os.environ["HOOK_SIGNAL"]), Path(os.environ["HOOK_RESULTS"]), NavEnv.step
# as a run started from a terminal has it: the signal unblocked, Python's own Ctrl-C handler. A child inherits
# its parent's signal mask across exec, and in the full suite the test worker's can hold SIGINT blocked (the
# signal then stays pending and the hook below times out), whatever this run would do with it
inherited = (sorted(int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])), signal.getsignal(signal.SIGINT))
signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
signal.signal(signal.SIGINT, signal.default_int_handler)

def hooked(self, *args, **kwargs):
    if results.exists() and results.read_bytes().count(b"\\n") >= 1:
        NavEnv.step = step
        # to the main thread: the kernel may hand a process-wide signal (os.kill) to any thread, an OpenMP or
        # renderer one on a loaded machine, and Python then runs the handler only when the main thread next
        # runs bytecode, which the sleep below would postpone by 60 s (the loaded suite saw that flake; a real
        # run is never in such a sleep, so the handler runs at once there)
        signal.pthread_kill(threading.main_thread().ident, sig)
        time.sleep(60)  # the signal ends this sleep at once; if it does not, fail loudly
        print(f"hook: the signal did not stop the run (inherited mask and SIGINT handler: {inherited})",
              file=sys.stderr, flush=True)
        os._exit(99)
    return step(self, *args, **kwargs)

NavEnv.step = hooked
sys.argv[0] = "imaginenav"
from imaginenav_eval.cli.app import main
main()
"""]


def _three_args(episodes_file):
    return ["eval", "--episodes", str(episodes_file), *BASE, "--maps", "0", "--limit", "3"]


@pytest.fixture(scope="module")
def three_episodes_run(episodes_file, tmp_path_factory):
    """An uninterrupted run of the first three episodes."""
    ref = tmp_path_factory.mktemp("eval") / "ref3"
    assert run_cli(*_three_args(episodes_file), "--out", ref).exit_code == 0
    return ref


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_ends_with_a_valid_partial_summary(episodes_file, three_episodes_run, tmp_path, sig):
    """Ctrl-C, and SIGTERM (what Slurm and other schedulers send on cancel), in the middle of the second
    of three episodes end with a valid partial summary of the first; the same command then finishes it."""
    args, ref = _three_args(episodes_file), three_episodes_run
    run = tmp_path / "interrupted"
    env = {**os.environ, "HOOK_SIGNAL": str(int(sig)), "HOOK_RESULTS": str(run / "results.jsonl")}
    proc = subprocess.run(HOOKED_EXE + args + ["--out", str(run)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 130, proc.stderr
    s = json.loads((run / "summary.json").read_text())
    assert s["interrupted"] and not s["complete"]
    assert s["episodes"] == {"selected": 3, "finished": 1, "errors": 0, "missing": 2}
    # the finished episode's result is whole and the same as in the uninterrupted run
    recs, ref_recs = result_lines(run), {r["index"]: r for r in result_lines(ref)}
    timing = ("wall_s", "cpu_s")
    assert len(recs) == 1
    assert {k: v for k, v in recs[0].items() if k not in timing} == \
        {k: v for k, v in ref_recs[recs[0]["index"]].items() if k not in timing}
    assert s["overall"]["spl"]["mean"] == pytest.approx(recs[0]["spl"])
    assert not (run / "errors.jsonl").exists() or not (run / "errors.jsonl").read_text().strip()
    assert proc.stdout.startswith("1/3 episodes: SR")
    assert "2 of 3 episodes not finished (interrupted); rerun the same command" in proc.stderr
    assert "INCOMPLETE: 2 of 3 episodes not finished" in (run / "summary.md").read_text()
    # the same command resumes: the finished episode is kept, the rest run, the summary is the full one
    first = (run / "results.jsonl").read_bytes()
    res = run_cli(*args, "--out", run)
    assert res.exit_code == 0, res.output
    assert "3/3 episodes" in res.output
    assert (run / "results.jsonl").read_bytes().startswith(first) and len(result_lines(run)) == 3
    assert (run / "summary.json").read_bytes() == (ref / "summary.json").read_bytes()


def test_shards_merge_to_the_unsharded_summary(episodes_file, tmp_path):
    full = tmp_path / "full"
    res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--limit", "7", "--out", full)
    assert res.exit_code == 0
    shards = []
    for i in range(3):
        d = tmp_path / f"shard{i}"
        extra = ["-j", "2"] if i == 0 else []  # worker processes give the same results
        res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--limit", "7", "--shard", f"{i}/3",
                   *extra, "--out", d)
        assert res.exit_code == 0, res.output
        shards.append(d)
    counts = [len(result_lines(d)) for d in shards]
    assert counts == [3, 2, 2]
    merged = tmp_path / "merged"
    res = run_cli("eval", "merge", *shards, "--out", merged, "--maps", "0")
    assert res.exit_code == 0, res.output
    assert (merged / "summary.json").read_bytes() == (full / "summary.json").read_bytes()
    # the merged folder is the unsharded run: rerunning that command there has nothing to do
    res = run_cli("eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--limit", "7", "--out", merged)
    assert res.exit_code == 0 and "7/7 episodes" in res.output
    one_line_error(run_cli("eval", "merge", shards[0], shards[1], "--out", tmp_path / "m2"), "2/3", "missing")
    one_line_error(run_cli("eval", "merge", shards[0], shards[0], shards[1], "--out", tmp_path / "m3"), "twice")
    one_line_error(run_cli("eval", "merge", full, shards[1], "--out", tmp_path / "m4"), "not a shard")
    # shards that other code made are not one run
    assert json.loads((merged / "config.json").read_text())["provenance"]["code_digest"]
    cfg = json.loads((shards[2] / "config.json").read_text())
    cfg["provenance"]["code_digest"] = "0" * 64
    (shards[2] / "config.json").write_text(json.dumps(cfg))
    one_line_error(run_cli("eval", "merge", *shards, "--out", tmp_path / "m5"), str(shards[2]), "other code",
                    "code digest")
    assert not (tmp_path / "m5").exists()
    # compare: side by side, CIs, overlap marks, privileged line
    res = run_cli("eval", "compare", full, merged, shards[0])
    assert res.exit_code == 0, res.output
    assert "≈" in res.output and "privileged: oracle-agent" in res.output and "not finish the same" in res.output
    # --did: (merged - full) - (merged - full) is 0 on every episode
    res = run_cli("eval", "compare", full, merged, full, merged, "--did")
    assert res.exit_code == 0, res.output
    row = next(line for line in res.output.splitlines() if line.startswith("| (merged − full) − (merged − full)"))
    assert row.count("+0.0 [+0.0, +0.0]") == 2 * 3 and "| 7 |" in row, row  # all, insinav, objectnav
    one_line_error(run_cli("eval", "compare", full, merged, full, "--did"), "--did", "exactly four runs", "got 3")
    # --plot: a PNG of the headline; an existing file is kept unless --overwrite; only .png
    png = tmp_path / "cmp.png"
    res = run_cli("eval", "compare", full, merged, "--plot", png)
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob(".cmp.png.partial-*"))
    one_line_error(run_cli("eval", "compare", full, merged, "--plot", png), str(png), "already exists", "--overwrite")
    assert run_cli("eval", "compare", full, merged, "--plot", png, "--overwrite").exit_code == 0
    one_line_error(run_cli("eval", "compare", full, merged, "--plot", tmp_path / "cmp.jpg"), "--plot", ".png")
    res = run_cli("eval", "compare", full, merged, "--names", "unsharded, merged shards")
    assert res.exit_code == 0 and "| unsharded | merged shards |" in res.output, res.output
    one_line_error(run_cli("eval", "compare", full, merged, "--names", "only one"), "--names", "2", "got 1")


def test_difference_in_differences_is_paired_per_episode():
    from imaginenav_eval.evaluation.results import did_delta, paired_delta

    def recs(values, task="objectnav"):
        return [{"scene_id": "s", "episode_id": str(i), "index": i, "task": task, "success": v}
                for i, v in enumerate(values)]

    a0, a1 = recs([1, 1, 0, 1]), recs([1, 1, 0, 1])  # A does not change
    b0, b1 = recs([1, 1, 1, 1]), recs([0, 1, 0, 1])  # B loses two of four
    m = did_delta(a0, a1, b0, b1, "success")
    assert m["mean"] == pytest.approx(0.5) and m["episodes"] == 4 and 0 <= m["ci_low"] < 0.5 < m["ci_high"] <= 1
    # it is the paired difference of the two paired differences
    assert m["mean"] == pytest.approx(paired_delta(a1, a0, "success")["mean"] - paired_delta(b1, b0, "success")["mean"])
    # only the episodes all four runs finished count; another task is left out when one is asked for
    m = did_delta(a0, a1[:3], b0, b1, "success")
    assert m["episodes"] == 3 and m["mean"] == pytest.approx(2 / 3)
    assert did_delta(a0, a1, b0, b1, "success", task="insinav") is None


def test_resume_refuses_episodes_that_other_code_made(episodes_file, tmp_path, monkeypatch):
    """Finished episodes are resumed only when the current code made them: after a code change, and in a
    folder from before the provenance records, a rerun is refused in one line naming what changed;
    --accept-stale keeps them, and the summaries say so from then on."""
    from imaginenav_eval.evaluation import provenance

    out = tmp_path / "run"
    args = ["eval", "--episodes", episodes_file, *BASE, "--maps", "0", "--limit", "2", "--out", out]
    assert run_cli(*args).exit_code == 0
    real = provenance.code_digest()
    prov = json.loads((out / "config.json").read_text())["provenance"]
    assert prov["code_digest"] == real and prov["toolkit_version"] and prov["inputs"] == {}
    assert json.loads((out / "card.json").read_text())["provenance"] == prov
    before = (out / "summary.json").read_bytes()
    monkeypatch.setattr(provenance, "code_digest", lambda: "f" * 64)  # the code changed since
    one_line_error(run_cli(*args), f"{out}: its 2 finished episodes were made by other code/checkpoints",
                    f"code digest {real[:12]} -> ffffffffffff", "--overwrite", "--accept-stale")
    one_line_error(run_cli(*args, "--limit", "4"), "its 2 finished episodes")  # extending it too
    assert (out / "summary.json").read_bytes() == before and len(result_lines(out)) == 2  # nothing was touched
    res = run_cli(*args, "--accept-stale")
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    (kept,) = s["stale_accepted"]
    assert kept["episodes"] == 2 and kept["what"] == f"code digest {real[:12]} -> ffffffffffff" and kept["at"]
    assert "STALE: 2 episodes made by other code/checkpoints" in (out / "summary.md").read_text()
    assert json.loads((out / "card.json").read_text())["stale_accepted"] == s["stale_accepted"]
    # the folder now records the current code: the next rerun resumes, and the summary keeps the record
    res = run_cli(*args)
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["stale_accepted"] == s["stale_accepted"]
    assert "STALE" in run_cli("eval", "compare", out, out).output
    # a folder made before the provenance records counts as stale
    cfg = json.loads((out / "config.json").read_text())
    del cfg["provenance"]
    (out / "config.json").write_text(json.dumps(cfg))
    one_line_error(run_cli(*args), "its 2 finished episodes", "no code or checkpoint digests recorded")
    res = run_cli(*args, "--overwrite")  # starts afresh: nothing stale left to mention
    assert res.exit_code == 0, res.output
    assert "stale_accepted" not in json.loads((out / "summary.json").read_text())
    assert json.loads((out / "config.json").read_text())["provenance"]["code_digest"] == "f" * 64


def test_bad_options_are_one_line_errors_before_anything_starts(episodes_file, tmp_path):
    out = tmp_path / "bad"
    src = ["--episodes", episodes_file, "--out", out]
    one_line_error(run_cli("eval", *src, "--planner", "gpt"), "--planner 'gpt'", "offline")
    one_line_error(run_cli("eval", *src, "--memory", "huge"), "--memory 'huge'")
    one_line_error(run_cli("eval", *src, "--nvs", "nosuchmodule:fn"), "--nvs")
    one_line_error(run_cli("eval", *src, "--imagination", "where2imagine"), "--w2i")  # no checkpoint given
    one_line_error(run_cli("eval", *src, "--imagination", "uniform", "--w2i", tmp_path / "none.safetensors"),
                    "--w2i", "no such checkpoint")
    one_line_error(run_cli("eval", *src, *BASE, "--shard", "3/3"), "--shard")
    one_line_error(run_cli("eval", *src, *BASE, "--task", "pointnav"), "--task")
    one_line_error(run_cli("eval", *src, *BASE, "--planner", "offline", "--vlm-model", "x"), "--vlm")
    one_line_error(run_cli("eval", "--episodes", tmp_path / "missing.json", *BASE, "--out", out), "missing.json")
    one_line_error(run_cli("eval", "--split", "grid-val", "--seeds", "0..1", *BASE, "--out", out), "exactly one")
    one_line_error(run_cli("eval", "--split", "grid-nope", *BASE, "--out", out), "grid-nope")
    assert not out.exists()  # nothing was started
    # another run's folder is refused; a folder that is no run is refused; a file is refused
    assert run_cli("eval", *src, *BASE, "--limit", "1", "--maps", "0").exit_code == 0
    one_line_error(run_cli("eval", *src, *BASE, "--limit", "1", "--seed", "3"), "other options", "seed")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    one_line_error(run_cli("eval", "--episodes", episodes_file, *BASE, "--out", tmp_path / "other"), "not an eval run")
    (tmp_path / "f").write_text("x")
    one_line_error(run_cli("eval", "--episodes", episodes_file, *BASE, "--out", tmp_path / "f"), "is a file")
    # an episode file of another generator version
    import gzip

    body = json.loads(gzip.decompress(Path(episodes_file).read_bytes()))
    body["generator_version"] = "grid-house-0"
    old = tmp_path / "old.json"
    old.write_text(json.dumps(body))
    one_line_error(run_cli("eval", "--episodes", old, *BASE, "--out", tmp_path / "o"), "generator_version")


def test_cli_defaults_are_the_agent_spec_defaults():
    from imaginenav_eval.agent.types import AgentOptions
    from imaginenav_eval.cli.evaluation import eval_run

    spec = AgentOptions()
    params = inspect.signature(eval_run).parameters
    for field in ("agent", "imagination", "nvs", "memory", "memory_encoder", "planner", "planner_inputs",
                  "detector", "cycle_steps", "uniform_distance", "seed", "planner_semantics"):
        assert params[field].default == getattr(spec, field), field
    # the one deliberate difference: the CLI drives with the learned controller and the bundled PointNav
    # policy (issue #17), the Python API keeps the geometric controller, which needs no weights
    assert params["controller"].default == "learned" and spec.controller == "geometric"


def test_limit_and_shard_are_deterministic_and_cover_everything():
    from imaginenav_eval.evaluation.run_config import parse_shard
    from imaginenav_eval.evaluation.selection import limit_indices, shard_indices

    assert limit_indices(10, 5) == [0, 2, 4, 6, 8] and limit_indices(3, 9) == [0, 1, 2]
    idx = limit_indices(295, 40)
    assert len(idx) == 40 and idx == sorted(set(idx))
    parts = [shard_indices(idx, (i, 4)) for i in range(4)]
    assert sorted(sum(parts, [])) == idx and max(map(len, parts)) - min(map(len, parts)) <= 1
    assert parse_shard("2/4") == (2, 4)


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_workers_exit_when_the_run_is_killed(episodes_file, tmp_path):
    """kill -9 of `imaginenav eval -j 2` leaves no worker running the episodes still queued for it."""
    run = tmp_path / "killed"
    cmd = EXE + ["eval", "--episodes", str(episodes_file), "--agent", "imaginenav", "--imagination", "uniform",
                 "--memory", "none", "--controller", "geometric", "--size", "64", "--max-steps", "400", "--maps", "0",
                 "-j", "2", "--no-progress", "--out", str(run)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 90
    workers = []
    while time.time() < deadline and proc.poll() is None:
        workers = [c for c in _children(proc.pid)
                   if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
        if len(workers) >= 2 and (run / "results.jsonl").exists() and (run / "results.jsonl").read_bytes():
            break
        time.sleep(0.05)
    if proc.poll() is not None or len(workers) < 2:
        proc.kill()
        pytest.skip("the run finished before its workers could be seen")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() and
                                         (Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z")
                                         for w in workers):
        time.sleep(0.2)
    alive = [w for w in workers if Path(f"/proc/{w}").exists() and
             Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive, f"workers {alive} kept running after their parent was killed"


def _count_generations(monkeypatch) -> list:
    """The house-seed lists that generate_split_episodes is called with from now on (it still generates)."""
    import imaginenav_eval.sim.episodes as episodes_mod

    calls = []
    real = episodes_mod.generate_split_episodes

    def counting(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(episodes_mod, "generate_split_episodes", counting)
    return calls


def test_select_episodes_generates_a_source_once_per_process(monkeypatch):
    """The quickstart and the ablations run many eval rows in one process: the second selection of the same
    source reuses the first's generated (and checksum-checked) episodes, as copies."""
    import dataclasses

    from imaginenav_eval.evaluation import selection

    calls = _count_generations(monkeypatch)
    monkeypatch.setattr(selection, "_GENERATED", {})
    a, src_a = selection.select_episodes(seeds="3..4", task="objectnav")
    b, src_b = selection.select_episodes(seeds="3..4", task="objectnav")
    assert len(calls) == 1 and src_a == src_b
    assert [dataclasses.asdict(e) for e in a] == [dataclasses.asdict(e) for e in b]
    assert all(x is not y for x, y in zip(a, b))  # copies: a caller's changes do not reach the next caller
    c, _ = selection.select_episodes(seeds="3..4", task="insinav")  # another task: generated anew
    assert len(calls) == 2 and {e.task for e in c} == {"insinav"}


def test_episodes_in_this_process_run_with_one_torch_thread_and_the_setting_comes_back(episodes_file, tmp_path,
                                                                                    monkeypatch):
    """-j 1 runs the episodes in the calling process: with one torch thread there, as in each worker (libgomp's
    spinning second thread takes the core the renderer needs), and the caller's thread count afterwards."""
    import torch

    from imaginenav_eval.agent.agent import ImagineNavAgent

    seen = []
    real_act = ImagineNavAgent.act

    def act(self, obs):
        seen.append(torch.get_num_threads())
        return real_act(self, obs)

    monkeypatch.setattr(ImagineNavAgent, "act", act)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        res = run_cli("eval", "--episodes", episodes_file, "--agent", "imaginenav", "--imagination", "uniform",
                      "--memory-encoder", "stats",
                      "--controller", "geometric", "--size", "64", "--max-steps", "12", "--limit", "2",
                      "--maps", "0", "--no-progress", "--out", tmp_path / "run")
        assert res.exit_code == 0, res.output
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_checked_split_is_cached_on_disk_for_the_next_process(tmp_path, monkeypatch):
    """The next process loads a split's checked episodes from the cache instead of generating them; another
    code digest, a damaged file or IMAGINENAV_CACHE=off means generating (and checking) again."""
    import dataclasses

    from imaginenav_eval.evaluation import provenance, selection

    calls = _count_generations(monkeypatch)
    monkeypatch.setenv("IMAGINENAV_CACHE", str(tmp_path / "cache"))

    def select():  # a new process: nothing generated in memory yet
        monkeypatch.setattr(selection, "_GENERATED", {})
        return selection.select_episodes(split="grid-val", task="objectnav")

    a, src_a = select()
    files = list((tmp_path / "cache" / "episodes").glob("grid-val-*.pkl"))
    assert len(calls) == 1 and len(files) == 1
    b, src_b = select()
    assert len(calls) == 1 and src_a == src_b  # loaded, not generated
    assert [dataclasses.asdict(e) for e in a] == [dataclasses.asdict(e) for e in b]
    assert {e.task for e in b} == {"objectnav"} and len(b) == 200
    c, _ = selection.select_episodes(split="grid-val", task="insinav")  # the same entry serves every task
    assert len(calls) == 1 and len(c) == 95
    files[0].write_bytes(files[0].read_bytes()[:100])  # a truncated file: generated again, and rewritten
    d, _ = select()
    assert len(calls) == 2 and [dataclasses.asdict(e) for e in d] == [dataclasses.asdict(e) for e in a]
    select()
    assert len(calls) == 2
    monkeypatch.setattr(provenance, "_CODE", "other code")  # other code: its own entry, the old one goes
    select()
    assert len(calls) == 3 and len(list((tmp_path / "cache" / "episodes").glob("grid-val-*.pkl"))) == 1
    monkeypatch.setenv("IMAGINENAV_CACHE", "off")
    select()
    select()
    assert len(calls) == 5


def test_paired_table_leaves_out_a_task_no_pair_has():
    """An ObjectNav-only run beside a both-task first run: the paired table has no InsINav column of dashes,
    and keeps it when one pair has InsINav episodes."""
    from imaginenav_eval.evaluation.results import _delta_table, paired_delta

    def recs(values, task):
        return [{"scene_id": "s", "episode_id": f"{task}{i}", "index": i, "task": task, "success": v, "spl": v / 2}
                for i, v in enumerate(values)]

    both = recs([1, 0, 1], "objectnav") + recs([0, 1], "insinav")
    obj_only = recs([1, 1, 0], "objectnav")
    sums = [{"per_task": {"objectnav": {}, "insinav": {}}}, {"per_task": {"objectnav": {}}}]

    def row(a, b):
        return lambda key, st: paired_delta(a, b, key, task=st)

    lines = _delta_table([("obj", row(obj_only, both))], sums, "run", "caption")
    assert "insinav" not in lines[3] and "all ΔSR" in lines[3] and "objectnav ΔSPL" in lines[3]
    assert lines[5].startswith("| obj | 3 |") and lines[5].count("[") == 4 and "–" not in lines[5]
    lines = _delta_table([("obj", row(obj_only, both)), ("both", row(both, both))], sums, "run", "caption")
    assert "insinav ΔSR" in lines[3] and lines[5].count("–") == 2 and lines[6].count("[") == 6
