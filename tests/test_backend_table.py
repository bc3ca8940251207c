"""The backend table (marvl_envs.backends): one entry per backend drives make_adapter and the registry checks."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from marvl_envs import catalog
from marvl_envs.backends import BACKENDS, SimOptions, backend
from marvl_envs.errors import MarvlError


def run_python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300)


def test_every_registry_suite_names_a_table_backend_and_every_task_its_vocabulary():
    reg = catalog.registry()
    for suite in reg.suites.values():
        assert suite.backend in BACKENDS
    for task in reg.tasks.values():
        entry = BACKENDS[reg.suites[task.suite].backend]
        assert task.backend_task in entry.signals, task.name
        for stage in task.stages:
            stage.until.check_signals(entry.signals[task.backend_task], task.name)


def test_loading_the_registry_imports_no_simulator_or_signal_module():
    out = run_python(
        """
        import sys
        from marvl_envs import catalog
        catalog.registry()
        heavy = ("metaworld", "mujoco", "panda_gym", "pybullet", "marvl_envs.sim.metaworld_signals",
                 "marvl_envs.sim.panda_oracles", "marvl_envs.sim.metaworld", "marvl_envs.sim.panda", "torch")
        print(sorted(m for m in heavy if m in sys.modules))
        """
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(("name", "module", "env_id"), [("metaworld", "metaworld", "MARVL-reach-v0"),
                                                          ("panda", "panda_gym", "MARVL-panda-reach-v0")])  # fmt: skip
def test_a_missing_simulator_names_the_extra_to_install(name, module, env_id):
    # sys.modules[x] = None makes `import x` raise ModuleNotFoundError as if x were not installed
    out = run_python(
        f"""
        import sys
        sys.modules[{module!r}] = None
        import gymnasium as gym, marvl_envs
        from marvl_envs.backends import MissingBackendError
        try:
            gym.make({env_id!r}, reward="sparse")
        except MissingBackendError as e:
            print("refused:", e)
        """
    )
    assert out.returncode == 0, out.stderr
    assert f"pip install 'marvl-envs[{BACKENDS[name].extra}]'" in out.stdout
    assert repr(module) in out.stdout


def test_options_a_backend_lacks_are_refused_before_its_simulator_is_imported():
    out = run_python(
        """
        import sys
        from marvl_envs.backends import SimOptions, backend
        for name, opts in [("metaworld", SimOptions(observation="dict")),
                           ("metaworld", SimOptions(pybullet_renderer="egl")),
                           ("panda", SimOptions(goal_observation="hidden")),
                           ("panda", SimOptions(pybullet_renderer="tiny-noshadows"))]:
            try:
                backend(name).check_options(opts)
            except ValueError as e:
                print("refused:", e)
        print("imported:", [m for m in ("metaworld", "mujoco", "panda_gym", "pybullet") if m in sys.modules])
        """
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert sum(line.startswith("refused:") for line in lines) == 4, out.stdout
    assert "observation='dict'" in lines[0] and "39-d" in lines[0]
    assert "pybullet_renderer='egl'" in lines[1]
    assert "Panda-Gym's desired goal" in lines[2]
    assert "'tiny-noshadows'" in lines[3] and "tiny-noshadow" in lines[3].split("'tiny-noshadows'")[1]  # the closest
    assert lines[-1] == "imported: []"


def test_options_each_backend_has_pass_and_unknown_backends_are_named():
    backend("metaworld").check_options(SimOptions(goal_observation="visible"))
    backend("panda").check_options(SimOptions(observation="dict", pybullet_renderer="tiny"))
    with pytest.raises(MarvlError, match=r"backend.*'isaac-lab'"):
        backend("isaac-lab")


def test_the_table_is_data_outside_sim_and_sim_still_re_exports_it():
    """``marvl_envs.backends`` holds the table; ``marvl_envs.sim`` (the adapters) re-exports its names unchanged,
    so code written against ``from marvl_envs.sim import BACKENDS, backend, register_backend`` keeps working."""
    import marvl_envs.backends as table
    import marvl_envs.sim as sim

    assert set(table.__all__) <= set(sim.__all__)
    for name in table.__all__:
        assert getattr(sim, name) is getattr(table, name), name
    assert sim.BACKENDS is BACKENDS and sim.backend("panda") is BACKENDS["panda"]
    builtin = ("metaworld", "panda", "fetch", "kitchen")
    for name in builtin:  # every built-in adapter lives in sim/, named by path (imported only at make)
        assert BACKENDS[name].adapter.startswith(f"marvl_envs.sim.{name}:"), name
