"""The runtime stands apart from the training code (issue 12, part 3).

The runtime is everything gym.make, env.step, make_vec, the SB3 VecEnv and the cli's list/render/demo/
goals/calibrate load; ``marvl_envs.training`` (``mini`` training, fine-tuning, reward evaluation) is
what makes and judges the models it loads. Checked twice: statically (no runtime module imports the
training package; cli.py only inside its training subcommands) and by running the runtime in a fresh
interpreter and looking at what it loaded.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "marvl_envs"
TRAINING = "marvl_envs.training"
ENV_ID = "MARVL-drawer-open-v0"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def runtime_files() -> list[Path]:
    training = PACKAGE / "training"
    return sorted(p for p in PACKAGE.rglob("*.py") if training not in p.parents)


def imports(path: Path) -> list[tuple[str, bool]]:
    """(absolute module name, inside a function) of every import statement in ``path``, relative ones resolved.

    ``from a import b`` yields ``a`` and ``a.b`` (``b`` may be a submodule); ``importlib.import_module("x")``
    with a literal name counts as an import of ``x``.
    """
    tree = ast.parse(path.read_text(), str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.Import):
            found.extend((alias.name, in_function) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            found.append((base, in_function))
            found.extend((f"{base}.{alias.name}", in_function) for alias in node.names)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.append((node.args[0].value, in_function))
        nested = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            visit(child, nested)

    visit(tree, False)
    return found


def is_training(module: str) -> bool:
    return module == TRAINING or module.startswith(TRAINING + ".")


def test_training_package_holds_the_training_code():
    """The packages this file guards exist: mini training, fine-tuning and reward evaluation live in one place."""
    for name in ("mini/train.py", "mini/data.py", "finetune/train.py", "finetune/collect.py", "evaluation/harness.py"):
        assert (PACKAGE / "training" / name).is_file(), name
    for old in ("mini", "finetune", "evaluation"):
        assert not (PACKAGE / old / "__init__.py").exists(), f"marvl_envs/{old}/ is training code outside {TRAINING}"


def test_no_runtime_module_imports_training_code():
    offenders = []
    for path in runtime_files():
        for module, in_function in imports(path):
            # the cli's training subcommands (train-backbone, collect, finetune, eval-reward) load it when they run
            if is_training(module) and not (path.name == "cli.py" and path.parent == PACKAGE and in_function):
                offenders.append(f"{path.relative_to(REPO)} imports {module}")
    assert not offenders, "\n".join(offenders)


def test_the_checker_sees_imports():
    """The walk above finds relative, function-local and importlib imports (else the test above proves nothing)."""
    package = PACKAGE / "encoders"
    found = dict(imports(package / "finetuned.py"))
    assert found["marvl_envs.encoders.image_towers"] is True  # `from .image_towers import ...` in __init__
    assert found["marvl_envs.encoders.spec"] is False
    spec = {m for m, _ in imports(package / "spec.py")}
    assert "marvl_envs.encoders.base" in spec
    cli = [(m, f) for m, f in imports(PACKAGE / "cli.py") if is_training(m)]
    assert cli and all(f for _, f in cli)


def test_encoders_have_no_import_cycle():
    """openclip.py and tiny.py once imported each other (behind a function-local import); no module here does."""
    files = {module_name(p): p for p in (PACKAGE / "encoders").glob("*.py")}
    graph = {m: {dep for dep, _ in imports(p) if dep in files and dep != m} for m, p in files.items()}
    graph = {m: deps - {"marvl_envs.encoders"} for m, deps in graph.items()}  # the package's lazy __getattr__

    def cycle_from(start: str) -> list[str] | None:
        stack = [(start, [start])]
        while stack:
            node, trail = stack.pop()
            for dep in graph[node]:
                if dep == start:
                    return [*trail, dep]
                if dep not in trail:
                    stack.append((dep, [*trail, dep]))
        return None

    cycles = [c for c in map(cycle_from, sorted(graph)) if c]
    assert not cycles, " -> ".join(cycles[0])


def test_light_modules_load_no_torch_and_no_simulator():
    """`import marvl_envs`, a backbone spec, the torch encoders' modules and the camera-pose sampler stay cheap."""
    code = (
        "import sys, marvl_envs, marvl_envs.sim.camera_poses, marvl_envs.encoders.torch_base\n"
        "import marvl_envs.encoders.mini, marvl_envs.encoders.finetuned\n"
        "from marvl_envs.encoders import parse_backbone\n"
        "parse_backbone('mini'), parse_backbone('finetuned:/nowhere')\n"
        "print([m for m in ('torch', 'mujoco', 'metaworld', 'pybullet', 'panda_gym', 'open_clip') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert out.stdout.strip() == "[]", out.stdout


@pytest.fixture(scope="module")
def finetuned_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``finetuned:<dir>`` folder in the format `marvl finetune` writes, made without the training code:
    its scene encoder is a copy of the ``mini`` tower."""
    pytest.importorskip("torch")
    pytest.importorskip("sentence_transformers")
    from safetensors.torch import save_file

    from marvl_envs.encoders import finetuned as ft
    from marvl_envs.encoders import get_encoder
    from marvl_envs.encoders.image_towers import image_tower
    from marvl_envs.encoders.mini import file_sha256

    folder = tmp_path_factory.mktemp("finetuned")
    tower, _ = image_tower(get_encoder("mini", device="cpu"))
    save_file({f"scene.{k}": v.contiguous() for k, v in tower.state_dict().items()}, str(folder / ft.WEIGHTS_FILE))
    config = {"format": ft.FORMAT, "base_backbone": "mini", "weights_sha256": file_sha256(folder / ft.WEIGHTS_FILE)}
    config[ft.CHECKSUM_KEY] = ft.config_sha256(config)
    (folder / ft.CONFIG_FILE).write_text(json.dumps(config))
    return folder


# Imports every runtime module that imports here, then does what a user does: gym.make and step with the
# offline backbone and with a fine-tuned one, make_vec, the SB3 VecEnv, `marvl list`. Prints what it loaded.
RUNTIME = """
import contextlib, importlib, io, json, sys

import gymnasium as gym
import numpy as np

import marvl_envs

env_id, finetuned, names = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
skipped = []
for name in names:
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as e:  # an optional dependency missing here (ray for marvl_envs.rllib, ...)
        if (e.name or "").startswith("marvl_envs"):
            raise
        skipped.append(name)

options = dict(reward="marvl", calibration_steps=3, max_episode_steps=5)
rewards = []
for backbone in ("mini", "finetuned:" + finetuned):
    env = gym.make(env_id, backbone=backbone, **options)
    env.reset(seed=0)
    for _ in range(4):
        rewards.append(float(env.step(env.action_space.sample())[1]))
    env.close()
vec = gym.make_vec(env_id, num_envs=2, backbone="mini", **options)
vec.reset(seed=0)
vec.step(vec.action_space.sample())
vec.close()
from marvl_envs.sb3 import make_sb3_vec_env

venv = make_sb3_vec_env(env_id, n_envs=1, seed=0, backbone="mini", reward="marvl", calibration_steps=3)
venv.reset()
venv.step(np.zeros((1, *venv.action_space.shape), np.float32))
venv.close()
from marvl_envs import cli

with contextlib.redirect_stdout(io.StringIO()):
    assert cli.main(["list"]) == 0
training = sorted(m for m in sys.modules if m == "marvl_envs.training" or m.startswith("marvl_envs.training."))
print(json.dumps({"training": training, "skipped": skipped, "rewards": rewards, "torch": "torch" in sys.modules}))
"""


def test_runtime_loads_no_training_code(finetuned_dir):
    pytest.importorskip("metaworld")
    pytest.importorskip("stable_baselines3")
    names = [module_name(p) for p in runtime_files()]
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    out = subprocess.run(
        [sys.executable, "-c", RUNTIME, ENV_ID, str(finetuned_dir), json.dumps(names)],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-4000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["torch"] and len(result["rewards"]) == 8  # the encoders really ran
    assert result["training"] == [], f"the runtime loaded training code: {result['training']}"
    assert len(result["skipped"]) < len(names) // 4, result["skipped"]  # most of the runtime was imported
