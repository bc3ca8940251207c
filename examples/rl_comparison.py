"""The RL comparison grid: tasks x reward modes x seeds, two runs at a time, resumable across sessions.

    python examples/rl_comparison.py                                   # the default grid (docs/site/rl-results.md)
    python examples/rl_comparison.py --tasks reach --modes sparse marvl --seeds 0 --steps 20000
    python examples/plot_rl.py --readme README.md                      # figure + tables from docs/rl/results.csv

Each run is ``examples/train.py`` in its own process with one thread per pool (``--threads 1``), so two
runs share two cores without oversubscription. A run that finished (``done.json``) is skipped; an
interrupted one resumes from its last checkpoint (model + replay buffer, written at every evaluation).
Gated modes get their CTS threshold from ``marvl calibrate`` (random actions, ``--calibration-steps``)
before their first run. After every finished run the evaluation rows of all runs of the grid are merged
into ``--results`` (columns task, camera, mode, algo, seed, step, success_rate, goal_obs); with
``--git-commit`` that file is committed (with, for the default file, the figure and the README's tables that
``plot_rl.py --readme`` redraws from it), so a session that stops keeps what finished; ``--finish-by`` starts
only the runs that would finish before the session does.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import fcntl
import importlib.util
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import marvl_envs
from marvl_envs import catalog
from marvl_envs.reward.modes import MODES, get_mode
from marvl_envs.specs import RENDER_QUALITIES
from marvl_envs.threads import THREAD_VARS

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_RESULTS = ROOT / "docs" / "rl" / "results.csv"  # the README's figure and tables are drawn from this file
PAPER_TASKS = ("reach", "button-press-topdown", "window-close", "panda-reach")
DEFAULT_MODES = ("sparse", "marvl", "dense")
# outside the work tree, which a new session lays anew; checkpoints and logs live here, results in git
DEFAULT_RUNS = Path(os.environ.get("MARVL_CACHE", Path.home() / ".cache" / "marvl_envs")).expanduser() / "rl-runs"
COLUMNS = ("task", "camera", "mode", "algo", "seed", "step", "success_rate", "goal_obs", "layout", "task_reward",
           "backbone")  # fmt: skip
# what rows written before a column existed mean: the 0/1 task reward, and `mini` for the modes that encode frames
COLUMN_DEFAULTS = {"task_reward": "success", "backbone": "mini"}
NO_BACKBONE = "-"  # the backbone column of a mode that encodes no frame (sparse, dense, the state controls)
# the task_reward column of a mode whose reward never reads the task reward (dense: the backend's own reward):
# its runs are the same experiment in either convention, so one set of rows serves both grids
NO_TASK_REWARD = "-"
# Until a run of a kind has finished in --out, --finish-by goes by these: steps/s of the slowest finished
# sbx-SAC run of each kind on the 2-core CI machine with two lanes (sessions 10-11), and the wall time of
# `marvl calibrate` per 10k random steps there. A kind missing here (fetch, kitchen) has no guess and starts.
FIRST_GUESS_STEPS_PER_S = {("metaworld", False): 70.0, ("metaworld", True): 35.0,
                           ("panda", False): 91.0, ("panda", True): 13.3}  # fmt: skip
CALIBRATION_GUESS_S = {"metaworld": 240.0, "panda": 780.0}


@dataclass(frozen=True)
class Run:
    task: str  # registry task name
    camera: str | None  # None: the task's default camera (the id MARVL-<task>-v0)
    mode: str
    seed: int

    @property
    def env_id(self) -> str:
        return marvl_envs.env_id(self.task, self.camera)

    def layout(self, goal_observation: str) -> str:
        """``fixed`` (the paper's hidden-goal protocol: one layout per seed, the run seed's) or ``episode``."""
        from marvl_envs.env import layout_for

        return layout_for(self.env_id, goal_observation if is_metaworld(self.task) else None)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS), help="task names; task@camera for a variant")
    p.add_argument("--modes", nargs="+", default=list(DEFAULT_MODES))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--extra", nargs="*", default=[], help="more runs as task[@camera]:mode (every seed)")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, help="default: train.py's (1 on a fixed layout, else 10)")
    p.add_argument("--learning-starts", type=int, default=2000, help="random warm-up steps (paper: 10k of 1M)")
    p.add_argument(
        "--calibration-steps",
        type=int,
        default=10_000,
        help="random-action steps for marvl calibrate (the paper's 10k)",
    )
    p.add_argument("--lib", default="sbx")
    p.add_argument("--algo", default="sac")
    p.add_argument("--backbone", default="mini")
    p.add_argument(
        "--task-reward", choices=("success", "success-1"), default="success",
        help="the sparse task reward's convention (train.py --task-reward): 1/0 or the paper's code's -1/0",
    )  # fmt: skip
    p.add_argument("--shaping", choices=("absolute", "potential"), default="absolute", help="train.py --shaping")
    p.add_argument(
        "--param", action="append", default=[], metavar="KEY=NUMBER",
        help="train.py --param for every run (repeatable), e.g. gate_floor=0.5; such runs have their own folders, so "
        "give them their own --results",
    )  # fmt: skip
    p.add_argument("--goal-observation", default="hidden", choices=("hidden", "visible"))
    p.add_argument(
        "--render-quality", default="decimated", choices=RENDER_QUALITIES,
        help="render_quality of the Meta-World runs that score frames (default decimated: ~1.4x faster marvl "
        "runs, reward fidelity alike; docs/site/reward-quality.md); Panda renders with PyBullet's Tiny",
    )  # fmt: skip
    p.add_argument("--parallel", type=int, default=2, help="runs at a time (one core each)")
    p.add_argument("--out", type=Path, default=DEFAULT_RUNS, help=f"run folders (default {DEFAULT_RUNS})")
    p.add_argument("--results", type=Path, default=DEFAULT_RESULTS)
    p.add_argument(
        "--git-commit", action="store_true",
        help="commit --results after every finished run; for the default file also redraw (plot_rl.py --readme) "
        "and commit docs/rl's figure and tables and README.md (the whole file: commit your own README edits first)",
    )  # fmt: skip
    p.add_argument("--dry-run", action="store_true", help="print the grid and exit")
    p.add_argument(
        "--finish-by", type=parse_deadline, metavar="HH:MM|ISO",
        help="start no run that would not finish by then (a session's end: a machine's checkpoints go with it); "
        "a run's time is estimated from the finished runs of its kind in --out (until one has finished, from "
        "speeds measured on the 2-core CI machine), plus its calibration if it still needs one",
    )  # fmt: skip
    p.add_argument(
        "--merge-only", action="store_true",
        help="rewrite --results from the run folders (runs in progress included, up to their last evaluation) and exit",
    )  # fmt: skip
    return p.parse_args(argv)


def parse_deadline(text: str) -> dt.datetime:
    """``HH:MM`` (its next occurrence, local time) or an ISO date-time."""
    try:
        if len(text) <= 5 and ":" in text:
            hour, minute = (int(x) for x in text.split(":"))
            now = dt.datetime.now()
            at = now.replace(hour=hour, minute=minute, second=0, microsecond=0)
            return at if at > now else at + dt.timedelta(days=1)
        return dt.datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HH:MM or an ISO date-time (2026-12-19T00:05)") from None


def kind(env_id: str, mode: str) -> tuple[str, bool]:
    """What a run's speed depends on here: its backend and whether it renders and encodes every step."""
    return catalog.id_backend(env_id), get_mode(mode).uses_vlm


def run_seconds(args: argparse.Namespace) -> dict[tuple[str, bool], float]:
    """Per kind, the longest a finished run in ``args.out`` would take for ``args.steps`` (from its speed);
    a kind with no finished run there yet gets its first guess (``FIRST_GUESS_STEPS_PER_S``)."""
    worst: dict[tuple[str, bool], float] = {}
    for done in args.out.glob("*/done.json"):
        try:
            speed = float(json.loads(done.read_text())["steps_per_s_this_part"])
            ran = json.loads((done.parent / "args.json").read_text())
        except (OSError, ValueError, KeyError):
            continue  # a run folder of another layout of this script: no estimate from it
        if ran.get("env") in catalog.env_ids() and ran.get("reward") in MODES and speed > 0:
            key = kind(ran["env"], ran["reward"])
            worst[key] = max(worst.get(key, 0.0), args.steps / speed)
    guesses = {key: args.steps / speed for key, speed in FIRST_GUESS_STEPS_PER_S.items()}
    return {**guesses, **worst}


def fits(args: argparse.Namespace, run: Run, estimates: dict[tuple[str, bool], float]) -> bool:
    """Whether ``run`` would finish before ``--finish-by``: its kind's estimate, plus the calibration it
    still needs, with 5% to spare."""
    if args.finish_by is None:
        return True
    seconds = estimates.get(kind(run.env_id, run.mode))
    if seconds is None:
        return True  # no run of its kind has finished here and there is no first guess: nothing to go by
    planned = calibration_command(args, run)
    if planned is not None and not planned[0].exists():
        per_10k = CALIBRATION_GUESS_S.get(catalog.id_backend(run.env_id), 0.0)
        seconds += per_10k * args.calibration_steps / 10_000
    return dt.datetime.now() + dt.timedelta(seconds=seconds * 1.05) <= args.finish_by


def split_task(text: str) -> tuple[str, str | None]:
    task, _, camera = text.partition("@")
    return task, camera or None


def grid(args: argparse.Namespace) -> list[Run]:
    """Seed-major order: every task x mode of seed 0 first, so an interrupted grid is balanced."""
    runs = [Run(*split_task(t), m, s) for s in args.seeds for t in args.tasks for m in args.modes]
    for item in args.extra:
        target, _, mode = item.rpartition(":")
        if not target or not mode:
            raise SystemExit(f"--extra {item!r}: expected task[@camera]:mode")
        runs += [Run(*split_task(target), mode, s) for s in args.seeds]
    return list(dict.fromkeys(runs))


def is_metaworld(task: str) -> bool:
    return catalog.id_backend(marvl_envs.env_id(task)) == "metaworld"


def render_quality(args: argparse.Namespace, run: Run) -> str | None:
    """The render_quality a run's frames use: MuJoCo's option (Meta-World's), for the modes that render."""
    return args.render_quality if is_metaworld(run.task) and get_mode(run.mode).uses_vlm else None


def run_dir(args: argparse.Namespace, run: Run) -> Path:
    # fixed-layout runs are named apart from the per-episode-layout runs of earlier sessions (not resumed),
    # and a run is never resumed from a checkpoint that scored other frames
    tag = "-fixed" if run.layout(args.goal_observation) == "fixed" else ""
    quality = render_quality(args, run)
    tag += f"-{quality}" if quality else ""
    convention = task_reward_column(args, run)  # a dense run is one folder for both conventions
    tag += "" if convention in ("success", NO_TASK_REWARD) else f"-{convention}"  # earlier folders keep their names
    tag += "" if args.shaping == "absolute" else f"-{args.shaping}"
    tag += "".join(f"-{pair.replace('=', '')}" for pair in args.param)  # as train.py names its runs
    return args.out / f"{run.env_id}-{args.lib}-{args.algo}-{run.mode}-{args.backbone}-s{run.seed}{tag}"


def train_command(args: argparse.Namespace, run: Run) -> list[str]:
    cmd = [sys.executable, str(ROOT / "examples" / "train.py"), "--env", run.env_id, "--reward", run.mode,
           "--lib", args.lib, "--algo", args.algo, "--backbone", args.backbone, "--seed", str(run.seed),
           "--steps", str(args.steps), "--learning-starts", str(args.learning_starts), "--threads", "1",
           "--out", str(args.out), "--name", run_dir(args, run).name, "--log-interval", "10",
           "--eval-every", str(args.eval_every)]  # fmt: skip
    if args.eval_episodes is not None:
        cmd += ["--eval-episodes", str(args.eval_episodes)]
    cmd += ["--task-reward", args.task_reward, "--shaping", args.shaping]
    for pair in args.param:
        cmd += ["--param", pair]
    if is_metaworld(run.task):
        cmd += ["--goal-observation", args.goal_observation]
    quality = render_quality(args, run)
    if quality:
        cmd += ["--render-quality", quality]
    return cmd


def calibration_command(args: argparse.Namespace, run: Run) -> tuple[Path, list[str]] | None:
    """``marvl calibrate`` for a gated mode (None for the others): once per (id, mode), and per seed on a
    fixed layout (train.py sets ``layout_seed`` to the run seed), with the run's render quality, so its file
    is the one ``calibration="auto"`` finds; with the marker file that says it ran."""
    if not get_mode(run.mode).gated:  # no CTS threshold to calibrate (marvl-state has one: from the state)
        return None
    fixed = run.layout(args.goal_observation) == "fixed"
    quality = render_quality(args, run)
    tag = (f"-layout{run.seed}" if fixed else "") + (f"-{quality}" if quality else "")
    marker = args.out / "calibrated" / f"{run.env_id}-{run.mode}-{args.backbone}-{args.calibration_steps}{tag}.done"
    cmd = [sys.executable, "-m", "marvl_envs.cli", "calibrate", run.env_id, "--backbone", args.backbone,
           "--reward", run.mode, "--steps", str(args.calibration_steps)]  # fmt: skip
    if is_metaworld(run.task):
        cmd += ["--option", f"goal_observation={args.goal_observation}"]
    if fixed:
        cmd += ["--option", f"layout_seed={run.seed}"]
    if quality:  # calibration files are keyed by render quality
        cmd += ["--option", f"render_quality={quality}"]
    return marker, cmd


def calibrate(args: argparse.Namespace, run: Run) -> None:
    planned = calibration_command(args, run)
    if planned is None or planned[0].exists():
        return
    marker, cmd = planned
    marker.parent.mkdir(parents=True, exist_ok=True)
    print("calibrating:", " ".join(cmd[2:]), flush=True)
    with (marker.parent / "calibrate.log").open("ab") as log:
        subprocess.run(cmd, check=True, env=one_thread_env(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    marker.write_text(time.strftime("%Y-%m-%d %H:%M:%S"))


def one_thread_env() -> dict[str, str]:
    """The environment for a child process: the pools ``limit_threads`` caps, at one thread (the child's
    imports read these variables; train.py also calls limit_threads itself), and this checkout first on
    PYTHONPATH: ``python examples/train.py`` puts examples/ on sys.path, not the repository, so without it a child
    would import whichever checkout the environment's editable install points at, not the one the grid runs from
    (a ``git worktree`` at a fixed commit)."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, **dict.fromkeys(THREAD_VARS, "1"), "PYTHONPATH": path}


def merge_results(args: argparse.Namespace, runs: list[Run]) -> int:
    """All evaluation rows of the grid's runs into ``args.results`` (rewritten whole, atomically, under a lock:
    two drivers of one grid share the file, and each read-merge-write must see the other's last rows)."""
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.with_suffix(".csv.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        return _merge_results_locked(args, runs)


def _merge_results_locked(args: argparse.Namespace, runs: list[Run]) -> int:
    rows = []
    for run in runs:
        path = run_dir(args, run) / "evals.csv"
        if not path.exists():
            continue
        cell = {"task": run.task, "camera": run.camera or "default", "mode": run.mode,
                "algo": f"{args.lib}-{args.algo}", "seed": run.seed,
                "goal_obs": args.goal_observation if is_metaworld(run.task) else "visible",
                "layout": run.layout(args.goal_observation), "task_reward": task_reward_column(args, run),
                "backbone": backbone_column(args, run)}  # fmt: skip
        with path.open() as f:
            evals = list(csv.DictReader(f))
        rows += [{**cell, "step": int(e["step"]), "success_rate": float(e["success_rate"])} for e in evals]
    old = []
    if args.results.exists():  # keep rows of runs outside this invocation's grid (other learners' included)
        ours = {row_key(r) for r in rows}
        with args.results.open() as f:
            old = [r for r in map(with_defaults, csv.DictReader(f)) if row_key(r) not in ours]
    merged = sorted([*old, *rows], key=lambda r: (r["task"], r["camera"], r["mode"], int(r["seed"]), int(r["step"])))
    tmp = args.results.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({k: r[k] for k in COLUMNS} for r in merged)
    tmp.replace(args.results)
    return len(merged)


KEY_COLUMNS = ("task", "camera", "mode", "algo", "seed", "layout", "task_reward", "backbone")


def row_key(row: dict[str, Any]) -> tuple[str, ...]:
    """The run a results row belongs to: task, camera, mode, learner, seed, layout, task reward and backbone."""
    row = with_defaults(row)
    return tuple(str(row[k]) for k in KEY_COLUMNS)


def with_defaults(row: dict[str, Any]) -> dict[str, Any]:
    """A results row with the columns added since it was written filled in as they were then."""
    out = {**row}
    for column, default in COLUMN_DEFAULTS.items():
        if not out.get(column):
            out[column] = default if column != "backbone" or get_mode(out["mode"]).uses_vlm else NO_BACKBONE
    if get_mode(out["mode"]).backend_reward:  # rows written before NO_TASK_REWARD named their run's flag
        out["task_reward"] = NO_TASK_REWARD
    return out


def backbone_column(args: argparse.Namespace, run: Run) -> str:
    return args.backbone if get_mode(run.mode).uses_vlm else NO_BACKBONE


def task_reward_column(args: argparse.Namespace, run: Run) -> str:
    return NO_TASK_REWARD if get_mode(run.mode).backend_reward else args.task_reward


def result_key(args: argparse.Namespace, run: Run) -> tuple[str, ...]:
    return (run.task, run.camera or "default", run.mode, f"{args.lib}-{args.algo}", str(run.seed),
            run.layout(args.goal_observation), task_reward_column(args, run), backbone_column(args, run))  # fmt: skip


def finished_in_results(args: argparse.Namespace) -> set[tuple[str, ...]]:
    """Runs whose rows in ``args.results`` reach the budget: done, even if their run folder is gone."""
    if not args.results.exists():
        return set()
    with args.results.open() as f:
        return {row_key(r) for r in csv.DictReader(f) if int(r["step"]) >= args.steps}


def redrawn_paths(args: argparse.Namespace, root: Path = ROOT) -> list[Path]:
    """The files that change with ``args.results``: for the default file (``root``'s docs/rl/results.csv) the
    figure, both tables and the README (its tables are drawn from this CSV, and a test holds the two equal),
    redrawn here by plot_rl; any other file alone."""
    default = root / DEFAULT_RESULTS.relative_to(ROOT)
    if args.results.resolve() != default.resolve():
        return [args.results]
    return [args.results, *plot_rl().draw(args.results, default.parent / "success.png", readme=root / "README.md",
                                          quiet=True)]  # fmt: skip


def plot_rl() -> Any:
    """examples/plot_rl.py, this script's sibling (examples/ is not a package), loaded on first use: the
    driver needs matplotlib only once a run has finished."""
    if "plot_rl" not in sys.modules:
        spec = importlib.util.spec_from_file_location("plot_rl", Path(__file__).resolve().parent / "plot_rl.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["plot_rl"] = module
        spec.loader.exec_module(module)
    return sys.modules["plot_rl"]


def git_commit(paths: list[Path], message: str) -> None:
    names = [str(p) for p in paths]
    for _ in range(5):  # another process may hold the index lock for a moment
        subprocess.run(["git", "add", *names], cwd=ROOT, check=False)
        done = subprocess.run(["git", "commit", "-q", "-m", message, "--", *names], cwd=ROOT, check=False)
        if done.returncode == 0:
            return
        time.sleep(3)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    runs = grid(args)
    finished = finished_in_results(args)
    todo = [r for r in runs if not (run_dir(args, r) / "done.json").exists() and result_key(args, r) not in finished]
    print(f"{len(runs)} runs in the grid, {len(runs) - len(todo)} done, {len(todo)} to go", flush=True)
    if args.merge_only:  # e.g. to commit a session's partial curves while the grid runs on
        print(f"{args.results} has {merge_results(args, runs)} rows", flush=True)
        return
    if args.dry_run:
        for r in todo:
            print(" ", r.env_id, r.mode, f"seed {r.seed}")
        return
    args.out.mkdir(parents=True, exist_ok=True)
    active: dict[Run, subprocess.Popen[bytes]] = {}
    failed: list[Run] = []
    while todo or active:
        while todo and len(active) < args.parallel:
            estimates = run_seconds(args)
            run = next((r for r in todo if fits(args, r, estimates)), None)
            if run is None:
                break
            todo.remove(run)
            calibrate(args, run)
            folder = run_dir(args, run)
            folder.mkdir(parents=True, exist_ok=True)
            log = (folder / "train.log").open("ab")
            print(f"start {folder.name}", flush=True)
            active[run] = subprocess.Popen(train_command(args, run), stdout=log, stderr=subprocess.STDOUT,
                                           env=one_thread_env(), cwd=ROOT)  # fmt: skip
        if not active:  # nothing runs and nothing left fits before --finish-by
            print(f"{len(todo)} runs would not finish by {args.finish_by:%Y-%m-%d %H:%M}; left for later", flush=True)
            break
        time.sleep(5)
        for run, proc in list(active.items()):
            if proc.poll() is None:
                continue
            del active[run]
            name = run_dir(args, run).name
            if proc.returncode != 0:
                failed.append(run)
                print(f"FAILED {name} (rc {proc.returncode}); see {run_dir(args, run) / 'train.log'}", flush=True)
                continue
            n = merge_results(args, runs)
            print(f"finished {name}; {args.results} has {n} rows", flush=True)
            if args.git_commit:
                git_commit(redrawn_paths(args), f"RL results: {run.env_id} {run.mode} seed {run.seed} finished")
    if failed:
        raise SystemExit(f"{len(failed)} runs failed: {[run_dir(args, r).name for r in failed]}")


if __name__ == "__main__":
    main()
