"""Per-task reward quality of a backbone on oracle rollouts: Spearman(score, time step) and goal-image cosines.

For each task and held-out seed the scripted oracle runs until its last stage ends; every step is rendered
from the training cameras and from the held-out camera. Scores per step:
  clip    cos(e(o_t), e(instruction))                                   (reward mode "clip")
  tdp     TDP with the episode's first frame, the final goal image and the instruction (mode "tdp")
  staged  the multi-stage TDP reward (k + r_k) / K with the stage tracker (mode "marvl-no-cts")
Goal images come from an oracle rollout on ``--goal-seed`` (a training seed, as the shipped goals/ are).
Goal-image cosines (for the stage threshold): cos(frame, goal_k) at stage k's end (max over +-2 steps), and
the largest cos(frame, goal_k) on frames before stage k began (a threshold must sit between the two).

Example:
    python tools/mini_eval.py --backbone mini
    python tools/mini_eval.py --backbone mini:/tmp/weights --tasks drawer-open --seeds 100
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.goals import GoalError, oracle_goal_frames
from marvl_envs.reward.modes import MODES, RewardParams
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings
from marvl_envs.reward.projection import cosine, tdp_score
from marvl_envs.training.evaluation import metrics

PAPER_TASKS = catalog.registry().tagged("paper")
THRESHOLDS = (0.8, 0.85, 0.9, 0.92, 0.94, 0.95, 0.96, 0.97, 0.98, 0.99, 0.995, 0.997)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """``marvl eval-reward``'s Spearman (evaluation.metrics), with 0 where it is undefined (a constant side, or
    fewer than 3 frames), as this table has always averaged it."""
    value = metrics.spearman(x, y)
    return 0.0 if math.isnan(value) else value


def rollout(adapter: Any, task: Any, seed: int, cameras: list[Any]) -> dict[str, Any] | None:
    """Oracle rollout from ``seed`` until the last stage ends: frames per camera and stage end steps."""
    adapter.reset(seed)
    oracle = adapter.make_oracle()
    frames = {c.name: [adapter.render(c)] for c in cameras}
    ends: list[int] = []
    for step in range(1, adapter.max_episode_steps + 1):
        adapter.step(oracle())
        for c in cameras:
            frames[c.name].append(adapter.render(c))
        signals = adapter.signals()
        while len(ends) < len(task.stages) and task.stages[len(ends)].until.holds(signals):
            ends.append(step)
        if len(ends) == len(task.stages):
            return {"frames": {k: np.stack(v) for k, v in frames.items()}, "ends": ends}
    return None


def collect(
    task_name: str, cameras: list[str], seeds: list[int], goal_seed: int, cache: Path | None, px: int = 96
) -> dict:
    """Rollouts + goal frames for one task (cached as ``px`` frames when ``cache`` is set: at least the tower's
    input size, 96 for mini v3, since a smaller cached frame would be upsampled)."""
    from marvl_envs.encoders.resize import resize_to_uint8
    from marvl_envs.env import make_adapter

    key = hashlib.sha256(json.dumps([task_name, cameras, seeds, goal_seed, px]).encode()).hexdigest()[:12]
    path = cache / f"{task_name}-{key}.npz" if cache else None
    if path is not None and path.exists():
        with np.load(path, allow_pickle=True) as z:
            return z["data"].item()
    reg = catalog.registry()
    task = reg.tasks[task_name]
    suite = reg.suites[task.suite]
    specs = [reg.camera(task_name, c) for c in cameras]
    adapter = make_adapter(task, specs[0], suite.image_size, suite.render_quality, "flat")
    shrink = (lambda a: resize_to_uint8(a, px)) if cache else (lambda a: a)
    try:
        goals = None
        for s in range(goal_seed, goal_seed + 5):
            try:
                goals = oracle_goal_frames(adapter, task, s, specs)
                break
            except GoalError:
                continue
        assert goals is not None, f"{task_name}: no goal seed worked"
        out: dict[str, Any] = {
            "goals": {c: shrink(np.stack(goals[c].stages)) for c in cameras},
            "episodes": {},
            "failed": [],
        }
        for seed in seeds:
            r = rollout(adapter, task, seed, specs)
            if r is None:
                out["failed"].append(seed)
                continue
            out["episodes"][seed] = {"ends": r["ends"], "frames": {c: shrink(f) for c, f in r["frames"].items()}}
    finally:
        adapter.close()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, data=np.array(out, dtype=object))
    return out


def tracker_stages(goal_sims: np.ndarray, threshold: float, patience: int = 4) -> list[int]:
    """Steps at which a StageTracker would advance, given cos(frame_t, goal_k) for all k (T, K)."""
    from marvl_envs.reward.stages import StageTracker

    tr = StageTracker(goal_sims.shape[1], threshold, patience)
    steps = []
    for t in range(goal_sims.shape[0]):
        before = tr.stage
        tr.update(float(goal_sims[t, before]))
        if tr.stage != before:
            steps.append(t)
    return steps


def evaluate(encoder: Any, task_name: str, data: dict, cameras: list[str], threshold: float) -> dict[str, Any]:
    """Per camera, per episode: the three scores' Spearman with time and the goal-image cosines. The rows keep
    what ``staged_spearman`` needs to re-score the staged reward at another threshold without encoding again."""
    reg = catalog.registry()
    task = reg.tasks[task_name]
    texts = [s.text for s in task.stages]
    emb = encoder.encode_texts([task.instruction, *texts, task.baseline])
    e_inst, e_stages, e_base = emb[0], emb[1:-1], emb[-1]
    res: dict[str, Any] = {}
    for cam in cameras:
        goals = encoder.encode_images(data["goals"][cam])
        stage_emb = StageEmbeddings(e_stages, goals, e_base)
        rows = []
        for _seed, ep in data["episodes"].items():
            e = encoder.encode_images(ep["frames"][cam])
            t = np.arange(len(e))
            clip = cosine(e, e_inst)
            tdp = tdp_score(e, e[0], goals[-1], e_inst, e_base, 0.8)
            sims = np.stack([cosine(e, g) for g in goals], axis=1)  # (T, K)
            ends = ep["ends"]
            at_end = [float(sims[max(0, b - 2) : b + 3, k].max()) for k, b in enumerate(ends)]
            before = [float(sims[: (ends[k - 1] if k else 1), k].max()) for k in range(len(ends))]
            row = {
                "clip": spearman(np.asarray(clip), t), "tdp": spearman(np.asarray(tdp), t),
                "at_end": at_end, "before": before, "sims": sims, "ends": ends, "emb": e, "stage_emb": stage_emb,
            }  # fmt: skip
            row["staged"] = staged_spearman(row, threshold)
            rows.append(row)
        res[cam] = rows
    return res


def staged_spearman(row: dict[str, Any], threshold: float) -> float:
    """Spearman with time of the multi-stage TDP reward (mode ``marvl-no-cts``) at stage threshold ``threshold``."""
    e = row["emb"]
    pipe = RewardPipeline(MODES["marvl-no-cts"], RewardParams(stage_threshold=threshold), row["stage_emb"])
    pipe.reset(e[0])
    staged = np.array([pipe.step(x)[0] for x in e])
    return spearman(staged, np.arange(len(e)))


def rescore(results: dict[str, Any], threshold: float) -> None:
    """Re-score every row's staged reward at ``threshold`` (in place)."""
    for per_cam in results.values():
        for rows in per_cam.values():
            for row in rows:
                row["staged"] = staged_spearman(row, threshold)


def detection_score(results: dict[str, Any], cams: dict[str, list[str]], threshold: float) -> tuple[int, int, int]:
    """(stage ends detected within +-8 steps, advances more than 8 steps early, stage ends that can advance)."""
    hit = early = total = 0
    for t, per_cam in results.items():
        for cam in cams[t]:
            for row in per_cam[cam]:
                for k, step in enumerate(tracker_stages(row["sims"], threshold)):
                    b = row["ends"][k]
                    hit += abs(step - b) <= 8
                    early += step < b - 8
                total += len(row["ends"]) - 1  # the last stage never advances
    return hit, early, total


def mean_staged_voc(results: dict[str, Any], cams: dict[str, list[str]], threshold: float) -> float:
    """Mean over the cameras' episodes of the staged reward's Spearman with time at ``threshold``."""
    vocs = [staged_spearman(row, threshold) for t, per_cam in results.items() for c in cams[t] for row in per_cam[c]]
    return float(np.mean(vocs)) if vocs else float("nan")


def sweep_thresholds(
    results: dict[str, Any], groups: dict[str, dict[str, list[str]]], criterion: str
) -> tuple[dict[str, float], dict[str, list[dict[str, float]]]]:
    """Per camera group, every threshold's detection rates and expert VOC, and the best threshold under
    ``criterion``: ``detection`` = (detected - early) / ends; ``detection+voc`` adds the mean staged VOC,
    since a threshold that detects stage ends well can still make the reward fall with time."""
    with_voc = criterion == "detection+voc"
    best: dict[str, float] = {}
    table: dict[str, list[dict[str, float]]] = {}
    for g, gcams in groups.items():
        best_score = -math.inf
        table[g] = []
        for thr in THRESHOLDS:
            hit, early, total = detection_score(results, gcams, thr)
            n = max(1, total)  # single-stage tasks only: nothing to detect, every threshold scores 0 there
            voc = mean_staged_voc(results, gcams, thr) if with_voc else float("nan")
            score = (hit - early) / n + (voc if with_voc else 0.0)
            table[g].append({"threshold": thr, "detected": hit / n, "early": early / n, "voc": voc})
            if score > best_score:
                best_score, best[g] = score, thr
    return best, table


def make_encoder(spec: str) -> Any:
    from marvl_envs.encoders import BackboneError, BackboneUnavailable, get_encoder

    try:
        return get_encoder(spec, device="cpu")
    except (BackboneError, BackboneUnavailable):  # BackboneUnavailable is no BackboneError since issue 33
        if not spec.startswith("mini:"):
            raise
        # spec parsers without optional kind arguments reject 'mini:<dir>'; build it directly
        from marvl_envs.encoders.mini import MiniEncoder

        return MiniEncoder(spec.partition(":")[2], device="cpu")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backbone", default="mini")
    p.add_argument("--tasks", nargs="*", default=list(PAPER_TASKS))
    p.add_argument("--seeds", nargs="*", type=int, default=[100, 101, 102, 103, 104])
    p.add_argument("--train-cameras", nargs="*", default=["corner2", "corner", "topview"])
    p.add_argument("--held-out-cameras", nargs="*", default=["corner3"])
    p.add_argument("--goal-seed", type=int, default=0)
    p.add_argument("--threshold", type=float, default=None, help="stage threshold (default: the backbone's best)")
    p.add_argument("--cache", default=os.path.expanduser("~/.cache/marvl_envs/mini-eval"),
                   help="folder for cached rollout frames ('' = none; needed for non-mini backbones)")  # fmt: skip
    p.add_argument("--cache-px", type=int, default=96, help="side of the cached frames (>= the tower's input)")
    p.add_argument("--json", default=None, help="also write the numbers here")
    p.add_argument("--criterion", choices=("detection", "detection+voc"), default="detection+voc",
                   help="how the sweep picks the stage threshold: stage ends detected (minus early advances), "
                   "plus the staged reward's mean Spearman with time for detection+voc")  # fmt: skip
    a = p.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant")
    enc = make_encoder(a.backbone)
    reg = catalog.registry()

    def declared(task: str, names: list[str], fallback: bool) -> list[str]:
        # cameras are per suite: keep the ones this task has; Panda tasks get their default camera
        have = reg.task_cameras(task)
        keep = [c for c in names if c in have]
        return keep or ([reg.camera(task, None).name] if fallback else [])

    train_cams = {t: declared(t, a.train_cameras, True) for t in a.tasks}
    held_cams = {t: declared(t, a.held_out_cameras, False) for t in a.tasks}
    t0 = time.perf_counter()
    cache = Path(a.cache) if a.cache else None
    data = {t: collect(t, [*train_cams[t], *held_cams[t]], a.seeds, a.goal_seed, cache, a.cache_px) for t in a.tasks}
    print(f"rollouts ready in {time.perf_counter() - t0:.0f} s")
    results = {t: evaluate(enc, t, data[t], [*train_cams[t], *held_cams[t]], a.threshold or 0.95) for t in a.tasks}

    groups = {"train": train_cams, "held-out": held_cams}
    best, sweep = sweep_thresholds(results, groups, a.criterion)
    print(
        f"\nstage-threshold sweep (tracker, patience 4; criterion {a.criterion}): per camera group, fraction of "
        "stage ends detected within +-8 steps / advanced too early (> 8 steps before the end) / staged VOC"
    )
    for g, rows_ in sweep.items():
        cells = [f"{r['threshold']}: {r['detected']:.2f}/{r['early']:.2f}/{r['voc']:+.2f}" for r in rows_]
        print(f"  {g:9s} " + "  ".join(cells))
    print(f"  best threshold: {best}")
    if a.threshold is None:  # re-score the staged reward at the training cameras' best threshold
        rescore(results, best["train"])
        thr_used = best["train"]
    else:
        thr_used = a.threshold

    def mean(t: str, cams_: list[str], key: str) -> float:
        rows = [r[key] for c in cams_ for r in results[t][c]]
        return float(np.mean(rows)) if rows else float("nan")

    print(f"\nSpearman(score, step) on held-out seeds {a.seeds} (staged: threshold {thr_used})")
    hdr = f"{'task':22s} | {'clip':>6s} {'tdp':>6s} {'staged':>6s} | {'clip':>6s} {'tdp':>6s} {'staged':>6s}"
    print(f"{'':22s} | train cameras {','.join(a.train_cameras):8s} | held-out {','.join(a.held_out_cameras)}")
    print(hdr)
    table = {}
    for t in a.tasks:
        vals = [mean(t, g[t], k) for g in (train_cams, held_cams) for k in ("clip", "tdp", "staged")]
        table[t] = vals
        print(f"{t:22s} | " + " ".join(f"{v:6.2f}" for v in vals[:3]) + " | " + " ".join(f"{v:6.2f}" for v in vals[3:]))
    avg = np.nanmean(list(table.values()), axis=0)
    print(f"{'MEAN':22s} | " + " ".join(f"{v:6.2f}" for v in avg[:3]) + " | " + " ".join(f"{v:6.2f}" for v in avg[3:]))
    cams = sorted({c for t in a.tasks for c in [*train_cams[t], *held_cams[t]]})
    per_cam = {c: float(np.mean([mean(t, [c], "clip") for t in a.tasks if c in results[t]])) for c in cams}
    per_cam_tdp = {c: float(np.mean([mean(t, [c], "tdp") for t in a.tasks if c in results[t]])) for c in cams}
    print("per camera mean clip:", {k: round(v, 2) for k, v in per_cam.items()})
    print("per camera mean tdp: ", {k: round(v, 2) for k, v in per_cam_tdp.items()})

    print("\ngoal-image cosine cos(frame, goal_k): at stage end (max +-2 steps) vs max before stage k began")
    for g, gcams in groups.items():
        ends = np.array([v for t in a.tasks for c in gcams[t] for r in results[t][c] for v in r["at_end"]])
        before = np.array([v for t in a.tasks for c in gcams[t] for r in results[t][c] for v in r["before"]])
        if not len(ends):
            continue
        q = [5, 25, 50, 75, 95]
        print(f"  {g:9s} at end: p5..p95 {np.round(np.percentile(ends, q), 3).tolist()}  min {ends.min():.3f}")
        print(f"  {g:9s} before: p5..p95 {np.round(np.percentile(before, q), 3).tolist()}  max {before.max():.3f}")
    failed = {t: data[t]["failed"] for t in a.tasks if data[t]["failed"]}
    if failed:
        print("oracle failed (seeds skipped):", failed)
    if a.json:
        summary = {"table": table, "mean": avg.tolist(), "threshold": thr_used, "best_thresholds": best,
                   "criterion": a.criterion, "sweep": sweep, "per_camera_clip": per_cam}  # fmt: skip
        Path(a.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
