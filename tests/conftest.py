"""Shared helpers for the env, rendering and registry-file tests (keep this small)."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # imported first: it sets MUJOCO_GL before any test module imports mujoco
from marvl_envs import catalog
from marvl_envs.errors import RegistryError
from marvl_envs.registry import load_file

REPO = Path(__file__).resolve().parents[1]
_names = itertools.count()


def suite_of(env_id: str) -> str:
    task, _ = catalog.id_target(env_id)
    return catalog.registry().tasks[task].suite


def backend_of(env_id: str) -> str:
    return catalog.registry().suites[suite_of(env_id)].backend


def is_default_camera(env_id: str) -> bool:
    return catalog.id_target(env_id)[1] is None


def ids_by_suite(default_camera_only: bool = False) -> dict[str, list[str]]:
    """The registered MARVL ids grouped by suite, in ``marvl_envs.ENV_IDS`` order."""
    groups: dict[str, list[str]] = {}
    for env_id in marvl_envs.ENV_IDS:
        if default_camera_only and not is_default_camera(env_id):
            continue
        groups.setdefault(suite_of(env_id), []).append(env_id)
    return groups


FULL_SWEEP = os.environ.get("MARVL_FULL_SWEEP", "") == "1"


def sampled(items: list[str], every: int, keep: int = 6) -> list[str]:
    """A fixed sample of an expensive per-id sweep: every ``every``-th item, or all with MARVL_FULL_SWEEP=1.

    A list of at most ``keep`` items (a small suite such as Panda's 6 tasks or Fetch's 4) is kept whole;
    Franka Kitchen's 8 (one backend env, differing only in the subtasks to complete) are sampled. The sample is the
    same on every run (no rotation), so a failure reproduces; CI stays under its time budget with it.
    """
    if FULL_SWEEP or len(items) <= keep:
        return list(items)
    return list(items[::every])


def sampled_by_suite(ids: list[str], every: int) -> list[str]:
    """:func:`sampled` within each suite, so every suite keeps ids in the sweep."""
    groups: dict[str, list[str]] = {}
    for env_id in ids:
        groups.setdefault(suite_of(env_id), []).append(env_id)
    return [i for group in groups.values() for i in sampled(group, every)]


def assert_same(a: Any, b: Any, where: str = "") -> None:
    """Exact equality of nested step results (dicts, sequences, arrays with their dtype, scalars; NaN == NaN)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, f"{where}: {a!r} vs {b!r}"
        if a.dtype == object:  # infos with None entries (theta before calibration)
            assert_same(a.tolist(), b.tolist(), where)
        else:
            assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), f"{where}: max diff {np.abs(a - b).max()}"
    else:
        assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
        assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"  # a != a: NaN


def one_id_per_suite() -> list[str]:
    """The first default-camera id of every suite that has tasks."""
    return [ids[0] for ids in ids_by_suite(default_camera_only=True).values()]


def marvl_gym_ids() -> set[str]:
    return {env_id for env_id in gym.registry if env_id.startswith("MARVL-")}


def unique_name(prefix: str = "t") -> str:
    """A task/camera name no other test (or xdist worker) uses: the registry is process-global."""
    return f"{prefix}-{os.getpid()}-{next(_names)}"


def run_fresh_python(code: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a new interpreter (nothing imported yet) with the repository importable."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.fixture
def write_registry(tmp_path: Path) -> Callable[..., Path]:
    """``write_registry(text, name="x.toml")`` writes a (dedented) registry file under tmp_path."""

    def write(text: str, name: str = "x.toml") -> Path:
        path = tmp_path / name
        path.write_text(textwrap.dedent(text), encoding="utf-8")
        return path

    return write


@pytest.fixture
def make_env() -> Callable[..., gym.Env]:
    """``make_env(id, **kwargs)``: ``gym.make`` with ``reward="sparse"`` by default; closed at teardown."""
    envs: list[gym.Env] = []

    def make(env_id: str, **kwargs: object) -> gym.Env:
        kwargs.setdefault("reward", "sparse")
        env = gym.make(env_id, **kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


@pytest.fixture(scope="module")
def torch_first():
    """For VLM-env test modules: open_clip before any EGL context (a triton/Mesa LLVM clash segfaults
    otherwise), and one torch thread (tiny-random is ~60x slower oversubscribed on a busy CPU)."""
    import open_clip  # noqa: F401
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module", autouse=True)
def _registry_per_module():
    """Undo the registry files a test module registered (user tasks, cameras, suites) when it ends.

    The registry is process-global; without this, a camera one module adds to the Meta-World suite makes
    every later module see a camera variant with no goal images (results would depend on test order). The
    state at the module's start is kept, so what collection registered stays."""
    registry, ids = catalog._registry, dict(catalog._env_ids)
    yield
    with catalog._lock:
        for env_id in [i for i in catalog._env_ids if i not in ids]:
            gym.registry.pop(env_id, None)
        catalog._env_ids.clear()
        catalog._env_ids.update(ids)
        catalog._registry = registry


def assert_rejected(path: Path, *fragments: str, parse_level: bool = True) -> str:
    """register_file fails naming the file and every fragment, and leaves every registry as it was.

    ``parse_level``: the error is one of a single file's (not a cross-file check), so load_file raises it too.
    """
    ids, gym_ids, reg = marvl_envs.ENV_IDS, marvl_gym_ids(), catalog.registry()
    with pytest.raises(RegistryError) as exc:
        marvl_envs.register_file(path)
    message = str(exc.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert ids == marvl_envs.ENV_IDS
    assert marvl_gym_ids() == gym_ids
    assert catalog.registry() is reg
    if parse_level:
        with pytest.raises(RegistryError) as exc2:
            load_file(path)
        assert str(exc2.value) == message
    return message
