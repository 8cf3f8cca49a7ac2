"""Studies: grid parsing and refusals, the cross product and its seeds, results/summary/curves against
train_many computed by hand, the figures (decoded), the recording read back, and rltab plot."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from matplotlib.image import imread
from rerun.chunk import RrdReader
from scipy import stats

from rltab import planning
from rltab.cli import main
from rltab.config import data_key, load_config
from rltab.engine.many import train_many
from rltab.errors import ConfigError
from rltab.grid import merge_grids, parse_values
from rltab.model import from_env
from rltab.plots import DPI, SIZE
from rltab.runner.sweep import run_sweep
from rltab.scaleout import MapInterrupted, cancel_queued
from rltab.study import describe, metric_bounds, stable_from

ROOT = Path(__file__).resolve().parent.parent
FROZEN = str(ROOT / "configs" / "frozenlake.yaml")
GRID3 = str(ROOT / "configs" / "grid3_qlearning.yaml")
SMALL = ["train.episodes=200"]


# ----------------------------------------------------------------------------------------------- parsing
@pytest.mark.parametrize(
    ("spec", "values"),
    [
        ("sarsa,q_learning", ["sarsa", "q_learning"]),
        ("0.5", [0.5]),
        ("1e-3,true,null_not", [0.001, True, "null_not"]),
        ("[1,-1,0],[1,0,0]", [[1, -1, 0], [1, 0, 0]]),
        ("0.1:1.0:10", [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]),
        ("100:1000:4", [100, 400, 700, 1000]),
        ("0:1:3", [0.0, 0.5, 1.0]),
        ("log:0.001:1:4", [0.001, 0.01, 0.1, 1.0]),
        ("log:1:1000:4", [1, 10, 100, 1000]),
        ([0.9, 0.99], [0.9, 0.99]),
    ],
)
def test_grid_values_every_form(spec, values):
    assert parse_values(spec) == values


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("", "no values"),
        ("1,,2", "cannot read"),
        ("1,1", "given twice"),
        ("0.1:1:1", "COUNT must be an integer >= 2"),
        ("0.1:1:2.5", "COUNT must be an integer >= 2"),
        ("0.1:1.0", "a range is START:STOP:COUNT, e.g. 0.1:1.0:10"),  # the count forgotten
        ("1:2:3:4", "a range is START:STOP:COUNT"),
        ("log:1:10", "log:START:STOP:COUNT"),
        ("log:a:10:3", "log:START:STOP:COUNT"),
        ("log:0:1:3", "START and STOP > 0"),
        (5, "allowed: a list of values"),
        ([], "an empty value"),
    ],
)
def test_grid_values_refusals(spec, message):
    from rltab.grid import GridError

    with pytest.raises(GridError, match=message):
        parse_values(spec)


@pytest.mark.parametrize(
    ("options", "key", "message"),
    [
        (["algo.learning_rate"], "", "expected KEY=VALUES"),
        (["=1,2"], "", "expected KEY=VALUES"),
        (["algo.lr=0.1,0.2"], "algo.lr", "unknown key 'lr'"),
        (["algo.name="], "algo.name", "no values"),
        (["sweep.seeds=1,2"], "sweep.seeds", "the sweep section itself"),
        (["algo.gamma=0.9", "algo.gamma=0.5"], "algo.gamma", "given twice"),
        (["baseline.gamma=0.9", "solve.gamma=0.5"], "solve.gamma", "given twice"),
    ],
)
def test_grid_option_refusals(options, key, message):
    with pytest.raises(ConfigError, match=message) as caught:
        merge_grids(None, options, "c.yaml")
    assert caught.value.key == key and "\n" not in str(caught.value)


def test_cli_grid_merges_with_the_config_grid():
    grid = merge_grids(
        {"algo.name": ["sarsa", "q_learning"], "algo.gamma": "0.5:1:2"},
        ["algo.name=double_q", "baseline.gamma=0.9"],
        "",
    )
    assert grid == {"algo.name": ["double_q"], "algo.gamma": [0.5, 1.0], "solve.gamma": [0.9]}


@pytest.mark.parametrize(
    ("section", "key", "message"),
    [
        ("sweep: {grid: {}}", "sweep.grid", "an empty grid"),
        ("sweep: {grid: {algo.lr: [1, 2]}}", "sweep.grid", "unknown key 'lr'"),
        ("sweep: {grid: {algo.learning_rate: 7}}", "sweep.grid", "allowed: a list of values"),
        ("sweep: {grid: {algo.learning_rate: 'log:0:1:3'}}", "sweep.grid", "START and STOP > 0"),
        ("sweep: {seeds: 0}", "sweep.seeds", r"allowed: an integer in \[1, "),
        ("sweep: {grids: {}}", "sweep.grids", r"unknown key \(did you mean grid\?\); allowed: grid, seeds, metric"),
    ],
)
def test_sweep_section_is_validated(tmp_path, section, key, message):
    path = tmp_path / "c.yaml"
    path.write_text(f"env: {{id: FrozenLake-v1}}\ntrain: {{episodes: 10}}\n{section}\n")
    with pytest.raises(ConfigError, match=message) as caught:
        load_config(path)
    assert caught.value.key == key


@pytest.mark.parametrize(
    ("args", "key"),
    [
        (["--grid", "algo.learning_rate=0.5,2"], "algo.learning_rate"),  # refused at its grid point
        (["--grid", "algo.name=sarsa,tabu"], "algo.name"),
        (["--grid", "algo.learning_rate=log:0:1:3"], "algo.learning_rate"),
        (["--grid", "train.timesteps=100,200"], "train.timesteps"),
        (["--grid", "env.kwargs.fickle_passenger=true", "--set", "algo.engine=compiled"], "algo.engine"),
        (["--grid", "algo.gamma=0.9,0.5", "--set", "algo.gamma=0.9"], "algo.gamma"),
        (["--grid", "algo.gamma=0.9", "--seeds", "0"], "--seeds"),
        (["--grid", "algo.gamma=0.9", "--workers", "0"], "--workers"),
    ],
)
def test_refusals_are_one_line_and_leave_no_run_directory(tmp_path, capsys, args, key):
    out = tmp_path / "never"
    config = str(ROOT / "configs" / ("taxi.yaml" if "fickle" in args[1] else "frozenlake.yaml"))
    assert main(["sweep", config, *args, "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and key in error and "Traceback" not in error
    assert not out.exists()


def test_env_kwargs_with_keys_of_mixed_types_get_the_envs_own_one_line_error(tmp_path, capsys):
    """A mapping keyed by both text and numbers cannot be sorted: the sweep's caches must still key it."""
    path = tmp_path / "mixed.yaml"
    path.write_text(
        "env:\n  id: rltab/GridWorld-v0\n  kwargs: {layout: ['S.G'], rewards: {G: 10, 1: 0}}\ntrain: {episodes: 10}\n"
    )
    assert main(["sweep", str(path), "--seeds", "2", "--out", str(tmp_path / "never")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "rewards has unknown cell types [1]" in error, error
    assert not (tmp_path / "never").exists()


def test_data_key_is_stable_and_keeps_key_types_apart():
    assert data_key({"b": 1, 1: {"x": 2, 3: [4]}}) == data_key({1: {3: [4], "x": 2}, "b": 1})
    assert data_key({1: 0}) != data_key({"1": 0})
    assert data_key({"a": 1}) != data_key({"a": 2})


def test_a_solve_sweep_config_is_pointed_at_rltab_solve(tmp_path, capsys):
    config = str(ROOT / "configs" / "grid3_gamma_sweep.yaml")
    assert main(["sweep", config, "--out", str(tmp_path / "never")]) == 2
    error = capsys.readouterr().err
    assert (
        error
        == f"rltab: error: {config}: train: missing: rltab sweep trains; solve.sweep runs with rltab solve {config}\n"
    )
    assert not (tmp_path / "never").exists()


def test_a_grid_of_envs_with_and_without_goals_is_refused(tmp_path, capsys):
    """exact_success would exist for some points only (the run once crashed after training them all)."""
    path = tmp_path / "mixed.yaml"
    mdp = "P: [[[1, 0, 0], [1, 0, 0], [0, 0, 1]], [[1, 0, 0], [0, 0, 1], [0, 0, 1]]], R: [0, 0, 1], start: 1"
    path.write_text(
        f"env: {{id: rltab/MDP-v0, kwargs: {{{mdp}, terminal: [0, 2], time_limit: 10}}}}\ntrain: {{episodes: 20}}\n"
    )
    out = tmp_path / "never"
    assert main(["sweep", str(path), "--seeds", "2", "--grid", "env.kwargs.goal=[2],[]", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "sweep.grid: its points mix envs with goal states and envs without" in error
    assert not out.exists()


def test_a_refused_grid_point_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"grid point algo.name=sarsa, algo.learning_rate=2") as caught:
        run_sweep(FROZEN, SMALL, 2, str(tmp_path / "x"), grid_options=["algo.name=sarsa", "algo.learning_rate=2"])
    assert caught.value.key == "algo.learning_rate" and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------------------------- results
def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A 2 × 2 grid, 3 seeds each, on slippery FrozenLake (200 episodes), with plots and recording."""
    out = tmp_path_factory.mktemp("study") / "run"
    grid = ["algo.learning_rate=0.1,0.5", "algo.name=q_learning,sarsa"]
    run_sweep(FROZEN, [*SMALL, "train.seed=7"], 3, str(out), grid_options=grid, plots=True)
    return out


def test_results_rows_are_the_cross_product_with_its_seeds(study):
    rows = read_csv(study / "results.csv")
    assert list(rows[0])[:4] == ["point", "algo.learning_rate", "algo.name", "seed"]
    combos = [(r["algo.learning_rate"], r["algo.name"], r["seed"]) for r in rows]
    assert combos == [(a, n, s) for a in ("0.1", "0.5") for n in ("q_learning", "sarsa") for s in ("7", "8", "9")]
    assert {r["engine"] for r in rows} == {"compiled"}


def test_results_and_summary_match_train_many_by_hand(study):
    rows = read_csv(study / "results.csv")
    summary = json.loads((study / "summary.json").read_text())
    curves = read_csv(study / "curves.csv")
    config = load_config(FROZEN, [*SMALL, "algo.learning_rate=0.5", "algo.name=sarsa"])
    result = train_many(config, [7, 8, 9], 1, "x", 10)  # 200 episodes / 20 curve points
    mine = [r for r in rows if r["algo.learning_rate"] == "0.5" and r["algo.name"] == "sarsa"]
    np.testing.assert_array_equal([float(r["exact_success"]) for r in mine], result.exact_success)
    np.testing.assert_array_equal([float(r["exact_return"]) for r in mine], result.exact_return)
    train_return = [r.mean() for r in result.episode_returns]
    np.testing.assert_allclose([float(r["train_return"]) for r in mine], train_return, rtol=1e-12)
    np.testing.assert_allclose(
        [float(r["train_return_last100"]) for r in mine], [r[-100:].mean() for r in result.episode_returns], rtol=1e-12
    )
    settled = stable_from(result.checkpoint_success, result.checkpoints)
    assert [float(r["settled_episode"]) for r in mine] == settled.tolist()
    assert [int(r["steps"]) for r in mine] == result.timesteps.tolist()
    model = result.model
    solution = planning.value_iteration(model, 0.99, 1e-6, 100_000)
    optimal = [
        all(
            solution.q_values[s, policy[s]] >= solution.values[s] - 1e-6
            for s in np.flatnonzero(planning.reachable(model, policy))
        )
        for policy in result.policies
    ]
    assert [r["optimal_policy"] for r in mine] == [str(float(o)) for o in optimal]

    point = next(p for p in summary["points"] if p["values"] == {"algo.learning_rate": 0.5, "algo.name": "sarsa"})
    assert summary["ci"].startswith("Student t") and summary["seeds_per_point"] == 3
    assert point["seeds"] == [7, 8, 9]
    success = point["metrics"]["exact_success"]
    half = stats.t.ppf(0.975, 2) * result.exact_success.std(ddof=1) / np.sqrt(3)
    assert success["mean"] == pytest.approx(result.exact_success.mean(), abs=1e-15)
    assert success["std"] == pytest.approx(result.exact_success.std(ddof=1), abs=1e-15)
    assert success["median"] == pytest.approx(np.median(result.exact_success), abs=1e-15)
    interval = np.clip([result.exact_success.mean() - half, result.exact_success.mean() + half], 0.0, 1.0)
    assert success["ci95"] == pytest.approx(interval.tolist()) and interval[0] == 0.0  # t reaches below 0 here
    assert point["optimal_success_rate"] == pytest.approx(0.7442, abs=5e-5)

    exact = [r for r in curves if r["point"] == str(point["point"]) and r["curve"] == "exact_success"]
    assert [int(r["episode"]) for r in exact] == result.checkpoints.tolist() == point["curve_episodes"]
    np.testing.assert_allclose([float(r["mean"]) for r in exact], result.checkpoint_success.mean(axis=0))
    np.testing.assert_allclose(point["curves"]["exact_success"]["mean"], result.checkpoint_success.mean(axis=0))
    windows = [r for r in curves if r["point"] == str(point["point"]) and r["curve"] == "train_return"]
    first = np.mean([r[:10].mean() for r in result.episode_returns])  # episodes 1..10 of each seed
    assert float(windows[0]["mean"]) == pytest.approx(first)


def test_same_seeds_give_the_same_rows_as_a_grid_or_point_by_point(study, tmp_path):
    single = tmp_path / "single"
    run_sweep(FROZEN, [*SMALL, "train.seed=7", "algo.learning_rate=0.1", "algo.name=sarsa"], 3, str(single),
              plots=False)  # fmt: skip
    grid_rows = [
        r for r in read_csv(study / "results.csv") if r["algo.learning_rate"] == "0.1" and r["algo.name"] == "sarsa"
    ]
    single_rows = read_csv(single / "results.csv")
    metrics = ["seed", "exact_success", "exact_return", "train_return", "settled_episode", "steps"]
    assert [[r[m] for m in metrics] for r in single_rows] == [[r[m] for m in metrics] for r in grid_rows]
    assert not (single / "study.png").exists()


def test_the_table_fits_a_terminal_and_names_the_metrics_it_leaves_out(study, capsys):
    from rltab.runner.sweep import print_table

    summary = json.loads((study / "summary.json").read_text())
    print_table(summary, summary["grid"], width=100)
    lines = capsys.readouterr().out.splitlines()
    table = lines[lines.index(next(line for line in lines if line.startswith("algo.learning_rate"))) :][:-1]
    assert len(table) == 5 and all(len(line) <= 100 for line in table)  # the header and the four points
    shown = table[0].split()[2:]  # after the grid's two keys
    assert shown[0] == "exact_success" and 1 <= len(shown) < len(summary["metrics"])
    assert lines[-1] == f"(more in results.csv and summary.json: {', '.join(list(summary['metrics'])[len(shown) :])})"
    print_table(summary, summary["grid"])  # a pipe or a file: every metric
    assert capsys.readouterr().out.splitlines()[3].split()[2:] == list(summary["metrics"])


def test_the_table_sorts_a_mean_of_zero_as_a_number(study, capsys):
    from rltab.runner.sweep import print_table

    summary = json.loads((study / "summary.json").read_text())
    for point, mean in zip(summary["points"], [-1.0, 0.0, -2.0, None]):  # returns never above 0; one missing
        point["metrics"][summary["metric"]]["mean"] = mean
    print_table(summary, summary["grid"])
    rows = capsys.readouterr().out.splitlines()[4:]
    labels = [point["values"] for point in summary["points"]]
    assert [row.split()[:2] for row in rows] == [[str(v) for v in labels[i].values()] for i in (1, 0, 2, 3)]


def test_the_table_is_sorted_by_the_primary_metric(tmp_path, capsys):
    run_sweep(FROZEN, SMALL, 2, str(tmp_path / "t"), grid_options=["algo.learning_rate=0.01,0.5"], plots=False)
    lines = capsys.readouterr().out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("algo.learning_rate"))
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    means = {p["values"]["algo.learning_rate"]: p["metrics"]["exact_success"]["mean"] for p in summary["points"]}
    best = max(means, key=means.get)
    assert lines[header + 1].split()[0] == str(best) and summary["metric"] == "exact_success"


def test_points_that_need_the_python_engine_still_run(tmp_path):
    out = tmp_path / "py"
    run_sweep(GRID3, ["train.episodes=20"], 2, str(out), grid_options=["algo.engine=python,compiled"], plots=False)
    rows = read_csv(out / "results.csv")
    assert [r["engine"] for r in rows] == ["python", "python", "compiled", "compiled"]
    from rltab.runner.train import run_train

    run_train(GRID3, ["train.episodes=20", "algo.engine=python", "train.seed=1"], str(tmp_path / "t"), rerun=False)
    trained = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert float(rows[1]["exact_return"]) == trained["exact_return"]
    assert int(rows[1]["steps"]) == trained["timesteps"]


# ----------------------------------------------------------------------------------------------- pictures
def assert_picture(path: Path, width: int, height: int) -> None:
    image = imread(path)
    assert image.shape[:2] == (height, width)
    ink = (image[..., :3] < 0.9).any(axis=2).mean()  # share of pixels that are not (near) white
    assert 0.02 < ink < 0.6, ink
    assert len(np.unique(image[..., :3].reshape(-1, 3), axis=0)) > 50  # lines, bands, text: not a flat image


def test_study_and_curves_pictures(study):
    assert_picture(study / "study.png", round(SIZE[0] * DPI), round(SIZE[1] * DPI))
    image = imread(study / "curves.png")
    assert image.shape[0] >= SIZE[1] * DPI * 0.79 and image.shape[1] >= SIZE[0] * DPI
    assert_picture(study / "curves.png", image.shape[1], image.shape[0])


def test_a_grid_of_one_numeric_key_is_plotted_as_one_line(tmp_path):
    """The --help example: one key swept over a range, no other key (the figure once failed with IndexError)."""
    out = tmp_path / "run"
    run_sweep(FROZEN, SMALL, 2, str(out), grid_options=["algo.learning_rate=0.1:0.5:3"], plots=True)
    assert_picture(out / "study.png", round(SIZE[0] * DPI), round(SIZE[1] * DPI))
    assert (out / "curves.png").exists() and (out / "recording.rrd").exists()


@pytest.mark.parametrize("args", [["--no-rerun"], ["--set", "logging.rerun=false"]], ids=["flag", "config"])
def test_a_sweep_without_rerun_writes_its_plots_but_no_recording(tmp_path, capsys, args):
    out = tmp_path / "run"
    argv = ["sweep", FROZEN, "--set", SMALL[0], "--seeds", "2", "--grid", "algo.learning_rate=0.1,0.5"]
    assert main([*argv, "--out", str(out), *args]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "config.yaml", "curves.csv", "curves.png", "results.csv", "study.png", "summary.json"
    ]  # fmt: skip
    assert "\nPlots written in " in capsys.readouterr().out


def test_intervals_are_clipped_to_what_the_metric_can_be():
    seeds = np.array([[0.0, 0.9], [0.05, 1.0], [0.1, 1.0]])  # three seeds at two checkpoints
    half = stats.t.ppf(0.975, 2) * seeds.std(axis=0, ddof=1) / np.sqrt(3)
    rate = describe(seeds, bounds=(0.0, 1.0))
    np.testing.assert_allclose(rate["low"], [0.0, seeds[:, 1].mean() - half[1]])  # t reaches below 0 ...
    np.testing.assert_allclose(rate["high"], [seeds[:, 0].mean() + half[0], 1.0])  # ... and above 1
    free = describe(seeds)
    np.testing.assert_allclose(free["low"], seeds.mean(axis=0) - half)
    np.testing.assert_allclose(free["high"], seeds.mean(axis=0) + half)


def test_returns_are_bounded_by_the_sign_of_the_rewards_and_the_one_reward_that_ends_an_episode():
    cliff = metric_bounds(from_env(gym.make("CliffWalking-v1")))  # every reward is -1 or -100
    lake = metric_bounds(from_env(gym.make("FrozenLake-v1")))  # 0, or 1 on the step that ends at the goal
    taxi = metric_bounds(from_env(gym.make("Taxi-v4")))  # -1 or -10 a step, +20 on the drop-off that ends it
    assert cliff["exact_return"] == cliff["train_return"] == (-np.inf, 0.0)
    assert lake["train_return_last100"] == (0.0, 1.0) and lake["exact_success"] == (0.0, 1.0)
    assert taxi["train_return"] == (-np.inf, 20.0)
    paid = metric_bounds(from_env(gym.make("rltab/GridWorld-v0", layout=["S.G"], step_reward=0.5)))  # each step
    assert paid["train_return"] == (0.0, np.inf)


# ----------------------------------------------------------------------------------------------- recording
def test_recording_holds_every_curve_and_a_whole_run_blueprint_at_the_end(study):
    path = study / "recording.rrd"
    summary = json.loads((path.parent / "summary.json").read_text())
    reader = RrdReader(path)
    found: dict[str, list] = {}
    for chunk in reader.store().stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names:
            found[chunk.entity_path] = list(zip(batch.column("episode").to_pylist(),
                                                batch.column("Scalars:scalars").to_pylist()))  # fmt: skip
    curves = ("exact_success", "exact_return", "train_return")
    assert set(found) == {f"/study/{c}/p{p:03d}" for c in curves for p in range(4)}
    point = summary["points"][3]
    rows = found["/study/exact_success/p003"]
    assert [episode for episode, _ in rows] == point["curve_episodes"]
    stats_ = point["curves"]["exact_success"]
    np.testing.assert_allclose([v for _, v in rows], np.stack([stats_["mean"], stats_["low"], stats_["high"]], 1))
    entities = {chunk.entity_path for chunk in reader.store().stream()}
    assert {"/summary", "/config"} <= entities

    blueprint = reader.store(store=reader.blueprints()[0])
    views, ranges, panel = {}, [], {}
    for chunk in blueprint.stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "ViewBlueprint:class_identifier" in names:
            views[batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]] = (
                batch.column("ViewBlueprint:class_identifier").to_pylist()[-1][0],
                batch.column("ViewBlueprint:space_origin").to_pylist()[-1][0],
            )
        if "VisibleTimeRanges:ranges" in names:
            ranges.extend(batch.column("VisibleTimeRanges:ranges").to_pylist()[-1])
        for name in ("TimePanelBlueprint:play_state", "TimePanelBlueprint:timeline"):
            if name in names:
                panel[name] = batch.column(name).to_pylist()[-1][0]
    assert views == {
        "Exact success of the greedy policy": ("TimeSeries", "/study/exact_success"),
        "Exact return of the greedy policy": ("TimeSeries", "/study/exact_return"),
        "Return while training": ("TimeSeries", "/study/train_return"),
        "Summary": ("TextDocument", "/summary"),
        "Config": ("TextDocument", "/config"),
    }
    assert len(ranges) == 3 and all(r["timeline"] == "episode" for r in ranges)
    assert all(r["range"]["start"] is None and r["range"]["end"] is None for r in ranges)  # unbounded: whole run
    assert panel == {"TimePanelBlueprint:play_state": 3, "TimePanelBlueprint:timeline": "episode"}  # 3: following


# ----------------------------------------------------------------------------------------------- rltab plot
def test_plot_compares_two_runs_and_a_sweep(study, tmp_path, capsys, monkeypatch):
    from rltab.runner.train import run_train

    for name in ("q", "s"):
        overrides = ["train.episodes=200", "eval.every=50", f"algo.name={'sarsa' if name == 's' else 'q_learning'}"]
        run_train(FROZEN, overrides, str(tmp_path / name), rerun=False, quiet=True)
    out = tmp_path / "cmp.png"
    assert main(["plot", str(tmp_path / "q"), str(tmp_path / "s"), str(study), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith(f"Plot saved to {out}")
    image = imread(out)
    assert_picture(out, image.shape[1], image.shape[0])
    assert main(["plot", str(tmp_path / "q"), "--metric", "train_return", "--out", str(tmp_path / "r.png")]) == 0
    assert main(["plot", str(tmp_path / "q"), "--out", str(out)]) == 2  # never overwrites
    capsys.readouterr()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert main(["plot", str(tmp_path / "q")]) == 0  # by default beside the run, not in the working directory
    (default,) = tmp_path.glob("plot-*.png")
    assert capsys.readouterr().out.strip().endswith(f"Plot saved to {default}")
    assert not any((tmp_path / "elsewhere").iterdir())
    assert main(["plot", str(tmp_path / "q"), str(ROOT / "configs")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "configs: not an rltab run directory" in error
    missing = tmp_path / "no_such_dir" / "p.png"
    assert main(["plot", str(tmp_path / "q"), "--out", str(missing)]) == 2
    error = capsys.readouterr().err
    assert error == f"rltab: error: --out {missing}: cannot create the figure (No such file or directory)\n"
    assert not missing.parent.exists()


def test_two_plots_at_once_never_write_one_file(tmp_path, monkeypatch):
    """The second plot starts while the first is drawing, in the same second: each gets a file of its own."""
    import rltab.plots
    from rltab.runner.plot import run_plot
    from rltab.runner.train import run_train

    run_train(FROZEN, ["train.episodes=100", "eval.every=50"], str(tmp_path / "q"), rerun=False, quiet=True)
    monkeypatch.setattr("rltab.runner.plot.time.strftime", lambda _: "20261225-000000")
    draw, written = rltab.plots.curves_figure, []

    def first_draws_while_a_second_plot_runs(*args, **kwargs):
        written.append(args[2])
        if len(written) == 1:
            written.append(run_plot([str(tmp_path / "q")], None, None))
        draw(*args, **kwargs)

    monkeypatch.setattr(rltab.plots, "curves_figure", first_draws_while_a_second_plot_runs)
    first = run_plot([str(tmp_path / "q")], None, None)
    assert first == tmp_path / "plot-20261225-000000.png"
    assert written[1:] == [tmp_path / "plot-20261225-000000-2.png"] * 2
    assert all(imread(path).shape[0] > 100 for path in (first, written[1]))


def test_curve_panels_are_titled_by_what_their_values_are():
    from rltab.plots import sweep_series

    grid = {"algo.learning_rate": [0.1, 0.5], "algo.name": ["sarsa"], "train.episodes": [100, 10000]}
    curve = {"exact_success": {"mean": [0.5], "low": [0.4], "high": [0.6]}}
    points = [
        {"values": {"algo.learning_rate": lr, "algo.name": "sarsa", "train.episodes": n}, "label": "", "curves": curve,
         "curve_episodes": [n]}
        for n in (100, 10000) for lr in (0.1, 0.5)
    ]  # fmt: skip
    lines = sweep_series(points, grid, "exact_success")
    assert [line.group for line in lines] == ["sarsa, episodes=100"] * 2 + ["sarsa, episodes=10000"] * 2
    assert [line.shade_label for line in lines] == ["0.1", "0.5"] * 2
    twice = {"algo.learning_rate": [0.1], "train.episodes": [100], "eval.episodes": [10]}
    point = {**points[0], "values": {"algo.learning_rate": 0.1, "train.episodes": 100, "eval.episodes": 10}}
    assert sweep_series([point], twice, "exact_success")[0].group == "train.episodes=100, eval.episodes=10"


def test_an_interrupted_sweep_waits_for_running_points_and_keeps_what_finished():
    """What ``threaded_map`` hands on when interrupted (the signal itself: test_hardening, in a real process): a
    point done before, one still running, one that fails meanwhile and one cancelled while queued."""
    import threading
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    release, both_running = threading.Event(), threading.Barrier(3, timeout=60)  # points 1, 2 and this test

    def point(index: int) -> SimpleNamespace:
        if index in (1, 2):
            both_running.wait()
            assert release.wait(60)
        if index == 2:
            raise ValueError("boom")
        return SimpleNamespace(index=index)

    pool = ThreadPoolExecutor(max_workers=2)
    futures = [pool.submit(point, 0)]
    futures[0].result()
    futures += [pool.submit(point, i) for i in (1, 2, 3)]  # 1 and 2 take both workers; 3 waits in the queue
    both_running.wait()
    stop = MapInterrupted([[future] for future in futures], lambda parts: parts[0], set(cancel_queued(futures)))
    assert stop.running == 2
    release.set()
    assert [r.index for r in stop.finish()] == [0, 1] and futures[3].cancelled()
    assert [str(e) for e in stop.failed] == ["boom"]
    pool.shutdown()


def test_a_map_interrupted_after_its_first_point_keeps_whole_points_only():
    """``chunked_map`` on threads, each point in two pieces, Ctrl-C as the first point is reported: that point
    is kept whole, the running pieces finish, a point only partly run is not kept, and queued pieces never start."""
    import threading

    from rltab.scaleout import LocalExecutor, chunked_map

    started, gate = [], threading.Event()

    def piece(job: tuple[int, int]) -> tuple[int, int]:
        started.append(job)
        if job[0] > 0:
            assert gate.wait(60)
        return job

    def report(result: list[tuple[int, int]], done: int, total: int) -> None:
        assert (result, done, total) == ([(0, 0), (0, 1)], 1, 3)
        raise KeyboardInterrupt  # as a Ctrl-C arriving right after the first point's line

    executor = LocalExecutor(slots=2)
    map_fn = chunked_map(executor, lambda job, parts: [(job, i) for i in range(2)], list, report)
    with pytest.raises(MapInterrupted) as caught:
        map_fn(piece, [0, 1, 2])
    gate.set()
    assert caught.value.finish() == [[(0, 0), (0, 1)]] and not caught.value.failed
    executor.close()
    assert len(started) < 6  # the third point's pieces were cancelled before they started


def test_an_interrupted_map_keeps_a_job_that_finished_while_it_stopped_and_no_half_submitted_one():
    """What ``stop`` keeps is kept, decided future by future (a job ending during the Ctrl-C is not lost); a
    job whose pieces were only partly handed out when the Ctrl-C came is stopped and not saved."""
    from concurrent.futures import Future

    from rltab.scaleout import run_pieces

    handed_out: list[Future] = []

    def submit(piece: int) -> Future:
        if piece == 3:  # Ctrl-C while the second job's pieces are handed out
            raise KeyboardInterrupt
        future: Future = Future()
        handed_out.append(future)
        return future

    def stop(futures: list[Future]) -> list[Future]:
        assert futures == handed_out  # the second job's first piece too
        for future in futures:  # every piece finishes "during" the Ctrl-C
            future.set_result(futures.index(future))
        return futures

    with pytest.raises(MapInterrupted) as caught:
        run_pieces(submit, [[0, 1], [2, 3]], sum, stop)
    assert caught.value.running == 0 and caught.value.finish() == [1] and not caught.value.failed


@pytest.mark.parametrize(
    ("args", "tail"),
    [
        (  # the grid replaced the mapping the --set was in: the grid point is named, not the override
            ["--set", "env.kwargs.is_slippery=true", "--grid", "env.kwargs={is_slippery: flase}"],
            "env.kwargs.is_slippery: got 'flase'; allowed: true or false "
            "(grid point env.kwargs={'is_slippery': 'flase'})",
        ),
        (["--set", "algo.gamma=0.5", "--grid", "algo.gamma=0.1", "--grid", "algo.gamma=0.2"], None),  # a --grid error
        (  # --seed is applied after --set train.seed, and named as typed
            ["--set", "train.seed=0", "--seed", "4294967290", "--seeds", "100"],
            "train.seed: the seeds 4294967290..4294967389 pass 4294967295 (--seed 4294967290)",
        ),
    ],
)
def test_a_sweep_error_blames_no_override_that_did_not_give_the_value(args, tail):
    from conftest import run_here

    result = run_here("sweep", "configs/frozenlake.yaml", *args, "--no-plots")
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    if tail is None:
        assert result.stderr == "rltab: error: --grid: algo.gamma: given twice (--grid algo.gamma=0.2)\n"
    else:
        assert result.stderr == f"rltab: error: configs/frozenlake.yaml: {tail}\n"
