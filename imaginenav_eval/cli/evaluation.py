"""CLI of the evaluation: ``imaginenav eval`` (run), ``eval compare``, ``eval merge``, ``bench eval``.

Module-level imports stay light (typer and the standard library) so ``imaginenav --help`` is fast.
The component defaults below are :class:`imaginenav_eval.agent.types.AgentOptions`'s (a test checks).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli import options as O
from imaginenav_eval.cli.options import progress_flag as _progress


@O.noise_flags()
def eval_run(
    ctx: typer.Context,
    out: Annotated[Optional[Path], typer.Option("--out", help="Run folder (resumed when it holds this run).")] = None,
    episodes: Annotated[Optional[Path], typer.Option("--episodes", help="Episode file (from `sim episodes`).")] = None,
    split: Annotated[Optional[str], typer.Option("--split",
                                                 help="Split name (grid-val, grid-test) or split JSON path.")] = None,
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds A..B (inclusive), A, or A,B,C: 10 "
                                                 "ObjectNav + 5 InsINav episodes each.")] = None,
    task: Annotated[str, typer.Option("--task", help="objectnav, insinav, or all.")] = "all",
    per_scene: Annotated[Optional[int], typer.Option("--per-scene", help="--split/--seeds: episodes per house and task "
                                                     "instead of the split's.")] = None,
    limit: Annotated[Optional[int], typer.Option("--limit", help="Only N episodes, spread evenly over the list (houses "
                                                 "and tasks).")] = None,
    shard: Annotated[Optional[str], typer.Option("--shard", help="I/N: this job's share (every N-th episode from I, 0 "
                                                 "<= I < N); join with `eval merge`.")] = None,
    agent: O.Agent = "imaginenav",
    imagination: O.Imagination = "where2imagine",
    nvs: O.NVS = "warp",
    memory: O.Memory = "global",
    memory_encoder: O.MemoryEncoder = "w2i",
    memory_thresholds: O.MemoryThresholds = None,
    planner: O.Planner = "offline",
    planner_inputs: O.PlannerInputs = "full",
    controller: O.Controller = "learned",
    detector: O.Detector = "auto",
    w2i: O.W2I = None,
    pointnav: O.PointNav = None,
    cycle_steps: O.CycleSteps = 11,
    uniform_distance: O.UniformDistance = 2.0,
    seed: O.Seed = 0,
    perception: O.Perception = None,
    perception_preset: O.PerceptionPreset = "truth",
    planner_semantics: O.PlannerSemantics = "truth",
    perception_rule: O.PerceptionRule = None,
    matcher: O.Matcher = None,
    matcher_rule: O.MatcherRule = None,
    planner_target: O.PlannerTarget = "category",
    planner_checked: O.PlannerChecked = "auto",
    vlm_url: O.VlmUrl = None,
    vlm_server: O.VlmServer = None,
    vlm_model: O.VlmModel = None,
    vlm_api_key_env: O.VlmApiKeyEnv = None,
    vlm_images: O.VlmImages = None,
    vlm_single_image: O.VlmSingleImage = None,
    vlm_json: O.VlmJson = None,
    vlm_max_calls: O.VlmMaxCalls = None,
    vlm_timeout: O.VlmTimeout = None,
    vlm_prompt: O.VlmPrompt = None,
    vlm_rate: O.VlmRate = None,
    concurrency: Annotated[int, typer.Option("--concurrency",
                                             help="Episodes in flight (threads) against a VLM server; with -j 1.")] = 1,
    workers: Annotated[int, typer.Option("-j", "--workers",
                                         help="Worker processes (the results do not depend on it).")] = 1,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step limit per episode.")] = 500,
    maps: Annotated[int, typer.Option("--maps", help="Top-down maps of the first N episodes.")] = 6,
    video: Annotated[bool, typer.Option("--video", help="Also write mp4s (observations + imagined options) of the "
                                        "--maps episodes.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite",
                                            help="Replace the run folder instead of resuming it.")] = False,
    accept_stale: Annotated[bool, typer.Option("--accept-stale", help="Resume even though other code or checkpoints "
                                               "made the finished episodes (kept, and said so in the "
                                               "summary).")] = False,
    progress: O.Progress = None,
    noise_args=None,
) -> None:
    """Evaluate an agent or baseline on an episode set (run with no subcommand).

    Results go to RUN/results.jsonl as episodes finish (a rerun skips finished episodes; other options into the same folder are refused, and so are finished episodes that other code or checkpoints made, unless --accept-stale); RUN/summary.json and summary.md give SR, SPL, SoftSPL and DTG with 95 % bootstrap CIs, overall, per task and per category, and list the privileged information the agent used.
    """  # noqa: E501
    if ctx.invoked_subcommand is not None:
        return
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        if out is None:
            raise UserError("--out: give the run folder (imaginenav eval --split grid-val --out RUN ...)")
        noise = noise_args.build()
        from imaginenav_eval.agent.types import AgentOptions
        from imaginenav_eval.agents import make_agent as build_agent
        from imaginenav_eval.evaluation.run_config import RunOptions, parse_shard, validate_spec
        from imaginenav_eval.evaluation.runner import run_eval
        from imaginenav_eval.evaluation.selection import limit_indices, select_episodes, shard_indices

        vlm = O.vlm_options(planner, url=vlm_url, server=vlm_server, model=vlm_model, api_key_env=vlm_api_key_env,
                            images=vlm_images, single_image=vlm_single_image, json_mode=vlm_json,
                            max_calls=vlm_max_calls, timeout=vlm_timeout, prompt=vlm_prompt, rate=vlm_rate)
        O.check_size(size)
        if max_steps < 1:
            raise UserError(f"--max-steps {max_steps}: must be at least 1")
        if maps < 0:
            raise UserError(f"--maps {maps}: must be >= 0")
        from imaginenav_eval.agent.memory import thresholds_option

        if agent == "imaginenav":  # baselines do not drive with it: no bundled policy to load and record
            pointnav = O.pointnav_for(controller, pointnav)
        spec = AgentOptions(agent=agent, imagination=imagination, nvs=nvs, memory=memory, memory_encoder=memory_encoder,
                         memory_thresholds=thresholds_option(memory_thresholds),
                         planner=planner, planner_inputs=planner_inputs, controller=controller, detector=detector,
                         w2i=str(w2i) if w2i else None, pointnav=str(pointnav) if pointnav else None,
                         cycle_steps=cycle_steps, uniform_distance=uniform_distance, vlm=vlm, seed=seed)
        spec = _with_perception(spec, perception, perception_preset, planner_semantics, perception_rule, matcher,
                                matcher_rule, planner_target, planner_checked)
        validate_spec(spec)
        from imaginenav_eval.evaluation.run_config import check_matcher_size, check_noise_for_spec

        check_matcher_size(spec, size)
        check_noise_for_spec(noise, spec)
        sh = parse_shard(shard)
        if limit is not None and limit < 1:
            raise UserError(f"--limit {limit}: must be positive")
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        eps, source = select_episodes(episodes, split, seeds, task, per_scene, progress=_progress(progress))
        check_detector_tasks(spec, eps)
        indices = shard_indices(limit_indices(len(eps), limit), sh)
        if not indices:
            raise UserError(f"--shard {shard}: gets no episodes of the {len(eps)} selected")
        built = build_agent(spec)  # options the agent refuses fail here, before anything is written
        _preflight(built)  # a VLM server refusing the key, the model or the path: one line, nothing written
        cfg = RunOptions(spec=spec.to_json(), source=source, size=size, max_steps=max_steps, shard=sh,
                         noise=None if noise.is_none else noise.to_json())
        res = run_eval(out, cfg, eps, indices, workers=workers, concurrency=concurrency, overwrite=overwrite,
                       progress=_progress(progress), maps=maps, video=maps if video else 0,
                       agent=built if workers == 1 and concurrency == 1 else None, accept_stale=accept_stale)
        if res.stopped:  # a fatal error (the server refused the key, the model or the images): what finished is kept
            raise UserError(f"{res.stopped}; the run stopped: {res.finished} of {res.selected} episodes finished "
                            f"(summary: {out}/summary.md)")
        _report(res, out)
        if res.interrupted:
            raise SystemExit(130)
        if res.errors:
            raise SystemExit(1)


def _with_perception(spec, perception, preset, planner_semantics, rule, matcher=None, matcher_rule=None,
                     planner_target="category", planner_checked="auto"):
    """The spec with the learned-perception options (``--perception*``, ``--planner-semantics``, ``--matcher*``)."""
    import dataclasses

    from imaginenav_eval.agent.matcher import match_rule_option
    from imaginenav_eval.agent.perception import rule_option

    detector, semantics = O.perception_preset(preset, spec.detector, planner_semantics)
    return dataclasses.replace(spec, detector=detector, planner_semantics=semantics,
                               perception=str(perception) if perception else None, perception_rule=rule_option(rule),
                               matcher=str(matcher) if matcher else None, matcher_rule=match_rule_option(matcher_rule),
                               planner_target=planner_target, planner_checked=planner_checked)


def check_detector_tasks(spec, eps) -> None:
    """``--detector matcher`` on ObjectNav episodes: a one-line error before anything runs."""
    from imaginenav_data.errors import UserError

    if spec.detector == "matcher":
        n = sum(1 for e in eps if e.task != "insinav")
        if n:
            raise UserError(f"--detector matcher: matches an InsINav goal image, but {n} of the {len(eps)} episodes "
                            "are not InsINav (give --task insinav, or --detector learned, which uses the matcher on "
                            "InsINav and the segmenter on ObjectNav)")


def _preflight(agent) -> None:
    """Ask the agent's planner to check its service once (the VLM server: GET /models or a one-token
    request); raises its VLMConfigError (a UserError) on 401/403/404. Planners without a service skip it."""
    pl = getattr(agent, "planner", None)
    check = getattr(pl, "preflight", None)
    got = check() if callable(check) else None
    if isinstance(got, dict) and got.get("ok") is None:
        print(f"imaginenav: warning: could not confirm the VLM server before the run ({got.get('url')}: "
              f"{got.get('detail') or 'no answer'}); going on (planning calls it does not answer fall back, "
              "recorded)", file=sys.stderr)


def _report(res, out) -> None:
    from imaginenav_eval.evaluation.results import fmt_ci, privileged_line

    s = res.summary
    o = s["overall"]
    line = (f"{res.finished}/{res.selected} episodes: SR {fmt_ci(o, 'success')}, SPL {fmt_ci(o, 'spl')}, "
            f"SoftSPL {fmt_ci(o, 'soft_spl')}, DTG {fmt_ci(o, 'distance_to_goal', 2)} m") if res.finished else \
        f"0/{res.selected} episodes finished"
    typer.echo(line)
    typer.echo(privileged_line(s["privileged"]))
    if res.ran and res.wall_s > 0:
        typer.echo(f"{res.ran} episodes run in {res.wall_s:.1f} s ({60 * res.ran / res.wall_s:.1f} episodes/min)")
    missing = res.selected - res.finished
    if missing:
        why = []
        if res.errors:
            why.append(f"{res.errors} raised errors (see {out}/errors.jsonl)")
        if res.interrupted:
            why.append("interrupted")
        print(f"imaginenav: {missing} of {res.selected} episodes not finished ({', '.join(why) or 'not run'}); "
              "rerun the same command to continue", file=sys.stderr)
    typer.echo(f"-> {out}/summary.md")


def eval_compare(
    runs: Annotated[list[Path], typer.Argument(help="Run folders (the first is the reference).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Also write the table to this markdown file.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out file.")] = False,
    did: Annotated[bool, typer.Option("--did", help="Exactly four runs A0 A1 B0 B1 (say: agent A noise-free, "
                                      "A noisy, agent B noise-free, B noisy): also the difference in differences "
                                      "(A1 - A0) - (B1 - B0), paired per episode, with its CI.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Also draw SR and SPL of each run with their CIs, "
                                                 "per task, to this PNG (hatched: privileged runs).")] = None,
    names: Annotated[Optional[str], typer.Option("--names", help="Comma-separated labels for the runs, in order "
                                                 "(default: the folder names), in the tables and the plot.")] = None,
) -> None:
    """Put runs side by side with 95 % CIs and paired differences against the first; ≈ marks values whose CI
    overlaps the first run's; --did adds a difference in differences; --plot draws the headline."""
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.evaluation.results import compare_markdown, load_summary

        if len(runs) < 2:
            raise UserError("eval compare: give at least two run folders")
        for p, what in ((out, "--out"), (plot, "--plot")):
            if p is not None and p.exists() and not overwrite:
                raise UserError(f"{p}: {what} already exists (pass --overwrite to replace it)")
        if plot is not None and plot.suffix.lower() != ".png":
            raise UserError(f"--plot {plot}: give a .png file")
        labels = None
        if names is not None:
            labels = [n.strip() for n in names.split(",")]
            if len(labels) != len(runs) or not all(labels):
                raise UserError(f"--names: give {len(runs)} non-empty comma-separated labels, one per run "
                                f"(got {len(labels)})")
        paths = [str(r) for r in runs]
        sums = [load_summary(r) for r in paths]  # read once for the tables and the plot
        md = compare_markdown(paths, names=labels, did=did, sums=sums)
        from imaginenav_data.cards import atomic_output_file

        if out is not None:
            with atomic_output_file(out, overwrite=overwrite) as tmp:
                Path(tmp).write_text(md)
        if plot is not None:
            from imaginenav_eval.evaluation.results import compare_plot

            with atomic_output_file(plot, overwrite=overwrite) as tmp:
                compare_plot(paths, tmp, names=labels, sums=sums)
        typer.echo(md, nl=False)


def eval_merge(
    shards: Annotated[list[Path], typer.Argument(help="The shard run folders (--shard i/n for every i).")],
    out: Annotated[Path, typer.Option("--out", help="Merged run folder.")],
    maps: Annotated[int, typer.Option("--maps", help="Top-down maps of the first N episodes.")] = 6,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output folder.")] = False,
) -> None:
    """Join the shards of a run into one run folder with the unsharded run's summary."""
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        from imaginenav_eval.evaluation.merge import merge_runs
        from imaginenav_eval.evaluation.results import fmt_ci, privileged_line

        s = merge_runs([str(d) for d in shards], out, overwrite=overwrite, maps=maps)
        ep = s["episodes"]
        typer.echo(f"{len(shards)} shards, {ep['finished']}/{ep['selected']} episodes: "
                   f"SR {fmt_ci(s['overall'], 'success')}, SPL {fmt_ci(s['overall'], 'spl')}")
        typer.echo(privileged_line(s["privileged"]))
        if not s["complete"]:
            print(f"imaginenav: {ep['missing']} episodes not finished in the shards; rerun those shards, then merge "
                  "again", file=sys.stderr)
        typer.echo(f"-> {out}/summary.md")


@O.noise_flags()
def bench_eval(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    episodes: Annotated[int, typer.Option("--episodes", "-n",
                                          help="grid-val episodes (spread evenly over the split).")] = 20,
    task: Annotated[str, typer.Option("--task", help="objectnav, insinav or all (both tasks, the figure of earlier "
                                      "releases; the split holds 200 + 95, the default -n 20 spread over it 18 + 2). "
                                      "A --baseline checkout must know --task unless it is all.")] = "all",
    workers: Annotated[int, typer.Option("-j", "--workers", help="Worker processes.")] = 2,
    w2i: Annotated[Optional[Path], typer.Option("--w2i",
                                                help="Where2Imagine checkpoint (else uniform imagination).")] = None,
    pointnav: O.PointNav = None,
    controller: Annotated[Optional[list[str]], typer.Option("--controller", help="Controllers to time (default: "
                                                            "learned and geometric).")] = None,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    vlm_latency: Annotated[float, typer.Option("--vlm-latency",
                                               help="Seconds per remote VLM call for the cost estimate.")] = 2.0,
    keep: Annotated[Optional[Path], typer.Option("--keep", help="Keep the bench runs in this folder (one per "
                                                 "controller).")] = None,
    baseline: Annotated[Optional[Path], typer.Option("--baseline", help="A checkout of other code (the previous "
                                                     "release): its own bench eval runs each row too, interleaved "
                                                     "with this code's; medians, their ratio, same results?")] = None,
    baseline_w2i: Annotated[Optional[Path], typer.Option(
        "--baseline-w2i", help="The Where2Imagine checkpoint the --baseline checkout runs (default: --w2i): an "
        "older checkout that cannot read an int8 copy runs the float32 run it was made from.")] = None,
    repeats: Annotated[int, typer.Option("--repeats", help="Runs of each row (and of the baseline's); medians.")] = 1,
    cycles: Annotated[int, typer.Option("--cycles", help="Planning cycles to time at episode starts (oracle NVS, "
                                        "one thread; 0: none).")] = 10,
    perception: Annotated[Optional[Path], typer.Option(
        "--perception", help="Segmenter checkpoint: time the rows with learned perception (--perception-preset "
        "learned: the learned detector on ObjectNav, SIFT on InsINav, the planner's semantics from the segmenter; "
        "no privileged perception).")] = None,
    perception_rule: O.PerceptionRule = None,
    progress: O.Progress = None,
    noise_args=None,
) -> None:
    """Evaluation throughput (episodes/minute, worker start-up included) for the offline planner + oracle NVS, the planning cycle's milliseconds, and what a 1,000-episode run costs here and with a remote VLM; --baseline DIR: beside another checkout's figure, measured in the same run."""  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.evaluation.bench import bench_eval as run

        if episodes < 1 or workers < 1:
            raise UserError("--episodes and -j must be at least 1")
        if task not in ("objectnav", "insinav", "all"):
            raise UserError(f"--task {task!r}: choose objectnav, insinav or all")
        ctrls = tuple(controller or ("learned", "geometric"))
        for c in ctrls:
            if c not in ("learned", "geometric", "oracle"):
                raise UserError(f"--controller {c!r}: choose learned, geometric or oracle")
        if not vlm_latency > 0:
            raise UserError(f"--vlm-latency {vlm_latency}: must be positive")
        if repeats < 1 or cycles < 0:
            raise UserError(f"--repeats {repeats} / --cycles {cycles}: need --repeats >= 1 and --cycles >= 0")
        if baseline is not None and not (baseline / "imaginenav_eval").is_dir():
            raise UserError(f"--baseline {baseline}: not a checkout of this toolkit (no imaginenav_eval folder)")
        if perception_rule and not perception:
            raise UserError("--perception-rule: a rule of the learned detector, which needs --perception CKPT")
        if baseline_w2i is not None:
            if baseline is None:
                raise UserError(f"--baseline-w2i {baseline_w2i}: the checkpoint of a --baseline checkout, which "
                                "is not given")
            if not baseline_w2i.exists():
                raise UserError(f"--baseline-w2i {baseline_w2i}: no such checkpoint")
        noise = noise_args.build()
        if baseline is not None and not noise.is_none:
            raise UserError(f"--baseline {baseline}: compares noise-free runs (the other checkout may have no noise "
                            "options); drop the noise options")
        pointnav = O.pointnav_for(ctrls, pointnav)
        res = run(episodes=episodes, task=task, workers=workers, w2i=w2i, pointnav=pointnav, controllers=ctrls,
                  size=size,
                  vlm_latency_s=vlm_latency, progress=_progress(progress), keep=str(keep) if keep else None,
                  baseline=str(baseline) if baseline else None, baseline_w2i=baseline_w2i, repeats=repeats,
                  cycles=cycles,
                  noise=None if noise.is_none else noise, perception=perception, perception_rule=perception_rule)
        if as_json:
            import json

            typer.echo(json.dumps(res, indent=2))
            return
        mix = " + ".join(f"{n} {t}" for t, n in res.get("episodes_by_task", {}).items())
        typer.echo(f"bench eval: {res['episodes']} grid-val episodes ({res['task']}: {mix}), "
                   f"{res['size']}x{res['size']}"
                   + (f", noise {res['noise']}" if res.get("noise", "none") != "none" else "")
                   + (f", perception {res['perception']}" if perception else ""))
        for r in res["rows"]:
            if "skipped" in r:
                typer.echo(f"  {r['config']}: skipped ({r['skipped']})")
                continue
            typer.echo(f"  {r['config']}: {r['episodes_per_minute']:.1f} episodes/min with -j {r['workers']} "
                       f"(wall; {r['cpu_s_per_episode']:.2f} CPU-s/episode, {r['cpu_ms_per_step']:.1f} ms/step = "
                       f"{r['episodes_per_minute_idle_cores']:.1f} episodes/min on {r['workers']} idle cores) "
                       f"({r['steps_per_episode']:.0f} steps, {r['planning_cycles_per_episode']:.1f} planner calls "
                       f"per episode, SR {r['success_rate']}); 1,000 episodes: "
                       f"{r['minutes_per_1000_episodes_here']:.0f} min here, "
                       f"~{r['vlm_minutes_per_1000_episodes_serial']:.0f} min with a remote VLM at "
                       f"{r['vlm_assumed_latency_s']} s/call (one episode in flight)")
            if "baseline" in r:
                mine = r.get("episodes_per_minute_runs", [r["episodes_per_minute"]])
                bw = f" with --w2i {r['baseline_w2i']}" if baseline_w2i is not None else ""
                typer.echo(f"    baseline {r['baseline']}{bw}: {r['baseline_episodes_per_minute']:.1f} episodes/min "
                           f"({r['baseline_cpu_ms_per_step']:.1f} CPU ms/step) -> {r['speedup']}x; runs "
                           f"{r['baseline_episodes_per_minute_runs']} vs {mine}; "
                           f"same results: {r['same_results_as_baseline']}")
        pc = res.get("planning_cycle")
        if pc:
            typer.echo(f"  planning cycle (oracle NVS, one thread, {pc['cycles_timed']} episode starts): "
                       f"{pc['cycle_oracle_cpu_ms']:.1f} CPU ms ({pc['cycle_oracle_ms']:.1f} wall): panorama "
                       f"{pc['panorama_ms']:.1f}, Where2Imagine {pc['where2imagine_ms']:.1f}, "
                       f"NVS {pc['nvs_oracle_ms']:.1f}, planner {pc['planner_ms']:.1f}, "
                       f"controller {pc['controller_ms']:.1f} (goal <= 100, moonshot 50)")
        typer.echo(res["note"])


def _app_runner(ctx: typer.Context):
    """Runs an ``imaginenav`` command line in this process through the app that is running now (the
    studies' stages), without the studies importing the CLI."""
    root = ctx.find_root().command

    def run(argv: list[str]):
        return root.main(args=list(argv), prog_name="imaginenav", standalone_mode=False)

    return run


@O.noise_flags()
def eval_ablation(
    ctx: typer.Context,
    preset: Annotated[str, typer.Option("--preset", help="table2 (the paper's Table 2), memory (its memory table) or "
                                        "horizon (its T = 8..15 study: rebuild pairs, retrain, evaluate; needs "
                                        "--demos).")],
    out: Annotated[Path, typer.Option("--out",
                                      help="Ablation folder: rows/<row>/ run folders, ablation.md, ablation.png.")],
    episodes: Annotated[Optional[Path], typer.Option("--episodes", help="Episode file (from `sim episodes`).")] = None,
    split: Annotated[Optional[str], typer.Option("--split", help="Split name or split JSON path.")] = None,
    seeds: Annotated[Optional[str], typer.Option("--seeds", help="House seeds A..B (inclusive), A, or A,B,C.")] = None,
    per_scene: Annotated[Optional[int], typer.Option("--per-scene",
                                                     help="--split/--seeds: episodes per house and task.")] = None,
    limit: Annotated[Optional[int], typer.Option("--limit",
                                                 help="Only N episodes, spread evenly over the list.")] = None,
    task: Annotated[Optional[str], typer.Option("--task", help="objectnav, insinav, or all (default: the paper's: all "
                                                "for table2, objectnav for memory and horizon).")] = None,
    row: Annotated[Optional[list[str]], typer.Option("--row", help="Only these rows (by name; default: all).")] = None,
    w2i: Annotated[Optional[Path], typer.Option("--w2i", help="Where2Imagine checkpoint (rows with Where2Imagine, and "
                                                "the w2i memory encoder).")] = None,
    pointnav: O.PointNav = None,
    planner: O.Planner = "offline",
    planner_inputs: O.PlannerInputs = "full",
    controller: O.Controller = "learned",
    detector: O.Detector = "auto",
    memory_encoder: O.MemoryEncoder = "w2i",
    memory_thresholds: O.MemoryThresholds = None,
    cycle_steps: O.CycleSteps = 11,
    seed: O.Seed = 0,
    perception: O.Perception = None,
    perception_preset: O.PerceptionPreset = "truth",
    planner_semantics: O.PlannerSemantics = "truth",
    perception_rule: O.PerceptionRule = None,
    matcher: O.Matcher = None,
    matcher_rule: O.MatcherRule = None,
    planner_target: O.PlannerTarget = "category",
    planner_checked: O.PlannerChecked = "auto",
    vlm_url: O.VlmUrl = None,
    vlm_model: O.VlmModel = None,
    vlm_api_key_env: O.VlmApiKeyEnv = None,
    vlm_server: O.VlmServer = None,
    vlm_images: O.VlmImages = None,
    vlm_single_image: O.VlmSingleImage = None,
    vlm_json: O.VlmJson = None,
    vlm_max_calls: O.VlmMaxCalls = None,
    vlm_timeout: O.VlmTimeout = None,
    vlm_prompt: O.VlmPrompt = None,
    vlm_rate: O.VlmRate = None,
    workers: Annotated[int, typer.Option("-j", "--workers", help="Worker processes.")] = 1,
    size: Annotated[int, typer.Option("--size", help="Image width and height.")] = 128,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Step limit per episode.")] = 500,
    reuse: Annotated[Optional[list[Path]], typer.Option("--reuse", help="table2/memory: take the results of rows with "
                                                        "the same options from this ablation or run folder (e.g. the "
                                                        "memory table's w/o and Selective rows from a table2 "
                                                        "folder).")] = None,
    demos: Annotated[Optional[Path], typer.Option("--demos", help="horizon: the demonstrations to rebuild the pairs "
                                                  "from (collect-demos output or a LeRobot dataset), e.g. "
                                                  "runs/quickstart/demos.")] = None,
    horizons: Annotated[str, typer.Option("--horizons",
                                          help="horizon: the values of T, A..B or a comma list.")] = "8..15",
    pair_size: Annotated[int, typer.Option("--pair-size",
                                           help="horizon: build-dataset --image-size of the rebuilt pairs.")] = 128,
    w2i_epochs: Annotated[int, typer.Option("--w2i-epochs",
                                            help="horizon: epochs of each Where2Imagine retraining.")] = 6,
    w2i_image_size: Annotated[int, typer.Option("--w2i-image-size",
                                                help="horizon: input size of each retrained Where2Imagine.")] = 64,
    report_only: Annotated[bool, typer.Option("--report-only", help="table2/memory: write ablation.md from the "
                                              "episodes finished so far and run nothing (e.g. while the ablation runs "
                                              "in another terminal).")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite",
                                            help="Replace the ablation folder instead of resuming it.")] = False,
    accept_stale: Annotated[bool, typer.Option("--accept-stale", help="table2/memory: keep (and --reuse) finished "
                                               "episodes that other code or checkpoints made, said so in ablation.md "
                                               "and the rows' summaries.")] = False,
    progress: O.Progress = None,
    noise_args=None,
) -> None:
    """Run the rows of one of the paper's ablation tables on the chosen episodes (every row on the same episodes) and write ablation.md with the paper's numbers beside ours, and ablation.png."""  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.agent.memory import thresholds_option
        from imaginenav_eval.agent.types import AgentOptions
        from imaginenav_eval.evaluation.selection import limit_indices, select_episodes
        from imaginenav_eval.studies.ablation import PRESETS, run_ablation

        if preset not in PRESETS:
            raise UserError(f"--preset {preset!r}: choose {', '.join(PRESETS)}")
        if preset == "horizon":
            from imaginenav_eval.studies.horizon import parse_horizons

            if demos is None:
                raise UserError("--preset horizon: give --demos (the demonstrations the pairs are rebuilt from, "
                                "e.g. runs/quickstart/demos)")
            if row or reuse or report_only:
                raise UserError("--row, --reuse and --report-only are for table2/memory; the horizon rows are "
                                "--horizons (a rerun reports and resumes)")
            if w2i is not None:
                raise UserError("--w2i: the horizon study trains its own Where2Imagine for every T")
            if accept_stale:
                raise UserError("--accept-stale: the horizon study redoes the stages other code made "
                                "(it never keeps them)")
            hs = parse_horizons(horizons)
            if w2i_epochs < 1 or not 16 <= w2i_image_size <= 512 or not 16 <= pair_size <= 1024:
                raise UserError("--w2i-epochs must be >= 1, --w2i-image-size 16..512, --pair-size 16..1024")
        elif demos is not None:
            raise UserError(f"--demos: only the horizon preset rebuilds pairs (this is {preset})")
        vlm = O.vlm_options(planner, url=vlm_url, server=vlm_server, model=vlm_model, api_key_env=vlm_api_key_env,
                            images=vlm_images, single_image=vlm_single_image, json_mode=vlm_json,
                            max_calls=vlm_max_calls, timeout=vlm_timeout, prompt=vlm_prompt, rate=vlm_rate)
        O.check_size(size)
        if max_steps < 1 or workers < 1:
            raise UserError("--max-steps and -j must be at least 1")
        noise = noise_args.build()
        noise_json = None if noise.is_none else noise.to_json()
        pointnav = O.pointnav_for(controller, pointnav)
        base = AgentOptions(agent="imaginenav", planner=planner, planner_inputs=planner_inputs, controller=controller,
                         detector=detector,
                         memory_encoder=memory_encoder, w2i=str(w2i) if w2i else None,
                         memory_thresholds=thresholds_option(memory_thresholds),
                         pointnav=str(pointnav) if pointnav else None, cycle_steps=cycle_steps, seed=seed, vlm=vlm)
        base = _with_perception(base, perception, perception_preset, planner_semantics, perception_rule, matcher,
                                matcher_rule, planner_target, planner_checked)
        from imaginenav_eval.evaluation.run_config import check_matcher_size, check_noise_for_spec

        check_matcher_size(base, size)
        check_noise_for_spec(noise, base)
        task = task or PRESETS[preset][1]  # select_episodes checks the value
        eps, source = select_episodes(episodes, split, seeds, task, per_scene, progress=_progress(progress))
        check_detector_tasks(base, eps)
        indices = limit_indices(len(eps), limit)
        if preset == "horizon":
            from imaginenav_eval.studies.horizon import HorizonOptions, run_horizon

            settings = HorizonOptions(demos=str(demos), horizons=tuple(hs), pair_size=pair_size,
                                       w2i_epochs=w2i_epochs, w2i_image_size=w2i_image_size, seed=seed)
            res = run_horizon(out, settings, base, eps, source, indices, size=size, max_steps=max_steps,
                              workers=workers, overwrite=overwrite, progress=_progress(progress),
                              run_command=_app_runner(ctx), noise=noise_json)
            typer.echo(res["markdown"], nl=False)
            typer.echo(f"-> {out}/horizon.md")
            return
        res = run_ablation(preset, out, base, eps, source, indices, size=size, max_steps=max_steps, workers=workers,
                           overwrite=overwrite, progress=_progress(progress), rows=list(row) if row else None,
                           reuse=[str(r) for r in reuse] if reuse else None, report_only=report_only,
                           accept_stale=accept_stale, noise=noise_json)
        typer.echo(res["markdown"], nl=False)
        typer.echo(f"-> {out}/ablation.md")


def quickstart(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out",
                                      help="Folder for every stage's output and report.md.")] = Path("runs/quickstart"),
    tiny: Annotated[bool, typer.Option("--tiny", help="CI size: a few demos, one epoch each, two episodes per row (a "
                                       "few minutes).")] = False,
    workers: Annotated[Optional[int], typer.Option(
        "-j", "--workers", help="Worker processes for demos, dataset and eval \\[default: 2; 1 with --tiny, where "
        "starting workers costs more than the work: 81 s against 145 s on 2 cores].", show_default=False)] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite",
                                            help="Redo every stage instead of reusing finished ones.")] = False,
    w2i_precision: Annotated[str, typer.Option(
        "--w2i-precision", help="The Where2Imagine the memory calibration and the eval rows use: int8 (quantized "
        "after training with `train quantize`, ~1.4x faster on a CPU; float32 where this torch lacks the x86 int8 "
        "kernels) or fp32.")] = "int8",
    task: Annotated[str, typer.Option(
        "--task", help="The eval rows' grid-val episodes: objectnav, or all (InsINav too: with the SIFT detector, "
        "which rarely recognises the goal image, those episodes mostly run to the step limit and take about half "
        "of every row's time).")] = "objectnav",
) -> None:
    """The whole pipeline at CPU size: demos -> Where2Imagine pairs -> train Where2Imagine -> quantize it to int8 -> calibrate the memory's thresholds to it; PointNav demos -> train PointNav; labelled frames -> train the perception segmenter -> tune its detector rule -> evaluate the framework (oracle and warp NVS, three controllers, learned perception), the no-imagination variant and the baselines on grid-val -> report.md (CIs and paired differences).

    A few seconds of probes first measure this machine and print every stage's estimated time."""  # noqa: E501
    from imaginenav_data.errors import UserError, cli_errors

    with cli_errors():
        from imaginenav_eval.studies.quickstart import run_quickstart

        if workers is None:
            workers = 1 if tiny else 2
        if workers < 1:
            raise UserError(f"-j {workers}: must be at least 1")
        report = run_quickstart(out, _app_runner(ctx), tiny=tiny, workers=workers, overwrite=overwrite,
                                precision=w2i_precision, task=task)
        typer.echo(f"quickstart done: the report is {report}")
