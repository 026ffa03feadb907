"""``imaginenav quickstart --tiny`` end to end (every stage, the report, reuse on a rerun, and stages other
code made redone rather than reused), as CI runs it.

The first run takes about 80 s on 2 idle cores; the two reruns reuse every stage but one eval row.
``IMAGINENAV_SKIP_QUICKSTART=1`` skips it during quick local iterations."""

import json
import os

import pytest
from typer.testing import CliRunner

from imaginenav_eval.cli.app import app

pytestmark = pytest.mark.skipif(os.environ.get("IMAGINENAV_SKIP_QUICKSTART") == "1",
                                reason="IMAGINENAV_SKIP_QUICKSTART=1")


@pytest.mark.long
def test_tiny_quickstart_runs_every_stage_and_reuses_them(tmp_path):
    out = tmp_path / "qs"
    res = CliRunner().invoke(app, ["quickstart", "--out", str(out), "--tiny"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert f"the report is {out / 'report.md'}" in res.output
    card = json.loads((out / "card.json").read_text())
    stages = {s["stage"]: s for s in card["stages"]}
    assert "quickstart: this machine: simulator " in res.output and " stage(s) to run, estimated " in res.output
    for name in ("demos", "where2imagine-pairs", "train-where2imagine", "quantize-where2imagine",
                 "calibrate-memory", "pointnav-demos",
                 "train-pointnav", "perception-frames", "train-perception", "tune-perception",
                 "imaginenav-oracle-nvs", "imaginenav-geometric-controller", "imaginenav-quickstart-policy",
                 "imaginenav-warp-nvs", "imaginenav-learned-perception", "no-imagination", "random", "fbe"):
        assert stages[name]["status"] == "ran", name
    for row in ("imaginenav-oracle-nvs", "imaginenav-geometric-controller", "imaginenav-quickstart-policy",
                "imaginenav-warp-nvs", "imaginenav-learned-perception", "no-imagination"):
        s = json.loads((out / "eval" / row / "summary.json").read_text())
        assert s["complete"] and s["episodes"]["finished"] == 2
        assert stages[row]["estimated_seconds"] > 0
    # the framework rows' memory runs with the thresholds calibrated to the Where2Imagine encoder
    th = json.loads((out / "memory-thresholds" / "thresholds.json").read_text())
    assert th["encoder_kind"] == "w2i" and th["data"]["episodes"] == 4
    # ... the int8 Where2Imagine quantized from the run trained here, which every framework row uses and says so
    int8_run = out / "where2imagine-int8"
    assert json.loads((int8_run / "best.json").read_text())["config"]["precision"] == "int8"
    assert json.loads((int8_run / "card.json").read_text())["compared_with_fp32"]["val_images"] > 0
    assert card["config"]["w2i_precision"] == "int8"
    for row in ("imaginenav-oracle-nvs", "imaginenav-warp-nvs"):
        spec = json.loads((out / "eval" / row / "summary.json").read_text())["spec"]
        assert spec["memory"] == "global" and spec["w2i"] == str(int8_run)
        assert json.loads((out / "eval" / row / "summary.json").read_text())["w2i_precision"] == "int8"
        assert spec["memory_thresholds"] == ",".join(f"{th['thresholds'][k]:.6g}" for k in ("tau_r", "tau_m", "tau_d"))
    md = (out / "report.md").read_text()
    assert "privileged:" in md and "imaginenav-warp-nvs" in md and "![chart](quickstart.png)" in md
    assert "This machine: `bench sim` " in md and "calibrated to the Where2Imagine encoder on 4 demos" in md
    # the simulator is measured again after the last stage, and the report gives both figures
    assert card["machine"]["sim_frames_per_s_end"] > 0 and "frames/s after the last one" in md
    assert "run its int8 quantization (`where2imagine-int8`" in md
    assert "Paired differences: each run minus **imaginenav-oracle-nvs**" in md and "| no-imagination | 2 |" in md
    # the bundled PointNav policy drives the framework rows; the geometric controller and the policy trained
    # here drive it in their own rows, on the same episodes as the first
    from imaginenav_eval.models import bundled_pointnav

    def spec_of(row):
        return json.loads((out / "eval" / row / "summary.json").read_text())["spec"]

    for row in ("imaginenav-oracle-nvs", "imaginenav-warp-nvs", "no-imagination"):
        assert spec_of(row)["controller"] == "learned" and spec_of(row)["pointnav"] == str(bundled_pointnav())
    assert spec_of("imaginenav-geometric-controller")["controller"] == "geometric"
    own = spec_of("imaginenav-quickstart-policy")
    assert own["controller"] == "learned" and own["pointnav"] == str(out / "pointnav")
    assert "| imaginenav-quickstart-policy | 2 |" in md and "| imaginenav-geometric-controller | 2 |" in md
    # the learned-perception row: the segmenter and the rule trained and chosen here, nothing privileged on
    # ObjectNav; the one-component table pairs it with the warp row it differs from
    lp = json.loads((out / "eval" / "imaginenav-learned-perception" / "summary.json").read_text())
    assert lp["spec"]["perception"] == str(out / "perception") and lp["spec"]["detector"] == "learned"
    assert lp["spec"]["planner_semantics"] == "learned" and lp["spec"]["nvs"] == "warp"
    rule = json.loads((out / "perception-rule" / "rule.json").read_text())
    assert lp["spec"]["perception_rule"].startswith(f"{rule['min_pixels_128']:.6g},{rule['min_confidence']:.6g}")
    assert rule["chosen_on"]["split"] == "grid-train"
    assert "One component at a time" in md
    assert "| learned perception − privileged perception (both warp NVS) | 2 |" in md
    assert (out / "quickstart.png").exists()
    # a rerun reuses every finished stage
    res = CliRunner().invoke(app, ["quickstart", "--out", str(out), "--tiny"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    card = json.loads((out / "card.json").read_text())
    assert {s["status"] for s in card["stages"]} == {"reused"}
    assert "this machine" not in res.output  # nothing to run: no probes

    def mtimes(folder):
        return {f.name: f.stat().st_mtime_ns for f in (out / folder).glob("*.safetensors")}

    w2i, pointnav = mtimes("where2imagine"), mtimes("pointnav")
    assert w2i and pointnav
    # the rows ran ObjectNav episodes (the default); a row whose recorded command differs (another --task) is
    # not reused
    from imaginenav_eval.studies.quickstart import eval_settings_same

    state = json.loads((out / "quickstart.json").read_text())
    assert card["config"]["task"] == "objectnav" and "grid-val ObjectNav episodes" in md
    for row in ("random", "imaginenav-learned-perception"):
        argv = state["finished"][row]
        assert argv[argv.index("--task") + 1] == "objectnav"
        assert eval_settings_same(row, argv, state["finished"])
        other = [("all" if a == "objectnav" else a) for a in argv]
        assert not eval_settings_same(row, other, state["finished"]) and not eval_settings_same(row, argv, {})
    # a stage that other code made is not reusable (the quickstart then redoes it and everything built on
    # it: the horizon study's test retrains through that path end to end; here the decision, cheaply)
    from imaginenav_eval.studies.stages import redone, reusable

    state = json.loads((out / "quickstart.json").read_text())
    made_by, finished = state["provenance"], state["finished"]
    folder = out / "pointnav"
    assert reusable("train-pointnav", folder, finished["train-pointnav"], finished, made_by,
                    made_by["train-pointnav"]) == (True, None)
    other = {**made_by["train-pointnav"], "code_digest": "0" * 64}
    ok, why = reusable("train-pointnav", folder, finished["train-pointnav"], finished, made_by, other)
    assert not ok and why.startswith("code digest ") and why.endswith("-> 000000000000")
    assert redone(why).startswith("redone (other code/checkpoints made it: code digest")
    # an eval row whose episodes other code made is redone end to end, the stages before it reused
    cfg_path = out / "eval" / "random" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["provenance"]["code_digest"] = "1" * 64
    cfg_path.write_text(json.dumps(cfg))
    res = CliRunner().invoke(app, ["quickstart", "--out", str(out), "--tiny"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "quickstart: eval random: made by other code/checkpoints (code digest 111111111111 -> " in res.output
    stages = {s["stage"]: s["status"] for s in json.loads((out / "card.json").read_text())["stages"]}
    assert stages["random"].startswith("redone") and stages["fbe"] == stages["train-pointnav"] == "reused"
    assert json.loads(cfg_path.read_text())["provenance"]["code_digest"] != "1" * 64
    assert mtimes("where2imagine") == w2i and mtimes("pointnav") == pointnav  # nothing retrained


def test_quickstart_plan_int8_or_float32(tmp_path):
    """The int8 plan quantizes after training and points the memory calibration and the framework rows at the
    int8 run; the float32 plan (``--w2i-precision fp32``, or a torch without fbgemm) has no such stage."""
    from imaginenav_data.errors import UserError
    from imaginenav_eval.studies.quickstart import TINY, plan, run_quickstart

    def w2i_args(stages):
        return {n: a[a.index("--w2i") + 1] for n, _, a in stages if "--w2i" in a}

    for int8, run in ((True, "where2imagine-int8"), (False, "where2imagine")):
        train, evals = plan(tmp_path, TINY, 2, int8=int8)
        names = [n for n, *_ in train]
        assert ("quantize-where2imagine" in names) == int8
        if int8:
            assert names.index("train-where2imagine") < names.index("quantize-where2imagine") < names.index(
                "calibrate-memory")
        calib = dict((n, a) for n, _, a in train)["calibrate-memory"]
        assert calib[calib.index("--encoder") + 1] == f"w2i:{tmp_path / run}"
        rows = w2i_args(evals)
        assert len(rows) == 6 and set(rows.values()) == {str(tmp_path / run)}
    with pytest.raises(UserError, match="--w2i-precision 'fp16': choose int8 or fp32"):
        run_quickstart(tmp_path / "qs", None, tiny=True, precision="fp16")
    assert not (tmp_path / "qs").exists()


def test_quickstart_evaluates_objectnav_unless_told_both_tasks(tmp_path):
    """The eval rows run ObjectNav episodes by default (``--task all`` adds InsINav), every row the same
    episodes; a bad value is one error before anything is written."""
    from imaginenav_data.errors import UserError
    from imaginenav_eval.studies.quickstart import FULL, TINY, estimate, plan, run_quickstart

    for task in ("objectnav", "all"):
        _, evals = plan(tmp_path, TINY, 2, task=task)
        assert {a[a.index("--task") + 1] for _, _, a in evals} == {task}
    rates = {"sim_frames_per_s": 1000.0, "train_samples_per_s": 80.0}
    one, both = estimate(FULL, rates, 2), estimate(FULL, rates, 2, task="all")
    assert both["imaginenav-oracle-nvs"] > one["imaginenav-oracle-nvs"] and both["fbe"] > one["fbe"]
    assert both["train-where2imagine"] == one["train-where2imagine"]
    with pytest.raises(UserError, match="--task 'pointnav': choose objectnav or all"):
        run_quickstart(tmp_path / "qs", None, tiny=True, task="pointnav")
    assert not (tmp_path / "qs").exists()
