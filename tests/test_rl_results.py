"""examples/rl_comparison.py and examples/plot_rl.py keep each learner's rows apart in one results file."""

from __future__ import annotations

import csv
import importlib.util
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
    cols = ("task", "camera", "mode", "algo", "seed", "step", "success_rate", "goal_obs")
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)


def row(algo: str, step: int, success: float) -> dict:
    return {"task": "reach", "camera": "default", "mode": "dense", "algo": algo, "seed": 0, "step": step,
            "success_rate": success, "goal_obs": "hidden"}  # fmt: skip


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
    assert rl.finished_in_results(args) == {("reach", "default", "dense", "0")}  # SB3's own rows reach the budget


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
