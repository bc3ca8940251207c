"""One error family (issue 33): ``MarvlError`` with an input branch (a ValueError) and a runtime branch (a
RuntimeError), every class defined in ``marvl_envs/errors.py``; ``__all__`` on every public module, each entry
bound; the top level exports what the docs call public, lazily where a name would load more than the registry."""

from __future__ import annotations

import ast
import builtins
import importlib
import inspect
import json
from pathlib import Path

import pytest
from conftest import run_fresh_python

import marvl_envs
from marvl_envs import errors
from marvl_envs.cli import main
from marvl_envs.errors import MarvlError, MarvlInputError, MarvlRuntimeError

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "marvl_envs"
BASES = (MarvlError, MarvlInputError, MarvlRuntimeError)
FAMILY = [obj for obj in vars(errors).values() if inspect.isclass(obj) and issubclass(obj, BaseException)]
INPUT = ["RegistryError", "UnknownChoiceError", "UnknownOptionError", "ConditionError", "GoalError",
         "CalibrationError", "CalibrationNotFound", "CalibrationCorrupt", "CalibrationStale", "BackboneError",
         "DatasetError", "FinetuneError"]  # fmt: skip
RUNTIME = ["MissingBackendError", "BackboneUnavailable", "RenderWorkerError"]
# where each error was defined before issue 33: those names keep working
OLD_HOMES = {
    "marvl_envs.conditions": ["ConditionError"],
    "marvl_envs.goals": ["GoalError"],
    "marvl_envs.vector_workers": ["RenderWorkerError"],
    "marvl_envs.reward.calibration": ["CalibrationError", "CalibrationNotFound", "CalibrationCorrupt",
                                      "CalibrationStale"],
    "marvl_envs.reward": ["CalibrationError", "CalibrationNotFound", "CalibrationCorrupt", "CalibrationStale"],
    "marvl_envs.encoders.base": ["BackboneError", "BackboneUnavailable"],
    "marvl_envs.encoders": ["BackboneError", "BackboneUnavailable"],
    "marvl_envs.backends": ["MissingBackendError"],
    "marvl_envs.sim": ["MissingBackendError"],
    "marvl_envs.training.finetune.collect": ["DatasetError"],
    "marvl_envs.training.finetune.train": ["FinetuneError"],
}  # fmt: skip


def public_modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name == "__init__.py" or not p.name.startswith("_"))


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


# --- the hierarchy ------------------------------------------------------------------------------------------------
def test_the_base_is_not_a_value_error_and_the_branches_are_what_they_say():
    assert MarvlError.__bases__ == (Exception,) and not issubclass(MarvlError, ValueError)
    assert issubclass(MarvlInputError, MarvlError) and issubclass(MarvlInputError, ValueError)
    assert issubclass(MarvlRuntimeError, MarvlError) and issubclass(MarvlRuntimeError, RuntimeError)
    assert not issubclass(MarvlRuntimeError, ValueError) and not issubclass(MarvlInputError, RuntimeError)


def test_every_error_class_is_in_exactly_one_branch():
    assert {c.__name__ for c in FAMILY} - {b.__name__ for b in BASES} == set(INPUT) | set(RUNTIME)
    for cls in FAMILY:
        if cls in BASES:
            continue
        assert issubclass(cls, MarvlInputError) != issubclass(cls, MarvlRuntimeError), cls
        assert cls.__doc__ and cls.__module__ == "marvl_envs.errors", cls


@pytest.mark.parametrize("name", INPUT)
def test_input_errors_are_value_errors(name):
    cls = getattr(errors, name)
    assert issubclass(cls, MarvlInputError) and issubclass(cls, ValueError) and not issubclass(cls, RuntimeError)


@pytest.mark.parametrize("name", RUNTIME)
def test_runtime_errors_are_not_value_errors(name):
    cls = getattr(errors, name)
    assert issubclass(cls, MarvlRuntimeError) and issubclass(cls, RuntimeError) and not issubclass(cls, ValueError)


def test_extra_bases_clients_rely_on_are_kept():
    assert issubclass(errors.UnknownOptionError, TypeError)  # TorchRL drops optional keywords on a TypeError
    assert issubclass(errors.MissingBackendError, ImportError)  # `except ImportError` around an optional simulator
    assert issubclass(errors.CalibrationStale, errors.CalibrationError)
    # a valid spec that cannot be built here is no malformed spec
    assert not issubclass(errors.BackboneUnavailable, errors.BackboneError)
    # caught by `except MarvlError`, never by `except ValueError`: a dead worker is no bad input
    with pytest.raises(MarvlError):
        try:
            raise errors.RenderWorkerError("render worker 0 died")
        except ValueError:  # pragma: no cover - the point of the test
            pytest.fail("a runtime error was caught as a ValueError")


@pytest.mark.parametrize(("module", "names"), OLD_HOMES.items())
def test_the_old_import_paths_give_the_same_classes(module, names):
    mod = importlib.import_module(module)
    for name in names:
        assert getattr(mod, name) is getattr(errors, name), f"{module}.{name}"
        assert name in mod.__all__, f"{module}.__all__ lacks {name}"


def test_no_error_class_is_defined_outside_errors_py_and_the_base_is_never_raised():
    family = {c.__name__ for c in FAMILY}
    builtin = {n for n, v in vars(builtins).items() if inspect.isclass(v) and issubclass(v, BaseException)}
    exceptions = family | builtin
    outside, raised_base = [], []
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and path.name != "errors.py":
                bases = {ast.unparse(b).rpartition(".")[2] for b in node.bases}
                if bases & family or any(b.endswith(("Error", "Exception")) and b in exceptions for b in bases):
                    outside.append(f"{path.relative_to(REPO)}: {node.name}")
            if isinstance(node, ast.Call) and ast.unparse(node.func) in ("MarvlError", "errors.MarvlError"):
                raised_base.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not outside, f"error classes outside marvl_envs/errors.py: {outside}"
    assert not raised_base, f"raise MarvlInputError or MarvlRuntimeError, not the base: {raised_base}"


# --- the CLI prints both branches as one clean line -------------------------------------------------------------
def test_cli_prints_an_input_error_without_a_traceback(capsys):
    assert main(["list", "--suite", "metawrold"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("marvl list: error: unknown suite 'metawrold'") and "metaworld" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_cli_prints_a_runtime_error_without_a_traceback(capsys, monkeypatch):
    def dies(args):
        raise errors.RenderWorkerError("render worker 1 (sub-envs [2, 3]) was killed by SIGKILL; make a new vector env")

    monkeypatch.setattr("marvl_envs.cli.cmd_list", dies)
    assert main(["list"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("marvl list: error: render worker 1") and "Traceback" not in err


# --- __all__ ------------------------------------------------------------------------------------------------------
def bound_names(tree: ast.Module) -> set[str]:
    """Names a module binds (in if/try blocks too), the keys of a lazy-export dict and the names its module
    ``__getattr__`` answers (``name == "ENV_IDS"``)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
            if node.name == "__getattr__":
                names.update(c.value for c in ast.walk(node) if isinstance(c, ast.Constant) and type(c.value) is str)
        elif isinstance(node, ast.Import | ast.ImportFrom):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif (
            isinstance(node, ast.Assign)
            and isinstance(node.value, ast.Dict)
            and any(isinstance(t, ast.Name) and t.id in ("_EXPORTS", "_LAZY") for t in node.targets)
        ):
            names.update(k.value for k in node.value.keys if isinstance(k, ast.Constant))
    return names


def declared_all(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        target = node.target if isinstance(node, ast.AnnAssign) else (node.targets[0] if isinstance(node, ast.Assign)
                                                                      else None)  # fmt: skip
        if isinstance(target, ast.Name) and target.id == "__all__":
            value = node.value
            return ast.literal_eval(value) if not isinstance(value, ast.Name) else None
        if isinstance(node, ast.ImportFrom) and any(a.asname == "__all__" for a in node.names):
            return None  # re-exported from another module's __all__ (sim/__init__): checked at run time below
    return []


def test_every_public_module_declares_all():
    missing = [str(p.relative_to(REPO)) for p in public_modules() if "__all__" not in p.read_text()]
    assert not missing, f"modules without __all__: {missing}"


def test_every_all_entry_is_bound_in_its_module():
    """Statically (no module imported, so the simulator and torch modules count too)."""
    unbound = []
    for path in public_modules():
        tree = ast.parse(path.read_text(), str(path))
        names = declared_all(tree)
        assert names is not None or path.name == "__init__.py", path
        assert len(set(names or ())) == len(names or ()), f"{path}: __all__ lists a name twice"
        unbound += [f"{module_name(path)}.{n}" for n in names or () if n not in bound_names(tree)]
    assert not unbound, f"__all__ entries the module does not define or import: {unbound}"


@pytest.mark.parametrize("module", ["marvl_envs", "marvl_envs.encoders", "marvl_envs.sim", "marvl_envs.reward",
                                    "marvl_envs.errors", "marvl_envs.backends", "marvl_envs.registry"])  # fmt: skip
def test_the_light_packages_all_resolves_at_run_time(module):
    mod = importlib.import_module(module)
    assert mod.__all__ and all(hasattr(mod, name) for name in mod.__all__), module


# --- the top level ------------------------------------------------------------------------------------------------
DOCUMENTED = ["MarvlEnv", "register_backend", "register_backbone_kind", "register_reward_mode", "RewardMode",
              "register_file", "env_id", "ENV_IDS", "Backend", "EnvParts", "MarvlError", "MarvlInputError",
              "MarvlRuntimeError"]  # fmt: skip


def test_the_top_level_exports_the_documented_names():
    from marvl_envs.backends import Backend, register_backend
    from marvl_envs.compose import EnvParts
    from marvl_envs.encoders.spec import register_backbone_kind
    from marvl_envs.env import MarvlEnv
    from marvl_envs.reward.modes import RewardMode, register_reward_mode

    assert set(DOCUMENTED) <= set(marvl_envs.__all__)
    assert {c.__name__ for c in FAMILY} <= set(marvl_envs.__all__)  # every error class
    expected = {"MarvlEnv": MarvlEnv, "EnvParts": EnvParts, "register_backend": register_backend, "Backend": Backend,
                "register_backbone_kind": register_backbone_kind, "RewardMode": RewardMode,
                "register_reward_mode": register_reward_mode}  # fmt: skip
    for name, obj in expected.items():
        assert getattr(marvl_envs, name) is obj, name
    for cls in FAMILY:
        assert getattr(marvl_envs, cls.__name__) is cls
    assert set(marvl_envs.__all__) <= set(dir(marvl_envs))


def test_import_marvl_envs_stays_light_and_the_lazy_export_resolves():
    code = (
        "import json, sys, marvl_envs\n"
        "heavy = ('torch', 'mujoco', 'metaworld', 'pybullet', 'panda_gym', 'open_clip', 'marvl_envs.env',\n"
        "         'marvl_envs.compose')\n"
        "before = [m for m in heavy if m in sys.modules]\n"
        "cls = marvl_envs.MarvlEnv\n"
        "import marvl_envs.env\n"
        "print(json.dumps({'before': before, 'same': cls is marvl_envs.env.MarvlEnv,\n"
        "                  'torch_after': 'torch' in sys.modules}))\n"
    )
    done = run_fresh_python(code)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"before": [], "same": True, "torch_after": False}, result
