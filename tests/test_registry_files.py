"""User registry files: broken ones are rejected with file/entry/key in the message and register nothing;
valid ones add tasks (and cameras) whose ids work with ``gym.make``.

The registry is process-global, so every test uses task/camera names of its own (``unique_name``).
"""

from __future__ import annotations

import importlib.util
import json

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_rejected, run_fresh_python, unique_name

import marvl_envs
from marvl_envs import catalog
from marvl_envs.errors import RegistryError, UnknownChoiceError
from marvl_envs.registry import Registry, load_file
from marvl_envs.sim import BACKENDS


def task_toml(name: str, *, extra: str = "", stages: str | None = None, **overrides: str) -> str:
    """A valid Meta-World task (a drawer-open variant), with keys replaced/added as TOML fragments."""
    keys = {
        "suite": '"metaworld"',
        "backend_task": '"drawer-open-v3"',
        "instruction": '"pull the drawer out"',
        **overrides,
    }
    body = "".join(f"{k} = {v}\n" for k, v in keys.items() if v is not None)
    if stages is None:
        stages = (
            f'[[tasks.{name}.stages]]\ntext = "grab the drawer handle"\nuntil = "tcp_to_obj < 0.03"\n'
            f'[[tasks.{name}.stages]]\ntext = "pull the drawer all the way out"\nuntil = "success > 0.5"\n'
        )
    return f"schema = 1\n[tasks.{name}]\n{body}{extra}{stages}"


def listed_after(message: str, marker: str) -> list[str]:
    """Names of a ``[...]``/comma list following ``marker`` in an error message."""
    rest = message.split(marker, 1)[1]
    rest = rest.split(", got")[0].strip().strip("[]")
    return [c.strip().strip("'\"") for c in rest.split(",")]


# --- syntax and structure ----------------------------------------------------------------------------------------


def test_toml_syntax_error(write_registry):
    path = write_registry(f'schema = 1\n[tasks.{unique_name()}\nsuite = "metaworld"\n')
    message = assert_rejected(path, "not valid TOML")
    assert "line 2" in message


def test_missing_file(tmp_path):
    assert_rejected(tmp_path / "nope.toml", "not found")


@pytest.mark.parametrize("key", ["suite", "backend_task", "instruction"])
def test_missing_required_task_key(write_registry, key):
    name = unique_name()
    assert_rejected(write_registry(task_toml(name, **{key: None})), f"tasks.{name}.{key}: missing required key")


def test_missing_stages(write_registry):
    name = unique_name()
    assert_rejected(write_registry(task_toml(name, stages="")), f"tasks.{name}.stages: missing required key")


def test_missing_stage_until(write_registry):
    name = unique_name()
    stages = f'[[tasks.{name}.stages]]\ntext = "a"\nuntil = "success > 0.5"\n[[tasks.{name}.stages]]\ntext = "b"\n'
    assert_rejected(write_registry(task_toml(name, stages=stages)), f"tasks.{name}.stages[1].until", "missing")


def test_missing_camera_kind_and_pose(write_registry):
    cam = unique_name("cam")
    path = write_registry(f"schema = 1\n[cameras.metaworld.{cam}]\nposition = [1.0, 0.0, 1.0]\n")
    assert_rejected(path, f"cameras.metaworld.{cam}.kind", "missing required key")
    path = write_registry(f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "pose"\nposition = [1.0, 0.0, 1.0]\n')
    assert_rejected(path, f"cameras.metaworld.{cam}.lookat", "missing required key")


# --- wrong types and values --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "key", "expected"),
    [
        ('[tasks.{name}.reward]\nrho = "high"\n', "reward.rho", "expected a number, got str 'high'"),
        ("[tasks.{name}.reward]\npatience = 2.5\n", "reward.patience", "expected an integer"),
        ("max_episode_steps = true\n", "max_episode_steps", "expected an integer, got bool"),
        ("max_episode_steps = 0\n", "max_episode_steps", "expected an integer >= 1"),
        ('cameras = "corner2"\n', "cameras", "expected an array"),
        ('goal_mode = "sometimes"\n', "goal_mode", "expected one of"),
    ],
)
def test_wrong_task_value(write_registry, extra, key, expected):
    name = unique_name()
    stages_first = extra.startswith("[")
    text = task_toml(name, extra="" if stages_first else extra) + (extra.format(name=name) if stages_first else "")
    assert_rejected(write_registry(text), f"tasks.{name}.{key}", expected)


def test_wrong_instruction_type(write_registry):
    name = unique_name()
    assert_rejected(write_registry(task_toml(name, instruction="5")), f"tasks.{name}.instruction", "expected a string")


@pytest.mark.parametrize(
    ("fields", "key", "expected"),
    [
        ("position = [1, 2]\nlookat = [0, 0, 0]\n", "position", "expected an array of 3 finite numbers"),
        ('position = [1, 2, "x"]\nlookat = [0, 0, 0]\n', "position", "expected an array of 3 finite numbers"),
        ("position = [1, 0, 1]\nlookat = [0, 0, nan]\n", "lookat", "expected an array of 3 finite numbers"),
        ('position = [1, 0, 1]\nlookat = [0, 0, 0]\nfovy = "wide"\n', "fovy", "expected a number"),
        ("position = [1, 0, 1]\nlookat = [0, 0, 0]\nfovy = 200\n", "fovy", "expected degrees in [1, 170]"),
        ("position = [1, 0, 1]\nlookat = [0, 0, 0]\nrotate = 45\n", "rotate", "expected 0, 90, 180 or 270, got 45"),
        ('position = [1, 0, 1]\nlookat = [0, 0, 0]\nrotate = "180"\n', "rotate", "expected an integer"),
    ],
)
def test_wrong_pose_camera_value(write_registry, fields, key, expected):
    cam = unique_name("cam")
    path = write_registry(f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "pose"\n{fields}')
    assert_rejected(path, f"cameras.metaworld.{cam}.{key}", expected)


def test_bad_rotate_on_named_camera(write_registry):
    cam = unique_name("cam")
    path = write_registry(
        f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "named"\nmodel_camera = "corner"\nrotate = 135\n'
    )
    assert_rejected(path, f"cameras.metaworld.{cam}.rotate", "expected 0, 90, 180 or 270, got 135")


def test_bad_camera_kind(write_registry):
    cam = unique_name("cam")
    path = write_registry(f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "poze"\nposition = [1, 0, 1]\n')
    message = assert_rejected(path, f"cameras.metaworld.{cam}.kind", "'poze'")
    assert listed_after(message, "expected one of")[0] == "pose"


def test_bad_task_name(write_registry):
    path = write_registry(task_toml("my_task"))
    assert_rejected(path, "tasks.my_task", "letters, digits and '-'")


def test_empty_and_duplicate_stage_texts(write_registry):
    name = unique_name()
    assert_rejected(write_registry(task_toml(name, stages="", extra="stages = []\n")), f"tasks.{name}.stages")
    stages = f'[[tasks.{name}.stages]]\ntext = "same"\nuntil = "step > 3"\n' * 2
    assert_rejected(write_registry(task_toml(name, stages=stages)), f"tasks.{name}.stages", "must differ")


# --- unknown keys ------------------------------------------------------------------------------------------------


def test_unknown_task_key_lists_allowed_keys_closest_first(write_registry):
    name = unique_name()
    message = assert_rejected(write_registry(task_toml(name, instrction='"x"')), f"tasks.{name}.instrction")
    assert "unknown key" in message
    allowed = listed_after(message, "allowed keys:")
    assert allowed[0] == "instruction" and {"suite", "stages", "cameras"} <= set(allowed)


def test_unknown_stage_key(write_registry):
    name = unique_name()
    stages = f'[[tasks.{name}.stages]]\ntext = "open it"\nuntill = "success > 0.5"\n'
    message = assert_rejected(write_registry(task_toml(name, stages=stages)), f"tasks.{name}.stages[0].untill")
    assert listed_after(message, "allowed keys:")[0] == "until"


def test_unknown_top_level_and_camera_keys(write_registry):
    message = assert_rejected(write_registry(f"schema = 1\n[task.{unique_name()}]\nsuite = 'metaworld'\n"), "task")
    assert listed_after(message, "allowed keys:")[0] == "tasks"
    cam = unique_name("cam")
    text = f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "pose"\nposition = [1, 0, 1]\nlookat = [0, 0, 0]\nfov = 40\n'
    message = assert_rejected(write_registry(text), f"cameras.metaworld.{cam}.fov")
    assert listed_after(message, "allowed keys:")[0] == "fovy"


def test_unknown_reward_param(write_registry):
    name = unique_name()
    text = task_toml(name) + f"[tasks.{name}.reward]\nrhoo = 0.1\n"
    message = assert_rejected(write_registry(text), f"tasks.{name}.reward.rhoo")
    assert listed_after(message, "allowed keys:")[0] == "rho"


# --- duplicates --------------------------------------------------------------------------------------------------


def test_duplicate_of_a_builtin_task(write_registry):
    message = assert_rejected(
        write_registry(task_toml("drawer-open")), "duplicate task 'drawer-open'", parse_level=False
    )
    assert "metaworld_tasks.toml" in message  # where the first declaration is


def test_duplicate_of_a_builtin_camera(write_registry):
    path = write_registry('schema = 1\n[cameras.metaworld.corner2]\nkind = "named"\nmodel_camera = "corner2"\n')
    assert_rejected(path, "duplicate camera metaworld.corner2", "suites.toml", parse_level=False)


def test_registering_a_file_twice(write_registry):
    name = unique_name()
    path = write_registry(task_toml(name))
    new = marvl_envs.register_file(path)
    assert f"MARVL-{name}-v0" in new
    assert_rejected(path, f"duplicate task {name!r}", parse_level=False)


def test_duplicate_user_camera_across_files(write_registry):
    cam = unique_name("cam")
    text = f'schema = 1\n[cameras.metaworld.{cam}]\nkind = "pose"\nposition = [1, 0, 1]\nlookat = [0, 0.6, 0]\n'
    marvl_envs.register_file(write_registry(text, "first.toml"))
    assert_rejected(write_registry(text, "second.toml"), f"duplicate camera metaworld.{cam}", parse_level=False)


# --- cross references --------------------------------------------------------------------------------------------


def test_unknown_suite_of_a_task(write_registry):
    name = unique_name()
    path = write_registry(task_toml(name, suite='"metawrld"'))
    message = assert_rejected(path, f"tasks.{name}.suite", "unknown suite 'metawrld'", parse_level=False)
    assert listed_after(message, "declared:")[0] == "metaworld"


def test_unknown_suite_of_a_camera(write_registry):
    path = write_registry('schema = 1\n[cameras.metawrld.c]\nkind = "named"\nmodel_camera = "corner"\n')
    assert_rejected(path, "cameras.metawrld", "unknown suite 'metawrld'", parse_level=False)


def test_unknown_camera_in_a_tasks_list(write_registry):
    name = unique_name()
    path = write_registry(task_toml(name, cameras='["corner2", "corner9"]'))
    message = assert_rejected(path, f"tasks.{name}.cameras", "unknown camera 'corner9'", parse_level=False)
    assert listed_after(message, "declared for metaworld:")[0].startswith("corner")


def test_unknown_backend(write_registry):
    suite = unique_name("suite")
    text = (
        f'schema = 1\n[suites.{suite}]\nbackend = "isaac"\ndefault_camera = "c"\n'
        f'[cameras.{suite}.c]\nkind = "pose"\nposition = [1, 0, 1]\nlookat = [0, 0, 0]\n'
    )
    message = assert_rejected(write_registry(text), f"suites.{suite}.backend", "'isaac'")
    # the backend table's names (a plugin's register_backend would add to them)
    assert set(listed_after(message, "expected one of")) == set(BACKENDS) >= {"metaworld", "panda"}


def test_suite_default_camera_not_declared(write_registry):
    suite = unique_name("suite")
    path = write_registry(f'schema = 1\n[suites.{suite}]\nbackend = "metaworld"\ndefault_camera = "nowhere"\n')
    assert_rejected(path, f"suites.{suite}.default_camera", "'nowhere'", parse_level=False)


def test_unknown_panda_backend_task(write_registry):
    name = unique_name()
    stages = f'[[tasks.{name}.stages]]\ntext = "reach"\nuntil = "success > 0.5"\n'
    path = write_registry(task_toml(name, suite='"panda"', backend_task='"PandaPsuh-v3"', stages=stages))
    message = assert_rejected(path, f"tasks.{name}.backend_task", "'PandaPsuh-v3'", parse_level=False)
    assert message.split("valid: ")[1].startswith("['PandaPush-v3'")


def test_unknown_metaworld_backend_task(write_registry):
    name = unique_name()
    path = write_registry(task_toml(name, backend_task='"drawer-opne-v3"'))
    assert_rejected(path, f"tasks.{name}.backend_task", "'drawer-opne-v3'", parse_level=False)


# --- stage conditions --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("until", "expected"),
    [
        ("success >> 1", "cannot parse"),
        ("success > 0.5 or step > 3", "cannot parse"),
        ("success > inf", "cannot parse"),
        ("", "expected a condition"),
    ],
)
def test_bad_until_syntax(write_registry, until, expected):
    name = unique_name()
    stages = (
        f'[[tasks.{name}.stages]]\ntext = "grab it"\nuntil = "tcp_to_obj < 0.03"\n'
        f'[[tasks.{name}.stages]]\ntext = "open it"\nuntil = "{until}"\n'
    )
    assert_rejected(write_registry(task_toml(name, stages=stages)), f"tasks.{name}.stages[1].until", expected)


def test_until_with_unknown_signal(write_registry):
    name = unique_name()
    stages = f'[[tasks.{name}.stages]]\ntext = "open it"\nuntil = "sucess > 0.5 and step > 2"\n'
    message = assert_rejected(
        write_registry(task_toml(name, stages=stages)),
        f"tasks.{name}.stages[0].until",
        "unknown signal(s) ['sucess']",
        parse_level=False,  # signals are backend-specific: checked once the task's suite is known
    )
    assert "available signals" in message and "success" in message


def test_panda_signal_on_a_metaworld_task(write_registry):
    name = unique_name()
    stages = f'[[tasks.{name}.stages]]\ntext = "lift the gripper"\nuntil = "tcp_height > 0.1"\n'
    assert_rejected(
        write_registry(task_toml(name, stages=stages)),
        f"tasks.{name}.stages[0].until",
        "'tcp_height'",
        parse_level=False,
    )


# --- all or nothing ----------------------------------------------------------------------------------------------


def test_one_bad_entry_registers_nothing(write_registry):
    good, bad, cam = unique_name(), unique_name(), unique_name("cam")
    text = (
        task_toml(good)
        + f'[cameras.metaworld.{cam}]\nkind = "pose"\nposition = [1, 0, 1]\nlookat = [0, 0.6, 0]\n'
        + task_toml(bad, stages=f'[[tasks.{bad}.stages]]\ntext = "x"\nuntil = "step > 1 and nope < 2"\n').replace(
            "schema = 1\n", ""
        )
    )
    assert_rejected(write_registry(text), f"tasks.{bad}.stages[0].until", parse_level=False)
    assert good not in catalog.registry().tasks
    assert cam not in catalog.registry().cameras["metaworld"]
    assert f"MARVL-{good}-v0" not in gym.registry and f"MARVL-drawer-open-{cam}-v0" not in gym.registry
    # the good parts alone still register afterwards: the failed attempt left no trace
    text_ok = text.split(f"[tasks.{bad}]")[0]
    new = marvl_envs.register_file(write_registry(text_ok, "ok.toml"))
    assert f"MARVL-{good}-v0" in new and f"MARVL-drawer-open-{cam}-v0" in new and f"MARVL-{good}-{cam}-v0" in new


# --- valid files -------------------------------------------------------------------------------------------------


def test_valid_task_registers_an_id_per_camera_and_makes(write_registry):
    name = unique_name("drawer")
    path = write_registry(task_toml(name))
    parsed = load_file(path)
    assert isinstance(parsed, Registry) and list(parsed.tasks) == [name]

    before = set(marvl_envs.ENV_IDS)
    cameras = list(catalog.registry().cameras["metaworld"])  # at test time: other tests may have added some
    new = marvl_envs.register_file(path)
    expected = [f"MARVL-{name}-v0", *(f"MARVL-{name}-{cam}-v0" for cam in cameras)]
    assert new == expected
    assert set(marvl_envs.ENV_IDS) == before | set(expected)
    for env_id in expected:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 500 and spec.kwargs["task"] == name
    task = catalog.registry().tasks[name]
    assert task.source == str(path) and [s.text for s in task.stages] == [
        "grab the drawer handle",
        "pull the drawer all the way out",
    ]

    env = gym.make(f"MARVL-{name}-corner3-v0", reward="sparse", render_mode="rgb_array")
    builtin = gym.make("MARVL-drawer-open-corner3-v0", reward="sparse", render_mode="rgb_array")
    try:
        assert env.unwrapped.task_spec.instruction == "pull the drawer out"
        assert env.unwrapped.camera_name == "corner3"
        obs, _ = env.reset(seed=0)
        ref, _ = builtin.reset(seed=0)
        assert np.array_equal(obs, ref)  # the same backend task and seed: the same episode
        zeros = np.zeros(4, dtype=np.float32)
        assert np.array_equal(env.step(zeros)[0], builtin.step(zeros)[0])
        assert np.array_equal(env.render(), builtin.render())
    finally:
        env.close()
        builtin.close()


def test_valid_task_with_own_cameras_and_episode_length(write_registry):
    name = unique_name()
    new = marvl_envs.register_file(
        write_registry(task_toml(name, cameras='["corner3", "topview"]', max_episode_steps="40"))
    )
    assert new == [f"MARVL-{name}-v0", f"MARVL-{name}-corner3-v0", f"MARVL-{name}-topview-v0"]
    env = gym.make(f"MARVL-{name}-topview-v0", reward="sparse")
    try:
        assert env.spec.max_episode_steps == env.unwrapped.max_episode_steps == 40
        env.reset(seed=0)
        zeros = np.zeros(4, dtype=np.float32)
        truncated = [env.step(zeros)[3] for _ in range(40)]
        assert truncated == [False] * 39 + [True]
        with pytest.raises(UnknownChoiceError, match="camera"):
            gym.make(f"MARVL-{name}-v0", reward="sparse", camera="corner")  # not one of the task's cameras
    finally:
        env.close()


def test_default_id_of_a_task_with_own_cameras_uses_one_of_them(write_registry):
    name = unique_name()
    marvl_envs.register_file(write_registry(task_toml(name, cameras='["corner3", "topview"]')))
    env = gym.make(f"MARVL-{name}-v0", reward="sparse")
    try:
        assert env.unwrapped.camera_name in ("corner3", "topview")
    finally:
        env.close()


def test_episode_length_above_the_backends_is_rejected_or_honoured(write_registry):
    name = unique_name()
    path = write_registry(task_toml(name, max_episode_steps="1000"))
    try:
        marvl_envs.register_file(path)
    except RegistryError as exc:
        assert f"tasks.{name}.max_episode_steps" in str(exc)
        return
    env = gym.make(f"MARVL-{name}-v0", reward="sparse")
    try:
        assert env.spec.max_episode_steps == env.unwrapped.max_episode_steps
    finally:
        env.close()


# --- Panda-Gym tasks in a user file ------------------------------------------------------------------------------

PANDA_TASKS = ("reach", "push", "slide", "pick-and-place", "stack", "flip")


@pytest.fixture(scope="module")
def panda_user_tasks(tmp_path_factory):
    """A user file with one task per Panda-Gym task, each made/reset/stepped/rendered in a fresh process
    (fresh: marvl_envs.sim.panda_oracles.ensure_flip_texture patches panda-gym process-wide once called)."""
    if importlib.util.find_spec("panda_gym") is None:
        pytest.skip("panda-gym is not installed")
    from marvl_envs.sim import PANDA_GYM_IDS

    prefix = unique_name("user-panda")
    lines = ["schema = 1"]
    for task in PANDA_TASKS:
        name = f"{prefix}-{task}"
        lines += [f"[tasks.{name}]", 'suite = "panda"', f'backend_task = "{PANDA_GYM_IDS[task]}"', 'instruction = "x"']
        for stage in catalog.registry().tasks[f"panda-{task}"].stages:  # the built-in task's stages
            lines += [f"[[tasks.{name}.stages]]", f'text = "{stage.text}"', f'until = "{stage.until.text}"']
    path = tmp_path_factory.mktemp("panda") / "panda.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    code = f"""
import json, gymnasium as gym, marvl_envs
marvl_envs.register_file({str(path)!r})
results = {{}}
for task in {list(PANDA_TASKS)!r}:
    try:
        env = gym.make(f"MARVL-{prefix}-{{task}}-v0", reward="sparse", render_mode="rgb_array")
        obs, _ = env.reset(seed=0)
        env.step(env.action_space.sample())
        frame = env.render()
        env.close()
        results[task] = f"ok {{obs.shape}} {{frame.shape}} {{frame.dtype}}"
    except Exception as exc:
        results[task] = f"{{type(exc).__name__}}: {{exc}}"
print("RESULTS " + json.dumps(results))
"""
    result = run_fresh_python(code)
    assert result.returncode == 0, result.stderr
    line = next(ln for ln in result.stdout.splitlines() if ln.startswith("RESULTS "))
    return json.loads(line[len("RESULTS ") :])


# regression: flip needs a texture the panda-gym 3.0.7 wheel lacks (the adapter must install a stand-in)
@pytest.mark.parametrize("task", PANDA_TASKS)
def test_user_panda_task_makes(panda_user_tasks, task):
    assert panda_user_tasks[task].startswith("ok "), panda_user_tasks[task]
    assert panda_user_tasks[task].endswith("(224, 224, 3) uint8")


# --- tags ----------------------------------------------------------------------------------------------------------


def test_paper_tag_names_the_papers_eight_meta_world_tasks():
    paper = catalog.registry().tagged("paper")
    assert len(paper) == 8 and {"reach", "button-press-topdown", "window-close", "drawer-open"} <= set(paper)
    assert all(catalog.registry().tasks[t].suite == "metaworld" for t in paper)


def test_user_tags_are_read_and_bad_tags_refused(write_registry):
    name = unique_name()
    marvl_envs.register_file(write_registry(task_toml(name, tags='["mine", "paper-like"]')))
    assert name in catalog.registry().tagged("mine") and name not in catalog.registry().tagged("paper")
    bad = unique_name()
    assert_rejected(write_registry(task_toml(bad, tags='["ok", 3]')), f"tasks.{bad}.tags", "non-empty strings")
