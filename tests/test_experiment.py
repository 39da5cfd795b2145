"""Config composition (``pse_jax.experiment``): the dataclasses are the one source of defaults,
every field can be overridden and is type-checked, and a resumed run keeps its saved config."""

import dataclasses
from pathlib import Path

import pytest

from pse_jax.experiment import RunConfig, UsageError, build, compose, options, resume_config
from pse_jax.pse import PSEConfig
from train import ALGORITHMS, algorithm


def _defaults(cls, exclude=("total_steps", "pse")):
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in exclude:
            v = getattr(cls(), f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


@pytest.mark.parametrize("alg", sorted(ALGORITHMS))
def test_composed_defaults_are_the_dataclasses(alg):
    conf = compose([f"alg={alg}"])
    config_cls, _ = algorithm(alg)
    assert conf["alg"] == {"name": alg, **_defaults(config_cls)}
    assert conf["pse"] == _defaults(PSEConfig, ())
    run = {k: v for k, v in conf.items() if k not in ("env", "alg", "pse")}
    assert run == _defaults(RunConfig, ())


def test_every_field_can_be_overridden_and_reaches_the_config():
    exp = build(
        compose(
            [
                "env=cooperative_navigation",
                "env.actions=continuous",
                "alg.init_log_std=-1.5",
                "pse.group=c4",
                "alg.hidden=[32]",
                "total_steps=1e4",
                "seeds=3",
            ]
        )
    )
    assert exp.alg.init_log_std == -1.5 and exp.alg.pse.group == "c4" and exp.group.size == 4
    assert exp.alg.hidden == (32,) and exp.alg.total_steps == 10_000 and exp.run.seeds == 3


def test_an_env_moves_the_run_defaults_and_the_command_line_wins():
    assert compose(["env=wildlife"])["total_steps"] == RunConfig.total_steps
    assert "formation" in options("env")
    formation = compose(["env=formation"])
    assert formation["total_steps"] < RunConfig.total_steps
    assert compose(["env=formation", "total_steps=1000"])["total_steps"] == 1000
    for alg in (
        "mappo",
        "qmix",
        "maddpg",
    ):  # formation's inputs are metres: no layer norm by default
        assert compose(["env=formation", f"alg={alg}"])["alg"]["feature_norm"] is False
        assert (
            compose(["env=formation", f"alg={alg}", "alg.feature_norm=true"])["alg"]["feature_norm"]
            is True
        )
        assert compose(["env=wildlife", f"alg={alg}"])["alg"]["feature_norm"] is True
    mappo = compose(["env=formation", "alg.update_epochs=3"])["alg"]  # one algorithm's options
    assert (mappo["update_epochs"], mappo["num_minibatches"]) == (3, 4)
    assert compose(["env=wildlife"])["alg"]["update_epochs"] == 4


def test_cfg_prints_the_composed_config(capsys):
    import yaml

    from pse_jax.train import main

    assert main(["--cfg", "alg=qmix", "env.noise=2"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed == compose(["alg=qmix", "env.noise=2"]) and printed["alg"]["seq_len"] == 60


def test_resume_keeps_the_saved_config_and_lets_only_the_budget_grow():
    saved = compose(
        ["env=wildlife", "env.noise=3", "alg.hidden=[16,16]", "pse.weight=adaptive", "out=runs/x"]
    )
    assert resume_config(saved, []) == saved
    grown = resume_config(saved, ["total_steps=400000", "progress=false"])
    assert (
        grown["total_steps"] == 400_000
        and grown["progress"] is False
        and grown["env"] == saved["env"]
    )
    with pytest.raises(UsageError, match="alg.lr cannot change on resume"):
        resume_config(saved, ["alg.lr=0.1"])
    with pytest.raises(UsageError, match="env.noise cannot change on resume"):
        resume_config(saved, ["env.noise=5"])
    # a QMIX run saved before alg.feature_norm existed for it normalised its inputs, on any env
    for env in ("wildlife", "formation"):
        old = compose([f"env={env}", "alg=qmix", "out=runs/x"])
        del old["alg"]["feature_norm"]
        assert resume_config(old, [])["alg"]["feature_norm"] is True


def test_every_kind_of_stored_run_config_resumes_as_it_was_saved():
    """The run configs kept under results/ were written by every earlier version of the trainer:
    one of each set of fields resumes, keeping every saved value (an option added since takes
    its default or its ``NEWER_OPTIONS`` value), and an option added since can still be set
    where it is resumable only."""
    import yaml

    from pse_jax.experiment import RESUMABLE, flatten

    root = Path(__file__).resolve().parent.parent / "results"
    kinds = {}
    for path in sorted(root.rglob("config.yaml")):
        saved = yaml.safe_load(path.read_text())
        kinds.setdefault(frozenset(flatten(saved)), (path, saved))
    assert len(kinds) >= 5, len(kinds)  # the stored history holds several generations
    for path, saved in kinds.values():
        conf = flatten(resume_config(saved, []))
        kept = {k: v for k, v in flatten(saved).items() if k not in RESUMABLE + ("resume",)}
        assert {k: conf[k] for k in kept} == kept, path
    old = compose(["env=wildlife", "out=runs/x"])
    del old["pse"]["trust"]
    assert resume_config(old, [])["pse"]["trust"] == "global"
    with pytest.raises(UsageError, match="pse.trust cannot change on resume"):
        resume_config(old, ["pse.trust=local"])


def test_wildlife_observation_is_an_env_option():
    exp = build(compose(["env=wildlife", "env.obs=egocentric"]))
    n = exp.env.size
    assert exp.env.obs == "egocentric" and exp.env.obs_dim == 2 * (exp.env.n_agents - 1) + n * n
    assert exp.group.obs.shape[1:] == (exp.env.obs_dim, exp.env.obs_dim)
