"""``python -m pse_jax.train env=wildlife alg=mappo pse=pse seeds=4 ...``: train, log, checkpoint.

The host loop only logs, checkpoints and shows progress: each tick runs one compiled chunk of
``log_every`` updates for every seed at once (``jit(vmap(scan(update)))``). Bad input exits with
status 2 and one line on stderr. Ctrl-C saves the last finished chunk; ``resume=<run folder>``
continues from it and ends where an uninterrupted run would. A grid of configs (noise levels, modes)
is ``python -m pse_jax.sweep``, which trains through the same ``pse_jax.fit.fit``. Every process
of a multi-process job runs the same command (``dist.*`` launch options or srun/mpirun: see
docs/cluster.md); process 0 writes the run folder and prints, the others print only errors.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.distributed import check_job_split, is_primary, launch, on_primary
from pse_jax.errors import ConfigError, UsageError
from pse_jax.experiment import Experiment, build, compose, resume_config
from pse_jax.fit import Cell, fit, group_updates
from pse_jax.options_help import help_text
from pse_jax.run_summary import print_summary
from pse_jax.runs import check_new_folder, default_run_dir, read_saved_config


def run(exp: Experiment, run_dir: Path, resuming: bool, out=sys.stdout) -> dict:
    """``python -m pse_jax.train``: one config, its seeds in one compiled call, into ``run_dir``."""
    conf, alg_cfg = exp.conf, exp.alg
    total_updates = group_updates(exp)
    steps = total_updates * alg_cfg.steps_per_update
    rounded = (
        f" (total_steps={exp.run.total_steps:,} rounded up to whole updates of "
        f"{alg_cfg.steps_per_update} steps and chunks of log_every={exp.run.log_every})"
        if steps != exp.run.total_steps
        else ""
    )
    print(
        f"pse_jax: env={conf['env']['name']} (noise {conf['env'].get('noise', 0)}) "
        f"alg={conf['alg']['name']} pse={alg_cfg.pse.mode} group={exp.group.size} elements | "
        f"{exp.run.seeds} seeds in one compiled call | {total_updates} updates x "
        f"{alg_cfg.steps_per_update} env steps = {steps:,} env steps per seed{rounded} | "
        f"run folder {run_dir}",
        file=out,
        flush=True,
    )
    (summary,) = fit([Cell(exp, run_dir)], run_dir, resuming, out)
    metric_names = list(summary["final"])
    print_summary(summary, metric_names, out)
    return summary


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    run_dir = None

    def action():
        nonlocal run_dir
        if "--help" in argv or "-h" in argv:
            print(help_text(__doc__, [a for a in argv if a not in ("--help", "-h")]))
            return
        if "--cfg" in argv:  # print the composed config (every option and its default) and stop
            import yaml

            conf = compose([a for a in argv if a not in ("--cfg", "job")])
            print(yaml.safe_dump(conf, sort_keys=False), end="")
            return
        args = launch(argv)  # the dist.* options out; a job of several processes joined
        out = sys.stdout if is_primary() else open(os.devnull, "w")
        resume = next((a.partition("=")[2] for a in args if a.startswith("resume=")), None)
        if resume:
            run_dir = Path(resume)
            sweep = run_dir.parent.parent
            if run_dir.parent.name == "cells" and (sweep / "sweep.yaml").exists():
                raise UsageError(
                    f"{run_dir} is a cell of the sweep {sweep}, trained with its group: "
                    f"continue it with  python -m pse_jax.sweep resume={sweep}"
                )
            saved = run_dir / "config.yaml"
            if not saved.exists():
                raise UsageError(
                    f"cannot resume {run_dir}: no config.yaml there (is it a run folder?)"
                )
            exp = build(resume_config(read_saved_config(saved), args))
            check_job_split([exp.run.seeds], f"resume={run_dir}")
            run(exp, run_dir, resuming=True, out=out)
            return
        exp = build(compose(args))  # validated before the file system is touched
        check_job_split([exp.run.seeds], "seeds")

        def new_folder():  # one name for every process of a job: process 0's
            path = Path(exp.run.out) if exp.run.out else default_run_dir(exp.conf)
            check_new_folder(path, "run")
            return path

        run_dir = Path(on_primary(new_folder))
        try:
            run(exp, run_dir, resuming=False, out=out)
        except (UsageError, ConfigError):  # a new run refused before training leaves no folder
            if is_primary() and run_dir.is_dir() and not (run_dir / "metrics.csv").exists():
                import shutil

                shutil.rmtree(run_dir)  # it was empty or absent (check_new_folder): all is ours
            raise

    # Every finished chunk is already checkpointed (Orbax finalises a step atomically).
    return run_command(
        action, lambda: f"python -m pse_jax.train resume={run_dir}" if run_dir else ""
    )


if __name__ == "__main__":
    sys.exit(main())
