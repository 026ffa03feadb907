"""``imaginenav memory calibrate``: fit the Selective Foveation Memory's thresholds for an encoder.

The paper set tau_r / tau_m / tau_d = 0.8 / 0.73 / 0.6 for DINOv2; another encoder's similarities
live on another scale. This command embeds every frame of recorded trajectories, plays the
episodes one after another, and fits the three thresholds to the paper's keyframe density
(:func:`imaginenav_eval.agent.memory_calibration.fit_thresholds` says exactly how). It writes a
thresholds JSON (also the artifact's card) that ``make_memory(..., thresholds=FILE)`` loads, and a
plot beside it.
Module-level imports stay light so ``imaginenav --help`` is fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from imaginenav_eval.cli.options import progress_flag as _progress

OBJECTIVE = (
    "tau_r: the uniform memory at tau_r keeps U keyframes per L frames (boundary rate b_r = (U-1)/(L-1), "
    "the b_r quantile of the consecutive-frame similarities); tau_m, tau_d: the b_r*q and b_r*q^2 quantiles "
    "(recent denser than medium denser than distant); q: bisection so that the global memory (n_recent, "
    "n_medium) holds K keyframes on average at the end of windows of round(L) frames cut from the "
    "trajectories played one after another. Defaults U=58.3, L=122.3, K=21.8: the paper's memory table "
    "(Uniform 0.8: 58.3 keyframes; Full: 122.3 frames, the average episode; Selective: 21.8)."
)


def calibrate_thresholds(trajectories, encoder_spec: str, out=None, *, n_recent: int = 8, n_medium: int = 8,
                         episode_frames: float = 122.3, uniform_keyframes: float = 58.3,
                         target_keyframes: float = 21.8, max_episodes: int = 0, image_size: int = 224,
                         device: str = "cpu", overwrite: bool = False, progress: bool = False,
                         options: dict | None = None) -> dict:
    """Embed the trajectories, fit the thresholds, write ``out`` (JSON card) and ``out``.png; return the card."""
    import numpy as np
    from tqdm import tqdm

    from imaginenav_data.cards import atomic_output_file, make_card, write_json
    from imaginenav_data.errors import UserError
    from imaginenav_data.trajectories import list_episodes, read_episode
    from imaginenav_eval.agent import memory as M
    from imaginenav_eval.agent import memory_calibration as C
    from imaginenav_eval.agent.encoders import make_encoder

    for name, v in (("--n-recent", n_recent), ("--n-medium", n_medium)):
        if v < 1:
            raise UserError(f"{name} must be at least 1, got {v}")
    if episode_frames < 2:
        raise UserError(f"--episode-frames must be at least 2, got {episode_frames}")
    if max_episodes < 0:
        raise UserError(f"--episodes must be 0 (all) or positive, got {max_episodes}")
    refs = list_episodes(trajectories)
    if max_episodes:
        refs = refs[:max_episodes]
    if not refs:
        raise UserError(f"{trajectories}: no episodes")
    encoder = make_encoder(encoder_spec, device=device, image_size=image_size)
    if out is None:
        if encoder.thresholds_path is None:
            raise UserError(f"--out: the {encoder.kind!r} encoder has no weights to store the thresholds beside; "
                            "give --out FILE.json")
        out = encoder.thresholds_path
    out = Path(out)
    if out.suffix != ".json":
        raise UserError(f"{out}: --out must be a .json file")
    plot = out.with_suffix(".png")
    for p in (out, plot):
        if p.exists() and not overwrite:
            raise FileExistsError(f"{p}: output already exists (pass --overwrite to replace it)")
    torch_threads = None
    if encoder.kind != "stats":
        import torch

        torch_threads = min(2, torch.get_num_threads())
        torch.set_num_threads(torch_threads)

    total = sum(r.num_frames for r in refs)
    sims_parts, lengths = [], []
    last = None
    with tqdm(total=total, unit="frame", desc=f"embed ({encoder.kind})", disable=not progress,
              dynamic_ncols=True) as bar:
        for ref in refs:
            ep = read_episode(ref)
            embs = []
            for i in range(0, ep.num_frames, 64):
                embs.append(encoder.embed(ep.rgb[i:i + 64]))
                bar.update(min(64, ep.num_frames - i))
            emb = np.concatenate(embs)
            if last is not None:  # the join: the next house is a real scene change
                sims_parts.append(M.consecutive_similarities(np.stack([last, emb[0]])))
            sims_parts.append(M.consecutive_similarities(emb))
            last = emb[-1]
            lengths.append(ep.num_frames)
    stream = np.concatenate(sims_parts) if sims_parts else np.zeros(0)
    fit = C.fit_thresholds(stream, n_recent=n_recent, n_medium=n_medium, episode_frames=episode_frames,
                           uniform_keyframes=uniform_keyframes, target_keyframes=target_keyframes)
    th = fit["thresholds"]
    # per-episode check: the global memory at the end of each recorded episode
    per_ep = []
    pos = 0
    for n in lengths:
        s = stream[pos:pos + n - 1]
        pos += n  # skip the join similarity
        c = C.tier_counts(s, th, n_recent, n_medium)["keyframes"]
        per_ep.append(sum(c.values()))
    card = make_card(
        "memory-thresholds",
        config=dict(options or {}, trajectories=str(trajectories), encoder=encoder_spec, n_recent=n_recent,
                    n_medium=n_medium, episode_frames=episode_frames, uniform_keyframes=uniform_keyframes,
                    target_keyframes=target_keyframes, episodes=max_episodes, image_size=image_size,
                    torch_threads=torch_threads),
        thresholds=th,
        encoder=encoder.name,
        encoder_kind=encoder.kind,
        encoder_dim=int(encoder.dim),
        n_recent=n_recent,
        n_medium=n_medium,
        objective=OBJECTIVE,
        paper_thresholds=M.PAPER_THRESHOLDS,
        fit={k: v for k, v in fit.items() if k != "thresholds"},
        data={"episodes": len(lengths), "frames": int(sum(lengths)), "similarities": int(len(stream)),
              "mean_episode_frames": float(np.mean(lengths)),
              "similarity_quantiles": {str(q): float(np.quantile(stream, q))
                                       for q in (0.01, 0.1, 0.25, 0.5, 0.75, 0.9)}},
        per_episode={"mean_keyframes": float(np.mean(per_ep)), "min": int(min(per_ep)), "max": int(max(per_ep)),
                     "mean_frames": float(np.mean(lengths))},
        plot=plot.name,
        usage=f"make_memory('global', make_encoder({encoder_spec!r}), thresholds={str(out)!r})",
    )
    with atomic_output_file(out, overwrite=overwrite, inputs=[trajectories]) as tmp_json, \
            atomic_output_file(plot, overwrite=overwrite, inputs=[trajectories]) as tmp_png:
        _plot(tmp_png, stream, fit, lengths, per_ep, encoder.kind, episode_frames, uniform_keyframes, target_keyframes,
              n_recent, n_medium)
        write_json(tmp_json, card)
    return card


def _plot(path, stream, fit, lengths, per_ep, kind, L, U, K, n_recent, n_medium) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    th = fit["thresholds"]
    colours = {"tau_r": "tab:red", "tau_m": "tab:orange", "tau_d": "tab:blue"}
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    lo = float(min(stream.min(), th["tau_d"])) - 0.02
    taus = np.linspace(lo, 1.0, 300)
    srt = np.sort(stream)
    rate = np.searchsorted(srt, taus, side="right") / len(srt)
    ax[0].plot(taus, 1 + rate * (L - 1), "k-", lw=1.5, label=f"uniform memory, keyframes per {L:g} frames")
    ax[0].axhline(U, color="grey", ls=":", lw=1, label=f"paper's Uniform row ({U:g})")
    for k, v in th.items():
        ax[0].axvline(v, color=colours[k], ls="--", lw=1.2, label=f"{k} = {v:.3f}")
    ax[0].set_xlabel("threshold tau (cosine similarity)")
    ax[0].set_ylabel("keyframes")
    ax[0].set_title(f"keyframes vs threshold ({kind} encoder)")
    ax[0].legend(fontsize=7)
    ax[1].hist(stream, bins=80, color="0.5")
    for k, v in th.items():
        ax[1].axvline(v, color=colours[k], ls="--", lw=1.2, label=k)
    ax[1].set_yscale("log")
    ax[1].set_xlabel("consecutive-frame cosine similarity")
    ax[1].set_ylabel("pairs")
    ax[1].set_title(f"{len(stream)} consecutive pairs")
    ax[1].legend(fontsize=7)
    w = fit["windows"]
    tiers = ["recent", "medium", "distant"]
    kf = [w["mean_keyframes_per_tier"][t] for t in tiers]
    fr = [w["mean_frames_per_tier"][t] for t in tiers]
    ax[2].bar(np.arange(3) - 0.2, kf, 0.4, color=[colours["tau_r"], colours["tau_m"], colours["tau_d"]],
              label="keyframes")
    ax2 = ax[2].twinx()
    ax2.bar(np.arange(3) + 0.2, fr, 0.4, color="0.8", label="frames covered")
    ax[2].set_xticks(range(3), [f"{t}\n{f / k:.1f} frames/kf" if k else t for t, f, k in zip(tiers, fr, kf)])
    ax[2].set_ylabel("mean keyframes per window")
    ax2.set_ylabel("mean frames per window")
    ax[2].set_title(f"global memory over {w['count']} windows of {w['frames']} frames: "
                    f"{w['mean_keyframes']:.1f} keyframes (target {K:g})\n"
                    f"N_r={n_recent}, N_m={n_medium}; recorded episodes ({np.mean(lengths):.0f} frames): "
                    f"{np.mean(per_ep):.1f}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def memory_calibrate(
    trajectories: Annotated[Path, typer.Option("--trajectories", help="Recorded trajectories (our parquet or a LeRobot "
                                               "dataset), e.g. out/demos.", show_default=False)],
    encoder: Annotated[str, typer.Option("--encoder", help="Encoder spec: stats | w2i:RUN | dinov2:PATH | PATH (local "
                                         "weights).", show_default=False)],
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Thresholds JSON (a plot .png goes beside it) "
                                                "\\[default: next to the encoder's weights].",
                                                show_default=False)] = None,
    n_recent: Annotated[int, typer.Option("--n-recent", help="N_r: keyframes of the recent tier.")] = 8,
    n_medium: Annotated[int, typer.Option("--n-medium", help="N_m: keyframes of the medium tier.")] = 8,
    episode_frames: Annotated[float, typer.Option("--episode-frames", help="L: window length in frames (the paper's "
                                                  "average episode, its Full-memory row).")] = 122.3,
    uniform_keyframes: Annotated[float, typer.Option("--uniform-keyframes", help="U: keyframes of the uniform memory "
                                                     "at tau_r per L frames (the paper's Uniform row).")] = 58.3,
    target_keyframes: Annotated[float, typer.Option("--target-keyframes", help="K: keyframes of the global memory per "
                                                    "L frames (the paper's Selective row).")] = 21.8,
    episodes: Annotated[int, typer.Option("--episodes", help="Use the first N episodes (0: all).")] = 0,
    image_size: Annotated[int, typer.Option("--image-size", help="DINOv2 input size (a multiple of its patch).")] = 224,
    device: Annotated[str, typer.Option("--device", help="Torch device of a model encoder.")] = "cpu",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing outputs.")] = False,
    progress: Annotated[Optional[bool], typer.Option("--progress/--no-progress", help="Progress bar (default: when "
                                                     "stderr is a terminal).", show_default=False)] = None,
) -> None:
    """Fit tau_r / tau_m / tau_d of the Selective Foveation Memory for one encoder on recorded trajectories."""
    from imaginenav_data.errors import cli_errors

    with cli_errors():
        card = calibrate_thresholds(
            trajectories, encoder, out, n_recent=n_recent, n_medium=n_medium, episode_frames=episode_frames,
            uniform_keyframes=uniform_keyframes, target_keyframes=target_keyframes, max_episodes=episodes,
            image_size=image_size, device=device, overwrite=overwrite, progress=_progress(progress),
            options={"out": str(out) if out else None})
    th, w = card["thresholds"], card["fit"]["windows"]
    typer.echo(f"{card['encoder']}: tau_r {th['tau_r']:.4f}  tau_m {th['tau_m']:.4f}  tau_d {th['tau_d']:.4f} "
               f"(paper, DINOv2: 0.8 / 0.73 / 0.6)")
    kt = w["mean_keyframes_per_tier"]
    typer.echo(f"global memory: {w['mean_keyframes']:.1f} keyframes per {w['frames']} frames "
               f"(recent {kt['recent']:.1f}, medium {kt['medium']:.1f}, distant {kt['distant']:.1f}); "
               f"uniform at tau_r: {w['uniform_keyframes_at_tau_r']:.1f}; "
               f"per recorded episode ({card['per_episode']['mean_frames']:.0f} frames): "
               f"{card['per_episode']['mean_keyframes']:.1f}")
