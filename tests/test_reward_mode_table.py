"""The reward-mode table (issue 33, part 2): built-in modes unchanged, fields validated, score kinds a closed set
mapped to functions, ``register_reward_mode`` for users (end to end through ``gym.make``), docs and README
generated from / checked against the table."""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import REPO, unique_name

import marvl_envs
from marvl_envs.errors import MarvlError, UnknownChoiceError
from marvl_envs.reward import modes as M
from marvl_envs.reward.modes import MODES, SCORE_KINDS, RewardMode, RewardParams, register_reward_mode
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings
from marvl_envs.reward.projection import cosine, progress_coordinate, tdp_score, vlmrm_score

DRAWER = "MARVL-drawer-open-v0"

# What the modes were before the table had flags (the old RewardMode(name, uses_vlm, multi_stage, score, gated) with
# from_state = score == "progress", shaped = uses_vlm or from_state, and dense special-cased by name):
# name -> (uses_vlm, multi_stage, score or None where unshaped, gated, from_state, shaped, the backend's reward)
BEFORE = {
    "sparse": (False, False, None, False, False, False, False),
    "dense": (False, False, None, False, False, False, True),
    "clip": (True, False, "cosine", False, False, True, False),
    "vlmrm": (True, False, "vlmrm", False, False, True, False),
    "tdp": (True, False, "tdp", False, False, True, False),
    "tdp+cts": (True, False, "tdp", True, False, True, False),
    "marvl": (True, True, "tdp", True, False, True, False),
    "marvl-no-tdp": (True, True, "cosine", True, False, True, False),
    "marvl-no-stages": (True, False, "tdp", True, False, True, False),
    "marvl-no-cts": (True, True, "tdp", False, False, True, False),
    "marvl-coordinate": (True, True, "coordinate", False, False, True, False),  # added with the coordinate score
    "marvl-state": (False, True, "progress", True, True, True, False),
    "progress": (False, True, "progress", False, True, True, False),
}


def test_the_built_in_modes_are_the_modes_they_were():
    assert tuple(BEFORE) == M.BUILTIN_MODES  # same names, same order (eval tables and docs list them so)
    for name, (uses_vlm, multi, score, gated, from_state, shaped, backend) in BEFORE.items():
        mode = MODES[name]
        got = (mode.uses_vlm, mode.multi_stage, mode.score, mode.gated, mode.from_state, mode.shaped)
        assert got == (uses_vlm, multi, score, gated, from_state, shaped), name
        assert mode.backend_reward is backend and mode.backend_only is backend, name
        assert mode.description, name
    assert M.reference_mode() is MODES["dense"]
    assert marvl_envs.RewardMode is RewardMode and marvl_envs.register_reward_mode is register_reward_mode


def test_score_kinds_are_the_projection_functions_bit_for_bit():
    """The pipeline's score of every kind is exactly the projection function the old if-chain called."""
    rng = np.random.default_rng(0)
    texts, goals, baseline = rng.normal(size=(2, 8)), rng.normal(size=(2, 8)), rng.normal(size=8)
    first, frame = rng.normal(size=8), rng.normal(size=8)
    params = RewardParams(alpha=0.8)
    old = {
        "tdp": [tdp_score(frame, s, goals[k], texts[k], baseline, 0.8) for k, s in enumerate((first, goals[0]))],
        "vlmrm": [vlmrm_score(frame, texts[k], baseline, 0.8) for k in range(2)],
        "cosine": [cosine(frame, texts[k]) for k in range(2)],
        "coordinate": [
            min(1.0, max(0.0, progress_coordinate(frame, s, goals[k]))) for k, s in enumerate((first, goals[0]))
        ],
    }
    assert {k for k, v in SCORE_KINDS.items() if v.reads == "frame"} == set(old)
    for kind, expected in old.items():
        mode = RewardMode(unique_name("kind"), score=kind, multi_stage=True)
        pipeline = RewardPipeline(mode, params, StageEmbeddings(texts, goals, baseline))
        pipeline.reset(first)
        assert pipeline.scores(frame).tolist() == [float(x) for x in expected], kind


def test_a_typo_in_the_score_kind_is_refused_naming_the_valid_kinds():
    with pytest.raises(UnknownChoiceError) as err:
        RewardMode("my-mode", score="tpd")
    message = str(err.value)
    assert "'my-mode'" in message and "score kind 'tpd'" in message
    assert message.index("tdp") < message.index("cosine")  # the closest first
    for kind in SCORE_KINDS:
        assert kind in message


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": "my mode"}, "letters, digits"),
        ({"name": ""}, "letters, digits"),
        ({"name": "g", "gated": True}, "gated=True needs a score"),
        ({"name": "s", "multi_stage": True}, "multi_stage=True needs a score"),
        ({"name": "p", "score": "progress"}, "multi_stage=True"),  # the state score follows every stage
        ({"name": "b", "score": "tdp", "gated": 1}, "gated=1: expected True or False"),
        ({"name": "d", "description": 3}, "description"),
    ],
)
def test_mode_fields_are_checked_when_built(kwargs, match):
    with pytest.raises(MarvlError, match=match):
        RewardMode(**kwargs)


def test_register_refuses_a_taken_name_and_anything_but_a_mode():
    with pytest.raises(MarvlError, match="already in the table"):
        register_reward_mode(RewardMode("marvl", score="cosine"))
    assert MODES["marvl"].score == "tdp"
    with pytest.raises(MarvlError, match=r"expected a marvl_envs\.RewardMode"):
        register_reward_mode({"name": "x"})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        MODES["x"] = MODES["marvl"]  # type: ignore[index]  # the table is read-only but for register_reward_mode


def test_a_user_mode_runs_end_to_end_through_gym_make():
    """A state-scored mode with the backend's dense reward as its base (no built-in mode has both): its reward is
    the ``dense`` run's reward + rho * the ``progress`` run's r_vlm, step for step on the same actions."""
    name = unique_name("dense+progress")
    mode = register_reward_mode(
        RewardMode(name, score="progress", multi_stage=True, backend_reward=True, description="dense + progress")
    )
    assert MODES[name] is mode and name not in M.BUILTIN_MODES

    def rollout(reward: str) -> list[tuple[float, dict]]:
        env = gym.make(DRAWER, reward=reward)
        try:
            env.reset(seed=0)
            oracle = env.unwrapped.sim.make_oracle()
            out = []
            for _ in range(40):
                _, r, _, _, info = env.step(oracle())
                out.append((r, info))
            assert env.unwrapped.mode is MODES[reward] and env.unwrapped.reward_model is None
            return out
        finally:
            env.close()

    mine, dense, progress = rollout(name), rollout("dense"), rollout("progress")
    rho = RewardParams().rho  # the registry's default, as for the built-in modes
    for (r, info), (r_dense, _), (_, info_progress) in zip(mine, dense, progress, strict=True):
        assert r == r_dense + rho * info_progress["r_vlm"]
        assert info["r_vlm"] == info_progress["r_vlm"] and info["dense_reward"] == r_dense
    assert max(info["r_vlm"] for _, info in mine) > 0  # the expert makes progress


@pytest.mark.usefixtures("torch_first")
def test_a_user_frame_mode_runs_end_to_end_through_gym_make():
    """A new combination of the existing parts (MARVL's stages and gate on the VLM-RMs score) is one
    ``register_reward_mode`` call: the env encodes frames, calibrates the gate, and keys calibration by its name."""
    pytest.importorskip("open_clip")
    name = unique_name("marvl-vlmrm")
    register_reward_mode(RewardMode(name, score="vlmrm", multi_stage=True, gated=True, description="MARVL on vlmrm"))
    env = gym.make(DRAWER, reward=name, backbone="tiny-random", calibration_steps=3)
    try:
        u = env.unwrapped
        _, info = env.reset(seed=0)
        assert u.reward_model is not None and info["n_stages"] == len(u.task_spec.stages)
        assert u.reward_model.calibration_key().mode == name
        env.action_space.seed(0)
        infos = []
        for _ in range(6):
            _, reward, _, _, info = env.step(env.action_space.sample())
            assert reward == info["r_task"] + u.params.rho * info["r_vlm"] and math.isfinite(reward)
            infos.append(info)
        assert [i["calibrating"] for i in infos] == [True] * 3 + [False] * 3
        assert all(i["r_vlm"] == 0.0 for i in infos[:3]) and all(i["theta"] is not None for i in infos[3:])
    finally:
        env.close()


def test_readme_names_exactly_the_built_in_modes():
    """The README's options table lists the modes; it must not disagree with the table (the docs' is generated)."""
    readme = (REPO / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `reward` |"))
    meaning = row.split(" | ")[2]
    named = set(re.findall(r"`([^`]+)`", meaning.split(" (the table:")[0]))
    assert named == set(M.BUILTIN_MODES)
    assert "docs/site/rewards.md#reward-modes" in row


def test_the_docs_mode_table_is_generated_from_the_table():
    pytest.importorskip("sphinx")
    spec = importlib.util.spec_from_file_location("marvl_docgen", REPO / "docs" / "site" / "_ext" / "marvl_docgen.py")
    assert spec is not None and spec.loader is not None
    docgen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(docgen)
    rows = [line for line in docgen.reward_modes().splitlines()[2:] if line.startswith("| `")]
    assert [re.match(r"\| `([^`]+)`", r).group(1) for r in rows] == list(MODES)  # registered modes too
    dense = next(r for r in rows if r.startswith("| `dense` |"))
    assert "backend's dense" in dense and MODES["dense"].description in dense
    kinds = docgen.score_kinds()
    assert all(f"`{k}`" in kinds for k in SCORE_KINDS)
    assert "marvl_envs.reward.projection.tdp_stage_score" in kinds and "StateReward" in kinds


def test_the_registry_reads_the_live_table(write_registry: object) -> None:
    """A registry file's ``[reward] mode`` is checked against the table, registered modes included."""
    from marvl_envs.registry import RegistryError, load_files

    name = unique_name("reg-mode")
    path = Path(write_registry(f'schema = 1\n[reward]\nmode = "{name}"\n'))  # type: ignore[operator]
    with pytest.raises(RegistryError, match=re.escape(name)):
        load_files([path])
    register_reward_mode(RewardMode(name, score="cosine"))
    assert load_files([path]).reward["mode"] == name
