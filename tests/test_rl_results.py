"""The RL driver and plot: results kept apart per learner and layout, the commands a run gets, --finish-by."""

from __future__ import annotations

import csv
import datetime as dt
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"marvl_example_{name}", REPO / "examples" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def write_rows(path: Path, rows: list[dict]) -> None:
    cols = ("task", "camera", "mode", "algo", "seed", "step", "success_rate", "goal_obs", "layout")
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)


def row(algo: str, step: int, success: float, layout: str = "fixed") -> dict:
    return {"task": "reach", "camera": "default", "mode": "dense", "algo": algo, "seed": 0, "step": step,
            "success_rate": success, "goal_obs": "hidden", "layout": layout}  # fmt: skip


def test_merging_one_learners_run_keeps_anothers_rows_of_the_same_cell(tmp_path):
    rl = load_example("rl_comparison")
    results = tmp_path / "results.csv"
    write_rows(results, [row("sbx-sac", 0, 0.0), row("sbx-sac", 5000, 0.3)])
    args = rl.parse_args(["--tasks", "reach", "--modes", "dense", "--seeds", "0", "--lib", "sb3",
                          "--steps", "5000", "--out", str(tmp_path / "runs"), "--results", str(results)])  # fmt: skip
    run = rl.Run("reach", None, "dense", 0)
    folder = rl.run_dir(args, run)
    folder.mkdir(parents=True)
    (folder / "evals.csv").write_text("step,success_rate\n0,0.1\n5000,0.4\n")
    assert rl.merge_results(args, [run]) == 4  # the SB3 run's 2 rows beside sbx's 2, not instead of them
    with results.open() as f:
        kept = {(r["algo"], r["step"], r["success_rate"]) for r in csv.DictReader(f)}
    assert kept == {("sbx-sac", "0", "0.0"), ("sbx-sac", "5000", "0.3"), ("sb3-sac", "0", "0.1"),
                    ("sb3-sac", "5000", "0.4")}  # fmt: skip
    # both learners' rows reach the budget; the grid skips only its own learner's
    # rows written before the task_reward and backbone columns: dense reads no task reward and encodes no frame
    assert rl.finished_in_results(args) == {("reach", "default", "dense", learner, "0", "fixed", "-", "-")
                                            for learner in ("sbx-sac", "sb3-sac")}  # fmt: skip
    assert rl.result_key(args, run) == ("reach", "default", "dense", "sb3-sac", "0", "fixed", "-", "-")
    assert folder.name.endswith("-s0-fixed")  # named apart from earlier per-episode-layout runs


def test_a_run_on_another_layout_is_not_taken_for_finished(tmp_path):
    # rows of the same cell measured on per-episode layouts (earlier sessions) are another experiment
    rl = load_example("rl_comparison")
    results = tmp_path / "results.csv"
    write_rows(results, [row("sbx-sac", 0, 0.0, "episode"), row("sbx-sac", 5000, 0.3, "episode")])
    args = rl.parse_args(["--tasks", "reach", "--modes", "dense", "--seeds", "0", "--steps", "5000",
                          "--out", str(tmp_path / "runs"), "--results", str(results)])  # fmt: skip
    run = rl.Run("reach", None, "dense", 0)
    assert rl.result_key(args, run) not in rl.finished_in_results(args)
    visible = rl.parse_args(["--goal-observation", "visible", "--steps", "5000", "--results", str(results)])
    assert rl.result_key(visible, run) in rl.finished_in_results(visible)  # goal visible: per-episode layouts
    assert rl.Run("panda-reach", None, "dense", 0).layout("hidden") == "episode"  # Panda keeps Panda-Gym's goals


def test_plot_reads_one_learner_and_refuses_a_mix(tmp_path):
    pytest.importorskip("matplotlib")
    plot = load_example("plot_rl")
    results = tmp_path / "results.csv"
    write_rows(results, [row("sbx-sac", 5000, 0.3), row("sb3-sac", 5000, 0.4)])
    with pytest.raises(SystemExit, match="--algo"):
        plot.read(results)
    assert plot.read(results, "sb3-sac")[("reach", "default")]["dense"][0] == {5000: 0.4}
    with pytest.raises(SystemExit, match="no rows"):
        plot.read(results, "td3")
    write_rows(results, [row("sbx-sac", 5000, 0.3, "fixed"), row("sbx-sac", 5000, 0.0, "episode")])
    with pytest.raises(SystemExit, match="mixes task layouts"):
        plot.read(results)


def test_merge_only_writes_the_rows_of_runs_in_progress(tmp_path):
    rl = load_example("rl_comparison")
    results, out = tmp_path / "results.csv", tmp_path / "runs"
    argv = ["--tasks", "reach", "--modes", "marvl", "--seeds", "0", "--out", str(out), "--results", str(results)]
    folder = rl.run_dir(rl.parse_args(argv), rl.Run("reach", None, "marvl", 0))
    folder.mkdir(parents=True)
    (folder / "evals.csv").write_text("step,success_rate\n0,0.0\n5000,1.0\n")  # no done.json: in progress
    rl.main([*argv, "--merge-only"])  # starts no run
    with results.open() as f:
        rows = list(csv.DictReader(f))
    got = [(r["step"], r["success_rate"], r["layout"]) for r in rows]
    assert got == [("0", "0.0", "fixed"), ("5000", "1.0", "fixed")]
    assert not (folder / "train.log").exists()


def test_frames_of_the_grids_metaworld_vlm_runs_use_the_render_quality_in_training_and_calibration(tmp_path):
    drv = load_example("rl_comparison")
    args = drv.parse_args(["--out", str(tmp_path), "--render-quality", "decimated"])
    marvl, sparse, panda = (
        drv.Run("reach", None, "marvl", 1),
        drv.Run("reach", None, "sparse", 1),
        drv.Run("panda-reach", None, "marvl", 1),
    )

    def option(cmd: list[str], flag: str) -> str | None:
        return cmd[cmd.index(flag) + 1] if flag in cmd else None

    assert option(drv.train_command(args, marvl), "--render-quality") == "decimated"
    marker, calibrate = drv.calibration_command(args, marvl)
    assert "render_quality=decimated" in calibrate and "layout_seed=1" in calibrate
    assert "decimated" in marker.name and drv.run_dir(args, marvl).name.endswith("-fixed-decimated")
    # sparse renders nothing; PyBullet has no MuJoCo render quality: neither gets the option
    assert option(drv.train_command(args, sparse), "--render-quality") is None
    assert drv.calibration_command(args, sparse) is None
    assert option(drv.train_command(args, panda), "--render-quality") is None
    assert "render_quality" not in " ".join(drv.calibration_command(args, panda)[1])
    # another quality is another run folder and another calibration: a checkpoint never mixes the two
    fast = drv.parse_args(["--out", str(tmp_path), "--render-quality", "fast"])
    assert drv.run_dir(fast, marvl) != drv.run_dir(args, marvl)
    assert drv.calibration_command(fast, marvl)[0] != marker


def test_train_passes_the_render_quality_only_to_modes_that_render():
    train = load_example("train")
    args = train.parse_args(["--env", "MARVL-reach-v0", "--reward", "marvl", "--render-quality", "decimated"])
    args.fixed_layout = True
    assert train.env_options(args)["render_quality"] == "decimated"
    args.reward = "dense"
    assert "render_quality" not in train.env_options(args)


def finished_run(out: Path, name: str, env: str, reward: str, steps_per_s: float) -> None:
    """A run folder as train.py leaves a finished run (the two files the driver reads)."""
    folder = out / name
    folder.mkdir(parents=True)
    (folder / "args.json").write_text(json.dumps({"env": env, "reward": reward, "steps": "100000"}))
    (folder / "done.json").write_text(json.dumps({"steps": 100000, "steps_per_s_this_part": steps_per_s}))


def test_finish_by_starts_only_runs_that_would_finish_in_time(tmp_path, capsys):
    drv = load_example("rl_comparison")
    finished_run(tmp_path, "a", "MARVL-reach-v0", "sparse", 100.0)  # 100k steps: 1,000 s
    finished_run(tmp_path, "b", "MARVL-reach-v0", "dense", 50.0)  # the slower of the kind counts: 2,000 s
    soon = (dt.datetime.now() + dt.timedelta(minutes=20)).isoformat(timespec="minutes")
    args = drv.parse_args(["--out", str(tmp_path), "--finish-by", soon])
    estimates = drv.run_seconds(args)
    assert estimates[("metaworld", False)] == 2000.0  # measured here: it replaces the first guess
    assert not drv.fits(args, drv.Run("reach", None, "sparse", 1), estimates)  # 33 min > 20
    # no run of these kinds finished here: the first guesses (from the CI machine) decide
    assert estimates[("metaworld", True)] == 100_000 / drv.FIRST_GUESS_STEPS_PER_S[("metaworld", True)]
    assert not drv.fits(args, drv.Run("reach", None, "marvl", 1), estimates)  # renders: ~48 min
    assert drv.fits(args, drv.Run("fetch-reach", None, "sparse", 1), estimates)  # no guess for its backend
    later = drv.parse_args(
        ["--out", str(tmp_path), "--finish-by", (dt.datetime.now() + dt.timedelta(hours=1)).isoformat()]
    )
    assert drv.fits(later, drv.Run("reach", None, "sparse", 1), estimates)
    assert not drv.fits(later, drv.Run("panda-reach", None, "marvl", 1), estimates)  # first guess: ~2 h 05 min
    # main(): nothing that fits, so nothing starts, and it says so
    results = tmp_path / "results.csv"
    drv.main(["--out", str(tmp_path), "--results", str(results), "--tasks", "reach", "--modes", "sparse",
              "--seeds", "1", "--finish-by", soon])  # fmt: skip
    assert "1 runs would not finish by" in capsys.readouterr().out
    assert not list(tmp_path.glob("*-s1-*")) and not results.exists()


def test_finish_by_counts_the_calibration_a_gated_run_still_needs(tmp_path):
    drv = load_example("rl_comparison")
    finished_run(tmp_path, "a", "MARVL-reach-v0", "marvl", 100.0)  # 100k steps of a rendering run: 1,000 s
    by = (dt.datetime.now() + dt.timedelta(seconds=1100)).isoformat(timespec="seconds")
    args = drv.parse_args(["--out", str(tmp_path), "--finish-by", by, "--calibration-steps", "20000"])
    estimates = drv.run_seconds(args)
    gated, ungated = drv.Run("reach", None, "marvl", 1), drv.Run("reach", None, "clip", 1)
    assert drv.fits(args, ungated, estimates)  # renders too, but has no threshold to calibrate
    assert not drv.fits(args, gated, estimates)  # + 2 x 240 s of calibration
    marker, _ = drv.calibration_command(args, gated)
    marker.parent.mkdir(parents=True)
    marker.write_text("done")
    assert drv.fits(args, gated, estimates)  # calibrated already: the run alone fits


def test_two_drivers_merging_into_one_results_file_keep_each_others_rows(tmp_path):
    """Two lanes of one grid share docs/rl/results.csv: each merge reads the file, adds its runs' rows and
    replaces it; without the lock one lane's replace drops rows the other just wrote."""
    import multiprocessing

    drv = load_example("rl_comparison")
    results = tmp_path / "results.csv"
    for seed in (0, 1):
        folder = drv.run_dir(drv.parse_args(["--out", str(tmp_path / "runs")]), drv.Run("reach", None, "dense", seed))
        folder.mkdir(parents=True)
        evals = "".join(f"{step},0.5\n" for step in range(0, 200_000, 500))  # a long file: a wide race window
        (folder / "evals.csv").write_text("step,success_rate\n" + evals)
    ctx = multiprocessing.get_context("spawn")  # the example module is loaded anew in each child
    lanes = [ctx.Process(target=_merge_many, args=(str(tmp_path), seed)) for seed in (0, 1)]
    for lane in lanes:
        lane.start()
    for lane in lanes:
        lane.join(timeout=120)
        assert lane.exitcode == 0
    with results.open() as f:
        seeds = {r["seed"] for r in csv.DictReader(f)}
    assert seeds == {"0", "1"}
    assert not results.with_suffix(".csv.tmp").exists()


def _merge_many(tmp: str, seed: int) -> None:
    drv = load_example("rl_comparison")
    args = drv.parse_args(["--out", f"{tmp}/runs", "--results", f"{tmp}/results.csv", "--tasks", "reach",
                           "--modes", "dense", "--seeds", str(seed)])  # fmt: skip
    for _ in range(15):
        drv.merge_results(args, drv.grid(args))


def test_finish_by_refuses_an_unreadable_time():
    drv = load_example("rl_comparison")
    with pytest.raises(SystemExit):
        drv.parse_args(["--finish-by", "midnight"])
    assert drv.parse_deadline("00:05") > dt.datetime.now()  # the next 00:05


def test_table_row_reports_the_late_mean_beside_the_last_point():
    plot = load_example("plot_rl")
    steps = range(0, 35_000, 5000)  # 7 evaluations
    # one evaluation episode: each point is 0 or 1; both reached the 25k budget, seed 0 evaluated once more
    seeds = {
        0: dict(zip(steps, [0, 0, 1, 1, 1, 0, 0], strict=True)),
        1: dict(zip(steps[:6], [0, 1, 1, 1, 1, 1], strict=True)),
    }
    row = plot.table_row("reach", "marvl", seeds, budget=25_000)
    cells = [c.strip() for c in row.strip("|").split("|")]
    # common steps 0-25k: means 0, .5, 1, 1, 1, .5; final .5 at 25k, last 5 (5k-25k) = 0.8, 50% first at 5k;
    # both seeds succeeded, in 3 + 5 of their 2 x 6 shared evaluations (seed 0's point at 30k is past the budget)
    assert cells == ["reach", "marvl", "2 (2)", "0.50 at 25,000", "0.80 (5,000-25,000)", "5,000", "2 of 2; 8 of 12"]
    # one seed of three succeeds once (at 15k) and loses it: only the last column shows it
    once = {0: dict.fromkeys(steps, 0.0), 1: dict(zip(steps, [0, 0, 0, 1, 0, 0, 0], strict=True)),
            2: dict.fromkeys(steps, 0.0)}  # fmt: skip
    cells = [c.strip() for c in plot.table_row("reach", "sparse", once, budget=25_000).strip("|").split("|")]
    assert cells[3:] == ["0.00 at 30,000", "0.07 (10,000-30,000)", "not reached", "1 of 3; 1 of 21"]
    assert plot.table_row("reach", "sparse", {0: {}}, budget=30_000) is None


def test_a_run_in_progress_does_not_cut_the_finished_seeds_curves():
    plot = load_example("plot_rl")
    done = {t: 1.0 for t in range(0, 30_000, 5000)}
    seeds = {0: done, 1: dict(done), 2: {0: 0.0, 5000: 0.0}}  # seed 2 has just started
    cells = [c.strip() for c in plot.table_row("reach", "dense", seeds, budget=25_000).strip("|").split("|")]
    assert cells[2:4] == ["3 (2)", "1.00 at 25,000"]  # the two finished seeds, to the budget
    early = {0: {0: 0.0, 5000: 1.0}, 1: {0: 0.0}}  # none finished: every seed, on the steps they share
    cells = [c.strip() for c in plot.table_row("reach", "dense", early, budget=25_000).strip("|").split("|")]
    assert cells[2:4] == ["2 (0)", "0.00 at 0"]


def test_per_seed_table_says_when_each_run_first_succeeded_and_where_it_ended():
    plot = load_example("plot_rl")
    steps = range(0, 30_000, 5000)  # 6 evaluations, budget 25k
    runs = {
        ("reach", "default"): {
            "marvl": {0: dict(zip(steps, [0, 0, 1, 1, 0, 1], strict=True)), 1: dict.fromkeys(steps, 0.0)},
            "sparse": {0: {0: 0.0, 5000: 0.0, 10_000: 1.0}},  # in progress; no seed 1 yet
        },
        ("panda-reach", "default"): {"dense": {0: dict(zip(steps, [0, 0.3, 0.7, 1, 1, 1], strict=True))}},
    }
    lines = plot.per_seed_table(runs, budget=25_000)
    assert lines[0] == "| task | seed | sparse | dense | marvl |"  # the plot's mode order, every mode once
    split = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    cells = {(task, seed): rest for task, seed, *rest in split}
    assert list(cells) == [("panda-reach", "0"), ("reach", "0"), ("reach", "1")]
    assert cells[("reach", "0")] == ["first at 10k; 1 of 3 evaluations; 1 at 10k (in progress)", "-",
                                     "first at 10k; 3 of 6 evaluations; 1 at 25k"]  # fmt: skip
    assert cells[("reach", "1")] == ["-", "-", "never; 0 of 6 evaluations; 0 at 25k"]
    # 10 episodes per Panda evaluation: one success among them counts the evaluation
    assert cells[("panda-reach", "0")][1] == "first at 5k; 5 of 6 evaluations; 1 at 25k"
    assert plot.seed_summary({30_000: 1.0}, budget=25_000) == "-"  # nothing up to the budget
    assert plot.seed_summary({0: 0.5}, budget=0) == "first at 0; 1 of 1 evaluations; 0.5 at 0"


def test_readme_tables_are_replaced_between_their_markers_and_nothing_else(tmp_path):
    plot = load_example("plot_rl")
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- rl-table -->\n| old |\n<!-- /rl-table -->\nmiddle\n<!-- rl-per-seed -->\n"
                      "<!-- /rl-per-seed -->\nend\n")  # fmt: skip
    plot.fill_readme(readme, {"rl-table": "| new |\n|---|", "rl-per-seed": "| seed |"})
    assert readme.read_text() == ("intro\n<!-- rl-table -->\n\n| new |\n|---|\n\n<!-- /rl-table -->\nmiddle\n"
                                  "<!-- rl-per-seed -->\n\n| seed |\n\n<!-- /rl-per-seed -->\nend\n")  # fmt: skip
    plot.fill_readme(readme, {"rl-table": "| newer |"})  # again: the markers stay, only the body changes
    assert "| new |" not in readme.read_text() and readme.read_text().count("<!-- rl-table -->") == 1
    # a block without its closing marker: refused by name, and the file is left as it was
    broken = "<!-- rl-table -->\n| old |\n<!-- rl-per-seed -->\n<!-- /rl-per-seed -->\n"
    readme.write_text(broken)
    with pytest.raises(SystemExit, match="<!-- /rl-table -->"):
        plot.fill_readme(readme, {"rl-per-seed": "| seed |", "rl-table": "| new |"})
    assert readme.read_text() == broken


def test_the_readme_shows_the_tables_of_the_committed_results():
    # docs/rl/results.csv and the README's copies of its tables change together (plot_rl.py --readme)
    plot = load_example("plot_rl")
    runs = plot.read(REPO / "docs" / "rl" / "results.csv")
    readme = (REPO / "README.md").read_text()
    for name, lines in (("rl-table", plot.summary_table(runs, 100_000)),
                        ("rl-per-seed", plot.per_seed_table(runs, 100_000))):  # fmt: skip
        block = readme.split(f"<!-- {name} -->")[1].split(f"<!-- /{name} -->")[0]
        assert block.strip() == "\n".join(lines), (
            f"README's {name} is stale: run examples/plot_rl.py --readme README.md"
        )


def test_git_commit_takes_the_readme_along_only_for_the_file_it_is_drawn_from(tmp_path):
    rl = load_example("rl_comparison")
    lane = rl.parse_args(["--results", str(tmp_path / "lane.csv")])
    assert rl.redrawn_paths(lane) == [tmp_path / "lane.csv"]  # a lane's own file: nothing redrawn, README untouched
    assert rl.parse_args([]).results.resolve() == rl.DEFAULT_RESULTS.resolve() == REPO / "docs/rl/results.csv"


def test_git_commit_redraws_the_figure_tables_and_readme_for_the_default_results(tmp_path):
    """The default file's branch, on a copy of the repository's README and results: every path it names is
    written, and a README table that fell behind the CSV is redrawn from it."""
    rl = load_example("rl_comparison")
    (tmp_path / "docs" / "rl").mkdir(parents=True)
    results = tmp_path / "docs" / "rl" / "results.csv"
    shutil.copy(REPO / "docs" / "rl" / "results.csv", results)
    readme = (REPO / "README.md").read_text()
    table = readme.split("<!-- rl-table -->")[1].split("<!-- /rl-table -->")[0]
    (tmp_path / "README.md").write_text(readme.replace(table, "\n| a stale table |\n"))
    paths = rl.redrawn_paths(rl.parse_args(["--results", str(results)]), root=tmp_path)
    assert paths[0] == results and tmp_path / "README.md" in paths
    assert all(p.exists() for p in paths)
    assert (tmp_path / "README.md").read_text() == readme  # the table back as the committed CSV gives it


def test_runs_in_another_task_reward_convention_are_other_cells(tmp_path):
    """The paper's code convention (-1/0) is another experiment: its rows never count as the 0/1 rows' runs,
    and its run folders are named apart."""
    rl = load_example("rl_comparison")
    results = tmp_path / "results.csv"
    write_rows(results, [row("sbx-sac", 0, 0.0) | {"mode": "sparse"}, row("sbx-sac", 5000, 0.3) | {"mode": "sparse"}])
    argv = ["--tasks", "reach", "--modes", "sparse", "--seeds", "0", "--steps", "5000", "--out", str(tmp_path / "r"),
            "--results", str(results)]  # fmt: skip
    shifted = rl.parse_args([*argv, "--task-reward", "success-1"])
    run = rl.Run("reach", None, "sparse", 0)
    assert rl.result_key(rl.parse_args(argv), run) in rl.finished_in_results(shifted)  # the 0/1 run is done
    assert rl.result_key(shifted, run) not in rl.finished_in_results(shifted)
    assert rl.run_dir(shifted, run).name.endswith("-fixed-success-1")
    assert "--task-reward" in rl.train_command(shifted, run) and "success-1" in rl.train_command(shifted, run)
    folder = rl.run_dir(shifted, run)
    folder.mkdir(parents=True)
    (folder / "evals.csv").write_text("step,success_rate\n0,0.0\n5000,1.0\n")
    assert rl.merge_results(shifted, [run]) == 4  # beside the 0/1 rows, not instead of them
    with results.open() as f:
        rows = list(csv.DictReader(f))
    assert {(r["task_reward"], r["backbone"]) for r in rows} == {("success", "-"), ("success-1", "-")}


def test_dense_rows_serve_both_task_reward_conventions(tmp_path):
    """The dense reward is the backend's own and never reads the task reward: a dense run is the same experiment
    in either convention, so its rows (and run folder) count for a -1/0 grid too, unlike sparse's."""
    rl = load_example("rl_comparison")
    results = tmp_path / "results.csv"
    write_rows(results, [row("sbx-sac", 0, 0.0), row("sbx-sac", 5000, 0.3)])  # dense, before the column
    argv = ["--tasks", "reach", "--modes", "dense", "sparse", "--seeds", "0", "--steps", "5000",
            "--out", str(tmp_path / "r"), "--results", str(results)]  # fmt: skip
    shifted = rl.parse_args([*argv, "--task-reward", "success-1"])
    dense, sparse = rl.Run("reach", None, "dense", 0), rl.Run("reach", None, "sparse", 0)
    assert rl.result_key(shifted, dense) in rl.finished_in_results(shifted)
    assert rl.result_key(shifted, sparse) not in rl.finished_in_results(shifted)
    assert rl.run_dir(shifted, dense) == rl.run_dir(rl.parse_args(argv), dense)
    assert rl.run_dir(shifted, sparse) != rl.run_dir(rl.parse_args(argv), sparse)


def test_plot_keeps_conventions_apart_and_names_a_modes_backbones(tmp_path):
    plot = load_example("plot_rl")
    cols = ("task", "camera", "mode", "algo", "seed", "step", "success_rate", "goal_obs", "layout", "task_reward",
            "backbone")  # fmt: skip
    base = {"task": "reach", "camera": "default", "algo": "sbx-sac", "seed": 0, "goal_obs": "hidden",
            "layout": "fixed", "task_reward": "success-1"}  # fmt: skip
    marvl = [base | {"mode": "marvl", "backbone": b, "step": s, "success_rate": 0.0} for b in ("mini", "mini-v2")
             for s in (0, 5000)]  # fmt: skip
    rows = [*marvl, base | {"mode": "sparse", "backbone": "-", "step": 0, "success_rate": 0.0}]
    path = tmp_path / "r.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)
    assert set(plot.read(path)[("reach", "default")]) == {"marvl [mini]", "marvl [mini-v2]", "sparse"}
    rows.append(base | {"mode": "sparse", "backbone": "-", "step": 0, "success_rate": 0.0, "task_reward": "success"})
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(SystemExit, match="mixes task reward conventions"):
        plot.read(path)
    rows[-1] = base | {"mode": "dense", "backbone": "-", "step": 0, "success_rate": 0.0, "task_reward": "-"}
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)
    assert "dense" in plot.read(path)[("reach", "default")]  # dense reads no task reward: fits either convention


def test_children_import_the_checkout_the_driver_runs_from(tmp_path, monkeypatch):
    """A grid run from a git worktree must train with that worktree's package, not the one the editable install
    points at: the child gets the driver's checkout first on PYTHONPATH, ahead of what the caller had there."""
    import subprocess

    rl = load_example("rl_comparison")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    env = rl.one_thread_env()
    assert env["PYTHONPATH"].split(":") == [str(rl.ROOT), str(tmp_path)]
    assert all(env[v] == "1" for v in rl.THREAD_VARS)
    # another checkout of the package (a stand-in, as a worktree at another commit is): its child imports it
    other = tmp_path / "worktree"
    (other / "marvl_envs").mkdir(parents=True)
    (other / "marvl_envs" / "__init__.py").write_text("")
    (other / "examples").mkdir()
    (other / "examples" / "where.py").write_text("import marvl_envs; print(marvl_envs.__file__)\n")
    monkeypatch.setattr(rl, "ROOT", other)
    out = subprocess.run([sys.executable, "examples/where.py"], cwd=other, env=rl.one_thread_env(),
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert Path(out.stdout.strip()).resolve() == (other / "marvl_envs" / "__init__.py").resolve()


def test_reward_params_reach_the_env_and_name_the_run_apart(tmp_path):
    """--param gate_floor=0.5 is a gym.make option of every run of the grid, and its runs have their own folders (a
    checkpoint trained with the paper's gate is never resumed with a floor); train.py refuses a pair that is not
    KEY=NUMBER and an unknown key reaches gym.make's own check."""
    drv, train = load_example("rl_comparison"), load_example("train")
    plain = drv.parse_args(["--out", str(tmp_path)])
    floor = drv.parse_args(["--out", str(tmp_path), "--param", "gate_floor=0.5"])
    run = drv.Run("reach", None, "marvl-state", 0)
    assert drv.run_dir(floor, run) != drv.run_dir(plain, run)
    cmd = drv.train_command(floor, run)
    assert cmd[cmd.index("--param") + 1] == "gate_floor=0.5"
    args = train.parse_args(cmd[2:])
    assert args.name == drv.run_dir(floor, run).name
    args.fixed_layout = True
    assert train.env_options(args)["gate_floor"] == 0.5
    named = train.parse_args(["--env", "MARVL-reach-v0", "--param", "gate_floor=0.5", "--param", "patience=2"])
    assert train.run_name(named).endswith("-s0-gate_floor0.5-patience2")
    with pytest.raises(SystemExit):
        train.parse_args(["--env", "MARVL-reach-v0", "--param", "gate_floor"])
    with pytest.raises(SystemExit):
        train.parse_args(["--env", "MARVL-reach-v0", "--algo", "relay", "--param", "rho=0.1"])
