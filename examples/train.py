"""Train SAC / TD3 / CrossQ on a MARVL env with the paper's hyperparameters (Appendix B), in SB3 or sbx (JAX);
or the paper's FuRL-codebase baselines Relay and FuRL with that code's settings (examples/relay.py, furl.py).

    python examples/train.py --env MARVL-reach-v0 --reward marvl --backbone mini --steps 100000 --lib sbx
    python examples/train.py --env MARVL-reach-v0 --algo furl --backbone mini   # or --algo relay
    tensorboard --logdir runs/

- ``--lib sb3`` is the reference implementation (PyTorch); ``--lib sbx`` runs the same algorithms and the
  same SB3 VecEnv in JAX, with a ~2.5x cheaper update on this CPU (docs/site/performance.md, "Training loop").
- Every ``--eval-every`` steps: ``--eval-episodes`` episodes on a separate env (reward ``sparse``, so it
  renders nothing; fixed seeds from 10000; the deterministic policy). Success rate = fraction of episodes
  with any successful step; rows go to ``<run>/evals.csv``.
- Task layout: where the env's layout is fixed (Meta-World's hidden goal, the paper's protocol), the
  training and evaluation envs share ``layout_seed`` (default: the run seed), so the policy is evaluated
  on the task it trained on, as FuRL does; the evaluation episodes are then the same episode (fixed
  layout, deterministic policy and simulator), so ``--eval-episodes`` defaults to 1 there (10 otherwise).
- Resumable: at each evaluation the model and its replay buffer go to ``<run>/checkpoint/`` (atomically
  replaced); run the same command again after an interruption and it continues from there. A finished
  run writes ``<run>/done.json`` and is skipped. The episode in progress at the interruption is lost;
  SB3's ``<run>/progress.csv`` keeps its rows up to the checkpoint and goes on after them. A run holds
  ``<run>/.lock`` while it runs: a second run of the same folder is refused.
- ``--algo relay`` / ``furl``: two SAC agents sharing one buffer (FuRL's code: lr 1e-4, tau 0.01, rho 0.05, the
  sparse reward ``success-1``); the env runs ``--reward clip`` (default for them) with rho 0, the learner adds
  rho * its own VLM reward (Relay: the env's r_vlm, stored; FuRL: a learned projection's cosine, per batch).
  One env (``--n-envs 1``); the VLM agent is the policy evaluated. The same evals.csv, checkpoints and resume.
- Logs to TensorBoard: SB3's rollout/success_rate and ep_rew_mean, and the reward diagnostics
  (marvl/r_vlm, marvl/score, marvl/stage, marvl/theta, marvl/r_task averaged over the logging interval).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import importlib.util
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a source checkout

from marvl_envs.specs import RENDER_QUALITIES
from marvl_envs.threads import limit_threads

# the paper's SAC settings (Appendix B, Table "Hyperparameters for MARVL and Baselines")
PAPER = {"learning_rate": 3e-4, "batch_size": 256, "tau": 0.005, "gamma": 0.99, "learning_starts": 10_000}
NET = [256, 256]
EVAL_SEED = 10_000  # far from the training episodes' seeds (drawn from the run seed) and mini's held-out 100-104
EVALS_FILE, DONE_FILE, CHECKPOINT_DIR = "evals.csv", "done.json", "checkpoint"
PROGRESS_FILE, LOCK_FILE = "progress.csv", ".lock"  # SB3's CSV log; held by the run using the folder
STEP_COLUMN = "time/total_timesteps"  # SB3's step count in progress.csv
RELAY_ALGOS = ("relay", "furl")  # examples/relay.py, examples/furl.py: the FuRL codebase's baselines


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="MARVL-drawer-open-v0")
    parser.add_argument("--lib", choices=("sb3", "sbx"), default="sbx")
    parser.add_argument("--algo", choices=("sac", "td3", "crossq", *RELAY_ALGOS), default="sac")
    parser.add_argument("--reward", help="reward mode (default: marvl; clip for relay/furl, the env's r_vlm they use)")
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--n-envs", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-starts", type=int, default=PAPER["learning_starts"])
    parser.add_argument("--calibration", default="auto", help="calibration file, 'auto', or 'online'")
    parser.add_argument(
        "--task-reward", choices=("success", "success-1"),
        help="the sparse task reward's convention: 1/0 (the paper's text; default) or -1/0 (the paper's code, FuRL's; "
        "default for relay/furl)",
    )  # fmt: skip
    parser.add_argument(
        "--shaping", choices=("absolute", "potential"), default="absolute",
        help="rho * r_vlm (the paper's) or potential-based rho * (gamma * r_vlm' - r_vlm) with the learner's gamma",
    )  # fmt: skip
    parser.add_argument(
        "--param", action="append", default=[], metavar="KEY=NUMBER", type=reward_param,
        help="a reward parameter over the registry's (repeatable), e.g. --param gate_floor=0.5; the default run name "
        "then ends with each KEY<NUMBER>",
    )  # fmt: skip
    parser.add_argument("--goal-observation", choices=("hidden", "visible"), help="Meta-World (default: hidden)")
    parser.add_argument(
        "--image-size", type=int,
        help="square frame side (default: twice the backbone's input size, at most the suite's 224: 128 for mini, "
        "224 for CLIP; sparse and dense rewards render nothing)",
    )  # fmt: skip
    parser.add_argument(
        "--render-quality", choices=RENDER_QUALITIES, help="the env's render_quality (MuJoCo; default: the suite's)"
    )
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument(
        "--eval-episodes", type=int, help="episodes per evaluation (default: 1 on a fixed layout, else 10)"
    )
    parser.add_argument("--layout", choices=("fixed", "episode"), help="task layout (default: the env's)")
    parser.add_argument("--layout-seed", type=int, help="seed of a fixed layout (default: --seed)")
    parser.add_argument(
        "--pause-at", type=int, help="stop after the checkpoint at this step; the same command without it resumes"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="cap every CPU thread pool at N (default 1; 0: the libraries' own sizes)"
    )
    parser.add_argument("--out", type=Path, default=Path("runs"))
    parser.add_argument("--name", help="run folder name (default: <env>-<lib>-<algo>-<reward>-<backbone>-s<seed>)")
    parser.add_argument("--log-interval", type=int, default=4, help="episodes between log rows")
    parser.add_argument("--stats-window", type=int, default=100, help="episodes SB3's success rate averages over")
    args = parser.parse_args(argv)
    if args.threads < 0:
        parser.error("--threads must be >= 0")
    for flag in ("steps", "eval_every", "eval_episodes", "n_envs"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1")
    relay_like = args.algo in RELAY_ALGOS
    if args.reward is None:
        args.reward = "clip" if relay_like else "marvl"
    if args.task_reward is None:
        args.task_reward = "success-1" if relay_like else "success"
    if relay_like:
        check_relay_args(parser, args)
    return args


def check_relay_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """What relay/furl run with (no marvl_envs import here: parse_args runs before limit_threads)."""
    if args.algo == "furl" and args.reward != "clip":
        parser.error("--algo furl learns its own VLM reward from the frames' embeddings: --reward must be clip "
                     "(its text and goal embeddings: the instruction's and the final goal image's)")  # fmt: skip
    if args.reward in ("sparse", "dense"):  # the modes without an r_vlm (marvl_envs.reward.modes: not shaped)
        parser.error(f"--algo relay stores the env's r_vlm: --reward {args.reward} has none (e.g. clip, marvl)")
    if args.shaping != "absolute":
        parser.error(f"--algo {args.algo} adds rho * its VLM reward itself (FuRL's code): --shaping must be absolute")
    if any(key == "rho" for key, _ in args.param):
        parser.error(f"--algo {args.algo} runs the env with rho 0 and adds FuRL's rho 0.05 itself: no --param rho")
    if args.n_envs != 1:
        parser.error(f"--algo {args.algo} runs one env (FuRL's loop): --n-envs must be 1")


def resolve_layout_args(args: argparse.Namespace) -> None:
    """Is the env's layout fixed (then the eval env shares its layout_seed)? Called after limit_threads: it
    imports marvl_envs.env (numpy, gymnasium)."""
    import marvl_envs  # noqa: F401  (registers the ids layout_for looks up)
    from marvl_envs.env import layout_for

    try:
        args.fixed_layout = layout_for(args.env, args.goal_observation, args.layout) == "fixed"
    except ValueError as exc:  # an unknown id: a MarvlError
        raise SystemExit(f"--env: {exc}") from None
    if args.layout_seed is not None and not args.fixed_layout:
        raise SystemExit("--layout-seed applies to a fixed layout; this env draws a new layout every episode")
    if args.eval_episodes is None:
        args.eval_episodes = 1 if args.fixed_layout else 10


def layout_options(args: argparse.Namespace) -> dict[str, Any]:
    """The layout make options the training env and the evaluation env share."""
    options: dict[str, Any] = {} if args.layout is None else {"layout": args.layout}
    if args.fixed_layout:
        options["layout_seed"] = args.seed if args.layout_seed is None else args.layout_seed
    return options


def reward_param(pair: str) -> tuple[str, int | float]:
    """``--param KEY=NUMBER``: every reward parameter is a number (the key is checked against them by the env)."""
    key, sep, raw = pair.partition("=")
    for cast in (int, float):
        try:
            if sep and key:
                return key, cast(raw)
        except ValueError:
            pass
    raise argparse.ArgumentTypeError(f"{pair!r}: expected KEY=NUMBER, e.g. gate_floor=0.5")


def run_name(args: argparse.Namespace) -> str:
    params = "".join(f"-{key}{value}" for key, value in args.param)
    return args.name or f"{args.env}-{args.lib}-{args.algo}-{args.reward}-{args.backbone}-s{args.seed}{params}"


def example_module(name: str) -> Any:
    """examples/ is not a package: load ``examples/<name>.py`` once, under a private module name."""
    key = f"marvl_examples_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, Path(__file__).resolve().with_name(f"{name}.py"))
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


def algorithm_class(lib: str, algo: str) -> Any:
    if algo == "relay":
        return example_module("relay").Relay  # its agents are sbx's or SB3's SAC (the lib travels in its checkpoint)
    if algo == "furl":
        return example_module("furl").FuRL
    if lib == "sbx":
        import sbx

        return {"sac": sbx.SAC, "td3": sbx.TD3, "crossq": sbx.CrossQ}[algo]
    import stable_baselines3 as sb3

    if algo == "crossq":
        raise SystemExit("--algo crossq is sbx's (or sb3-contrib's); use --lib sbx")
    return {"sac": sb3.SAC, "td3": sb3.TD3}[algo]


def env_options(args: argparse.Namespace) -> dict[str, Any]:
    options: dict[str, Any] = {"reward": args.reward, "terminate_on_success": False, **layout_options(args)}
    if args.task_reward != "success":  # unset stays the env's default, so runs made before the option are unchanged
        options["task_reward"] = args.task_reward
    if args.shaping == "potential":
        options.update(shaping="potential", gamma=PAPER["gamma"])  # the learner's discount
    if args.goal_observation:
        options["goal_observation"] = args.goal_observation
    if args.image_size:
        options["image_size"] = (args.image_size, args.image_size)
    from marvl_envs.reward.modes import get_mode

    options.update(dict(args.param))  # gym.make checks the keys and the values (RewardParams)
    if args.algo in RELAY_ALGOS:
        options["rho"] = 0.0  # the env's reward is r_task; the learner adds rho * its own VLM reward
        if args.algo == "furl":
            options["info_embedding"] = True  # the frame embeddings its projection is trained on
    if get_mode(args.reward).uses_vlm:  # the modes that render and encode (not the state controls)
        options.update(backbone=args.backbone, calibration=None if args.calibration == "online" else args.calibration)
        if args.render_quality:  # frames only exist in the modes that score them
            options["render_quality"] = args.render_quality
    return options


def build_model(args: argparse.Namespace, venv: Any) -> Any:
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise

    act_dim = venv.action_space.shape[0]
    if args.algo in RELAY_ALGOS:  # FuRL's code's settings (relay.FURL_SAC, relay.RELAY, furl.FURL)
        return algorithm_class(args.lib, args.algo)(
            venv, lib=args.lib, seed=args.seed, learning_starts=min(args.learning_starts, args.steps),
            buffer_size=max(args.steps, 1), stats_window_size=args.stats_window,
        )  # fmt: skip
    common: dict[str, Any] = dict(
        learning_rate=PAPER["learning_rate"],
        batch_size=PAPER["batch_size"],
        gamma=PAPER["gamma"],
        learning_starts=min(args.learning_starts, args.steps),
        buffer_size=max(args.steps, 1),  # the whole run fits; a 1M default would pickle 1M rows per checkpoint
        policy_kwargs={"net_arch": NET},
        seed=args.seed,
        stats_window_size=args.stats_window,
        verbose=1,
    )
    cls = algorithm_class(args.lib, args.algo)
    if args.algo == "sac":
        return cls("MlpPolicy", venv, tau=PAPER["tau"], target_entropy=-act_dim / 2, **common)
    if args.algo == "td3":
        noise = NormalActionNoise(np.zeros(act_dim), 0.1 * np.ones(act_dim))
        return cls("MlpPolicy", venv, tau=PAPER["tau"], action_noise=noise, **common)
    # CrossQ: no target network (no tau); its own defaults otherwise, with the paper's lr/batch/gamma/net
    return cls("MlpPolicy", venv, target_entropy=-act_dim / 2, **common)


def make_callbacks(args: argparse.Namespace, run_dir: Path, wall_before: float = 0.0) -> list[Any]:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.callbacks import BaseCallback

    class RewardDiagnostics(BaseCallback):
        """Averages the env's reward diagnostics over each logging interval into TensorBoard."""

        KEYS = ("r_vlm", "score", "stage", "theta", "r_task", "goal_similarity")

        def __init__(self) -> None:
            super().__init__()
            self._sums: dict[str, list[float]] = {k: [] for k in self.KEYS}

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                for key in self.KEYS:
                    value = info.get(key)
                    if value is not None:
                        self._sums[key].append(float(value))
            return True

        def _on_rollout_end(self) -> None:
            for key, values in self._sums.items():
                if values:
                    self.logger.record(f"marvl/{key}", float(np.mean(values)))
                values.clear()

    class EvaluateAndCheckpoint(BaseCallback):
        """Success rate on a separate env every ``eval_every`` steps, then a resumable checkpoint."""

        def __init__(self) -> None:
            super().__init__()
            options: dict[str, Any] = {"reward": "sparse", "terminate_on_success": True, **layout_options(args)}
            if args.goal_observation:
                options["goal_observation"] = args.goal_observation
            self.eval_env = gym.make(args.env, **options)
            # the run's clock goes on from the checkpoint's, so evals.csv's wall_s is the run's whole time
            self.t0 = time.perf_counter() - wall_before
            self.next_eval = 0

        def _on_training_start(self) -> None:
            done = self.num_timesteps
            self.next_eval = (done // args.eval_every + 1) * args.eval_every
            if done == 0 and not (run_dir / EVALS_FILE).exists():
                self._evaluate()  # the untrained policy: step 0 of every curve

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval += args.eval_every
                self._evaluate()
                save_checkpoint(self.model, run_dir, self.num_timesteps, time.perf_counter() - self.t0)
                if args.pause_at is not None and self.num_timesteps >= args.pause_at:
                    print(f"paused at step {self.num_timesteps} (checkpoint written)", flush=True)
                    return False  # SB3 stops learning; main() writes no done.json
            return True

        def _evaluate(self) -> None:
            successes, returns = [], []
            for i in range(args.eval_episodes):
                obs, _ = self.eval_env.reset(seed=EVAL_SEED + i)
                done, success, ret = False, False, 0.0
                while not done:
                    action, _ = self.model.predict(obs, deterministic=True)
                    obs, reward, terminated, truncated, info = self.eval_env.step(action)
                    success = success or bool(info.get("is_success"))
                    ret += float(reward)
                    done = terminated or truncated
                successes.append(success)
                returns.append(ret)
            rate = float(np.mean(successes))
            self.logger.record("eval/success_rate", rate)
            append_row(run_dir / EVALS_FILE, {"step": self.num_timesteps, "success_rate": rate,
                                              "mean_return": float(np.mean(returns)),
                                              "wall_s": round(time.perf_counter() - self.t0, 1)})  # fmt: skip
            print(f"[eval] step {self.num_timesteps}: success rate {rate:.2f}", flush=True)

        def _on_training_end(self) -> None:
            self.eval_env.close()

    return [RewardDiagnostics(), EvaluateAndCheckpoint()]


def append_row(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(model: Any, run_dir: Path, steps: int, wall_s: float) -> None:
    """Model + replay buffer into a fresh folder, then swapped in: an interruption leaves the old one whole."""
    tmp, final = run_dir / f"{CHECKPOINT_DIR}.partial", run_dir / CHECKPOINT_DIR
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    model.save(tmp / "model.zip")
    model.save_replay_buffer(tmp / "replay_buffer.pkl")
    (tmp / "state.json").write_text(json.dumps({"steps": steps, "wall_s": round(wall_s, 1)}))
    old = run_dir / f"{CHECKPOINT_DIR}.old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def trim_evals(path: Path, up_to: int) -> None:
    """Drop evaluation rows past the checkpoint we resume from (they will be measured again)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= up_to]
    path.unlink()
    for row in rows:
        append_row(path, row)


def kept_progress_rows(path: Path, up_to: int) -> tuple[list[str], list[dict[str, str]]]:
    """progress.csv's header and its complete rows up to step ``up_to`` (later ones will be logged again)."""
    if not path.exists():
        return [], []
    text = path.read_text()
    if not text.endswith("\n"):  # a row cut short by the kill
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(text.splitlines())
    rows = [r for r in reader if not r.get(STEP_COLUMN) or float(r[STEP_COLUMN]) <= up_to]
    return list(reader.fieldnames or []), rows


def resumed_csv_format(path: Path, up_to: int) -> Any:
    """An SB3 CSV writer that goes on after progress.csv's rows up to ``up_to``, instead of starting it over.

    SB3's CSVOutputFormat opens its file with "w+" (a resume would lose every earlier row); this one is
    given the existing file, rewritten to the rows before the checkpoint, and its columns as its keys: new
    columns are then added by SB3's own code (which pads the earlier rows), missing ones stay empty.
    """
    from stable_baselines3.common.logger import CSVOutputFormat

    from marvl_envs.fileio import atomic_write

    header, rows = kept_progress_rows(path, up_to)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, lineterminator="\n")
    if header:
        writer.writeheader()
        writer.writerows(rows)
    atomic_write(path, buffer.getvalue().encode())  # a kill now still leaves the earlier rows on disk
    fmt = CSVOutputFormat(os.devnull)  # its own open() would truncate progress.csv
    fmt.file.close()
    fmt.file = path.open("r+")  # SB3 rewrites the header in place when columns are added: not append mode
    fmt.file.seek(0, os.SEEK_END)
    fmt.keys = header
    return fmt


def configure_logger(run_dir: Path, resume_from: int | None) -> Any:
    """SB3's stdout + CSV + TensorBoard logger; on a resume from step ``resume_from`` progress.csv is continued."""
    from stable_baselines3.common.logger import Logger, configure, make_output_format

    if resume_from is None:
        return configure(str(run_dir), ["stdout", "csv", "tensorboard"])
    formats = [make_output_format("stdout", str(run_dir)), resumed_csv_format(run_dir / PROGRESS_FILE, resume_from),
               make_output_format("tensorboard", str(run_dir))]  # fmt: skip
    return Logger(folder=str(run_dir), output_formats=formats)


@contextlib.contextmanager
def run_lock(run_dir: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``run_dir`` for this process; a second run on the same folder is refused."""
    path = run_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not O_TRUNC: the holder's pid stays readable
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise SystemExit(
                f"{run_dir} is in use by another run (pid {holder}, lock {path}); two runs in one folder would "
                "overwrite each other's checkpoints: wait for it to end, or give this one another --name or --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock (the kernel does so too when the process is killed)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.threads:
        limit_threads(args.threads)  # before jax / torch / mujoco start their pools
    resolve_layout_args(args)
    run_dir = args.out / run_name(args)
    run_dir.mkdir(parents=True, exist_ok=True)
    with run_lock(run_dir):  # checked under the lock: a run that just finished is skipped, not redone
        if (run_dir / DONE_FILE).exists():
            print(f"skip {run_dir} (done)")
            return
        run_training(args, run_dir)


def run_training(args: argparse.Namespace, run_dir: Path) -> None:
    """Train (or resume) the run in ``run_dir``; the caller holds its lock."""
    from marvl_envs.sb3 import make_sb3_vec_env

    (run_dir / "args.json").write_text(json.dumps({k: str(v) for k, v in vars(args).items()}, indent=1))
    venv = make_sb3_vec_env(args.env, n_envs=args.n_envs, seed=args.seed, **env_options(args))
    checkpoint = run_dir / CHECKPOINT_DIR
    wall_before, resume_from = 0.0, None
    if (checkpoint / "state.json").exists():
        state = json.loads((checkpoint / "state.json").read_text())
        model = algorithm_class(args.lib, args.algo).load(checkpoint / "model.zip", env=venv)
        model.load_replay_buffer(checkpoint / "replay_buffer.pkl")
        trim_evals(run_dir / EVALS_FILE, state["steps"])
        wall_before, resume_from = float(state.get("wall_s", 0.0)), int(state["steps"])
        print(f"resuming {run_dir} from step {state['steps']}")
    else:
        (run_dir / EVALS_FILE).unlink(missing_ok=True)
        model = build_model(args, venv)
    model.set_logger(configure_logger(run_dir, resume_from))
    t0, start = time.perf_counter(), model.num_timesteps
    remaining = args.steps - model.num_timesteps
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=make_callbacks(args, run_dir, wall_before),
            log_interval=args.log_interval,
            reset_num_timesteps=False,
        )
    wall = time.perf_counter() - t0
    if model.num_timesteps < args.steps:  # paused (--pause-at): the checkpoint is what the next run resumes
        venv.close()
        return
    done = {
        "steps": int(model.num_timesteps),
        "wall_s": round(wall_before + wall, 1),  # the whole run's, up to its checkpoints
        "wall_s_this_part": round(wall, 1),
        "steps_per_s_this_part": round((model.num_timesteps - start) / max(wall, 1e-9), 2),
    }
    (run_dir / DONE_FILE).write_text(json.dumps(done))
    shutil.rmtree(checkpoint, ignore_errors=True)  # replay buffers are large; the result is evals.csv
    venv.close()
    print(f"done {run_dir}: {done}")


if __name__ == "__main__":
    main()
