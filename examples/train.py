"""Train SB3 SAC or TD3 on a MARVL env with the paper's hyperparameters (Appendix B).

    python examples/train_sb3.py --env MARVL-drawer-open-v0 --reward marvl --backbone mini --steps 100000
    tensorboard --logdir runs/

Logs to TensorBoard: SB3's rollout/success_rate and ep_rew_mean, and the reward diagnostics
(marvl/r_vlm, marvl/score, marvl/stage, marvl/theta, marvl/r_task averaged over the logging
interval). Writes runs/<name>/progress.csv for examples/plot_success.py. CPU-runnable at small
budgets; uses the GPU when present.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise

from marvl_envs.sb3 import make_sb3_vec_env

# the paper's SAC settings (Appendix B, Table "Hyperparameters for MARVL and Baselines")
PAPER = {"learning_rate": 3e-4, "batch_size": 256, "tau": 0.005, "gamma": 0.99, "learning_starts": 10_000}
NET = [256, 256]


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="MARVL-drawer-open-v0")
    parser.add_argument("--algo", choices=("sac", "td3"), default="sac")
    parser.add_argument("--reward", default="marvl")
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--n-envs", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-starts", type=int, default=PAPER["learning_starts"])
    parser.add_argument("--calibration", default="auto", help="calibration file, 'auto', or 'online'")
    parser.add_argument("--out", type=Path, default=Path("runs"))
    parser.add_argument("--log-interval", type=int, default=4, help="episodes between log rows")
    parser.add_argument(
        "--stats-window", type=int, default=100, help="episodes the logged success rate averages over (SB3: 100)"
    )
    args = parser.parse_args()

    calibration = None if args.calibration == "online" else args.calibration
    env_kwargs = {"reward": args.reward, "terminate_on_success": False}
    if args.reward not in ("sparse", "dense"):
        env_kwargs.update(backbone=args.backbone, calibration=calibration)
    venv = make_sb3_vec_env(args.env, n_envs=args.n_envs, seed=args.seed, **env_kwargs)
    act_dim = venv.action_space.shape[0]
    common = dict(
        learning_rate=PAPER["learning_rate"],
        batch_size=PAPER["batch_size"],
        tau=PAPER["tau"],
        gamma=PAPER["gamma"],
        learning_starts=min(args.learning_starts, args.steps),
        policy_kwargs={"net_arch": NET},
        seed=args.seed,
        stats_window_size=args.stats_window,
        verbose=1,
    )
    if args.algo == "sac":
        model = SAC("MlpPolicy", venv, target_entropy=-act_dim / 2, **common)
    else:
        noise = NormalActionNoise(np.zeros(act_dim), 0.1 * np.ones(act_dim))
        model = TD3("MlpPolicy", venv, action_noise=noise, **common)
    name = f"{args.env}-{args.algo}-{args.reward}-{args.backbone}-s{args.seed}"
    model.set_logger(configure(str(args.out / name), ["stdout", "csv", "tensorboard"]))
    model.learn(total_timesteps=args.steps, callback=RewardDiagnostics(), log_interval=args.log_interval)
    model.save(args.out / name / "model")
    print(f"saved {args.out / name / 'model.zip'}")


if __name__ == "__main__":
    main()
