"""``marvl demo``: make an env, roll out its scripted expert, and draw what the cameras see and the reward.

Writes ``<out>/<env-id>-cameras.png`` (every camera of the task at a few moments of the rollout) and
``<out>/<env-id>-reward.png`` (r_vlm per reward mode along the same rollout, stage changes marked,
with the backend's dense reward for reference), and prints a short summary.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from marvl_envs import catalog
from marvl_envs.errors import MarvlInputError, unknown_choice

DEMO_MODES = ("clip", "tdp", "marvl")


def rollout(env_id: str, seed: int, **make_kwargs: Any) -> dict[str, Any]:
    """One oracle episode (until success + a few steps, or the episode limit); per-step records."""
    import gymnasium as gym

    env = gym.make(env_id, **make_kwargs)
    base: Any = env.unwrapped
    model = base.reward_model
    if model is not None and model.mode.gated and not model.calibrator.ready:
        # CTS needs its threshold before it lets any reward through: calibrate on random actions, on the layout
        # the rollout shows (a threshold is used only on the layout it was measured on; a fixed layout is its seed's)
        env.action_space.seed(seed)
        env.reset(seed=seed)
        for _ in tqdm(range(model.params.calibration_steps), desc=f"calibrating ({make_kwargs.get('reward')})"):
            if any(env.step(env.action_space.sample())[2:4]):
                env.reset()
    _, info = env.reset(seed=seed)
    oracle = base.sim.make_oracle()
    records: list[dict[str, Any]] = []
    states = [base.sim.get_state()]
    after_success = 0
    for _ in range(base.max_episode_steps):
        _, reward, terminated, truncated, info = env.step(oracle())
        records.append({"reward": reward, **{k: v for k, v in info.items() if np.isscalar(v) or v is None}})
        states.append(base.sim.get_state())
        after_success += bool(info["is_success"])
        if terminated or truncated or after_success > 10:
            break
    result = {"records": records, "env": env, "states": states}
    return result


def _check_out_dir(out_dir: Path) -> None:
    """Refuse an output folder that is, or lies under, an existing file."""
    for path in (out_dir, *out_dir.parents):
        if path.exists():
            if not path.is_dir():
                raise MarvlInputError(f"--out {out_dir}: {path} is a file, not a folder; choose another output folder")
            return


def run_demo(
    env_id: str,
    backbone: str = "mini",
    out_dir: Path = Path("marvl-demo"),
    seed: int = 0,
    reward: str = "marvl",
    calibration_steps: int = 500,
) -> dict[str, Path]:
    from marvl_envs.plotting import subplots

    if env_id not in catalog.env_ids():  # before anything is made or written: no empty folder left behind
        raise unknown_choice("env id", env_id, catalog.env_ids(), "see `marvl list --ids`")
    _check_out_dir(out_dir)  # before minutes of rollouts, not when the first figure is saved
    modes = list(dict.fromkeys([*DEMO_MODES, reward]))
    runs = {
        mode: rollout(env_id, seed, reward=mode, backbone=backbone, calibration_steps=calibration_steps)
        for mode in modes
    }
    main = runs[reward]
    base: Any = main["env"].unwrapped
    task = base.task_spec
    records = main["records"]
    steps = np.arange(1, len(records) + 1)

    # reward curves
    fig, ax = subplots(figsize=(8, 4))
    for mode, run in runs.items():
        ax.plot(steps, [r.get("r_vlm", 0.0) for r in run["records"]], label=f"r_vlm ({mode})")
    dense = np.array([r["dense_reward"] for r in records])
    span = float(np.ptp(dense)) or 1.0
    ax.plot(steps, (dense - dense.min()) / span, "g--", alpha=0.6, label="backend dense reward (scaled)")
    for t, r in zip(steps, records, strict=True):
        if r.get("stage_advanced"):
            ax.axvline(float(t), color="orange", ls="--", alpha=0.8)
    first_success = next((t for t, r in zip(steps, records, strict=True) if r["is_success"]), None)
    if first_success is not None:
        ax.axvline(float(first_success), color="k", ls=":", label="success")
    ax.set_xlabel("step of the scripted expert")
    ax.set_ylabel("r_vlm")
    ax.set_title(f"{env_id} / backbone {backbone}: {task.instruction}")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)  # only now: a rollout that fails leaves no empty folder
    reward_png = out_dir / f"{env_id}-reward.png"
    fig.savefig(reward_png, dpi=90)

    # what every camera sees at a few moments of the same rollout
    reg = catalog.registry()
    cameras = [reg.camera(task.name, c) for c in reg.task_cameras(task.name)]
    moments = sorted({0, len(records) // 3, 2 * len(records) // 3, len(records)})
    fig, axes = subplots(len(cameras), len(moments), figsize=(2.2 * len(moments), 2.3 * len(cameras)), squeeze=False)
    sim = base.sim
    for c, moment in enumerate(moments):
        sim.set_state(main["states"][moment])
        for r, cam in enumerate(cameras):
            ax = axes[r][c]
            ax.imshow(sim.render(cam))
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(cam.name, fontsize=8)
            if r == 0:
                stage = records[moment - 1].get("stage", 0) if moment else 0
                ax.set_title(f"step {moment}, stage {stage}", fontsize=8)
    fig.suptitle(f"{env_id}: every camera along the expert rollout", fontsize=9)
    fig.tight_layout()
    cameras_png = out_dir / f"{env_id}-cameras.png"
    fig.savefig(cameras_png, dpi=80)

    print(f"{env_id}: {len(records)} steps, success at step {first_success}, backbone {backbone}")
    for mode, run in runs.items():
        r_vlm = np.array([r.get("r_vlm", 0.0) for r in run["records"]])
        stages = max((r.get("stage", 0) for r in run["records"]), default=0)
        print(f"  {mode:8s} r_vlm first {r_vlm[0]:+.3f}  last {r_vlm[-1]:+.3f}  max stage reached {stages}")
    print(f"wrote {reward_png} and {cameras_png}")
    for run in runs.values():
        run["env"].close()
    return {"reward": reward_png, "cameras": cameras_png}


__all__ = [
    "DEMO_MODES",
    "rollout",
    "run_demo",
]
