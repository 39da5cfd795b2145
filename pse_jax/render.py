"""``python -m pse_jax.render RUN [--compare RUN2] [--frames 8] [--out PATH]``: watch a trained policy.

Rebuilds the run's learner from its saved ``config.yaml``, restores the latest good checkpoint,
takes one seed's policy without exploration (``learner.greedy``: the most likely action, the
Gaussian mean, QMIX's greedy grid action) and draws one episode: a GIF by default, or with
``--frames K`` a strip of ``K`` still frames (a PNG) for papers and READMEs. ``--compare RUN2``
draws a second run's policy beside it on the same seeded episode (the same start; a run of the
same env). Wildlife and the MPE tasks are drawn by ``pse_jax.drawing``; formation change by
``envs.formation_render`` (a GIF with the terrain; no ``--compare`` or ``--frames`` there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pse_jax.experiment import UsageError


def _policy_episode(run, seed_index: int, episode_seed: int):
    import jax

    from pse_jax.drawing import episode

    carry, act = run.learner.greedy(run.seed_state(seed_index))
    return episode(run.exp.env, run.exp.env_params, act, carry, jax.random.PRNGKey(episode_seed))


def _label(run) -> str:
    conf = run.exp.conf
    network = conf["alg"].get("network", "mlp")
    return f"{conf['alg']['name']}{'' if network in (None, 'mlp') else '-' + network} pse={conf['pse']['mode']}: "


def render_run(run_dir: Path, out: Path | None = None, seed_index: int = 0, episode_seed: int = 0,
               compare: Path | None = None, frames: int | None = None) -> Path:
    from pse_jax.drawing import DRAWN, save_gif, save_strip
    from pse_jax.trained import load_trained

    if frames is not None and frames < 1:
        raise UsageError(f"--frames must be >= 1, got {frames}")
    run = load_trained(run_dir)
    task = run.exp.conf["env"]["name"]
    if task == "formation":
        if compare is not None or frames is not None:
            raise UsageError("--compare and --frames draw wildlife and MPE runs; a formation run is drawn as a GIF")
        return _render_formation(run, out, seed_index, episode_seed)
    if task not in DRAWN:
        raise UsageError(f"{task} runs have no drawing (drawn: {', '.join(DRAWN + ('formation',))})")
    runs = [run]
    if compare is not None:
        other = load_trained(compare)
        if other.exp.conf["env"] != run.exp.conf["env"]:
            raise UsageError(f"--compare needs a run of the same env config: {compare} differs from {run_dir} in env")
        runs.append(other)
    episodes = [(_label(r), _policy_episode(r, seed_index, episode_seed)) for r in runs]
    kind = "strip.png" if frames is not None else "episode.gif"
    out = Path(out) if out is not None else run_dir / f"{kind.split('.')[0]}-update{run.update}-seed{seed_index}.{kind.split('.')[1]}"
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: {out.parent} is not a folder")
    if frames is not None:
        save_strip(task, run.exp.env, episodes, out, frames)
    else:
        save_gif(task, run.exp.env, episodes, out)
    for label, ep in episodes:
        print(f"{label}update {run.update}, seed {seed_index}: {ep.length} steps, episode return "
              f"{ep.rewards.sum():.2f}")
    print(f"-> {out}")
    return out


def _render_formation(run, out, seed_index: int, episode_seed: int) -> Path:
    import jax

    from envs.formation_render import render_episode

    carry, act = run.learner.greedy(run.seed_state(seed_index))
    out = out or run.path / f"episode-update{run.update}-seed{seed_index}.gif"
    rewards = render_episode(run.exp.env, run.exp.env_params, lambda c, k, obs: act(c, obs),
                             jax.random.PRNGKey(episode_seed), out, policy_carry=carry)
    print(f"update {run.update}, seed {seed_index}: episode return {rewards.mean(axis=1).sum():.2f} -> {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a run folder of python -m pse_jax.train")
    ap.add_argument("--out", type=Path, default=None, help="GIF or PNG path (default: in the run folder)")
    ap.add_argument("--compare", type=Path, default=None, help="a second run folder, drawn beside on the same episode")
    ap.add_argument("--frames", type=int, default=None, help="a strip of this many still frames (PNG) instead of a GIF")
    ap.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds to draw")
    ap.add_argument("--episode-seed", type=int, default=0, help="PRNG seed of the drawn episode's start")
    args = ap.parse_args(argv)
    try:
        render_run(args.run, args.out, args.seed_index, args.episode_seed, args.compare, args.frames)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
