"""``marvl`` command line: ids, goal images, contact sheets, calibration, demo, evaluation, data, fine-tuning.

Run ``marvl <command> --help`` for each command's options.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from marvl_envs import catalog
from marvl_envs.backends import PYBULLET_RENDERERS
from marvl_envs.errors import MarvlError, MarvlInputError, unknown_choice
from marvl_envs.specs import RENDER_QUALITIES


def _resolve_targets(target: str) -> list[tuple[str, str | None]]:
    """``all`` | an env id | a task name -> [(task, camera or None)]."""
    reg = catalog.registry()
    if target == "all":
        return [(t, None) for t in reg.tasks]
    ids = dict(catalog.env_ids_for(reg))
    if target in ids:
        return [ids[target]]
    if target in reg.tasks:
        return [(target, None)]
    raise unknown_choice("env id or task", target, [*reg.tasks, *ids, "all"])


def _register_files(files: Sequence[Path] | None) -> None:
    """``--registry FILE``: the user's registry files, so their tasks can be named."""
    import marvl_envs

    for path in files or ():
        marvl_envs.register_file(path)


def cmd_list(args: argparse.Namespace) -> int:
    reg = catalog.registry()
    if args.suite and args.suite not in reg.suites:
        raise unknown_choice("suite", args.suite, reg.suites)
    if args.ids:
        print("\n".join(catalog.env_ids()))
        return 0
    for name, task in reg.tasks.items():
        if args.suite and task.suite != args.suite:
            continue
        stages = " -> ".join(s.text for s in task.stages)
        print(f"{name:28s} {task.suite:9s} cameras={','.join(reg.task_cameras(name))}  stages: {stages}")
    return 0


def cmd_goals(args: argparse.Namespace) -> int:
    from marvl_envs.goal_generation import generate
    from marvl_envs.goals import cache_goals_dir, is_installed

    if args.out is not None and is_installed(args.out):
        raise MarvlInputError(
            f"--out {args.out} is inside an installed package: pip owns those files and replaces them at the next "
            f"install; leave --out out to write to {cache_goals_dir()}, where envs look for regenerated goal images"
        )
    _register_files(args.registry)
    targets = _resolve_targets(args.target)
    tasks = list(dict.fromkeys(t for t, _ in targets))
    camera_filter = args.camera or ([c for _, c in targets if c] or None)
    written = generate(tasks, cameras=camera_filter, seed=args.seed, retries=args.retries, root=args.out)
    roots = sorted({str(path.parent.parent) for path in written})  # <root>/<task>/<camera>
    print(f"wrote {len(written)} goal sets under {', '.join(roots) or args.out}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from marvl_envs.contact_sheet import contact_sheet

    _register_files(args.registry)
    (task, _), *_ = _resolve_targets(args.target)
    out = Path(args.out or f"{task}-goals.png")
    contact_sheet(task, out, root=args.goals)
    print(f"wrote {out}")
    return 0


def _parse_options(pairs: Sequence[str] | None, flag: str = "--option") -> dict[str, object]:
    """``KEY=VALUE`` gym.make options; values parsed as int, float, true/false, else kept as strings."""
    options: dict[str, object] = {}
    for pair in pairs or ():
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise MarvlInputError(f"{flag} {pair!r}: expected KEY=VALUE, e.g. {flag} alpha=0.5")
        value: object = raw
        for cast in (int, float):
            try:
                value = cast(raw)
                break
            except ValueError:
                pass
        options[key] = {"true": True, "false": False}.get(raw.lower(), value) if isinstance(value, str) else value
    return options


# calibrate() parameters with a flag of their own: passed again as --option they reach calibrate() twice
_CALIBRATE_FLAGS = {
    "reward": "--reward", "backbone": "--backbone", "seed": "--seed", "out": "--out", "steps": "--steps",
    "calibration_steps": "--steps",
}  # fmt: skip


def _calibrate_options(pairs: Sequence[str] | None) -> dict[str, object]:
    """``--option`` pairs for calibrate(), refusing those that have their own flag."""
    options = _parse_options(pairs)
    for key, value in options.items():
        if key in _CALIBRATE_FLAGS:
            flag = _CALIBRATE_FLAGS[key]
            raise MarvlInputError(f"--option {key}={value}: {key} has its own flag; use {flag} {value} instead")
        if key == "env_id":
            raise MarvlInputError(f"--option env_id={value}: give the env id as the first argument instead")
    return options


def cmd_calibrate(args: argparse.Namespace) -> int:
    from marvl_envs.calibrate import calibrate

    if args.env_id not in catalog.env_ids():
        raise unknown_choice("env id", args.env_id, catalog.env_ids(), "see `marvl list --ids`")
    options = _calibrate_options(args.option)  # calibrate() checks --out before any step runs
    path = calibrate(
        args.env_id, steps=args.steps, backbone=args.backbone, out=args.out, seed=args.seed, reward=args.reward,
        **options,
    )  # fmt: skip
    print(f"wrote {path}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from marvl_envs.demo import run_demo

    run_demo(args.env_id, backbone=args.backbone, out_dir=Path(args.out), seed=args.seed, reward=args.reward)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from marvl_envs.policy_eval import evaluate_on_cameras, format_table

    if not args.model.is_file():  # SB3 would add ".zip" and fail on "missing.zip.zip" in a traceback
        raise MarvlInputError(f"no model file at {args.model}; give the .zip an SB3 model.save() wrote")
    if args.env_id not in catalog.env_ids():
        raise unknown_choice("env id", args.env_id, catalog.env_ids(), "see `marvl list --ids`")

    results = evaluate_on_cameras(
        args.model, args.env_id, episodes=args.episodes, seed=args.seed, reward=args.reward,
        backbone=args.backbone, out_dir=args.out, layout_seed=args.layout_seed,
    )  # fmt: skip
    print(format_table(results))
    print(f"wrote {args.out / 'camera_eval.json'} and {args.out / 'camera_eval.png'}")
    return 0


def cmd_eval_reward(args: argparse.Namespace) -> int:
    from marvl_envs.training.evaluation import DEFAULT_MODES, PAPER_TASKS, evaluate_reward
    from marvl_envs.training.evaluation.failures import DEFAULT_SIGMAS, HOVER_STEPS, MODE_METRICS, parse_kinds
    from marvl_envs.training.evaluation.report import failure_table, summary_table

    tasks = list(PAPER_TASKS) if args.tasks == ["paper"] else args.tasks
    kinds = parse_kinds(args.failures)  # before any work: an unknown kind is refused by name
    hover_steps = HOVER_STEPS if args.hover_steps is None else (args.hover_steps or None)  # 0: to the episode end
    result = evaluate_reward(
        args.backbone, tasks, args.cameras, args.seeds, args.out, calibration_steps=args.calibration_steps,
        held_out_cameras=args.held_out_cameras, image_size=args.image_size, render_quality=args.render_quality,
        pybullet_renderer=args.pybullet_renderer, modes=args.modes or DEFAULT_MODES, failure_kinds=kinds,
        noise_sigmas=args.noise_sigmas or DEFAULT_SIGMAS, hover_steps=hover_steps,
        reward_params=_parse_options(args.param, "--param"),
    )  # fmt: skip
    print(summary_table(result))
    if kinds:
        for metric in MODE_METRICS:
            print(f"\n{metric}:\n{failure_table(result, metric)}")
    print(f"wrote {args.out / 'eval.json'} and figures under {args.out}")
    return 0


def cmd_train_backbone(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from marvl_envs.backends import backend
    from marvl_envs.training.mini.data import training_tasks
    from marvl_envs.training.mini.train import TrainConfig, parse_backend_weights, train_backbone

    backends = None if args.backends == ["all"] else args.backends
    for name in backends or ():
        backend(name)  # an unknown name is refused with the known ones, not silently trained without
    tasks = None if args.quick else training_tasks(backends)
    cfg = TrainConfig(backend_weights=parse_backend_weights(args.backend_weight))  # train_backbone checks them
    if args.steps is not None:
        cfg = replace(cfg, steps=args.steps, warmup_steps=min(cfg.warmup_steps, args.steps // 10))
    if args.lr is not None:
        cfg = replace(cfg, lr=args.lr)
    path = train_backbone(
        args.out, quick=args.quick, seed=args.seed, seconds_budget=args.seconds, tasks=tasks, train_config=cfg,
        init=args.init, input_size=args.input_size,
    )  # fmt: skip
    print(f"wrote {path}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from marvl_envs.training.evaluation import PAPER_TASKS
    from marvl_envs.training.finetune.collect import CollectConfig, collect_multiview

    if args.tasks == ["paper"]:
        tasks = list(PAPER_TASKS)
    elif args.tasks == ["all"]:
        tasks = list(catalog.registry().tasks)
    else:
        tasks = args.tasks
    config = CollectConfig(
        tasks=tuple(tasks), images=args.images, views=args.views, seed=args.seed, image_size=args.image_size
    )
    path = collect_multiview(config, args.out, overwrite=args.overwrite)
    n_scenes = config.images // config.views
    print(
        f"wrote {n_scenes * config.views} images ({n_scenes} scenes x {config.views} views, {len(tasks)} tasks) "
        f"to {path}/images and {path / 'manifest.json'}"
    )
    return 0


def cmd_finetune(args: argparse.Namespace) -> int:
    import logging

    from marvl_envs.training.finetune.collect import CollectConfig, collect_multiview
    from marvl_envs.training.finetune.train import FinetuneConfig, finetune

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    config = FinetuneConfig.smoke(args.backbone or "tiny-random") if args.smoke else FinetuneConfig(
        **({"backbone": args.backbone} if args.backbone else {}))  # fmt: skip
    overrides = {"epochs": tuple(args.epochs) if args.epochs else None, "batch_size": args.batch_size,
                 "grad_accumulation": args.grad_accumulation, "lr": args.lr,
                 "warmup_epochs": args.warmup_epochs, "seed": args.seed, "perceptual": args.perceptual}  # fmt: skip
    config = FinetuneConfig.from_json({**config.to_json(), **{k: v for k, v in overrides.items() if v is not None}})
    data, collected = args.data, False
    if data is None:
        if not args.smoke:
            raise MarvlInputError("--data is required (a folder written by `marvl collect`); or pass --smoke")
        data = out.parent / f"{out.name}-data"  # the smoke run collects its own few images beside the run
        if not (data / "manifest.json").is_file():
            smoke_data = CollectConfig(tasks=("drawer-open", "reach"), images=12, views=3, image_size=64)
            collect_multiview(smoke_data, data)
            collected = True
    finished_before = (out / "config.json").is_file() and not args.overwrite
    try:
        finetune(data, out, config, device=args.device, overwrite=args.overwrite)
    except MarvlError:
        if collected:  # a refused smoke run leaves nothing of its own behind (an interrupted one resumes)
            shutil.rmtree(data, ignore_errors=True)
        raise
    if finished_before:
        print(f"{out} already holds this finished fine-tune; nothing was written (--overwrite redoes it): "
              f"use backbone='finetuned:{out}'")  # fmt: skip
    else:
        print(f"wrote {out / 'model.safetensors'} and {out / 'config.json'}: use backbone='finetuned:{out}'")
    if args.report:
        from marvl_envs.training.finetune.report import format_report
        from marvl_envs.training.finetune.run_report import write_finetune_report

        report = write_finetune_report(out, args.report_data, device=args.device or "cpu")
        print(format_report(report))
        print(f"wrote the report (report.json, tsne.png, similarity.png, reconstructions.png) to {out / 'report'}")
    return 0


def _image_side(text: str) -> int | str:
    if text == "auto":
        return text
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a side in pixels (e.g. 128) or 'auto'")
    return int(text)


def _add_list_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("list", help="list tasks (or every env id with --ids)")
    p.add_argument("--ids", action="store_true", help="print every registered env id")
    p.add_argument("--suite", help="only tasks of this suite (metaworld, panda, fetch, kitchen, ...)")
    p.set_defaults(func=cmd_list)


def _add_goals_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("goals", help="roll out scripted oracles and write stage goal images")
    p.add_argument("target", help="env id, task name, or 'all'")
    p.add_argument("--camera", nargs="+", help="only these cameras (default: every declared camera)")
    p.add_argument("--seed", type=int, default=0, help="oracle rollout seed (default 0)")
    p.add_argument("--retries", type=int, default=10, help="further seeds to try when the oracle fails (default 10)")
    p.add_argument(
        "--out", type=Path,
        help="goals folder to write (default: beside a user task's registry file; for built-in tasks the "
        "package's goals/ in a source checkout, $MARVL_CACHE/goals when installed)",
    )  # fmt: skip
    p.add_argument("--registry", type=Path, action="append", metavar="FILE",
                   help="a user registry file whose tasks to generate (repeatable)")  # fmt: skip
    p.set_defaults(func=cmd_goals)


def _add_render_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("render", help="contact sheet PNG of a task's start frame and stage goals per camera")
    p.add_argument("target", help="env id or task name")
    p.add_argument("--out", help="output PNG (default <task>-goals.png)")
    p.add_argument("--goals", type=Path, help="goals folder to read (default: where envs find them)")
    p.add_argument("--registry", type=Path, action="append", metavar="FILE", help="a user registry file (repeatable)")
    p.set_defaults(func=cmd_render)


def _add_calibrate_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("calibrate", help="run random actions and write the CTS threshold file")
    p.add_argument("env_id")
    p.add_argument("--steps", type=int, default=None, help="calibration steps (default: the registry's, 10000)")
    p.add_argument("--backbone", help="encoder spec (default $MARVL_BACKBONE or the paper's CLIP)")
    p.add_argument(
        "--out", type=Path, help="output JSON (default: the user cache, where envs look with calibration='auto')"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reward", default="marvl", help="gated reward mode to calibrate (default marvl)")
    p.add_argument(
        "--option", action="append", metavar="KEY=VALUE",
        help="further gym.make options the threshold depends on (alpha, quantile, render_quality, goal_mode, ...)",
    )  # fmt: skip
    p.set_defaults(func=cmd_calibrate)


def _add_demo_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("demo", help="roll out an env's oracle and write what its cameras see and the reward")
    p.add_argument("env_id", nargs="?", default="MARVL-drawer-open-v0")
    p.add_argument("--backbone", default="mini", help="encoder spec (default: mini, which works offline)")
    p.add_argument("--reward", default="marvl")
    p.add_argument("--out", default="marvl-demo", help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)


def _add_evaluate_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("evaluate", help="run a trained SB3 policy on every camera variant of its task")
    p.add_argument("model", type=Path, help="SB3 model .zip (SAC, TD3 or PPO)")
    p.add_argument("env_id", help="the id it was trained on (its task's cameras are evaluated)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000, help="first episode seed (held out from training seeds)")
    p.add_argument("--reward", default="marvl", help="reward mode whose r_vlm is reported per camera")
    p.add_argument("--backbone", help="encoder spec (default $MARVL_BACKBONE or the paper's CLIP)")
    p.add_argument("--out", type=Path, default=Path("marvl-evaluate"))
    p.add_argument(
        "--layout-seed", type=int,
        help="the layout the policy trained on, on a fixed layout (Meta-World's hidden goal; examples/train.py "
        "uses its --seed); without it each episode's seed draws its own layout",
    )  # fmt: skip
    p.set_defaults(func=cmd_evaluate)


def _add_eval_reward_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("eval-reward", help="reward fidelity of every reward mode for a backbone (JSON + figures)")
    p.add_argument("--backbone", default="mini")
    p.add_argument("--tasks", nargs="+", default=["paper"], help="task names, or 'paper' for the paper's 8")
    p.add_argument("--cameras", nargs="+", help="cameras (default: each task's default camera)")
    p.add_argument("--held-out-cameras", nargs="+", help="cameras reported separately (e.g. the backbone's held-out)")
    p.add_argument("--seeds", nargs="+", type=int, default=[100, 101, 102], help="oracle seeds (held out)")
    p.add_argument("--calibration-steps", type=int, default=500)
    p.add_argument(
        "--modes", nargs="+",
        help="reward modes to score (default: clip vlmrm tdp tdp+cts marvl); the state modes marvl-state and progress "
        "(perfect perception: scored on the simulator's signals) too",
    )  # fmt: skip
    p.add_argument(
        "--failures", nargs="+", default=["none"], metavar="KIND",
        help="failure rollouts to add and score (hover gate, saturation, Kendall order, reversed/static VOC, "
        "stage AUPRC): 'all' (about 3x the run time), 'none' (default), or any of: noisy hover stop-short "
        "reversed static",
    )  # fmt: skip
    p.add_argument("--noise-sigmas", nargs="+", type=float, help="noisy expert's noise std (default: 0.3 0.5 1.0)")
    p.add_argument(
        "--hover-steps", type=int, help="zero-action steps of hover/stop-short rollouts (default 100; 0: to the end)"
    )
    p.add_argument(
        "--image-size", type=_image_side, metavar="PX|auto",
        help="render square frames of this side (default: the suite's, 224); auto: the RL env's frame for the "
        "backbone (twice its input: 128 for mini)",
    )  # fmt: skip
    p.add_argument(
        "--render-quality", choices=RENDER_QUALITIES, help="the envs' render_quality (default: fast; MuJoCo suites)"
    )
    p.add_argument(
        "--pybullet-renderer", choices=PYBULLET_RENDERERS, help="the envs' pybullet_renderer (default: tiny; Panda)"
    )
    p.add_argument(
        "--param", action="append", metavar="KEY=VALUE",
        help="a reward parameter over the registry's for every task (repeatable), e.g. --param kappa=10",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("marvl-eval"))
    p.set_defaults(func=cmd_eval_reward)


def _add_train_backbone_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("train-backbone", help="train `mini` weights (collect + train; fresh, or continued with --init)")
    p.add_argument("--out", type=Path, default=Path("marvl-mini"), help="output folder for the weights")
    p.add_argument("--quick", action="store_true", help="a small run (minutes) for tests")
    p.add_argument("--seconds", type=float, help="training time budget in seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--backends", nargs="+", default=["metaworld", "panda"],
        help="backends whose tasks to train on (default: metaworld panda, the 56 tasks of the shipped weights' first "
        "step; 'all' adds Fetch and Franka Kitchen, the second step's 68; see docs/site/backbones.md)",
    )  # fmt: skip
    p.add_argument("--init", help="weights folder to continue training from ('mini': the shipped weights)")
    p.add_argument("--input-size", type=int, help="the image tower's input in px (default 96, the data's size)")
    p.add_argument("--steps", type=int, help="optimiser steps (default 4000; fewer when continuing with --init)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 2e-3; lower when continuing with --init)")
    p.add_argument(
        "--backend-weight", action="append", metavar="BACKEND=WEIGHT",
        help="draw that backend's frames WEIGHT times as often as the others' (repeatable; e.g. panda=3)",
    )  # fmt: skip
    p.set_defaults(func=cmd_train_backbone)


def _add_collect_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("collect", help="render the multi-view data set for scene-view fine-tuning (images + manifest)")
    p.add_argument("--out", type=Path, required=True, help="output folder (written whole or not at all)")
    p.add_argument("--images", type=int, default=500, help="total images; scenes = images // views (default 500)")
    p.add_argument("--views", type=int, default=5, help="camera poses per suite, each scene seen from all (default 5)")
    p.add_argument("--tasks", nargs="+", default=["paper"], help="task names, 'paper' (the paper's 8) or 'all'")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=224, help="square image side in pixels (default 224)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing data set at --out")
    p.set_defaults(func=cmd_collect)


def _add_finetune_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("finetune", help="scene-view decomposition fine-tune of a backbone's image tower")
    p.add_argument("--data", type=Path, help="multi-view data set from `marvl collect`")
    p.add_argument("--out", type=Path, required=True, help="run folder (an interrupted run there is resumed)")
    p.add_argument("--backbone", help="backbone to fine-tune (default: the paper's CLIP; --smoke: tiny-random)")
    p.add_argument("--smoke", action="store_true", help="a few images, a small backbone, 1 epoch per stage (CPU)")
    p.add_argument("--epochs", type=int, nargs=3, metavar=("S1", "S2", "S3"), help="epochs per stage (30 30 30)")
    p.add_argument("--batch-size", type=int, help="images per batch (32)")
    p.add_argument("--grad-accumulation", type=int, help="batches per optimiser step (2)")
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup-epochs", type=int, help="linear warm-up before the cosine decay (5)")
    p.add_argument("--seed", type=int)
    p.add_argument("--perceptual", choices=("lpips", "ssim"), help="lpips (falls back to 1-SSIM, logged) or ssim")
    p.add_argument("--device", help="cpu / cuda (default: cuda if available)")
    p.add_argument("--overwrite", action="store_true", help="start over instead of resuming")
    p.add_argument("--report", action="store_true", help="write t-SNE, similarity and reconstruction figures")
    p.add_argument("--report-data", type=Path, help="data set for the report (default: the training data)")
    p.set_defaults(func=cmd_finetune)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="marvl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    # the order of these calls is the order `marvl --help` lists the commands in
    _add_list_parser(sub)
    _add_goals_parser(sub)
    _add_render_parser(sub)
    _add_calibrate_parser(sub)
    _add_demo_parser(sub)
    _add_evaluate_parser(sub)
    _add_eval_reward_parser(sub)
    _add_train_backbone_parser(sub)
    _add_collect_parser(sub)
    _add_finetune_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import gymnasium as gym

    try:
        return int(args.func(args) or 0)
    except (MarvlError, gym.error.Error) as exc:
        print(f"marvl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `marvl list | head -1`: the reader left; stop quietly, as other Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's own flush at exit would raise again
        return 141  # 128 + SIGPIPE, what the shell reports for a tool killed by the broken pipe


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = [
    "build_parser",
    "cmd_calibrate",
    "cmd_collect",
    "cmd_demo",
    "cmd_eval_reward",
    "cmd_evaluate",
    "cmd_finetune",
    "cmd_goals",
    "cmd_list",
    "cmd_render",
    "cmd_train_backbone",
    "main",
]
