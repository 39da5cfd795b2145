"""``python -m pse_jax.render RUN [--compare RUN2] [--frames 8] [--out PATH]``:
watch a trained policy.

Rebuilds the run's learner from its saved ``config.yaml``, restores the latest good checkpoint,
takes one seed's policy without exploration (``learner.greedy``: the most likely action, the
Gaussian mean, QMIX's greedy grid action) and draws one episode: a GIF by default, an MP4 with
``--out NAME.mp4`` (needs ffmpeg: on the path, or the ``video`` extra's ``imageio-ffmpeg``), or
with ``--frames K`` a strip of ``K`` still frames (a PNG) for papers and READMEs. ``--compare RUN2``
draws a second run's policy beside it on the same seeded episode (the same start; a run of the
same env). Wildlife and the MPE tasks are drawn by ``pse_jax.drawing``; formation change by
``envs.formation.render`` (with the terrain), and with ``--out NAME.html`` by
``envs.formation.brax``: brax's interactive 3-D viewer of the episode on its terrain.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.experiment import UsageError
from pse_jax.options_help import STYLES


def _policy_episode(run, seed_index: int, episode_seed: int):
    """One seeded episode of the run's greedy policy, and a line saying how it went."""
    import jax

    carry, act = run.learner.greedy(run.seed_state(seed_index))
    key = jax.random.PRNGKey(episode_seed)
    if run.exp.conf["env"]["name"] == "formation":
        from envs.formation.render import episode

        ep = episode(
            run.exp.env, run.exp.env_params, lambda c, k, obs: act(c, obs), key, policy_carry=carry
        )
        return ep, f"episode return {ep.reward.mean(axis=1).sum():.2f}"
    from pse_jax.drawing import episode

    ep = episode(run.exp.env, run.exp.env_params, act, carry, key)
    return ep, f"{ep.length} steps, episode return {ep.rewards.sum():.2f}"


STILL_SUFFIXES = (".png", ".pdf", ".svg", ".jpg")


def movie_writer(path: Path):
    """The matplotlib animation writer class for a movie at ``path``: Pillow for ``.gif``, ffmpeg
    for ``.mp4`` (the system's, else ``imageio-ffmpeg``'s binary)."""
    import matplotlib
    from matplotlib import animation

    suffix = path.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter
    if suffix != ".mp4":
        raise UsageError(
            f"cannot write {path}: a movie is .gif or .mp4 (--frames writes a still strip, .png)"
        )
    if not animation.writers.is_available("ffmpeg"):
        try:
            import imageio_ffmpeg

            matplotlib.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            raise UsageError(
                f"cannot write {path}: an MP4 needs ffmpeg (install it, or pip install -e "
                '".[video]"); a .gif needs nothing'
            ) from None
    return animation.FFMpegWriter


def _label(run) -> str:
    conf = run.exp.conf
    network = conf["alg"].get("network", "mlp")
    return (
        f"{conf['alg']['name']}{'' if network in (None, 'mlp') else '-' + network} "
        f"pse={conf['pse']['mode']}: "
    )


def render_run(
    run_dir: Path,
    out: Path | None = None,
    seed_index: int = 0,
    episode_seed: int = 0,
    compare: Path | None = None,
    frames: int | None = None,
    overwrite: bool = False,
) -> Path:
    from pse_jax.drawing import DRAWN
    from pse_jax.trained import load_trained

    if frames is not None and frames < 1:
        raise UsageError(f"--frames must be >= 1, got {frames}")
    if out is not None and Path(out).exists() and not overwrite:
        raise UsageError(
            f"--out {out} exists: pass --overwrite to replace it, or pick another path"
        )
    run = load_trained(run_dir)
    task = run.exp.conf["env"]["name"]
    if task not in DRAWN + ("formation",):
        print(f"{task} has no drawing of its own: each frame shows every agent's observation")
    runs = [run]
    if compare is not None:
        other = load_trained(compare)
        if other.exp.conf["env"] != run.exp.conf["env"]:
            raise UsageError(
                f"--compare needs a run of the same env config: {compare} differs from {run_dir} "
                "in env"
            )
        runs.append(other)
    kind = "strip.png" if frames is not None else "episode.gif"
    out = (
        Path(out)
        if out is not None
        else run_dir
        / f"{kind.split('.')[0]}-update{run.update}-seed{seed_index}.{kind.split('.')[1]}"
    )
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: {out.parent} is not a folder")
    if frames is not None and out.suffix.lower() not in STILL_SUFFIXES:
        raise UsageError(
            f"cannot write {out}: a strip of frames is one of {', '.join(STILL_SUFFIXES)}"
        )
    page = out.suffix.lower() == ".html"
    if page and (task != "formation" or compare is not None or frames is not None):
        raise UsageError(
            f"cannot write {out}: an .html page (brax's 3-D viewer) draws one formation run, "
            "without --compare or --frames"
        )
    writer = movie_writer(out) if frames is None and not page else None
    if page:
        import importlib.util

        if importlib.util.find_spec("brax") is None:
            raise UsageError(
                f'cannot write {out}: the 3-D page needs brax (pip install -e ".[mjx]")'
            )
        from envs.formation.brax import save_page

        save_movie = lambda episodes, path: save_page(run.exp.env, episodes[0][1], path)  # noqa: E731
        save_strip = None
    elif task == "formation":
        from envs.formation import render as fr

        save_movie = functools.partial(fr.save_movie, run.exp.env, writer=writer)
        save_strip = functools.partial(fr.save_strip, run.exp.env)
    else:
        from pse_jax import drawing

        save_movie = functools.partial(drawing.save_movie, task, run.exp.env, writer=writer)
        save_strip = functools.partial(drawing.save_strip, task, run.exp.env)
    drawn = [(r, _label(r), *_policy_episode(r, seed_index, episode_seed)) for r in runs]
    episodes = [(label, ep) for _, label, ep, _ in drawn]
    if frames is not None:
        save_strip(episodes, out, frames)
    else:
        save_movie(episodes, out)
    for r, label, _, how in drawn:
        print(f"{label}update {r.update}, seed {seed_index}: {how}")
    print(f"-> {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pse_jax.render", description=__doc__.split("\n\n")[0], epilog=STYLES
    )
    ap.add_argument(
        "run",
        type=Path,
        help=(
            "a run folder of python -m pse_jax.train, or a sweep cell folder (<sweep>/cells/<name>)"
        ),
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help=(
            "GIF, MP4, formation .html or (with --frames) PNG path (default: a GIF in the run "
            "folder)"
        ),
    )
    ap.add_argument(
        "--compare",
        type=Path,
        default=None,
        help="a second run folder, drawn beside on the same episode",
    )
    ap.add_argument(
        "--frames",
        type=int,
        default=None,
        help="a strip of this many still frames (PNG) instead of a GIF",
    )
    ap.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds to draw")
    ap.add_argument(
        "--episode-seed", type=int, default=0, help="PRNG seed of the drawn episode's start"
    )
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    args = ap.parse_args(argv)
    return run_command(
        lambda: render_run(
            args.run,
            args.out,
            args.seed_index,
            args.episode_seed,
            args.compare,
            args.frames,
            args.overwrite,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
