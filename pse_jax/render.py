"""``python -m pse_jax.render <run folder> [--out episode.gif]``: watch a trained formation policy.

Rebuilds the run's learner from its saved ``config.yaml``, restores the latest checkpoint, takes
one seed's policy without exploration (``learner.greedy``: the most likely action, the Gaussian
mean, QMIX's greedy grid action) and draws one episode top-down as a GIF
(``envs.formation_render``). Any algorithm works, recurrent ones included. Only the formation
task has a drawing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pse_jax.experiment import UsageError


def render_run(run_dir: Path, out: Path | None = None, seed_index: int = 0, episode_seed: int = 0) -> Path:
    import jax

    from pse_jax.runs import CONFIG_FILE
    from pse_jax.trained import load_trained
    from pse_jax.train import read_saved_config

    if not (run_dir / CONFIG_FILE).exists():
        raise UsageError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    saved = read_saved_config(run_dir / CONFIG_FILE)
    if saved["env"]["name"] != "formation":
        raise UsageError(f"only formation runs can be drawn; {run_dir} is a {saved['env']['name']} run")
    run = load_trained(run_dir)
    carry, act = run.learner.greedy(run.seed_state(seed_index))
    from envs.formation_render import render_episode

    out = out or run_dir / f"episode-update{run.update}-seed{seed_index}.gif"
    rewards = render_episode(run.exp.env, run.exp.env_params, lambda c, k, obs: act(c, obs),
                             jax.random.PRNGKey(episode_seed), out, policy_carry=carry)
    print(f"update {run.update}, seed {seed_index}: episode return {rewards.mean(axis=1).sum():.2f} -> {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a run folder of python -m pse_jax.train env=formation")
    ap.add_argument("--out", type=Path, default=None, help="GIF path (default: in the run folder)")
    ap.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds to draw")
    ap.add_argument("--episode-seed", type=int, default=0, help="PRNG seed of the drawn episode's layout")
    args = ap.parse_args(argv)
    try:
        render_run(args.run, args.out, args.seed_index, args.episode_seed)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
