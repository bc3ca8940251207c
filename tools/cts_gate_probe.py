"""Where does the CTS gate open, and how much of a stage does it still grade? (oracle vs random frames)

    python tools/cts_gate_probe.py --tasks button-press-topdown window-close reach --kappas 100 30 10 3

For each task (its default camera, backbone ``mini`` unless ``--backbone``): theta from random-action episodes
(``--calibration-steps``, as ``marvl calibrate`` does), then oracle episodes on held-out seeds replayed
through the ``marvl`` pipeline. Per stage it prints the ungated TDP score where the oracle enters the stage,
where it leaves it (or succeeds), theta, and for each kappa: the fraction of the oracle's in-stage steps whose
gate is already >= 0.99 (saturated: no more reward for further progress), the late gain (gate at the stage's
last step minus gate halfway through it: what the second half of the stage still earns), and the mean gate on
random-action frames (reward paid for noise). Writes the numbers as JSON with ``--out``. Why: an RL policy
that reaches a saturated region of the final stage gets the whole VLM reward without finishing the task.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from marvl_envs import catalog
from marvl_envs.encoders import get_encoder, resolve_backbone
from marvl_envs.env import MarvlEnv, resolve_image_size
from marvl_envs.reward.gating import cts_gate
from marvl_envs.reward.modes import resolve_params
from marvl_envs.training.evaluation.harness import calibration_episodes
from marvl_envs.training.evaluation.rollouts import CameraReward, run_episode

EXTRA_AFTER_SUCCESS = 10


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["button-press-topdown", "window-close", "reach"])
    p.add_argument("--backbone", default="mini")
    p.add_argument("--kappas", nargs="+", type=float, default=[100.0, 30.0, 10.0])
    p.add_argument("--seeds", nargs="+", type=int, default=[100, 101, 102], help="oracle seeds (held out)")
    p.add_argument("--calibration-steps", type=int, default=5000)
    p.add_argument("--out", type=Path, help="write the numbers as JSON here")
    return p.parse_args(argv)


def _late_gain(gate: np.ndarray) -> float:
    """Gate at the stage's last step minus gate halfway through it."""
    return float(gate[-1] - gate[len(gate) // 2])


def probe_task(task: str, encoder: Any, args: argparse.Namespace, bar: tqdm) -> dict[str, Any]:
    reg = catalog.registry()
    # the frames an RL env with this backbone renders (image_size="auto"), so theta is the one it calibrates
    frame_size = resolve_image_size(None, reg.suites[reg.tasks[task].suite].image_size, encoder)
    env = MarvlEnv(task, reward="sparse", image_size=frame_size)
    try:
        spec = env.task_spec
        camera = reg.camera(task, None)  # the suite's default camera, as MARVL-<task>-v0 uses
        layers = reg.reward_layers(task, getattr(encoder, "reward_key", args.backbone))
        params = resolve_params(*layers, {"calibration_steps": args.calibration_steps})
        reward = CameraReward(encoder, spec, camera, ["marvl"], params)
        cal = calibration_episodes(env, encoder, [camera], args.calibration_steps, 0, bar.update)
        reward.calibrate(cal)
        theta = reward.theta("marvl")
        assert theta is not None
        pipe = reward.pipelines["marvl"]
        random_scores = []  # (n, K): every random frame against every stage
        for ep in cal:
            seq = ep.sequence(camera.name)
            pipe.reset(seq[0])
            random_scores += [pipe.scores(row) for row in seq[1:]]
        rand = np.asarray(random_scores)
        oracle = [
            run_episode(env, encoder, s, "oracle", lambda t: [camera], env.max_episode_steps, EXTRA_AFTER_SUCCESS)
            for s in args.seeds
        ]
        bar.update(sum(ep.n_steps for ep in oracle))
    finally:
        env.close()
    n_stages = len(theta)
    # each oracle episode through the pipeline once (its stages and ungated scores), read by every stage below
    curves = [reward.curve("marvl", ep.sequence(camera.name), fresh=True) for ep in oracle]
    stages: list[dict[str, Any]] = []
    for k in range(n_stages):
        rows: dict[str, Any] = {"stage": k, "text": spec.stages[k].text if k < len(spec.stages) else None}
        rows["theta"] = float(theta[k])
        rows["random_score_p50"] = float(np.median(rand[:, k]))
        enter, leave, steps_in = [], [], []
        gated: dict[float, list[np.ndarray]] = {kp: [] for kp in args.kappas}
        for ep, curve in zip(oracle, curves, strict=True):
            first_success = int(np.argmax(ep.success)) if ep.success.any() else len(ep.success)
            inside = np.flatnonzero((curve.stage == k) & (np.arange(len(curve.stage)) <= first_success))
            if inside.size == 0:
                continue
            s = curve.score[inside]
            enter.append(float(s[0]))
            leave.append(float(s[-1]))
            steps_in.append(int(inside.size))
            for kp in args.kappas:
                gated[kp].append(np.asarray(cts_gate(s, theta[k], kp)))
        rows["oracle_episodes_in_stage"] = len(enter)
        rows["oracle_steps_in_stage"] = steps_in
        rows["oracle_score_enter"] = float(np.mean(enter)) if enter else None
        rows["oracle_score_leave"] = float(np.mean(leave)) if leave else None
        rows["by_kappa"] = {
            str(kp): {
                "oracle_saturated_fraction": float(np.mean(np.concatenate(g) >= 0.99)) if g else None,
                "oracle_late_gain": float(np.mean([_late_gain(x) for x in g])) if g else None,
                "random_mean_gate": float(np.mean(cts_gate(rand[:, k], theta[k], kp))),
            }
            for kp, g in gated.items()
        }
        stages.append(rows)
    size = "x".join(map(str, frame_size))
    return {"task": task, "camera": camera.name, "image_size": size, "kappa_default": params.kappa, "stages": stages}


def print_report(results: list[dict[str, Any]], kappas: list[float]) -> None:
    head = "| task | stage | theta | random p50 | oracle enter -> leave |"
    head += "".join(f" k={kp:g}: sat / late gain / random |" for kp in kappas)
    print(head)
    print("|" + "---|" * (5 + len(kappas)))
    for res in results:
        for st in res["stages"]:
            enter, leave = st["oracle_score_enter"], st["oracle_score_leave"]
            span = "not reached" if enter is None else f"{enter:+.2f} -> {leave:+.2f}"
            cells = []
            for kp in kappas:
                b = st["by_kappa"][str(kp)]
                if b["oracle_saturated_fraction"] is None:
                    cells.append(f" - / - / {b['random_mean_gate']:.2f} |")
                else:
                    sat, gain = b["oracle_saturated_fraction"], b["oracle_late_gain"]
                    cells.append(f" {sat:.2f} / {gain:+.2f} / {b['random_mean_gate']:.2f} |")
            row = f"| {res['task']} | {st['stage']} | {st['theta']:+.2f} | {st['random_score_p50']:+.2f} | {span} |"
            print(row + "".join(cells))


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    encoder = get_encoder(resolve_backbone(args.backbone))
    results = []
    with tqdm(desc="frames", unit="frame", file=sys.stderr) as bar:
        for task in args.tasks:
            results.append(probe_task(task, encoder, args, bar))
    print_report(results, args.kappas)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"backbone": args.backbone, "results": results}, indent=1))


if __name__ == "__main__":
    main()
