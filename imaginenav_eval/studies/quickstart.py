"""``imaginenav quickstart --out runs/quickstart [--tiny]``: the whole pipeline at CPU size.

demos (human-like, grid-train) → build-dataset → train Where2Imagine → fit the Selective Foveation
Memory's thresholds to its encoder (``memory calibrate``: the paper's 0.8/0.73/0.6 were fitted to the
paper's encoder and keep one keyframe with ours); PointNav demos (shortest-path with action noise) →
train PointNav; labelled frames → train the perception segmenter → choose its detector rule on other
grid-train houses; then evaluate on a grid-val subset: the full framework (offline planner, the learned
controller with the bundled PointNav policy, calibrated memory) with ``oracle`` and with ``warp`` NVS, the
same framework driven by the geometric controller and by the PointNav policy trained here, the warp row
with the perception segmenter trained here instead of the simulator's labels (no privileged information
on ObjectNav), the no-imagination variant, and the ``random`` / ``fbe`` baselines where this installation has them →
``report.md`` with the table (95 % CIs), paired differences against the framework, a chart and episode
maps.

Before the first stage a few seconds of probes measure this machine (simulator frames/s, Where2Imagine
training samples/s) and print every stage's estimated time from them (:func:`estimate`); the report
states the machine's simulator speed.

Every stage is an ordinary ``imaginenav`` command writing its own folder under OUT, so each stays
reachable alone (the report lists the exact commands). A stage whose folder holds its ``card.json``
is finished and reused when the same command and the same code made it (``quickstart.json`` records
each stage's code digest, :mod:`imaginenav_eval.evaluation.provenance`); a stage other code made is redone, and
so is everything after it, and an eval stage whose episodes other code or checkpoints made is redone
too (the log line and the report say so). Eval stages resume. ``--overwrite`` redoes everything.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

from imaginenav_data.errors import UserError
from imaginenav_eval.studies.stages import redone, reusable, run_stage, stage_key, stale_eval


@dataclasses.dataclass(frozen=True)
class QuickstartOptions:
    demos: int
    demo_size: int
    pair_size: int
    w2i_epochs: int
    w2i_input: int
    pointnav_demos: int
    pointnav_epochs: int
    eval_episodes: int
    eval_size: int
    max_steps: int
    calib_episodes: int
    frames: int  # labelled frames for the perception segmenter (grid-train houses, 20 per house)
    perception_epochs: int
    perception_input: int
    tune_frames: int  # grid-train frames of other houses that choose the learned detector's rule
    quant_images: int  # train images that calibrate the int8 Where2Imagine's activations (train quantize)
    quant_val: int  # val images on which the int8 model's card compares it with float32


FULL = QuickstartOptions(demos=200, demo_size=128, pair_size=128, w2i_epochs=6, w2i_input=64, pointnav_demos=800,
                         pointnav_epochs=6, eval_episodes=40, eval_size=128, max_steps=500, calib_episodes=60,
                         frames=1200, perception_epochs=8, perception_input=64, tune_frames=300, quant_images=256,
                         quant_val=512)
TINY = QuickstartOptions(demos=20, demo_size=64, pair_size=64, w2i_epochs=1, w2i_input=32, pointnav_demos=16,
                         pointnav_epochs=1, eval_episodes=2, eval_size=64, max_steps=40, calib_episodes=4,
                         frames=40, perception_epochs=1, perception_input=32, tune_frames=30, quant_images=16,
                         quant_val=16)


THRESHOLDS = "thresholds.json"  # the calibrate-memory stage's output (its card: it marks the stage finished)
RULE = "rule.json"  # the tune-perception stage's output (eval perception --tune; it writes no card.json)
# the frames stage records grid-train houses from the first in split order, 20 frames each; the rule is tuned on
# houses after those (and after the segmenter's validation houses, which are among them)
FRAMES_PER_HOUSE = 20
TUNE_FRAMES_PER_HOUSE = 15


def stage_done_marker(folder: Path) -> Path:
    """The file whose presence says a stage finished: its folder's card.json (the thresholds file,
    itself a card, for the calibration stage; the rule file for the rule-tuning stage)."""
    special = {"memory-thresholds": THRESHOLDS, "perception-rule": RULE}
    return folder / special.get(folder.name, "card.json")


def tune_seeds(s: QuickstartOptions) -> str:
    """The grid-train houses the detector's rule is chosen on: the ones right after the frames' houses."""
    from imaginenav_eval.evaluation.splits import load_split

    seeds = load_split("grid-train").seeds
    first = -(-s.frames // FRAMES_PER_HOUSE)
    n = -(-s.tune_frames // TUNE_FRAMES_PER_HOUSE)
    chosen = seeds[first:first + n]
    return f"{chosen[0]}..{chosen[-1]}"


def baselines_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("imaginenav_eval.baselines") is not None


def int8_available() -> bool:
    """Whether this torch has the int8 kernels ``imaginenav train quantize`` needs (fbgemm, x86); without
    them the quickstart evaluates the float32 Where2Imagine and its report says so."""
    from imaginenav_train.int8 import check_engine

    try:
        check_engine()
    except UserError:
        return False
    return True


# the eval rows' episodes: ObjectNav only (the default) or both tasks (``--task all``: InsINav with SIFT, which
# rarely recognises the goal, so those episodes mostly run to the step limit and take about half of every row's
# CPU; the learned matcher that recognises it needs its own ~20 CPU-minute training, docs/matcher.md)
TASKS = ("objectnav", "all")


def plan(out: Path, s: QuickstartOptions, workers: int, int8: bool = True,
         task: str = "objectnav") -> tuple[list, list]:
    """(training stages, eval rows): each stage is (name, folder, argv). ``int8``: quantize the trained
    Where2Imagine (``train quantize``) and let the memory calibration and every eval row use the int8 run
    (about 1.4x more episodes per minute on a CPU, the same SR within noise: docs/train.md). ``task``: the
    eval rows' episodes (:data:`TASKS`)."""
    j = ["-j", str(workers)]
    w2i_run = out / ("where2imagine-int8" if int8 else "where2imagine")
    train = [
        ("demos", out / "demos", ["collect-demos", "--out", str(out / "demos"), "-n", str(s.demos),
                                  "--episodes-per-house", str(max(2, min(10, s.demos // 5))), "--size",
                                  str(s.demo_size), *j, "--no-progress"]),
        ("where2imagine-pairs", out / "where2imagine-pairs",
         ["build-dataset", str(out / "demos"), "--out", str(out / "where2imagine-pairs"), "--image-size",
          str(s.pair_size), *j]),
        ("train-where2imagine", out / "where2imagine",
         ["train", "where2imagine", "--data", str(out / "where2imagine-pairs"), "--out", str(out / "where2imagine"),
          "--epochs", str(s.w2i_epochs), "--image-size", str(s.w2i_input), "--batch-size", str(min(64, s.demos)),
          "--workers", "0", "--device", "cpu"]),
        *([("quantize-where2imagine", out / "where2imagine-int8",
            ["train", "quantize", str(out / "where2imagine"), "--out", str(out / "where2imagine-int8"),
             "--calibration-images", str(s.quant_images), "--val-images", str(s.quant_val), "--no-progress"])]
          if int8 else []),
        ("calibrate-memory", out / "memory-thresholds",
         ["memory", "calibrate", "--trajectories", str(out / "demos"), "--encoder", f"w2i:{w2i_run}",
          "--episodes", str(s.calib_episodes), "--out", str(out / "memory-thresholds" / THRESHOLDS),
          "--no-progress"]),
        ("pointnav-demos", out / "pointnav-demos",
         ["collect-demos", "--demonstrator", "shortest-path", "--task", "pointnav", "--noise", "0.25", "-n",
          str(s.pointnav_demos), "--episodes-per-house", "2", "--size", str(s.demo_size), *j,
          "--out", str(out / "pointnav-demos"), "--no-progress"]),
        ("train-pointnav", out / "pointnav",
         ["train", "pointnav", "--data", str(out / "pointnav-demos"), "--out", str(out / "pointnav"), "--epochs",
          str(s.pointnav_epochs), "--device", "cpu", "--no-progress"]),
        # learned perception (issue #18): labelled frames -> the segmenter -> its detector rule, for the
        # framework row without privileged information
        ("perception-frames", out / "perception-frames",
         ["collect-frames", "--out", str(out / "perception-frames"), "-n", str(s.frames), "--frames-per-house",
          str(FRAMES_PER_HOUSE), "--size", str(s.eval_size), *j, "--no-progress"]),
        ("train-perception", out / "perception",
         ["train", "perception", "--data", str(out / "perception-frames"), "--out", str(out / "perception"),
          "--epochs", str(s.perception_epochs), "--input-size", str(s.perception_input), "--batch-size", "16",
          "--device", "cpu", "--no-progress"]),
        ("tune-perception", out / "perception-rule",
         ["eval", "perception", "--ckpt", str(out / "perception"), "--split", "grid-train", "--seeds",
          tune_seeds(s), "-n", str(s.tune_frames), "--frames-per-house", str(TUNE_FRAMES_PER_HOUSE), "--size",
          str(s.eval_size), "--tune", *j, "--out", str(out / "perception-rule"), "--no-progress"]),
    ]
    common = ["--split", "grid-val", "--task", task, "--limit", str(s.eval_episodes), "--size", str(s.eval_size),
              "--max-steps", str(s.max_steps), *j, "--maps", "3", "--no-progress"]
    # The framework rows drive with the learned controller, the paper's choice: the PointNav policy bundled
    # with the package (imaginenav_eval/models/pointnav-grid-v1: 90 % SR on grid-val point goals, issue #17),
    # which `--controller learned` uses when no --pointnav is given. Two rows pair with the first on the same
    # episodes: the geometric controller (depth occupancy grid + local planner) and the CPU-sized policy this
    # quickstart trains.
    w2i = ["--w2i", str(w2i_run)]
    ckpt = [*w2i, "--controller", "learned"]
    memory = ["--memory", "global", "--memory-thresholds", str(out / "memory-thresholds" / THRESHOLDS)]
    rows = [
        ("imaginenav-oracle-nvs", ["--agent", "imaginenav", "--nvs", "oracle", *memory, *ckpt]),
        ("imaginenav-geometric-controller", ["--agent", "imaginenav", "--nvs", "oracle", *memory, *w2i,
                                             "--controller", "geometric"]),
        ("imaginenav-quickstart-policy", ["--agent", "imaginenav", "--nvs", "oracle", *memory, *w2i,
                                          "--controller", "learned", "--pointnav", str(out / "pointnav")]),
        ("imaginenav-warp-nvs", ["--agent", "imaginenav", "--nvs", "warp", *memory, *ckpt]),
        # the same row with the segmenter trained here instead of the simulator's labels (detector and planner):
        # on ObjectNav episodes nothing privileged is left (with --task all, InsINav: SIFT, and the goal
        # category as text)
        ("imaginenav-learned-perception", ["--agent", "imaginenav", "--nvs", "warp", *memory, *ckpt,
                                           "--perception-preset", "learned", "--perception", str(out / "perception"),
                                           "--perception-rule", str(out / "perception-rule" / RULE)]),
        ("no-imagination", ["--agent", "imaginenav", "--imagination", "none", "--nvs", "oracle", "--memory", "none",
                            *ckpt]),
    ]
    if baselines_available():
        rows += [("random", ["--agent", "random"]), ("fbe", ["--agent", "fbe", "--controller", "geometric"])]
    evals = [(name, out / "eval" / name, ["eval", *common, *args, "--out", str(out / "eval" / name)])
             for name, args in rows]
    return train, evals


def w2i_rows(evals) -> set[str]:
    """The eval rows that run Where2Imagine (their command takes ``--w2i``)."""
    return {n for n, _, argv in evals if "--w2i" in argv}


def run_quickstart(out, run_command, *, tiny: bool = False, workers: int = 2, overwrite: bool = False,
                   precision: str = "int8", task: str = "objectnav") -> Path:
    """Every stage through ``run_command(argv)`` (the CLI's app), then report.md. ``precision``: the
    Where2Imagine the memory calibration and the eval rows use, ``int8`` (quantized after training, where
    this torch has the kernels; else float32, said in the log and the report) or ``fp32``. ``task``: the eval
    rows' episodes, ``objectnav`` or ``all`` (:data:`TASKS`)."""
    from imaginenav_data.cards import make_card, write_json
    from imaginenav_train.int8 import PRECISIONS

    if precision not in PRECISIONS:
        raise UserError(f"--w2i-precision {precision!r}: choose int8 or fp32")
    if task not in TASKS:
        raise UserError(f"--task {task!r}: choose objectnav or all")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file, not a folder")
    if out.exists() and overwrite:
        shutil.rmtree(out)
    elif out.exists() and any(out.iterdir()) and not (out / "quickstart.json").exists():
        raise UserError(f"{out}: exists and is not a quickstart folder (pass --overwrite to replace it)")
    sizes = TINY if tiny else FULL
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "quickstart.json"
    state = {}
    if state_path.exists():
        import json

        try:
            state = json.loads(state_path.read_text())
        except (OSError, ValueError):
            state = {}
    finished = dict(state.get("finished", {}))  # stage -> the command that made its folder
    made_by = dict(state.get("provenance", {}))  # stage -> the code that made it (provenance.code_provenance)

    def save_state():
        write_json(state_path, {"tiny": tiny, "sizes": dataclasses.asdict(sizes), "finished": finished,
                                "provenance": made_by, "machine": state.get("machine")})

    save_state()
    from imaginenav_eval.evaluation.provenance import code_provenance

    current = code_provenance()
    int8 = precision == "int8" and int8_available()
    if precision == "int8" and not int8:
        print("quickstart: this torch has no int8 x86 kernels (fbgemm): the eval rows use the float32 "
              "Where2Imagine", flush=True)
    train, evals = plan(out, sizes, workers, int8=int8, task=task)
    todo = []  # the stages that will run: the first training stage not reusable and all after it, ...
    for n, f, a in train:
        if todo or not reusable(n, f, a, finished, made_by, current, marker=stage_done_marker(f).name)[0]:
            todo.append(n)
    retrain = bool(todo)  # ... then every eval row when anything was retrained, else the unfinished or stale ones
    todo += [n for n, f, a in evals
             if retrain or not eval_settings_same(n, a, finished) or not _complete(f) or stale_eval(f)]
    rates = probe_rates(log=print, quick=tiny) if todo else dict(state.get("machine") or {})
    planned = {n for n, *_ in train + evals}
    fp32_rows = () if int8 else w2i_rows(evals)
    etas = ({n: v for n, v in estimate(sizes, rates, workers, fp32_rows, task).items() if n in planned}
            if rates else {})
    if todo:
        state["machine"] = rates
        print_plan(etas, todo)
    log = []
    t_all = time.perf_counter()
    for name, folder, argv in train:
        ok, stale = reusable(name, folder, argv, finished, made_by, current, marker=stage_done_marker(folder).name)
        if ok:
            log.append((name, folder, argv, "reused", 0.0))
            continue
        if stale:
            print(f"quickstart: {name}: made by other code ({stale}): redoing it", flush=True)
        if folder.exists():  # interrupted, made with other settings (--tiny or not) or by other code: redo it
            shutil.rmtree(folder)
        for later, *_ in train[[n for n, *_ in train].index(name):]:
            finished.pop(later, None)  # what was built on it is stale
            made_by.pop(later, None)
        t0 = time.perf_counter()
        run_stage(run_command, argv, name)
        finished[name] = argv
        made_by[name] = current
        save_state()
        log.append((name, folder, argv, redone(stale), time.perf_counter() - t0))
        print_progress(log, etas, todo)
    save_state()
    retrained = any(st != "reused" for *_, st, _ in log)
    for name, folder, argv in evals:
        if retrained and folder.exists():  # evaluated with older checkpoints
            shutil.rmtree(folder)
        if folder.exists() and not eval_settings_same(name, argv, finished):  # e.g. another --task
            print(f"quickstart: eval {name}: made with other settings: redoing it", flush=True)
            shutil.rmtree(folder)
        stale = stale_eval(folder) if folder.exists() else None
        if stale:  # the same checkpoints' paths, but other code or other files behind them
            print(f"quickstart: eval {name}: made by other code/checkpoints ({stale}): redoing it", flush=True)
            shutil.rmtree(folder)
        done = _complete(folder)
        t0 = time.perf_counter()
        if not done:
            run_stage(run_command, argv, f"eval {name}")
            finished[name] = argv
            save_state()
        log.append((name, folder, argv, "reused" if done else redone(stale), time.perf_counter() - t0))
        if not done:
            print_progress(log, etas, todo)
    total = time.perf_counter() - t_all
    if todo and rates:  # these shared machines change speed within minutes: measure the simulator again at the end
        rates = {**rates, "sim_frames_per_s_end": probe_sim(quick=tiny)}
        state["machine"] = rates
        save_state()
    report = write_report(out, log, evals, sizes, tiny, total, rates, etas, int8=int8, task=task)
    write_json(out / "card.json", make_card("quickstart", config={"tiny": tiny, "workers": workers,
                                                                  "w2i_precision": "int8" if int8 else "fp32",
                                                                  "task": task,
                                                                  "sizes": dataclasses.asdict(sizes)},
                                            machine=rates,
                                            stages=[{"stage": n, "folder": str(f),
                                                     "command": "imaginenav " + " ".join(a),
                                                     "status": st, "seconds": round(sec, 1),
                                                     "estimated_seconds": round(etas.get(n, 0.0), 1)}
                                                    for n, f, a, st, sec in log],
                                            seconds=round(total, 1), baselines=baselines_available()))
    return report

# ------------------------------------------------------------------------------ the machine and the ETA

# What each stage cost on a reference run, per unit of its work, in seconds at the reference probe
# rates below: the quickstart's stage times measured in issue #16 (the code before that issue, -j 2 on
# 2 cores, `bench sim` 495 frames/s, Where2Imagine training 52 samples/s; calibrate-memory did not
# exist then: ~84 frames per demo embedded at ~3x the training rate). A stage's estimate scales the
# reference cost by reference rate / this machine's probe rate: simulator-bound stages by the
# simulator probe, training/inference stages by the training probe. The code is faster than the
# reference's, so the first estimates run high; after each stage the time left is rescaled by how
# the estimates fared (:func:`print_progress`).
REF_SIM_FPS = 495.0
REF_TRAIN_SPS = 52.0
REF_COST = {  # stage: (probe it scales with, reference seconds per unit, the unit)
    # refit to the full quickstart of 2026-12-21 with the int8 Where2Imagine (probes 856 frames/s and 74
    # samples/s; every stage's seconds / units / (reference rate / probe rate)); the run before it, float32,
    # same day (probes 912 and 83), gave the same training-stage costs within 15 % (the machine's speed moved)
    "demos": ("sim", 0.47, "demo"),
    "where2imagine-pairs": ("sim", 0.07, "demo"),
    "train-where2imagine": ("train", 0.47, "demo-epoch"),
    "quantize-where2imagine": ("train", 0.033, "image"),
    "calibrate-memory": ("train", 0.64, "calibration episode"),
    "pointnav-demos": ("sim", 0.26, "pointnav demo"),
    "train-pointnav": ("train", 0.051, "pointnav demo-epoch"),  # 6 epochs + the 12-episode closed-loop check
    "perception-frames": ("sim", 0.024, "frame"),
    "train-perception": ("train", 0.021, "frame-epoch"),
    "tune-perception": ("sim", 0.056, "tuning frame"),
    # the eval rows on ObjectNav episodes with the int8 Where2Imagine (float32 framework rows: x FP32_ROW_FACTOR;
    # --task all: x ALL_TASKS_ROW_FACTOR): the both-task costs of the run above over the factors below
    "imaginenav-oracle-nvs": ("sim", 2.4, "episode"),
    "imaginenav-geometric-controller": ("sim", 2.4, "episode"),
    "imaginenav-quickstart-policy": ("sim", 2.15, "episode"),
    "imaginenav-warp-nvs": ("sim", 2.85, "episode"),
    "imaginenav-learned-perception": ("sim", 7.95, "episode"),  # warp's + the segmenter on every step and view
    "no-imagination": ("sim", 2.0, "episode"),
    "random": ("sim", 0.35, "episode"),
    "fbe": ("sim", 3.6, "episode"),
}
# --task all's rows against ObjectNav-only ones, seconds for 40 episodes measured back to back on 2026-12-21 with
# the same models (-j 2): the framework with oracle views 60.5 / 31.5 s (its 9 InsINav episodes of 40 run SIFT on
# every step, ~16 ms, and mostly to the step limit), learned perception 110.8 / 101.7 s (its ObjectNav episodes
# carry the segmenter on every step and view), FBE 97.1 / 41.8 s; every other row (the framework's, the
# no-imagination variant) as the oracle-NVS row, random as ObjectNav
ALL_TASKS_ROW_FACTOR = {"imaginenav-learned-perception": 1.09, "random": 1.0, "fbe": 2.32}
ALL_TASKS_FRAMEWORK_FACTOR = 1.92
# float32 framework rows against int8 ones, from the two runs of 2026-12-21 (each row's seconds per probe-scaled
# episode: 1.34-1.63x, oracle NVS the most)
FP32_ROW_FACTOR = 1.45


def probe_rates(log=print, quick: bool = False) -> dict:
    """A few seconds measuring this machine: simulator frames/s (RGB-D-semantic 128x128 views, one
    core, :func:`imaginenav_eval.sim.bench.run_sim_bench`) and Where2Imagine training samples/s
    (ResNet-18 at 64 px, batch 32, this process's torch threads). ``quick``: fewer frames (--tiny)."""
    import torch

    from imaginenav_train.bench import in_memory_samples_per_s

    t0 = time.perf_counter()
    sim = _sim_probe(quick, houses=1 if quick else 2)
    sps = in_memory_samples_per_s(64, 32, 3, warm=1)
    rates = {"sim_frames_per_s": round(float(sim["frames_per_s"]), 1), "house_s_mean": sim.get("house_s_mean"),
             "train_samples_per_s": round(sps, 1), "torch_threads": torch.get_num_threads(),
             "probe_seconds": round(time.perf_counter() - t0, 1)}
    log(f"quickstart: this machine: simulator {rates['sim_frames_per_s']:.0f} frames/s (bench sim's figure, one "
        f"core), Where2Imagine training {sps:.0f} samples/s ({rates['torch_threads']} threads); probes took "
        f"{rates['probe_seconds']:.0f} s", flush=True)
    return rates


def _sim_probe(quick: bool, houses: int) -> dict:
    from imaginenav_eval.sim.bench import run_sim_bench

    return run_sim_bench(frames=150 if quick else 600, panoramas=10, steps=50, houses=houses)


def probe_sim(quick: bool = False) -> float:
    """The simulator probe of :func:`probe_rates` alone (frames/s, one core): about 2 s."""
    return round(float(_sim_probe(quick, houses=1)["frames_per_s"]), 1)


def stage_units(s: QuickstartOptions) -> dict:
    """Each stage's work in the units of :data:`REF_COST`."""
    u = {"demos": s.demos, "where2imagine-pairs": s.demos, "train-where2imagine": s.demos * s.w2i_epochs,
         "quantize-where2imagine": s.quant_images + s.quant_val,
         "calibrate-memory": s.calib_episodes, "pointnav-demos": s.pointnav_demos,
         "train-pointnav": s.pointnav_demos * s.pointnav_epochs, "perception-frames": s.frames,
         "train-perception": s.frames * s.perception_epochs, "tune-perception": s.tune_frames}
    for row in REF_COST:
        if row not in u:  # the eval rows
            u[row] = s.eval_episodes
    return u


def estimate(s: QuickstartOptions, rates: dict, workers: int, fp32_rows=(), task: str = "objectnav") -> dict:
    """Estimated seconds of every stage on this machine (see :data:`REF_COST`; ``task``: the eval rows'
    episodes, :data:`ALL_TASKS_ROW_FACTOR` for both tasks). The tiny size's stages are dominated by start-up
    and their images are smaller: its estimate is rougher. The reference ran with -j 2; more workers are
    assumed to help the simulator stages up to the cores there are."""
    import os

    scale_sim = REF_SIM_FPS / max(1.0, rates["sim_frames_per_s"])
    scale_train = REF_TRAIN_SPS / max(1.0, rates["train_samples_per_s"])
    par = max(1, min(workers, os.cpu_count() or 1)) / 2
    out = {}
    for name, units in stage_units(s).items():
        probe, cost, unit = REF_COST[name]
        if name in fp32_rows:  # the rows a float32 Where2Imagine runs in (REF_COST is the int8 one's)
            cost *= FP32_ROW_FACTOR
        if task == "all" and unit == "episode":  # REF_COST's eval rows are ObjectNav episodes
            cost *= ALL_TASKS_ROW_FACTOR.get(name, ALL_TASKS_FRAMEWORK_FACTOR)
        if probe == "sim":
            secs = units * cost * scale_sim / par
        else:
            secs = units * cost * scale_train
        out[name] = secs
    return out


def _mmss(seconds: float) -> str:
    """``m:ss``, or ``h:mm:ss`` from an hour."""
    m, sec = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def print_plan(etas: dict, todo: list) -> None:
    total = sum(etas[n] for n in todo)
    print(f"quickstart: {len(todo)} stage(s) to run, estimated {_mmss(total)} here:", flush=True)
    width = max((len(n) for n in etas), default=0) + 1
    for n in etas:
        print(f"  {n:<{width}} {'~' + _mmss(etas[n]) if n in todo else 'reused'}", flush=True)


def print_progress(log: list, etas: dict, todo: list) -> None:
    """After a stage (the last entry of ``log``): its time against its estimate, and the time left,
    the estimates rescaled by how they have fared on the stages run so far."""
    name, seconds = log[-1][0], log[-1][-1]
    ran = {n: sec for n, *_, st, sec in log if st != "reused"}
    left = [n for n in todo if n not in ran]
    msg = f"quickstart: {name} took {_mmss(seconds)} (estimated {_mmss(etas[name])})"
    if left:
        est = sum(etas[n] for n in ran)
        ratio = sum(ran.values()) / est if est > 0 else 1.0
        msg += f"; {len(left)} stage(s) left, ~{_mmss(ratio * sum(etas[n] for n in left))}"
    print(msg, flush=True)


def eval_settings_same(name: str, argv, finished: dict) -> bool:
    """Whether an eval row's folder was made by this very command (``finished``: the quickstart's record of
    each stage's command; ``-j`` aside): a row run with other settings (another ``--task``, sizes) is redone,
    not reused. A row with no record is redone too."""
    return stage_key(finished.get(name)) == stage_key(argv)


def _complete(folder: Path) -> bool:
    """Whether an eval row's folder holds the summary of a complete run (False: none, or unreadable)."""
    import json

    try:
        return bool(json.loads((folder / "summary.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def write_report(out: Path, log, evals, sizes: QuickstartOptions, tiny: bool, total: float, rates: dict,
                 etas: dict, int8: bool = False, task: str = "objectnav") -> Path:
    import json

    from imaginenav_eval.evaluation.results import compare_markdown

    runs = [str(f) for _, f, _ in evals]
    th_text = "the paper's"
    th_path = out / "memory-thresholds" / THRESHOLDS
    if th_path.exists():
        th = json.loads(th_path.read_text())
        t = th["thresholds"]
        th_text = (f"calibrated to the Where2Imagine encoder on {th['data']['episodes']} demos "
                   f"(τ_r {t['tau_r']:.3f} / τ_m {t['tau_m']:.3f} / τ_d {t['tau_d']:.3f}, "
                   f"{th['per_episode']['mean_keyframes']:.1f} keyframes per demo; `memory-thresholds/`)")
    lines = [f"# imaginenav quickstart{' (--tiny)' if tiny else ''}", "",
             f"{sizes.eval_episodes} grid-val "
             + ("ObjectNav episodes (spread over houses; `--task all` adds InsINav)" if task == "objectnav"
                else "episodes (spread over houses and both tasks)")
             + f", {sizes.eval_size}x"
             f"{sizes.eval_size} views, at most {sizes.max_steps} steps; offline planner (privileged semantics); "
             f"the learned controller drives the framework rows with the PointNav policy bundled with the "
             f"package (`imaginenav_eval/models/pointnav-grid-v1`, 90 % SR on grid-val point goals; its card says "
             f"how it was made), except `imaginenav-geometric-controller` (the hand-written geometric controller) "
             f"and `imaginenav-quickstart-policy`, where the CPU-sized policy trained here "
             f"({sizes.pointnav_demos} shortest-path demos, {sizes.pointnav_epochs} epochs; its own "
             f"point-goal SR/SPL in `pointnav/card.json`) drives; both on the same episodes as the first "
             f"row; Where2Imagine trained here on "
             f"the pairs of {sizes.demos} human-like demos ({sizes.w2i_epochs} epochs at {sizes.w2i_input} px)"
             + ("; the framework rows and the memory calibration run its int8 quantization (`where2imagine-int8`, "
                "`imaginenav train quantize`; its `card.json` compares it with float32 on the val split), about "
                "1.4x faster on a CPU with the same SR within noise (docs/train.md; `--w2i-precision fp32` "
                "evaluates the float32 model)"
                if int8 else "; the framework rows run it in float32") + "; "
             f"the framework rows' global memory uses thresholds {th_text}. `imaginenav-learned-perception` "
             f"is `imaginenav-warp-nvs` with the segmenter trained here (LR-ASPP on {sizes.frames} labelled "
             f"grid-train frames, {sizes.perception_epochs} epochs at {sizes.perception_input} px; its detector "
             f"rule chosen on {sizes.tune_frames} frames of other grid-train houses, `perception-rule/`) in place "
             f"of the simulator's labels, in the detector and in the planner: "
             + ("it uses no privileged information." if task == "objectnav" else
                "on ObjectNav episodes it uses no privileged information (InsINav: SIFT, and the goal category "
                "as text).")
             + (" Tiny models and episodes: the numbers only show that the pipeline runs." if tiny else ""), "",
             (f"This machine: `bench sim` {rates['sim_frames_per_s']:.0f} frames/s (one core), Where2Imagine "
              f"training {rates['train_samples_per_s']:.0f} samples/s at 64 px ({rates['torch_threads']} threads), "
              "measured before the stages ran"
              + (f"; `bench sim` {rates['sim_frames_per_s_end']:.0f} frames/s after the last one (shared machines "
                 "change speed: stage times scale with it)" if rates.get("sim_frames_per_s_end") else "")
              + "." if rates else "This machine's speed was not measured (every stage "
              "was reused from a run before the probes were recorded)."), ""]
    if not baselines_available():
        lines += ["The `random` and `fbe` baselines are not in this installation (imaginenav_eval.baselines), "
                  "so their rows are missing.", ""]
    lines.append(compare_markdown(runs, names=[n for n, _, _ in evals]))
    lines += one_component_pairs(evals)
    lines += ["", "![chart](quickstart.png)", ""]
    _chart(out / "quickstart.png", evals)
    for n, f, _ in evals[:3]:
        if (f / "maps.png").exists():
            lines += [f"Episodes of `{n}` (path blue, imagined options grey, chosen waypoints pink, memory "
                      "keyframes by tier):", "", f"![maps]({(f / 'maps.png').relative_to(out)})", ""]
    lines += ["## Stages", "", "| stage | folder | status | seconds | estimated | command |",
              "| --- | --- | --- | ---: | ---: | --- |"]
    for n, f, a, st, sec in log:
        lines.append(f"| {n} | `{Path(f).relative_to(out)}` | {st} | {sec:.0f} | {etas.get(n, 0):.0f} | "
                     f"`imaginenav {' '.join(a)}` |")
    lines += ["", f"Total {total / 60:.1f} min (stages that were reused cost nothing).", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


# rows that differ from another row in one component only: (label, row, the row it is compared with)
PAIRS = [
    ("learned perception − privileged perception (both warp NVS)", "imaginenav-learned-perception",
     "imaginenav-warp-nvs"),
    ("the quickstart's PointNav policy − the geometric controller", "imaginenav-quickstart-policy",
     "imaginenav-geometric-controller"),
    ("the bundled PointNav policy − the geometric controller", "imaginenav-oracle-nvs",
     "imaginenav-geometric-controller"),
]


def one_component_pairs(evals) -> list[str]:
    """The report's second paired table: each row of :data:`PAIRS` minus the row it differs from in one
    component, on the episodes both finished."""
    import json

    from imaginenav_eval.evaluation.results import paired_pairs

    folders = {n: str(f) for n, f, _ in evals}
    pairs = [(label, folders[a], folders[b]) for label, a, b in PAIRS if a in folders and b in folders]
    sums = []
    for _, a, b in pairs:
        for f in (a, b):
            try:
                sums.append(json.loads((Path(f) / "summary.json").read_text()))
            except (OSError, ValueError):
                pass
    return paired_pairs(pairs, sums, "One component at a time: each row minus the row it differs from in one "
                                     "component only, on the episodes both finished (percentage points, 95 % "
                                     "paired bootstrap CI; ▲/▼ where the CI excludes 0).")


def _chart(path, evals) -> None:
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names, sums = [], []
    for n, f, _ in evals:
        p = Path(f) / "summary.json"
        if p.exists():
            names.append(n)
            sums.append(json.loads(p.read_text()))
    if not sums:
        return
    fig, ax = plt.subplots(figsize=(8, 4))
    xs = np.arange(len(names))
    for k, (key, label) in enumerate((("success", "SR"), ("spl", "SPL"), ("soft_spl", "SoftSPL"))):
        m = [s["overall"].get(key, {"mean": 0, "ci_low": 0, "ci_high": 0}) for s in sums]
        ax.bar(xs + (k - 1) * 0.27, [v["mean"] for v in m], 0.27,
               yerr=[[v["mean"] - v["ci_low"] for v in m], [v["ci_high"] - v["mean"] for v in m]], capsize=3,
               label=label)
    ax.set_xticks(xs, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("mean (95 % bootstrap CI)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
