# RL Baselines3 Zoo hyperparameters for SAC on MARVL envs: the paper's settings (Appendix B).
#
#   pip install "marvl-envs[all]" rl_zoo3
#   python -m rl_zoo3.train --algo sac --env MARVL-reach-v0 --gym-packages marvl_envs \
#       -conf examples/zoo/sac_marvl.yml --env-kwargs "reward:'marvl'" "backbone:'mini'"
#
# Keys are env ids; `default` covers every Meta-World id (all have a 4-d action space).
# zoo needs --gym-packages marvl_envs: it checks the id against the registry before gym.make, so the
# "marvl_envs:MARVL-reach-v0" form is refused there.
# env_kwargs: rl_zoo3 2.9.2 gives the ones below to the training env only; its evaluation env (on by
# default, every 25k steps) gets gym.make's defaults (reward marvl with the paper's CLIP backbone, which
# needs downloaded weights) unless the options come from --env-kwargs (used for both envs, replacing the
# block below, not merged) or --eval-env-kwargs. --env-kwargs values are Python expressions, as above.
# Or pass --eval-freq -1 (no evaluation env), or set MARVL_BACKBONE=mini. -n N changes the budget.

default: &sac_marvl
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  learning_rate: 0.0003
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  learning_starts: 10000
  buffer_size: 1000000
  train_freq: 1
  gradient_steps: 1
  # -act_dim / 2 (zoo passes target_entropy to SAC as given, so it is a number per action size)
  target_entropy: -2.0
  policy_kwargs: "dict(net_arch=[256, 256])"
  # log info["is_success"] to monitor.csv too (SB3 logs rollout/success_rate from it anyway)
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  env_kwargs:
    reward: marvl
    backbone: mini # the offline backbone; drop it for the paper's CLIP (downloaded weights)
    calibration: auto # a `marvl calibrate` file when one exists, else online calibration

# Panda-Gym: 3-d actions for reach / push / slide, 4-d for pick-and-place / stack / flip
MARVL-panda-reach-v0: &sac_marvl_3d
  <<: *sac_marvl
  target_entropy: -1.5
MARVL-panda-push-v0: *sac_marvl_3d
MARVL-panda-slide-v0: *sac_marvl_3d
MARVL-panda-pick-and-place-v0: *sac_marvl
MARVL-panda-stack-v0: *sac_marvl
MARVL-panda-flip-v0: *sac_marvl
