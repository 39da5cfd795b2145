"""``pse_jax.stats``: intervals on hand cases, env steps to a threshold, and the table
from run folders."""

import json
import math

import numpy as np
import pytest
import yaml

from pse_jax import stats
from pse_jax.runs import RunFolder


def test_mean_interval_hand_case():
    # n = 4, mean 2.5, sample sd sqrt(5/3); t(0.975, 3) = 3.182446
    m, lo, hi = stats.mean_interval([1.0, 2.0, 3.0, 4.0])
    half = 3.182446 * math.sqrt(5 / 3) / 2
    assert m == pytest.approx(2.5)
    assert lo == pytest.approx(2.5 - half, rel=1e-5) and hi == pytest.approx(2.5 + half, rel=1e-5)
    # all equal: a zero-width interval, not nan
    assert stats.mean_interval([1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)


def test_intervals_stay_in_the_metric_range_and_need_three_seeds():
    # capture rates 1, 1, 1, 0.5: the t interval's top (1.27) is not a rate; clipped, it is 1
    m, lo, hi = stats.mean_interval([1.0, 1.0, 1.0, 0.5])
    assert hi > 1.0
    m, lo_b, hi_b = stats.mean_interval([1.0, 1.0, 1.0, 0.5], bounds=(0, 1))
    assert (lo_b, hi_b) == (pytest.approx(lo), 1.0)
    # counts >= 0 (predator-prey's touches at 2 seeds went to -23.9 before)
    assert stats.mean_interval([0.0, 0.0, 0.0, 9.0], bounds=(0, None))[1] == 0.0
    # a difference of two rates lies in [-1, 1]
    d, dlo, dhi = stats.difference_interval([1.0, 1.0, 0.0], [0.0, 0.0, 1.0], bounds=(0, 1))
    assert d == pytest.approx(1 / 3) and -1.0 <= dlo and dhi <= 1.0
    # fewer than 3 seeds: the mean, and no interval (nan bounds, printed as such)
    m, lo, hi = stats.mean_interval([0.2, 0.9], bounds=(0, 1))
    assert m == pytest.approx(0.55) and math.isnan(lo) and math.isnan(hi)
    assert math.isnan(stats.difference_interval([1.0, 2.0], [1.0, 2.0, 3.0])[1])
    from pse_jax.intervals import format_interval

    assert format_interval(lo, hi) == "[no interval below 3 seeds]"
    assert format_interval(0.25, 1.0) == "[0.250, 1.000]"
    assert stats._interval((4500.0, lo, hi), 1e3, "k") == "4.5k [no interval below 3 seeds]"


def test_difference_interval_hand_case():
    x, y = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 4.0, 6.0])
    d, lo, hi = stats.difference_interval(x, y)
    vx, vy = x.var(ddof=1) / 4, y.var(ddof=1) / 3
    se = math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / 3 + vy**2 / 2)  # Welch-Satterthwaite: 3.66
    from scipy.stats import t

    half = t.ppf(0.975, df) * se
    assert d == pytest.approx(-1.5)
    assert lo == pytest.approx(-1.5 - half, rel=1e-6) and hi == pytest.approx(-1.5 + half, rel=1e-6)
    assert lo < 0 < hi  # these two samples do not differ significantly


def test_a_curve_skips_updates_where_no_seed_finished_an_episode():
    # formation: most updates end no episode; a nan column must not break the plotted line
    nan = math.nan
    values = np.array(
        [[1.0, nan, 3.0, nan, 1.0], [3.0, nan, nan, nan, 2.0], [2.0, nan, nan, nan, nan]]
    )
    steps, mean, low, high = stats.curve([10, 20, 30, 40, 50], values)
    np.testing.assert_array_equal(steps, [10, 30, 50])
    np.testing.assert_allclose(mean, [2.0, 3.0, 1.5])
    half = 4.302653 * 1.0 / math.sqrt(3.0)  # t(0.975, 2) * sd / sqrt(n), sd = 1
    np.testing.assert_allclose([low[0], high[0]], [2.0 - half, 2.0 + half], rtol=1e-6)
    # one seed, or two (below MIN_SEEDS): a point without a band
    assert np.isnan(low[1:]).all() and np.isnan(high[1:]).all()


def test_steps_to_threshold():
    steps = np.array([100, 200, 300, 400, 500])
    values = np.array(
        [
            [0.0, 1.0, 1.0, 1.0, 1.0],  # trailing means of 2: 0, .5, 1, 1, 1 -> reaches 0.9 at 300
            [0.0, 0.0, 0.0, 0.0, 0.5],  # never
            [np.nan, 2.0, 2.0, 2.0, 2.0],  # an update without an episode is skipped: 2 at 200
            [
                np.nan,
                0.0,
                np.nan,
                2.0,
                np.nan,
            ],  # episodes end every other update: means 0, 1 -> 400
            [
                0.0,
                np.nan,
                1.0,
                np.nan,
                1.0,
            ],  # 0, .5 (over 0 and 1, the nan between skipped), 1 -> 500
            [np.nan] * 5,  # no episode ever ended
        ]
    )
    got = stats.steps_to_threshold(steps, values, 0.9, smooth=2)
    np.testing.assert_array_equal(got[[0, 2, 3, 4]], [300, 200, 400, 500])
    assert np.isnan(got[1]) and np.isnan(got[5])
    np.testing.assert_array_equal(stats.steps_to_threshold(steps, values[:1], 0.9, smooth=1), [200])


def test_variant_names():
    base = {"alg": {"recurrent": False}}
    assert stats.variant({**base, "pse": {"mode": "none"}}) == "none"
    assert stats.variant({**base, "pse": {"mode": "pse", "weight": 0.1}}) == "pse-weight0.1"
    assert stats.variant({**base, "pse": {"mode": "pse"}}) == "pse"  # the default
    assert (
        stats.variant({**base, "pse": {"mode": "pse", "weight": "adaptive", "adaptive_scale": 1.0}})
        == "pse-scale1"
    )
    assert stats.variant({**base, "pse": {"mode": "pse", "weight": "adaptive"}}) == "pse"
    assert (
        stats.variant({**base, "pse": {"mode": "pse", "weight": "adaptive", "fade": 0.0}}) == "pse"
    )  # the default
    assert (
        stats.variant({**base, "pse": {"mode": "pse", "weight": "adaptive", "fade": 0.25}})
        == "pse-fade0.25"
    )
    assert (
        stats.variant({**base, "pse": {"mode": "pse", "weight": 0.1, "ratio": "transformed"}})
        == "pse-weight0.1-transformed"
    )
    assert (
        stats.variant({"alg": {"recurrent": True}, "pse": {"mode": "da", "ratio": "behaviour"}})
        == "da-gru"
    )
    assert stats.variant({"alg": {"network": "mlp"}, "pse": {"mode": "none"}}) == "none"
    assert stats.variant({"alg": {"network": "eqmpn"}, "pse": {"mode": "none"}}) == "none-eqmpn"
    assert stats.variant({"alg": {"network": "mpn"}, "pse": {"mode": "pse"}}) == "pse-mpn"
    assert stats.variant({**base, "pse": {"mode": "pse", "trust": "global"}}) == "pse"
    assert (
        stats.variant({"alg": {"network": "mpn"}, "pse": {"mode": "pse", "trust": "local"}})
        == "pse-local-mpn"
    )


def fake_run(path, mode, finals, level=0.0, updates=10):
    """A finished run folder whose per-seed returns ramp linearly to ``finals`` over 5 updates."""
    folder = RunFolder(path)
    path.mkdir(parents=True)
    rows = []
    for s, f in enumerate(finals):
        for u in range(1, updates + 1):
            rows.append(
                {
                    "seed": s,
                    "update": u,
                    "env_steps": 100 * u,
                    "episode_return": f * min(1.0, u / 5),
                    "capture": 1.0,
                }
            )
    folder.append_metrics(rows)
    conf = {
        "total_steps": 100 * updates,
        "env": {"name": "wildlife", "noise": level},
        "alg": {"name": "mappo"},
        "pse": {"mode": mode},
    }
    (path / "config.yaml").write_text(yaml.safe_dump(conf))
    (path / "summary.json").write_text(
        json.dumps({"random_policy": {"episode_return": 0.0}, "env_steps_per_s": 1000.0})
    )


def test_cli_table_from_run_folders(tmp_path, capsys):
    fake_run(tmp_path / "runs" / "a", "none", [1.0, 1.1, 0.9, 1.0])
    fake_run(tmp_path / "runs" / "b", "pse", [2.0, 2.1, 1.9, 2.0])  # the default: pse
    fake_run(tmp_path / "runs" / "c", "da", [1.0, 1.2, 0.8, 1.05])
    fake_run(tmp_path / "runs" / "d", "da", [1.0, 1.2, 0.8, 1.05])
    (tmp_path / "runs" / "d" / "summary.json").unlink()  # still training: left out, and said
    assert stats.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "skipped 1 unfinished run folder(s)" in err and "differ" not in err
    fake_run(tmp_path / "longer" / "e", "none", [1.0, 1.1, 0.9, 1.0], updates=20)
    args = [str(tmp_path / "runs"), str(tmp_path / "longer"), "--out", str(tmp_path / "o3")]
    assert stats.main(args) == 0
    assert "warning: the runs differ in total_steps (1000, 2000)" in capsys.readouterr().err
    table = (tmp_path / "out" / "table.md").read_text()
    lines = {ln.split("|")[2].strip(): ln for ln in table.splitlines() if ln.startswith("| 0 ")}
    assert set(lines) == {"`none`", "`pse`", "`da`"}
    # final = mean of the last update (10 % of 10 updates):
    # pse - none = 1.0, well away from zero
    assert "+1.000" in lines["`pse`"] and "includes 0" not in lines["`pse`"]
    assert "includes 0" in lines["`da`"]
    # threshold 0 + 0.9 x 2.0 = 1.8: the trailing mean of 5 reaches it at update 8 (7 for 2.1)
    assert "0.8k [" in lines["`pse`"] and "(4/4)" in lines["`pse`"] and "(0/4)" in lines["`none`"]
    rows = (tmp_path / "out" / "cells.csv").read_text().splitlines()
    assert len(rows) == 1 + 12 and rows[0].startswith("env,alg,facet,level,variant,seed,")
    assert (tmp_path / "out" / "levels.png").exists() and (tmp_path / "out" / "curves.png").exists()
    assert stats.main([str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")]) == 2
    assert "no finished run folder" in capsys.readouterr().err


def test_networks_are_variants_of_one_table_and_metrics_get_their_figures(tmp_path, capsys):
    """MPN, EQ-MPN and MPN with PSE land in one table (the network is part of the variant, not a
    facet, and neither is the logger), differences go to ``--baseline``, and ``--metrics`` draws
    the named keys too."""
    for name, network, mode, finals in [
        ("m", "mpn", "none", [1.0, 1.1]),
        ("e", "eqmpn", "none", [0.5, 0.6]),
        ("p", "mpn", "pse", [2.0, 2.1]),
    ]:
        fake_run(tmp_path / "runs" / name, mode, finals)
        conf_path = tmp_path / "runs" / name / "config.yaml"
        conf = yaml.safe_load(conf_path.read_text())
        conf["alg"]["network"] = network
        if mode == "pse":
            conf["logger"] = "csv"  # a run made after the logger option existed: not a facet either
        conf_path.write_text(yaml.safe_dump(conf))
    out = tmp_path / "out"
    argv = [
        str(tmp_path / "runs"),
        "--out",
        str(out),
        "--baseline",
        "none-mpn",
        "--metrics",
        "capture",
    ]
    assert stats.main(argv) == 0
    table = (out / "table.md").read_text()
    assert table.count("### ") == 1
    lines = {ln.split("|")[2].strip(): ln for ln in table.splitlines() if ln.startswith("| 0 ")}
    assert set(lines) == {"`none-mpn`", "`none-eqmpn`", "`pse-mpn`"}
    assert "+1.000" in lines["`pse-mpn`"] and "-0.500" in lines["`none-eqmpn`"]
    assert (out / "levels_capture.png").exists() and (out / "curves_capture.png").exists()
    assert (
        stats.main([str(tmp_path / "runs"), "--out", str(tmp_path / "o2"), "--metrics", "nope"])
        == 2
    )
    assert "metric 'nope' is not in every run" in capsys.readouterr().err


def test_runs_differing_in_more_than_level_and_variant_get_facets(tmp_path):
    for group in ("c4", "d4"):
        for mode in ("none", "pse"):
            fake_run(
                tmp_path / "runs" / f"{group}-{mode}",
                mode,
                [1.0, 1.2] if mode == "none" else [2.0, 2.2],
            )
            conf_path = tmp_path / "runs" / f"{group}-{mode}" / "config.yaml"
            conf = yaml.safe_load(conf_path.read_text())
            conf["env"]["group"] = group
            conf_path.write_text(yaml.safe_dump(conf))
    runs = stats.load_runs([tmp_path / "runs"])
    assert sorted({r["facet"] for r in runs}) == ["group=c4", "group=d4"]
    _, cells = stats.analyse(runs)
    diffs = [c for c in cells if "diff" in c]
    assert len(diffs) == 2 and all(
        c["diff"][0] == pytest.approx(1.0) for c in diffs
    )  # like with like
    table = stats.format_table(cells)
    assert "### wildlife, mappo, group=c4" in table and "### wildlife, mappo, group=d4" in table
    # two runs that would share a row keep apart, named by their folders
    for r in runs:
        r["facet"] = ""
    names = {r["variant"] for r in stats.disambiguate(runs)}
    assert "none (c4-none)" in names and "pse (d4-pse)" in names


def test_a_field_an_older_run_lacks_counts_at_its_default(tmp_path):
    """A run saved before ``env.obs`` existed is compared with today's default (``obs=full``)
    run, and kept apart from an ``obs=egocentric`` one."""
    for name, mode, obs in (
        ("old", "none", None),
        ("new", "pse", "full"),
        ("ego", "pse", "egocentric"),
    ):
        fake_run(tmp_path / "runs" / name, mode, [1.0, 1.2])
        conf_path = tmp_path / "runs" / name / "config.yaml"
        conf = yaml.safe_load(conf_path.read_text())
        conf["env"].pop("obs", None)
        if obs is not None:
            conf["env"]["obs"] = obs
        conf_path.write_text(yaml.safe_dump(conf))
    facet = {r["name"]: r["facet"] for r in stats.load_runs([tmp_path / "runs"])}
    assert facet["old"] == facet["new"] == "obs=full" and facet["ego"] == "obs=egocentric"


def test_a_noise_mean_axis_is_a_facet_not_the_level(tmp_path):
    """An MPE sweep over ``env.noise`` and ``env.noise_mean``: the mean is a facet (its name starts
    like the level's, which must not hide it), so each facet's ``none`` is its baseline."""
    for mean in (None, 0.0):
        for mode in ("none", "pse"):
            path = tmp_path / "runs" / f"{mean}-{mode}"
            fake_run(path, mode, [1.0, 1.2] if mode == "none" else [2.0, 2.2])
            conf = yaml.safe_load((path / "config.yaml").read_text())
            conf["env"]["noise_mean"] = mean
            (path / "config.yaml").write_text(yaml.safe_dump(conf))
    runs = stats.load_runs([tmp_path / "runs"])
    assert sorted({r["facet"] for r in runs}) == ["noise_mean=0.0", "noise_mean=None"]
    _, cells = stats.analyse(runs)
    assert len([c for c in cells if "diff" in c]) == 2


def test_a_folder_without_metrics_is_one_line(tmp_path, capsys):
    fake_run(tmp_path / "runs" / "a", "none", [1.0, 1.1])
    (tmp_path / "runs" / "a" / "metrics.csv").unlink()  # and not a cell of a kept sweep either
    assert stats.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    assert "no metrics.csv rows, and is not a cell of a kept sweep" in capsys.readouterr().err


def test_a_baseline_no_run_has_is_one_line(tmp_path, capsys):
    fake_run(tmp_path / "runs" / "a", "none", [1.0, 1.1])
    fake_run(tmp_path / "runs" / "b", "pse", [1.2, 1.3])
    assert (
        stats.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--baseline", "da"])
        == 2
    )
    assert "--baseline da is not a variant of these runs (none, pse)" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_task_metric_read_from_the_summary():
    assert stats.task_metric({"task_metric": "final_distance", "final": {}}) == "final_distance"
    assert stats.task_metric({"task_metric": None, "final": {"episode_return": {}}}) is None
    older = {
        "final": {"episode_return": {}, "capture": {}, "episode_length": {}}
    }  # before it was named
    assert stats.task_metric(older) == "capture"
    assert stats.task_metric({"final": {"episode_return": {}}}) is None


def test_eval_table_intervals_and_differences(tmp_path):
    import json

    runs = []
    for variant_name, returns in (("pse", [4.0, 5.0, 6.0]), ("none", [1.0, 2.0, 3.0])):
        path = tmp_path / variant_name
        (path / "eval").mkdir(parents=True)
        record = {
            "policy": "greedy",
            "episodes_per_seed": 4,
            "per_seed": {"episode_return": returns, "episode_length": [10.0] * 3},
        }
        (path / "eval" / "greedy-episodes4-seed0.json").write_text(json.dumps(record))
        runs.append(
            {
                "env": "wildlife",
                "alg": "mappo",
                "facet": "",
                "level": 0.0,
                "variant": variant_name,
                "path": path,
            }
        )
    runs.append({**runs[0], "level": 3.0, "path": tmp_path / "not-evaluated"})  # no file: left out
    table = stats.eval_table(runs, "greedy-episodes4-seed0")
    rows = [ln for ln in table.splitlines() if ln.startswith("| 0 ")]
    # none first; mean 2 with t(2) = 4.303 * 1/sqrt(3); difference +3, Welch df 4: 2.776 * sqrt(2/3)
    assert rows[0] == "| 0 | episode_return | `none` | 3 | 2.000 [-0.484, 4.484] | — |"
    assert rows[1] == (
        "| 0 | episode_return | `pse` | 3 | 5.000 [2.516, 7.484] | +3.000 [+0.733, +5.267] |"
    )
    assert (
        len(rows) == 2 and "\n| 3 |" not in table
    )  # episode_length is not a row; level 3 has no file
    assert stats.eval_table(runs, "greedy-episodes9-seed0") is None


def test_vary_compares_the_values_of_one_field(tmp_path, capsys):
    """``--vary alg.explore_std``: two settings of one field are variants of one table, with the
    difference to ``--baseline``; without it they are facets, never compared."""
    for name, std, finals in [("narrow", 0.1, [1.0, 1.1, 0.9]), ("wide", 0.3, [2.0, 2.1, 1.9])]:
        fake_run(tmp_path / "runs" / name, "none", finals)
        conf_path = tmp_path / "runs" / name / "config.yaml"
        conf = yaml.safe_load(conf_path.read_text())
        conf["alg"]["explore_std"] = std
        conf_path.write_text(yaml.safe_dump(conf))
    assert sorted(r["facet"] for r in stats.load_runs([tmp_path / "runs"])) == [
        "explore_std=0.1",
        "explore_std=0.3",
    ]
    out = tmp_path / "out"
    argv = [
        str(tmp_path / "runs"),
        "--out",
        str(out),
        "--vary",
        "alg.explore_std",
        "--baseline",
        "none-explore_std0.1",
    ]
    assert stats.main(argv) == 0
    table = (out / "table.md").read_text()
    lines = {ln.split("|")[2].strip(): ln for ln in table.splitlines() if ln.startswith("| 0 ")}
    assert (
        set(lines) == {"`none-explore_std0.1`", "`none-explore_std0.3`"}
        and table.count("### ") == 1
    )
    assert (
        "+1.000" in lines["`none-explore_std0.3`"]
        and "includes 0" not in lines["`none-explore_std0.3`"]
    )
    assert (
        stats.main([str(tmp_path / "runs"), "--out", str(tmp_path / "o2"), "--vary", "alg.nope"])
        == 2
    )
    assert "--vary alg.nope" in capsys.readouterr().err


def test_stats_refuses_to_write_into_a_sweep_folder(tmp_path, capsys):
    """A sweep folder's cells.csv and table.md are the sweep's own (with its swept columns):
    ``--out`` there is refused in one line and nothing is rewritten."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.yaml").write_text("argv: []\n")
    (sweep / "table.md").write_text("the sweep's\n")
    assert stats.main([str(tmp_path), "--out", str(sweep)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a sweep folder" in err[0] and "metrics" in err[0], err
    assert (sweep / "table.md").read_text() == "the sweep's\n"


def test_curves_of_many_levels_stay_a_readable_figure(tmp_path):
    """200 levels drew a 72,000-pixel-wide curves.png (50 here): at most CURVE_COLUMNS panels a
    row and CURVE_LEVELS levels, evenly spaced."""
    from PIL import Image

    for level in range(50):
        fake_run(tmp_path / f"r{level}", "none", [1.0, 1.1], level=float(level), updates=3)
    runs = stats.load_runs([tmp_path])
    stats.plot_level_curves(runs, tmp_path / "curves.png")
    with Image.open(tmp_path / "curves.png") as im:
        width, height = im.size
    assert width <= 3.6 * 100 * stats.CURVE_COLUMNS + 10, width
    assert height <= 3.0 * 100 * -(-stats.CURVE_LEVELS // stats.CURVE_COLUMNS) + 10, height


def test_a_run_starved_of_cpu_is_marked_as_shared_though_the_load_is_low():
    """A sweep at ``nice 10`` under foreground work: a load average near the cores, but
    stretches of chunks that got a tenth of the CPU. ``cpu_share`` finds the starved time and
    ``shared_machine`` marks the run; an even run is not marked."""
    from pse_jax.fit import ChunkLoads
    from pse_jax.run_summary import cpu_share

    loads = ChunkLoads()
    for _ in range(16):
        loads.add(1.0, 1.8)  # 1.8 CPU seconds a second: both cores mostly busy
    for _ in range(2):
        loads.add(10.0, 1.8)  # the same work in ten times the time: starved
    share = cpu_share(loads)
    assert share["cpu_per_second_median"] == pytest.approx(1.8)
    assert share["starved_time_share"] == pytest.approx(20.0 / 36.0)
    calm = {"mean": 2.1, "max": 2.4, "cores": 2}
    assert stats.shared_machine({"load_average_1m": calm, "cpu_share": share})
    even = ChunkLoads()
    for _ in range(18):
        even.add(1.0, 1.8)
    assert not stats.shared_machine({"load_average_1m": calm, "cpu_share": cpu_share(even)})
    assert not stats.shared_machine({"load_average_1m": calm})  # a run made before cpu_share
