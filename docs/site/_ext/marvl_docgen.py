"""Sphinx extension: write the docs' generated fragments from the code and the registry.

At ``builder-inited`` (before Sphinx reads a page) it writes Markdown fragments into ``docs/site/_generated/``
(git-ignored), which the hand-written pages ``{include}``:

- ``suites.md``: one row per suite (backend, extra, tasks, cameras, ids), from ``catalog.registry()``
- ``suites/<suite>.md``: each camera with its start frame (``suites/cameras/*.png``), and every task with its
  stages and ids
- ``reward-modes.md``: ``marvl_envs.reward.modes.MODES``, every field and each mode's description
- ``score-kinds.md``: ``marvl_envs.reward.modes.SCORE_KINDS``, the scores a mode chooses from
- ``make-options.md``: ``marvl_envs.env.make_options()`` with ``MarvlEnv``'s docstring and defaults
- ``reward-defaults.md``: ``RewardParams`` and the registry's ``[reward]`` / ``by_backbone`` values
- ``registry-keys.md``: camera keys per kind, reward keys, and each backend's stage-condition signals
- ``cli.md``: every ``marvl`` subcommand, from ``marvl_envs.cli.build_parser()``
- ``rl-tables.md``: the RL grid's two tables, drawn from ``docs/rl/results.csv`` by ``examples/plot_rl.py``

Something the docs cannot describe (a suite without its page, an option without a docstring entry, a mode
without a description) is a Sphinx warning, so the ``-W`` build fails instead of shipping a page that fell behind
the code.
A fragment is rewritten only when its text changes, so an unchanged build stays incremental.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import os
import re
from dataclasses import fields
from pathlib import Path
from typing import Any

from sphinx.application import Sphinx
from sphinx.util import logging

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[3]
# the task whose camera pictures a suite page shows (any other suite: its first task)
SHOWCASE = {"metaworld": "drawer-open", "panda": "panda-push", "fetch": "fetch-push", "kitchen": "kitchen-complete"}


def md_cell(text: object) -> str:
    """One Markdown table cell: pipes escaped, no line breaks."""
    return " ".join(str(text).split()).replace("|", "\\|")


def code(text: object) -> str:
    return f"``{text}``" if "`" in str(text) else f"`{text}`"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(md_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def rst_to_md(text: str, owner: Any = None) -> str:
    """The inline RST of docstrings and help strings, as MyST: ``x`` -> `x`, :role:`x` -> {py:role}`x`.

    A role's bare name is qualified the way Sphinx reads it inside ``owner``'s docstring (a class: its
    attribute, else a name of its module), so the cross-reference resolves on a page of its own."""

    def qualify(match: re.Match[str]) -> str:
        role, target = match.group(1), match.group(2)
        if owner is not None and "." not in target.lstrip("~"):
            module = inspect.getmodule(owner)
            if hasattr(owner, target):
                target = f"~{owner.__module__}.{owner.__qualname__}.{target}"
            elif module is not None and hasattr(module, target):
                target = f"~{module.__name__}.{target}"
        return f"{{py:{role}}}`{target}`"

    text = re.sub(r"``(.+?)``", r"`\1`", text)
    return re.sub(r":(\w+):`([^`]+)`", qualify, text)


# --- environments --------------------------------------------------------------------------------------------------


def suites_summary(reg: Any, backends: Any) -> str:
    from marvl_envs import catalog

    ids = catalog.env_ids_for(reg)
    rows = []
    for name, suite in reg.suites.items():
        tasks = [t for t in reg.tasks.values() if t.suite == name]
        backend = backends[suite.backend]
        n_ids = sum(1 for task, _ in ids.values() if reg.tasks[task].suite == name)
        rows.append(
            [
                f"[{name}](../environments/{name}.md)",
                backend.label,
                code(f"pip install 'marvl-envs[{backend.extra}]'"),
                str(len(tasks)),
                ", ".join(code(c) for c in reg.cameras.get(name, {})),
                code(suite.default_camera),
                str(n_ids),
            ]
        )
    head = ["suite", "simulator", "install", "tasks", "cameras", "default camera", "ids"]
    total = f"\n{len(reg.tasks)} tasks, {len(ids)} ids in all (`marvl list --ids` prints them).\n"
    return table(head, rows) + total


def camera_pose(cam: Any) -> str:
    pose = {k: v for k, v in cam.pose_dict().items() if k != "kind" and v not in (None, 0, 0.0)}
    return ", ".join(f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in pose.items())


def start_frame_png(reg: Any, task: str, camera: str, out_dir: Path) -> Path | None:
    """The start frame of ``task``'s shipped goal set for ``camera``, written as a PNG into ``out_dir`` (the goal
    sets store their frames in one WebP strip; a page shows one frame). None, with a warning, if it cannot be read."""
    from marvl_envs.goals import GoalError, load_fixed_goals, png_bytes

    try:
        start = load_fixed_goals(reg.tasks[task], reg.camera(task, camera)).start
    except GoalError as exc:
        logger.warning(f"marvl_docgen: no start frame for {task} from {camera!r}: {exc}")
        return None
    path = out_dir / f"{task}-{camera}.png"
    data = png_bytes(start)
    if not path.is_file() or path.read_bytes() != data:  # unchanged: left alone, so the build stays incremental
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return path


def suite_page(reg: Any, backends: Any, name: str, fragment: Path) -> str:
    from marvl_envs import catalog

    suite = reg.suites[name]
    backend = backends[suite.backend]
    tasks = [t for t in reg.tasks.values() if t.suite == name]
    showcase: str = SHOWCASE[name] if SHOWCASE.get(name) in reg.tasks else tasks[0].name
    steps = suite.max_episode_steps or backend.max_episode_steps
    out = [
        "## Suite settings\n",
        table(
            ["setting", "value"],
            [
                ["backend", f"{backend.label} (`{suite.backend}`)"],
                ["install", code(f"pip install 'marvl-envs[{backend.extra}]'")],
                ["default camera", code(suite.default_camera)],
                ["frame size (height, width)", f'{suite.image_size} (`image_size="auto"`: see the options)'],
                ["episode length", f"{steps} steps" if steps else "the backend's"],
                [
                    "render",
                    code(suite.pybullet_renderer) + " (`pybullet_renderer`)"
                    if backend.pybullet_renderers
                    else code(suite.render_quality) + " (`render_quality`)",
                ],
                ["baseline text", code(suite.baseline)],
                ["observations", ", ".join(code(o) for o in backend.observations)],
                ["scripted expert", backend.oracle],
            ],
        ),
        f"\n## Cameras\n\nEach camera is an id per task, `MARVL-<task>-<camera>-v0`; the default camera also serves "
        f"`MARVL-<task>-v0`. The pictures are the start frames of `{showcase}`'s shipped goal images "
        f"(the first frame of `goals/{showcase}/<camera>/frames.webp`).\n",
    ]
    rows = []
    for cam_name, cam in reg.cameras.get(name, {}).items():
        if cam_name not in reg.task_cameras(showcase):
            picture = "(not declared for this task)"
        else:
            png = start_frame_png(reg, showcase, cam_name, fragment.parent / "cameras")
            if png is not None:
                rel = os.path.relpath(png, fragment.parent)
                picture = f"![{showcase} from {cam_name}]({rel}){{width=180px}}"
            else:
                picture = "-"
        label = code(cam_name) + (" (default)" if cam_name == suite.default_camera else "")
        rows.append([label, cam.kind, code(camera_pose(cam)), picture])
    out.append(table(["camera", "kind", "pose", "start frame"], rows))
    out.append(
        f"\n## Tasks\n\n{len(tasks)} tasks, generated from the registry (`marvl list --suite {name}` "
        "prints the same). A stage ends when its condition holds on the scripted expert's rollout (goal "
        "images) and when the encoder's frame matches its goal image (reward).\n"
    )
    rows = []
    for task in tasks:
        stages = "; ".join(f"{i}. {s.text} (until {code(s.until.text)})" for i, s in enumerate(task.stages))
        cams = reg.task_cameras(task.name)
        extra = [] if task.cameras is None else [f"cameras: {', '.join(cams)}"]
        if task.tags:
            extra.append("tags: " + ", ".join(task.tags))
        if task.goal_mode != "fixed":
            extra.append(f"goal_mode: {task.goal_mode}")
        rows.append(
            [
                code(catalog.env_id(task.name)),
                code(task.backend_task),
                task.instruction,
                stages,
                "; ".join([f"{len(cams) + 1} ids", *extra]),
            ]
        )
    out.append(table(["id (default camera)", "backend task", "instruction", "stages", "notes"], rows))
    return "\n".join(out)


# --- rewards and options -------------------------------------------------------------------------------------------


def reward_modes() -> str:
    """The mode table, from :data:`marvl_envs.reward.modes.MODES` (every field and each mode's description)."""
    from marvl_envs.reward import modes

    rows = []
    for name, mode in modes.MODES.items():
        if not mode.description:
            logger.warning(f"marvl_docgen: reward mode {name!r} has no description (RewardMode.description)")
        shaped = mode.shaped
        rows.append(
            [
                code(name),
                "backend's dense" if mode.backend_reward else "task",
                code(mode.score) if shaped else "-",
                ("multi" if mode.multi_stage else "single") if shaped else "-",
                ("yes" if mode.gated else "no") if shaped else "-",
                "yes" if mode.uses_vlm else "no",
                mode.description,
            ]
        )
    head = ["mode", "base reward", "score", "stages", "CTS gate", "renders + encodes frames", "what it is"]
    return table(head, rows)


def score_kinds() -> str:
    """The closed set of score kinds a mode chooses from (:data:`marvl_envs.reward.modes.SCORE_KINDS`)."""
    from marvl_envs.reward import modes

    rows = []
    for name, kind in modes.SCORE_KINDS.items():
        computed = (
            code(f"{kind.function.__module__}.{kind.function.__name__}")
            if kind.function is not None
            else "`marvl_envs.reward.state.StateReward`"
        )
        rows.append([code(name), kind.reads, kind.description, computed])
    return table(["score", "reads", "what it is", "computed by"], rows)


def docstring_args(doc: str) -> dict[str, str]:
    """The ``Args:`` section of a Google-style docstring: {name: description (RST)}. ``a, b:`` documents both."""
    lines = inspect.cleandoc(doc).splitlines()
    if "Args:" not in lines:
        return {}
    entries: list[tuple[list[str], list[str]]] = []  # (names, description lines)
    for line in lines[lines.index("Args:") + 1 :]:
        if line and not line.startswith(" "):
            break  # the next section
        match = re.match(r"^ {4}(\*{0,2}\w[\w, ]*?):\s*(.*)$", line)
        if match:
            names = [n.strip().lstrip("*") for n in match.group(1).split(",")]
            entries.append((names, [match.group(2)]))
        elif entries and line.strip():
            entries[-1][1].append(line.strip())
    return {name: " ".join(text) for names, text in entries for name in names}


def make_options() -> str:
    from marvl_envs import env
    from marvl_envs.reward.modes import RewardParams

    described = docstring_args(env.MarvlEnv.__doc__ or "")
    signature = inspect.signature(env.MarvlEnv.__init__).parameters
    rows = []
    for name in env.make_options():
        if name not in described:
            logger.warning(f"marvl_docgen: gym.make option {name!r} is not in MarvlEnv's docstring (Args:)")
        default = signature[name].default
        rows.append([code(name), code(repr(default)), rst_to_md(described.get(name, ""), env.MarvlEnv)])
    params_doc = rst_to_md(described.get("reward_params", ""), env.MarvlEnv)
    for f in fields(RewardParams):
        rows.append(
            [
                code(f.name),
                code(repr(f.default)),
                f"reward parameter (registry, then this option). {params_doc}"
                if f.name == "rho"
                else "reward parameter, as above",
            ]
        )
    note = (
        "\n`None` means: from the registry (suite, task, backbone), the environment variable named, or the "
        "backend, as the description says. An unknown option is a `TypeError` naming the valid ones.\n"
    )
    return table(["option", "signature default", "meaning"], rows) + note


def reward_defaults(reg: Any) -> str:
    from marvl_envs.reward.modes import RewardParams

    rows = [
        [code(f.name), code(repr(f.default)), code(repr(reg.reward.get(f.name, f.default)))]
        + [code(repr(over[f.name])) if f.name in over else "" for over in reg.reward_by_backbone.values()]
        for f in fields(RewardParams)
    ]
    rows.insert(0, [code("mode"), "", code(repr(reg.reward.get("mode")))] + [""] * len(reg.reward_by_backbone))
    head = ["parameter", "`RewardParams` default", "registry `[reward]`"]
    head += [f"`[reward.by_backbone.{b}]`" for b in reg.reward_by_backbone]
    task_overrides = [t.name for t in reg.tasks.values() if t.reward or t.reward_by_backbone]
    note = (
        f"\nTasks with their own `[tasks.<task>.reward]` values: {', '.join(code(t) for t in task_overrides)}.\n"
        if task_overrides
        else "\nNo built-in task overrides these.\n"
    )
    return table(head, rows) + note


def entry_keys(func: Any) -> tuple[list[str], tuple[str, ...]]:
    """The keys a registry parser accepts and requires, read off its ``_check_keys(entry, {...}, ...,
    required=(...))`` call (the dict may be a local variable), so the reference is the parser's own list."""
    import ast
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(func)))
    local_dicts = {
        t.id: node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        for t in node.targets
        if isinstance(t, ast.Name) and isinstance(node.value, ast.Dict)
    }
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "_check_keys":
            allowed = node.args[1]
            table_node = local_dicts[allowed.id] if isinstance(allowed, ast.Name) else allowed
            assert isinstance(table_node, ast.Dict), ast.dump(table_node)
            keys = [str(k.value) for k in table_node.keys if isinstance(k, ast.Constant)]
            required: tuple[str, ...] = ()
            for kw in node.keywords:
                if kw.arg == "required":
                    required = tuple(ast.literal_eval(kw.value))
            return keys, required
    logger.warning(f"marvl_docgen: no _check_keys call in {func.__qualname__}; the registry reference is incomplete")
    return [], ()


def registry_keys(backends: Any) -> str:
    from marvl_envs import registry

    out = ["### Entry keys\n"]
    rows = []
    for entry, func in (
        ("`[suites.<suite>]`", registry._parse_suite),
        ("`[tasks.<task>]`", registry._parse_task),
        ("`[[tasks.<task>.stages]]`", registry._parse_stage),
    ):
        keys, required = entry_keys(func)
        rows.append([entry, ", ".join(code(k) + (" (required)" if k in required else "") for k in keys)])
    out.append(table(["entry", "keys"], rows))
    out.append("\n### Camera keys by kind\n")
    rows = []
    for kind, kind_keys in registry._CAMERA_KEYS.items():
        required = registry._CAMERA_REQUIRED[kind]
        rows.append(
            [
                code(kind),
                ", ".join(code(k) + (" (required)" if k in required else "") for k in kind_keys if k != "kind"),
            ]
        )
    out.append(table(["kind", "keys"], rows))
    out.append(
        "\n### Reward keys\n\n`[reward]`, `[tasks.<task>.reward]` and their `by_backbone.<spec>` tables "
        "take: " + ", ".join(code(k) for k in registry.REWARD_PARAMS) + ".\n"
    )
    out.append(
        "\n### Stage-condition signals by backend\n\nA stage's `until` (and `progress`) may name these "
        "signals; the registry checks them when a file is loaded, without importing a simulator.\n"
    )
    rows = []
    for name, backend in backends.items():
        by_task: dict[frozenset[str], list[str]] = {}
        for task, signals in backend.signals.items():
            by_task.setdefault(signals, []).append(task)
        common = frozenset.intersection(*by_task) if by_task else frozenset()
        special = {", ".join(tasks): sorted(s - common) for s, tasks in by_task.items() if s - common}
        text = ", ".join(code(s) for s in sorted(common))
        for tasks, extra in special.items():
            text += f"; {tasks} also " + ", ".join(code(s) for s in extra)
        rows.append([f"`{name}` ({backend.label})", text])
    out.append(table(["backend", "signals"], rows))
    return "\n".join(out)


# --- CLI -------------------------------------------------------------------------------------------------------------


def cli_reference() -> str:
    from marvl_envs import cli

    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in subparsers._choices_actions}
    out = [
        f"`marvl` (`marvl_envs.cli:main`) has {len(subparsers.choices)} subcommands; `marvl <command> --help` "
        "prints the same as this page. An error in the command's use exits 2 with a message naming the fix.\n"
    ]
    for name, sub in subparsers.choices.items():
        out.append(f"## marvl {name}\n")
        out.append(rst_to_md(helps.get(name) or "") + ".\n")
        out.append(f"```text\n{sub.format_usage().strip()}\n```\n")
        rows = []
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            flag = ", ".join(action.option_strings) or action.dest
            if action.metavar and action.option_strings:
                meta = action.metavar if isinstance(action.metavar, str) else " ".join(action.metavar)
                flag += f" {meta}"
            default = action.default
            unset = default is None or default is False or default == argparse.SUPPRESS or action.required
            shown = "" if unset else repr(str(default) if isinstance(default, Path) else default)
            extra = []
            if action.choices:
                extra.append("one of " + ", ".join(str(c) for c in action.choices))
            if action.nargs in ("+", "*"):
                extra.append("several values")
            if isinstance(action, argparse._AppendAction) and "repeatable" not in (action.help or ""):
                extra.append("repeatable")
            if action.required and action.option_strings:
                extra.append("required")
            help_text = (action.help or "") + (f" ({'; '.join(extra)})" if extra else "")
            rows.append([code(flag), code(shown) if shown else "", help_text])
        if rows:
            out.append(table(["argument", "default", "help"], rows))
    return "\n".join(out)


# --- RL tables -------------------------------------------------------------------------------------------------------


def rl_tables() -> str:
    spec = importlib.util.spec_from_file_location("plot_rl", REPO / "examples" / "plot_rl.py")
    assert spec is not None and spec.loader is not None
    plot_rl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot_rl)
    budget = inspect.signature(plot_rl.draw).parameters["steps"].default  # the grid's budget, as plot_rl draws it
    runs = plot_rl.read(REPO / "docs" / "rl" / "results.csv")
    summary = "\n".join(plot_rl.summary_table(runs, budget))
    per_seed = "\n".join(plot_rl.per_seed_table(runs, budget))
    return (
        f"### Summary\n\n{summary}\n\n### Each run\n\nA Meta-World seed is its own layout; a Panda evaluation "
        f"is 10 episodes and counts when any succeeded.\n\n{per_seed}\n"
    )


# --- writing ---------------------------------------------------------------------------------------------------------


def fragments(srcdir: Path) -> dict[str, str]:
    from marvl_envs import catalog
    from marvl_envs.backends import BACKENDS

    reg = catalog.registry()
    gen = srcdir / "_generated"
    pages = {
        "suites.md": suites_summary(reg, BACKENDS),
        "reward-modes.md": reward_modes(),
        "score-kinds.md": score_kinds(),
        "make-options.md": make_options(),
        "reward-defaults.md": reward_defaults(reg),
        "registry-keys.md": registry_keys(BACKENDS),
        "cli.md": cli_reference(),
        "rl-tables.md": rl_tables(),
    }
    for name in reg.suites:
        if not (srcdir / "environments" / f"{name}.md").is_file():
            logger.warning(f"marvl_docgen: suite {name!r} has no page docs/site/environments/{name}.md")
        pages[f"suites/{name}.md"] = suite_page(reg, BACKENDS, name, gen / "suites" / f"{name}.md")
    header = "<!-- generated by docs/site/_ext/marvl_docgen.py at build time: do not edit -->\n\n"
    return {name: header + text for name, text in pages.items()}


def generate(app: Sphinx) -> None:
    srcdir = Path(app.srcdir)
    out = srcdir / "_generated"
    pages = fragments(srcdir)
    for name, text in pages.items():
        path = out / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
    for stale in out.rglob("*.md"):  # a fragment nothing generates any more (a suite removed)
        if stale.relative_to(out).as_posix() not in pages:
            stale.unlink()


def plain_pipes(app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """Docstrings write norms as plain text (``|d|^2``), which RST would read as substitution references: escape
    every ``|`` outside inline literals (the package's docstrings use no RST tables or substitutions)."""
    for i, line in enumerate(lines):
        if "|" in line:
            parts = re.split(r"(``.*?``|`[^`]*`)", line)
            lines[i] = "".join(p if p.startswith("`") else p.replace("|", "\\|") for p in parts)


def setup(app: Sphinx) -> dict[str, Any]:
    app.connect("builder-inited", generate)
    app.connect("autodoc-process-docstring", plain_pipes)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
