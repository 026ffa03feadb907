"""The episode runner behind ``imaginenav eval``: worker processes or threads over a run folder
(:mod:`imaginenav_eval.evaluation.run_folder`), Ctrl-C / SIGTERM, the summary at the end."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

from imaginenav_data.errors import UserError, first_line
from imaginenav_eval.agents import make_agent as build_agent
from imaginenav_eval.evaluation.episode import run_episode
from imaginenav_eval.evaluation.run_config import RunOptions, spec_from_json
from imaginenav_eval.evaluation.run_folder import EPISODES, ERRORS, RESULTS, _Appender, prepare_run_dir, read_results
from imaginenav_eval.evaluation.selection import episode_key

_W: dict = {}
_TLS = threading.local()


def _exit_with_parent() -> None:
    """A worker whose parent died (kill -9, a cluster job cancelled) exits at once instead of running
    the episodes still queued for it: their results would have nowhere to go."""
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(2.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="imaginenav-parent-watch", daemon=True).start()


def _worker_init(run_dir: str, cfg_json: dict, video_keys: frozenset) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "0")
    if multiprocessing_child():
        _exit_with_parent()
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one process per core (read when torch loads)
            os.environ.setdefault(var, "1")
    from imaginenav_eval.sim.episodes import load_episodes

    eps = load_episodes(Path(run_dir) / EPISODES)
    idx = json.loads((Path(run_dir) / ".index.json").read_text())
    _W.update(run_dir=Path(run_dir), cfg=cfg_json, video_keys=video_keys,
              episodes={episode_key(e.scene_id, e.episode_id): (e, idx[episode_key(e.scene_id, e.episode_id)])
                        for e in eps})


def _thread_state():
    """This thread's env and agent, built once."""
    st = getattr(_TLS, "state", None)
    if st is None:
        from imaginenav_eval.sim.env import NavEnv

        cfg = _W["cfg"]
        spec = spec_from_json(cfg["spec"])
        from imaginenav_eval.sim.noise import NoiseOptions

        env = NavEnv(width=cfg["size"], height=cfg["size"], max_steps=cfg["max_steps"],
                     outputs=("rgb", "depth", "semantic", "instance"), noise=NoiseOptions.from_json(cfg.get("noise")))
        st = _TLS.state = {"env": env, "agent": build_agent(spec), "seed": spec.seed}
        _one_torch_thread()
    return st


_SAVED_THREADS: dict = {}


def _one_torch_thread() -> None:
    """Episodes run with one torch thread, in a worker process as in this one (the caller's setting
    comes back when :func:`run_eval` ends: the quickstart trains in the same process).

    The agent's networks run at batch 1-6 on 64-128 px images, where a second intra-op thread gains
    little, and libgomp's threads spin-wait between the many small calls: on a 2-core machine they
    take the core that the renderer and any other process need (10 grid-val episodes with -j 1 beside
    a 2-process job: 79.8 s with torch's default of 2 threads, 21.3 s with 1). Agents without torch
    (random, FBE) do not import it for this."""
    torch = sys.modules.get("torch")
    if torch is None:
        return
    if not multiprocessing_child():
        _SAVED_THREADS.setdefault("torch", torch.get_num_threads())
    torch.set_num_threads(1)


def _restore_threads() -> None:
    old = _SAVED_THREADS.pop("torch", None)
    if old is not None:
        sys.modules["torch"].set_num_threads(old)


def multiprocessing_child() -> bool:
    import multiprocessing as mp

    return mp.parent_process() is not None


def _run_key(key: str) -> dict:
    ep, index = _W["episodes"][key]
    video = None
    if key in _W["video_keys"]:
        video = _W["run_dir"] / "videos" / f"{index:05d}_{ep.episode_id}.mp4"
    try:
        st = _thread_state()
        return run_episode(st["env"], st["agent"], ep, index, st["seed"], video_path=video)
    except Exception as exc:  # an agent bug must not end the run: recorded, retried by a rerun
        import traceback

        rec = {"error": f"{type(exc).__name__}: {first_line(exc)}", "index": index, "scene_id": ep.scene_id,
               "episode_id": ep.episode_id, "traceback": traceback.format_exc()[-4000:]}
        if getattr(exc, "fatal", False):  # every episode would fail alike (a VLM server refusing the key): stop
            rec["fatal"] = True
        return rec


try:
    from concurrent.futures.process import BrokenProcessPool as BrokenProcessPoolError
except ImportError:  # pragma: no cover
    BrokenProcessPoolError = RuntimeError


@dataclasses.dataclass
class RunOutcome:
    summary: dict
    finished: int
    selected: int
    errors: int
    interrupted: bool
    wall_s: float
    ran: int
    stopped: str | None = None  # why the run stopped early (an episode's fatal error)


def run_eval(out, cfg: RunOptions, episodes, indices: list[int], *, workers: int = 1, concurrency: int = 1,
             overwrite: bool = False, progress: bool = True, maps: int = 6, video: int = 0,
             agent=None, accept_stale: bool = False) -> RunOutcome:
    """Evaluate ``episodes[i] for i in indices`` into the run folder ``out`` (resuming when it holds
    this run; ``accept_stale``: even when other code or checkpoints made its finished episodes, see
    :func:`prepare_run_dir`). Always ends by writing the summary of what finished (Ctrl-C included)."""
    from tqdm import tqdm

    from imaginenav_data.cards import write_json
    from imaginenav_eval.sim.episodes import save_episodes

    out = Path(out)
    if workers < 1:
        raise UserError(f"-j {workers}: must be at least 1")
    if concurrency < 1:
        raise UserError(f"--concurrency {concurrency}: must be at least 1")
    if concurrency > 1 and workers > 1:
        raise UserError("--concurrency K runs K episodes in threads of one process (for a VLM server); "
                        "use it with -j 1")
    resumed = prepare_run_dir(out, cfg, overwrite, accept_stale)
    selected = [episodes[i] for i in indices]
    keys = [episode_key(e.scene_id, e.episode_id) for e in selected]
    index_of = {k: i for k, i in zip(keys, indices)}
    save_episodes(out / EPISODES, selected, split=cfg.source.get("split"))
    write_json(out / ".index.json", index_of)
    done = {k: r for k, r in read_results(out).items() if k in index_of}
    todo = [k for k in keys if k not in done]
    video_keys = frozenset(keys[:video]) if video else frozenset()
    t0 = time.perf_counter()
    errors: dict[str, dict] = {}
    interrupted = False
    appender = _Appender(out / RESULTS)
    err_app = _Appender(out / ERRORS)
    n_ok = sum(r["success"] for r in done.values())
    bar = tqdm(total=len(keys), initial=len(done), desc=f"eval {cfg.spec['agent']}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    if done:
        bar.set_postfix(SR=f"{n_ok / len(done):.2f}")
    ran = 0
    stopped = None

    def handle(rec):
        nonlocal n_ok, ran, stopped
        k = episode_key(rec["scene_id"], rec["episode_id"])
        if "error" in rec:
            errors[k] = rec
            err_app.write(rec)
            if rec.get("fatal"):  # the run stops (RunOutcome.stopped: the caller reports it, once)
                stopped = stopped or rec["error"]
            else:
                bar.write(f"imaginenav: warning: episode {rec['episode_id']} ({rec['scene_id']}): {rec['error']}")
        else:
            appender.write(rec)
            done[k] = rec
            n_ok += rec["success"]
            ran += 1
        bar.update(1)
        bar.set_postfix(SR=f"{n_ok / max(len(done), 1):.2f}", errors=len(errors))

    pool = None
    import signal

    old_term = None
    if threading.current_thread() is threading.main_thread():  # a scheduler's cancel (SIGTERM) ends like Ctrl-C
        def _on_term(signum, frame):
            raise KeyboardInterrupt

        old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        if todo:
            _W.clear()
            _worker_init(str(out), cfg.to_json(), video_keys)
            if workers == 1 and concurrency == 1:
                if agent is not None:  # the agent the caller already built (to check its options)
                    from imaginenav_eval.sim.env import NavEnv

                    _TLS.state = {"env": NavEnv(width=cfg.size, height=cfg.size, max_steps=cfg.max_steps,
                                                outputs=("rgb", "depth", "semantic", "instance"),
                                                noise=cfg.noise_options()),
                                  "agent": agent, "seed": cfg.spec["seed"]}
                    _one_torch_thread()
                for k in todo:
                    handle(_run_key(k))
                    if stopped:
                        break
            else:
                from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait

                if concurrency > 1:
                    pool = ThreadPoolExecutor(max_workers=concurrency)
                    n_flight = concurrency
                else:
                    import multiprocessing as mp

                    wcfg = json.loads(json.dumps(cfg.to_json()))
                    if wcfg["spec"].get("vlm", {}).get("rate_limit"):  # --vlm-rate is for the whole run
                        wcfg["spec"]["vlm"]["rate_limit"] = wcfg["spec"]["vlm"]["rate_limit"] / workers
                    if wcfg["spec"].get("vlm", {}).get("max_calls") is not None:  # so is --vlm-max-calls:
                        # never more in all
                        wcfg["spec"]["vlm"]["max_calls"] = int(wcfg["spec"]["vlm"]["max_calls"]) // workers
                    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                               initializer=_worker_init, initargs=(str(out), wcfg, video_keys))
                    n_flight = 2 * workers
                it = iter(todo)
                pending = set()
                for k in it:
                    pending.add(pool.submit(_run_key, k))
                    if len(pending) >= n_flight:
                        break
                while pending:
                    fin, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in fin:
                        handle(f.result())
                        nxt = None if stopped else next(it, None)
                        if nxt is not None:
                            pending.add(pool.submit(_run_key, nxt))
                    if stopped:  # submit nothing more, cancel what has not started, keep what finishes
                        pending = {f for f in pending if not f.cancel()}
    except KeyboardInterrupt:
        interrupted = True
    except BrokenProcessPoolError as exc:  # a worker died (killed, out of memory): keep what finished
        interrupted = True
        print(f"imaginenav: warning: a worker process died ({first_line(exc)}); stopping the run", file=sys.stderr)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if pool is not None:
            pool.shutdown(wait=not interrupted, cancel_futures=True)
        bar.close()
        appender.close()
        err_app.close()
        st = getattr(_TLS, "state", None)
        if st is not None:
            st["env"].close()
            _TLS.state = None
        _restore_threads()
    wall = time.perf_counter() - t0
    from imaginenav_eval.evaluation.report import write_run_report

    done = {k: r for k, r in read_results(out).items() if k in index_of}  # the file is the truth (Ctrl-C mid-update)
    summary = write_run_report(out, cfg, [done[k] for k in keys if k in done], total=len(keys),
                               errors=len(errors), interrupted=interrupted, maps=maps, stopped=stopped,
                               timing={"wall_s": round(wall, 2), "episodes_run": ran, "workers": workers,
                                       "concurrency": concurrency, "resumed": resumed})
    return RunOutcome(summary, len(done), len(keys), len(errors), interrupted, wall, ran, stopped)
