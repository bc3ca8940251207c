"""Ray RLlib integration: MARVL's success rate and reward diagnostics in RLlib's metrics.

RLlib's new API stack runs a MARVL id by string with nothing from this module::

    from ray.rllib.algorithms.ppo import PPOConfig
    from marvl_envs.rllib import MarvlMetricsCallback

    config = (
        PPOConfig()
        .environment("marvl_envs:MARVL-reach-v0", env_config={"backbone": "mini"})
        .env_runners(num_env_runners=2, num_envs_per_env_runner=4, gym_env_vectorize_mode="vector_entry_point")
        .callbacks(MarvlMetricsCallback)
    )
    algo = config.build_algo()
    algo.train()["env_runners"]["marvl/success_rate"]

How RLlib 2.61 builds it (``SingleAgentEnvRunner.make_env``): every env runner process calls
``gym.make_vec(env, num_envs=num_envs_per_env_runner, vectorization_mode=gym_env_vectorize_mode, **env_config)``.

- ``"marvl_envs:"`` before the id makes Gymnasium import ``marvl_envs`` in that process, which registers the
  ids; a bare ``"MARVL-reach-v0"`` is unknown there unless something else imported the package first.
- ``env_config`` holds ``gym.make`` options (``backbone``, ``reward``, ``image_size``, ``calibration``, ...,
  and ``max_episode_steps``).
- ``gym_env_vectorize_mode="vector_entry_point"`` gives each runner MARVL's own vector env
  (:class:`marvl_envs.vector.MarvlVectorEnv`): one encoder per runner, one batched forward for all of the
  runner's sub-envs per step, one CTS threshold shared by them. RLlib's default, ``"sync"``, also works but
  builds ``num_envs_per_env_runner`` separate envs that encode one frame at a time and calibrate one
  threshold each; :class:`MarvlMetricsCallback` logs a warning when it sees that.

Calibration is per runner with the default online calibration: each runner's vector env calibrates its
own threshold over its first ``calibration_steps`` sub-env steps, as one process would (runners share no
env state). For one threshold in every runner and no calibration window, write a file once with
``marvl calibrate <id>`` and pass ``env_config={"calibration": "<path>"}`` (the path must exist on every
node; ``"auto"`` looks in each node's ``$MARVL_CACHE``).
"""

from __future__ import annotations

import logging
from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

logger = logging.getLogger(__name__)

# the info keys of a MarvlEnv step that become per-episode metrics (absent keys, e.g. r_vlm of
# reward="sparse", are skipped)
_STEP_MEAN_KEYS = ("r_vlm", "goal_similarity", "calibrating")
_DEFAULT_WINDOW = 100


class MarvlMetricsCallback(RLlibCallback):
    """Logs, per finished episode, MARVL's diagnostics into the env runners' metrics.

    Keys (under ``result["env_runners"]``, each a mean over the last ``metrics_num_episodes_for_smoothing``
    episodes, as RLlib's own ``episode_return_mean``):

    - ``marvl/success_rate``: 1 for an episode with any successful step (``info["is_success"]``), else 0
    - ``marvl/r_vlm``, ``marvl/goal_similarity``: the episode's mean (VLM reward modes)
    - ``marvl/stage``: the stage index the episode ended in (VLM modes)
    - ``marvl/calibrating``: fraction of the episode's steps inside the online calibration window (VLM modes)
    - ``marvl/theta``: the CTS threshold of the last step's stage, once calibrated

    Per step it only adds a few numbers to ``episode.custom_data``, which RLlib carries over when it cuts
    an episode into rollout fragments, so an episode longer than a fragment is summarised whole.
    """

    def on_environment_created(self, *, env_runner: Any, env: Any, **kwargs: Any) -> None:
        sub_envs = getattr(env, "envs", None)
        if type(env).__name__ == "SyncVectorEnv" and sub_envs and _is_marvl(sub_envs[0]):
            logger.warning(
                "MARVL env runner got a SyncVectorEnv of %d MarvlEnvs: each sub-env encodes its own frame and "
                'calibrates its own threshold. Set .env_runners(gym_env_vectorize_mode="vector_entry_point") '
                "for MARVL's batched vector env (one encoder forward per step, one threshold per runner).",
                len(sub_envs),
            )

    def on_episode_start(self, *, episode: Any, **kwargs: Any) -> None:
        episode.custom_data["marvl"] = {"steps": 0, "success": False, "sums": {}, "last": {}}

    def on_episode_step(self, *, episode: Any, **kwargs: Any) -> None:
        acc = episode.custom_data.get("marvl")
        if acc is None:  # an episode begun before this callback was attached
            return
        info = episode.get_infos(-1)
        acc["steps"] += 1
        acc["success"] = acc["success"] or bool(info.get("is_success", False))
        for key in _STEP_MEAN_KEYS:
            if info.get(key) is not None:
                acc["sums"][key] = acc["sums"].get(key, 0.0) + float(info[key])
        # next_stage: the stage after this step's transition, i.e. where the episode is now
        if info.get("next_stage") is not None:
            acc["last"]["stage"] = int(info["next_stage"])
        if info.get("theta") is not None:
            acc["last"]["theta"] = float(info["theta"])

    def on_episode_end(
        self, *, episode: Any, env_runner: Any = None, metrics_logger: Any = None, **kwargs: Any
    ) -> None:
        acc = episode.custom_data.get("marvl")
        if acc is None or metrics_logger is None or acc["steps"] == 0:
            return
        window = getattr(getattr(env_runner, "config", None), "metrics_num_episodes_for_smoothing", _DEFAULT_WINDOW)
        values: dict[str, float] = {"success_rate": float(acc["success"])}
        values.update({key: total / acc["steps"] for key, total in acc["sums"].items()})
        values.update(acc["last"])
        for key, value in values.items():
            metrics_logger.log_value(f"marvl/{key}", value, reduce="mean", window=window)


def _is_marvl(env: Any) -> bool:
    from marvl_envs.env import MarvlEnv

    return isinstance(getattr(env, "unwrapped", env), MarvlEnv)


__all__ = ["MarvlMetricsCallback"]
