"""Speed of the novel-view synthesis options (``bench_nvs``; wired into ``imaginenav bench agent``).

Measures, on one CPU core (the caller's affinity comes back after), wall-clock and CPU (process
time: steadier on a shared, busy machine) milliseconds per imagined option of ``warp`` (point cloud
of the 6-view panorama built once per cycle, included, then one z-buffered warp per option) and
``oracle`` (one render per option), plus the depth pull-back of the 6 ``uniform`` options, over real
panoramas of grid houses at 128x128.
"""

from __future__ import annotations

import math
import time

import numpy as np


def bench_nvs(seeds=(0, 1, 2), cycles: int = 10, width: int = 128, height: int = 128, core: int | None = None) -> dict:
    """Returns ``{"warp_ms_per_option", "oracle_ms_per_option", "pullback_ms_per_cycle", the same
    as ``*_cpu_ms_*`` (process time), "warp_hole_fraction_mean", "cycles", "options", "size",
    "core"}``."""
    from imaginenav_eval.agent.imagination import make_imagination
    from imaginenav_eval.agent.nvs import make_nvs
    from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors
    from imaginenav_eval.sim.bench import one_core
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    start = np.array([0.0, 0.0, math.pi / 2])
    env = NavEnv(width=width, height=height)
    cases = []  # (env state, panorama) per cycle, rendered before timing
    try:
        with one_core(core) as used:
            for seed in seeds:
                for ep in generate_episodes(generate_house(int(seed)), cycles, seed=int(seed)):
                    env.reset(ep)
                    sensors = SimSensors(env)
                    cases.append((ep, sensors.panorama()))
            intr = SimSensors(env).intrinsics
            imag = make_imagination("uniform")
            warp, oracle = make_nvs("warp"), make_nvs("oracle")
            t_pull = t_warp = t_oracle = 0.0
            c_pull = c_warp = c_oracle = 0.0
            holes = []
            n_opt = 0
            for ep, pano in cases:
                env.reset(ep)
                priv = SimPrivileged(env)
                t0, p0 = time.perf_counter(), time.process_time()
                opts = imag.propose(pano, start, intr)
                t1, p1 = time.perf_counter(), time.process_time()
                warp.fill(opts, pano, start, intr)
                t2, p2 = time.perf_counter(), time.process_time()
                holes += [o.hole_fraction for o in opts]
                for o in opts:
                    o.rgb = None
                oracle.fill(opts, pano, start, intr, privileged=priv)
                t3, p3 = time.perf_counter(), time.process_time()
                t_pull += t1 - t0
                t_warp += t2 - t1
                t_oracle += t3 - t2
                c_pull += p1 - p0
                c_warp += p2 - p1
                c_oracle += p3 - p2
                n_opt += len(opts)
    finally:
        env.close()
    return {
        "warp_ms_per_option": 1e3 * t_warp / n_opt,
        "oracle_ms_per_option": 1e3 * t_oracle / n_opt,
        "pullback_ms_per_cycle": 1e3 * t_pull / len(cases),
        "warp_cpu_ms_per_option": 1e3 * c_warp / n_opt,
        "oracle_cpu_ms_per_option": 1e3 * c_oracle / n_opt,  # the GL driver (llvmpipe) runs in-process
        "pullback_cpu_ms_per_cycle": 1e3 * c_pull / len(cases),
        "warp_hole_fraction_mean": float(np.mean(holes)),
        "cycles": len(cases),
        "options": n_opt,
        "size": [width, height],
        "core": used,
    }




def nvs_figure(out_png, seed: int = 0, episode: int = 0, size: int = 128) -> dict:
    """A picture of one planning cycle's imagined views: per option (column) the current view, the
    ``warp`` view (holes magenta) and the ``oracle`` view, with each option's waypoint and hole
    fraction. Returns the hole fractions and the pulled-back flags."""
    import cv2

    from imaginenav_eval.agent.imagination import make_imagination
    from imaginenav_eval.agent.nvs import make_nvs
    from imaginenav_eval.agent.sim_bridge import SimPrivileged, SimSensors
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    start = np.array([0.0, 0.0, math.pi / 2])
    env = NavEnv(width=size, height=size)
    try:
        ep = generate_episodes(generate_house(int(seed)), episode + 1, seed=int(seed))[episode]
        env.reset(ep)
        sensors, priv = SimSensors(env), SimPrivileged(env)
        pano = sensors.panorama()
        intr = sensors.intrinsics
        opts = make_imagination("uniform").propose(pano, start, intr)
        make_nvs("warp").fill(opts, pano, start, intr)
        oracle = [priv.render_odom(o.pose)["rgb"] for o in opts]
    finally:
        env.close()
    label_h = 18
    cols = []
    for o, true in zip(opts, oracle):
        head = np.full((label_h, size, 3), 255, np.uint8)
        txt = f"{o.index}: {o.rel[1]:.2f} m{' (pulled)' if o.pulled_back else ''}"
        cv2.putText(head, txt, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        holes = np.full((label_h, size, 3), 255, np.uint8)
        cv2.putText(holes, f"holes {100 * o.hole_fraction:.1f}%", (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cols.append(np.concatenate([head, pano["rgb"][o.index], holes, o.rgb, true], 0))
    sep = np.full((cols[0].shape[0], 3, 3), 255, np.uint8)
    grid = np.concatenate(sum(([c, sep] for c in cols), [])[:-1], 1)
    side = np.full((grid.shape[0], 62, 3), 255, np.uint8)
    for text, y in (("current", label_h + size // 2), ("warp", 2 * label_h + size + size // 2),
                    ("oracle", 2 * label_h + 2 * size + size // 2)):
        cv2.putText(side, text, (3, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    img = np.concatenate([side, grid], 1)
    from imaginenav_data.cards import atomic_output_file

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    with atomic_output_file(out_png, overwrite=True) as tmp:
        tmp.write_bytes(buf.tobytes())
    return {"hole_fraction": [round(o.hole_fraction, 4) for o in opts], "pulled_back": [o.pulled_back for o in opts]}


if __name__ == "__main__":  # python -m imaginenav_eval.agent.nvs_bench [FIGURE.png]
    import json
    import sys

    if len(sys.argv) > 1:
        print(json.dumps(nvs_figure(sys.argv[1])))
    else:
        print(json.dumps(bench_nvs(), indent=1))
