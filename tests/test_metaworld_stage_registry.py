"""The Meta-World stage registry: schema, conditions, and that the scripted oracle reaches every stage.

The oracle check imports ``stage_boundaries`` from ``tools/check_metaworld_stages.py`` (tools/ is put on
sys.path) so the test and the command-line checker replay exactly the same rollout. It runs the real
simulator; no mocks.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from marvl_envs.conditions import Condition
from marvl_envs.sim.metaworld_signals import METAWORLD_SIGNALS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

REPO_ROOT = Path(__file__).resolve().parents[1]
REGISTRY = REPO_ROOT / "registry" / "metaworld_tasks.toml"
TASK_KEYS = {"suite", "backend_task", "instruction", "baseline", "stages"}
STAGE_KEYS = {"text", "until"}
FINAL_UNTIL = "success > 0.5"
from marvl_envs.training.evaluation import PAPER_TASKS  # noqa: E402 - the eight tasks of the MARVL paper


def _load() -> dict[str, dict[str, Any]]:
    with open(REGISTRY, "rb") as f:
        return tomllib.load(f)["tasks"]


TASKS = _load()


def test_all_50_v3_tasks_are_declared() -> None:
    env_dict = pytest.importorskip("metaworld.env_dict")
    expected = {name.removesuffix("-v3") for name in env_dict.ALL_V3_ENVIRONMENTS}
    assert len(expected) == 50
    assert set(TASKS) == expected
    assert set(PAPER_TASKS) <= set(TASKS)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_schema(name: str) -> None:
    task = TASKS[name]
    assert set(task) - {"tags"} == TASK_KEYS, f"{name}: keys {sorted(task)}"  # tags: optional
    assert task["suite"] == "metaworld"
    assert task["backend_task"] == f"{name}-v3"
    for key in ("instruction", "baseline"):
        assert isinstance(task[key], str) and task[key].strip() == task[key] and task[key], f"{name}.{key}"
    stages = task["stages"]
    assert isinstance(stages, list) and 1 <= len(stages) <= 3, f"{name}: {len(stages)} stages"
    for i, stage in enumerate(stages):
        assert set(stage) == STAGE_KEYS, f"{name}.stages[{i}]: keys {sorted(stage)}"
        assert isinstance(stage["text"], str) and stage["text"].strip(), f"{name}.stages[{i}].text is empty"
        assert isinstance(stage["until"], str), f"{name}.stages[{i}].until"


@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_conditions_and_texts(name: str) -> None:
    stages = TASKS[name]["stages"]
    for i, stage in enumerate(stages):
        cond = Condition.parse(stage["until"])  # raises ConditionError on bad grammar
        cond.check_signals(METAWORLD_SIGNALS, f"{name}.stages[{i}]")  # raises on unknown signals
    assert stages[-1]["until"] == FINAL_UNTIL, f"{name}: the last stage must end on success"
    # an earlier stage ending on success would leave the later stages nothing to do
    assert all(s["until"] != FINAL_UNTIL for s in stages[:-1]), name
    texts = [s["text"].strip() for s in stages]
    assert len(set(texts)) == len(texts), f"{name}: stage texts repeat: {texts}"


@pytest.mark.expensive
@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high:UserWarning")  # Meta-World's own policies
@pytest.mark.parametrize("name", PAPER_TASKS)
def test_oracle_reaches_every_stage_in_order(name: str) -> None:
    pytest.importorskip("metaworld")
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    try:
        from check_metaworld_stages import stage_boundaries
    finally:
        sys.path.remove(str(REPO_ROOT / "tools"))

    stages = TASKS[name]["stages"]
    bounds = stage_boundaries(name, 0, stages)
    assert bounds is not None, f"{name}: the seed-0 oracle did not reach all {len(stages)} stages in 500 steps"
    assert len(bounds) == len(stages)
    assert bounds == sorted(set(bounds)) and bounds[0] >= 1, f"{name}: boundaries not strictly increasing: {bounds}"
