"""Other RL libraries train on a MARVL id string unchanged: RL Baselines3 Zoo through its own entry point.

``python -m rl_zoo3.train --algo sac --env MARVL-reach-v0 --gym-packages marvl_envs -conf
examples/zoo/sac_marvl.yml`` as a user runs it (short budget, the offline ``mini`` backbone), then the
saved model is loaded back to check that the config's hyperparameters reached SAC.
"""

from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import yaml

import marvl_envs

REPO = Path(__file__).resolve().parents[1]
ZOO_CONFIG = REPO / "examples" / "zoo" / "sac_marvl.yml"
PAPER_SAC = {"learning_rate": 3e-4, "batch_size": 256, "tau": 0.005, "gamma": 0.99, "learning_starts": 10_000}


def test_zoo_config_has_the_paper_settings() -> None:
    config = yaml.safe_load(ZOO_CONFIG.read_text(encoding="utf-8"))
    default = config["default"]
    for key, value in PAPER_SAC.items():
        assert default[key] == value, key
    assert eval(default["policy_kwargs"]) == {"net_arch": [256, 256]}  # zoo evals this string the same way
    env = gym.make("MARVL-reach-v0", reward="sparse")
    assert default["target_entropy"] == -env.action_space.shape[0] / 2
    env.close()
    assert {"reward", "backbone"} <= set(default["env_kwargs"])
    for key in config:  # every other key is an id zoo can look up
        assert key == "default" or key in marvl_envs.ENV_IDS, key


@pytest.mark.expensive
def test_rl_zoo3_trains_sac_on_a_marvl_id(tmp_path: Path) -> None:
    # in the dev extra: a missing rl_zoo3 fails here rather than skipping
    assert importlib.util.find_spec("rl_zoo3") is not None, "rl_zoo3 is not installed: pip install -e '.[dev]'"
    from stable_baselines3 import SAC

    steps, episode = 200, 50
    cmd = [
        *(sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "MARVL-reach-v0"),
        *("--gym-packages", "marvl_envs", "-conf", str(ZOO_CONFIG), "-f", str(tmp_path / "logs")),
        *("-n", str(steps), "-params", "learning_starts:100", "--seed", "0", "--num-threads", "1"),
        # zoo's documented way to pass options; they also reach its evaluation env (1 episode at step 150);
        # calibration_steps:50 switches the gated MARVL reward on within the run
        *("--env-kwargs", "reward:'marvl'", "backbone:'mini'", "calibration_steps:50", f"max_episode_steps:{episode}"),
        *("--eval-freq", "150", "--eval-episodes", "1", "--log-interval", "1"),
    ]
    pythonpath = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, MARVL_CACHE=str(tmp_path / "cache"), PYTHONPATH=pythonpath)
    env.pop("MARVL_BACKBONE", None)  # the backbone must come from --env-kwargs, for the eval env too
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    run = tmp_path / "logs" / "sac" / "MARVL-reach-v0_1"
    # SB3's logger table: rollout/ep_rew_mean and success_rate (fed by info["is_success"]), then eval/
    assert "ep_rew_mean" in proc.stdout and "success_rate" in proc.stdout and "eval/" in proc.stdout
    with open(run / "0.monitor.csv", encoding="utf-8") as f:
        next(f)  # the monitor's JSON header line
        rows = list(csv.DictReader(f))
    assert len(rows) == steps // episode
    assert all(int(row["l"]) == episode and row["is_success"] in ("True", "False") for row in rows)
    assert (run / "evaluations.npz").is_file() and (run / "best_model.zip").is_file()

    model = SAC.load(run / "MARVL-reach-v0.zip", device="cpu")
    assert model.observation_space.shape == (39,) and model.action_space.shape == (4,)
    assert model.target_entropy == -2.0 and model.batch_size == 256 and model.tau == 0.005
    assert model.policy_kwargs["net_arch"] == [256, 256] and model.actor.net_arch == [256, 256]
    assert (run / "MARVL-reach-v0" / "config.yml").is_file()  # zoo's record of the hyperparameters used
