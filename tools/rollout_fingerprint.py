"""Fingerprint what users get (ids, rewards, infos, observations, frames) to check a refactor changes nothing.

Run it on two checkouts and compare the JSON files; the rewards are written as exact float hex:

    PYTHONPATH=/path/to/old python tools/rollout_fingerprint.py old.json
    PYTHONPATH=. python tools/rollout_fingerprint.py new.json
    python tools/rollout_fingerprint.py --compare old.json new.json

Covers the offline backbones (mini, tiny-random), fixed and episode goals, Meta-World and Panda, and every
built-in reward mode (with its calibration key); 40 seeded random-action steps each.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np

import marvl_envs
from marvl_envs.env import MarvlEnv

CASES: list[tuple[str, dict[str, Any]]] = [
    ("MARVL-drawer-open-v0", {"backbone": "mini", "calibration_steps": 20}),
    ("MARVL-reach-corner3-v0", {"backbone": "tiny-random", "reward": "clip"}),
    ("MARVL-drawer-open-v0", {"backbone": "mini", "goal_mode": "episode", "calibration_steps": 20}),
    ("MARVL-panda-push-v0", {"backbone": "mini", "calibration_steps": 20}),
    ("MARVL-button-press-topdown-v0", {"reward": "dense"}),
]
# every built-in reward mode on a three-stage task (tiny-random; short calibration so the gated modes gate). Listed
# here, not read from marvl_envs.reward.modes, so the tool also runs on checkouts from before the mode table
BUILTIN_MODES = ("sparse", "dense", "clip", "vlmrm", "tdp", "tdp+cts", "marvl", "marvl-no-tdp", "marvl-no-stages",
                 "marvl-no-cts", "marvl-state", "progress")  # fmt: skip
CASES += [("MARVL-door-open-v0", {"backbone": "tiny-random", "reward": m, "calibration_steps": 6})
          for m in BUILTIN_MODES]  # fmt: skip


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def calibration_key(env: Any) -> str | None:
    """What a calibration file for this env is keyed by (None for a mode with no threshold)."""
    model = env.reward_model if env.reward_model is not None else getattr(env, "state_reward", None)
    return None if model is None else repr(model.calibration_key())


def fingerprint(steps: int = 40) -> dict[str, Any]:
    out: dict[str, Any] = {"ids": sha("\n".join(sorted(marvl_envs.ENV_IDS)).encode()), "n_ids": len(marvl_envs.ENV_IDS)}
    for env_id, options in CASES:
        env = gym.make(env_id, **options)
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(0)
        rewards, infos = [], []
        for _ in range(steps):
            obs, reward, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            rewards.append(float(reward).hex())
            number = (int, float, np.floating)
            infos.append({k: (float(v) if isinstance(v, number) else str(v)) for k, v in info.items()})
        out[f"{env_id} {json.dumps(options, sort_keys=True)}"] = {
            "rewards": rewards,
            "infos": sha(json.dumps(infos, sort_keys=True).encode()),
            "obs": sha(np.asarray(obs).tobytes()),
            "frame": sha(cast(MarvlEnv, env.unwrapped).sim.render().tobytes()),
            "calibration_key": calibration_key(env.unwrapped),
        }
        env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", nargs="?", help="write the fingerprint here")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two fingerprint files")
    args = parser.parse_args(argv)
    if args.compare:
        a, b = (json.loads(Path(p).read_text()) for p in args.compare)
        differ = [k for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)]
        for key in differ:
            print("differs:", key)
        print("identical" if not differ else f"{len(differ)} entries differ")
        return 1 if differ else 0
    if not args.out:
        parser.error("give an output file, or --compare A B")
    Path(args.out).write_text(json.dumps(fingerprint(), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
