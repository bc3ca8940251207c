"""Replay Meta-World's scripted oracle and check that every registry stage boundary is reached in order.

For each task in ``registry/metaworld_tasks.toml`` and each seed, the oracle policy runs for up to 500
steps; after every step the signals of ``marvl_envs.sim.metaworld_signals`` are computed and the
current stage's ``until`` condition is tested. Stage k is only tested once stage k-1 has ended, and at
most one stage ends per step, so boundaries are strictly increasing. The frame at each boundary is
what a goal-image generator would store for that stage.

Usage:
    python tools/check_metaworld_stages.py all --seeds 0 1 2
    python tools/check_metaworld_stages.py door-open push --seeds 0 1 2 3 4

The table shows the boundary steps per seed, or ``FAIL(<boundaries reached>)`` with ``,expert`` added
when the scripted policy never succeeded on that seed at all (on seeds 0..4: soccer s0, stick-pull s0,
sweep-into s4; push-back and peg-insert-side are slow on some seeds). A task passes when every
requested seed reaches all its stages, or else when at least 2 of seeds 0..4 do. Exit status 1 if
any task fails.

Importable: ``stage_boundaries(name, seed, stages)`` is the core, used by the registry tests.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# rendering is never used here, but metaworld/mujoco may pick a GL backend at import time
os.environ.setdefault("MUJOCO_GL", "egl")

from marvl_envs import catalog
from marvl_envs.conditions import Condition
from marvl_envs.sim.metaworld_signals import METAWORLD_SIGNALS, metaworld_signals

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

DEFAULT_REGISTRY = catalog.data_dir("registry") / "metaworld_tasks.toml"
MAX_STEPS = 500  # Meta-World v3's max_path_length; stepping past it raises
FALLBACK_SEEDS = (0, 1, 2, 3, 4)
FALLBACK_MIN_PASSES = 2
MIN_GAP = 3  # boundaries closer than this give near-identical goal images; reported, not fatal

StageSpec = str | Condition | Mapping[str, Any]


def backend_name(name: str) -> str:
    """Accept a registry key (``drawer-open``) or a Meta-World name (``drawer-open-v3``)."""
    return name if name.endswith("-v3") else f"{name}-v3"


def _as_condition(stage: StageSpec) -> Condition:
    if isinstance(stage, Condition):
        return stage
    if isinstance(stage, str):
        return Condition.parse(stage)
    return Condition.parse(stage["until"])


def make_oracle_env(name: str, seed: int) -> tuple[Any, Any]:
    """A seeded Meta-World env and its scripted policy, reset and ready to step.

    Returns ``(env, obs)``; the policy is built by the caller from ``ENV_POLICY_MAP``.
    """
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[backend_name(name)]()
    # sample a fresh task from env.np_random on every reset, so env.seed(seed) picks the layout
    env._freeze_rand_vec = False
    env._set_task_called = True
    env.seeded_rand_vec = True
    # The classes in ALL_V3_ENVIRONMENTS hide the goal (obs[-3:] == 0, and step() clips it to a
    # zero-width box). The scripted policies read the goal from obs, so with it hidden push, reach,
    # assembly, box-close, sweep, ... never succeed. Observability only changes what obs reports,
    # not the sampled layout, so the oracle sees the same scene a hidden-goal env gets for this seed.
    env._partially_observable = False
    env.__dict__.pop("sawyer_observation_space", None)  # drop the cached zero-width goal bounds
    env.seed(seed)  # reset(seed=...) is ignored by Meta-World 3.1.1
    env.reset()
    # reset_model moves bodies without mj_forward, so the reset observation shows the previous layout
    # for drawer-open, dial-turn, faucet-open, lever-pull and window-* (obj_moved would start at up to
    # 0.2). Recompute it from the real state, exactly as marvl_envs.sim.metaworld.MetaWorldAdapter does,
    # so boundaries found here match the ones the env's goal generation finds.
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    env._prev_obs = env._get_curr_obs_combined_no_goal()
    obs = env._get_obs()
    return env, obs


def stage_progress(name: str, seed: int, stages: Sequence[StageSpec]) -> tuple[list[int], bool]:
    """Boundaries reached on the oracle rollout (possibly fewer than ``stages``) and whether it ever succeeded.

    Telling the two apart separates a scripted expert that fails this seed from a condition that never holds.
    """
    from metaworld.policies import ENV_POLICY_MAP

    conditions = [_as_condition(s) for s in stages]
    for i, cond in enumerate(conditions):
        cond.check_signals(METAWORLD_SIGNALS, f"{name} stage {i + 1}")
    env, obs = make_oracle_env(name, seed)
    policy_class: Any = ENV_POLICY_MAP[backend_name(name)]  # a concrete Policy subclass; the map is typed abstract
    policy = policy_class()
    init_obs = obs.copy()
    boundaries: list[int] = []
    succeeded = False
    try:
        for step in range(1, MAX_STEPS + 1):
            obs, _reward, terminated, truncated, info = env.step(policy.get_action(obs))
            signals = metaworld_signals(env, obs, info, init_obs, step)
            succeeded = succeeded or signals["success"] > 0.5
            # one boundary per step at most, so stage k ends strictly after stage k-1
            if conditions[len(boundaries)].holds(signals):
                boundaries.append(step)
                if len(boundaries) == len(conditions):
                    break
            if terminated or truncated:
                break
    finally:
        env.close()
    return boundaries, succeeded


def stage_boundaries(name: str, seed: int, stages: Sequence[StageSpec]) -> list[int] | None:
    """Steps (1-based) at which each stage ends on the oracle rollout, or None if one is never reached.

    ``name`` is a registry key or Meta-World name; ``stages`` are ``until`` strings, parsed
    ``Condition``s, or registry stage tables with an ``until`` key. Stage k is tested only after stage
    k-1 ended, one boundary per step at most, within Meta-World's 500-step episode.
    """
    boundaries, _ = stage_progress(name, seed, stages)
    return boundaries if len(boundaries) == len(stages) else None


def load_registry(path: Path | str = DEFAULT_REGISTRY) -> dict[str, dict[str, Any]]:
    with open(path, "rb") as f:
        return tomllib.load(f)["tasks"]


SeedResult = tuple[list[int], bool]  # (boundaries reached, oracle ever succeeded)


def check_task(task: Mapping[str, Any], seeds: Sequence[int]) -> tuple[bool, dict[int, SeedResult]]:
    """Run the requested seeds, falling back to seeds 0..4 when some fail. Returns (passed, per-seed results)."""
    n = len(task["stages"])
    results = {seed: stage_progress(task["backend_task"], seed, task["stages"]) for seed in seeds}
    if all(len(b) == n for b, _ in results.values()):
        return True, results
    for seed in FALLBACK_SEEDS:
        if seed not in results:
            results[seed] = stage_progress(task["backend_task"], seed, task["stages"])
    passes = sum(len(results[s][0]) == n for s in FALLBACK_SEEDS)
    return passes >= FALLBACK_MIN_PASSES, results


def min_gap(bounds: Sequence[int]) -> int:
    """Smallest number of steps between consecutive boundaries (the first one counts from reset)."""
    return min(b - a for a, b in zip([0, *bounds[:-1]], bounds, strict=True))


def _fmt(result: SeedResult, n: int) -> str:
    bounds, succeeded = result
    if len(bounds) == n:
        return "/".join(map(str, bounds))
    # "expert" when the scripted policy itself never succeeded on this seed
    return f"FAIL({'/'.join(map(str, bounds)) or '-'}{'' if succeeded else ',expert'})"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tasks", nargs="+", help="registry task keys (e.g. drawer-open) or 'all'")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--registry", type=Path, default=DEFAULT_REGISTRY)
    args = parser.parse_args(argv)

    registry = load_registry(args.registry)
    names = list(registry) if args.tasks == ["all"] else [n.removesuffix("-v3") for n in args.tasks]
    unknown = [n for n in names if n not in registry]
    if unknown:
        parser.error(f"unknown task(s) {unknown}; known: {sorted(registry)}")

    failed: list[str] = []
    print(f"{'task':28s} {'ok':>5s}  boundary steps per seed (stage ends, '/'-separated)")
    for name in names:
        passed, results = check_task(registry[name], args.seeds)
        n = len(registry[name]["stages"])
        shown = sorted(results)
        done = {s: results[s][0] for s in shown if len(results[s][0]) == n}
        close = [f"s{s}" for s, b in done.items() if min_gap(b) < MIN_GAP]
        cells = "  ".join(f"s{s}={_fmt(results[s], n)}" for s in shown)
        notes = ("" if passed else "  <-- FAILED") + (f"  (gap<{MIN_GAP}: {','.join(close)})" if close else "")
        print(f"{name:28s} {len(done):>2d}/{len(shown):<2d}  {cells}{notes}", flush=True)
        if not passed:
            failed.append(name)
    if failed:
        print(f"\n{len(failed)} task(s) failed: {', '.join(failed)}")
        return 1
    print(f"\nall {len(names)} task(s) passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
