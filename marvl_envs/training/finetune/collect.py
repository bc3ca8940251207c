"""The multi-view data set for scene-view decomposition fine-tuning (``marvl collect``; paper Appendix C).

A *scene* is one simulator state: (task, episode seed, time step, source), where source is ``"oracle"``
(the task's scripted expert with Gaussian action noise) or ``"random"`` (uniform random actions). Every
scene is rendered from all ``views`` cameras of its suite at that same state. The views are free-camera
poses sampled once per suite (``random_mujoco_pose`` for Meta-World, away from the held-out cameras;
``random_orbit_pose`` for Panda-Gym), so view ``k`` is the same pose in every scene of its suite: the
data holds both "same scene, other view" and "same view, other scene" pairs.

Layout of the folder ``DIR``::

    DIR/manifest.json
    DIR/images/s{scene:05d}_v{view:02d}.png     RGB, image_size x image_size

``manifest.json``::

    {"format": "marvl-multiview", "version": 1,
     "config": {...CollectConfig...}, "software": {"marvl-envs": ..., "mujoco": ..., ...},
     "image_size": 224,
     "tasks": {name: {"instruction": str, "suite": str}},
     "views": [{"id": 0, "suite": "metaworld", "camera": {"kind": "pose", "position": [..], "lookat": [..],
                "fovy": 52.1, "rotate": 0}}, ...],
     "scenes": [{"id": 0, "task": "drawer-open", "seed": 1000, "step": 37, "source": "oracle"}, ...],
     "images": [{"file": "images/s00000_v00.png", "scene": 0, "view": 0, "sha256": "..."}, ...]}

Scenes are spread over the tasks round robin (scene ``i`` belongs to ``tasks[i % len(tasks)]``); each
episode yields up to ``scenes_per_episode`` scenes at distinct time steps drawn uniformly over the
episode. Oracle episodes end ``success_tail`` steps after the first success (else at the episode limit),
so most oracle scenes show the task in progress rather than its finished state. Episode seeds start at
``episode_seed`` (1000), apart from the evaluation seeds (100-104) and the ``mini`` backbone's training
seeds (0-19). Collection is deterministic: the same config gives byte-identical PNGs on one machine.

The folder is written as a sibling ``DIR.partial-<random>`` and renamed into place when complete, so
``DIR`` is either absent or a whole data set. The writer holds a lock on a file inside the partial
folder; the next collect into ``DIR`` removes the partial folders whose lock is free (their writer was
killed). :func:`load_multiview` reads and checks it.
"""

from __future__ import annotations

import fcntl
import glob
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
import time
import warnings
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.backends import BACKENDS
from marvl_envs.errors import DatasetError, unknown_choice
from marvl_envs.fileio import atomic_write
from marvl_envs.specs import RENDER_QUALITIES, CameraSpec
from marvl_envs.training.evaluation import PAPER_TASKS

FORMAT = "marvl-multiview"
VERSION = 1
SOURCES = ("oracle", "random")


@dataclass(frozen=True)
class CollectConfig:
    """What ``marvl collect`` renders. The defaults are the paper's recipe (500 images, 8 Meta-World tasks)."""

    tasks: tuple[str, ...] = PAPER_TASKS
    images: int = 500  # total images; n_scenes = images // views
    views: int = 5  # camera poses per suite; every scene is rendered from all of them
    seed: int = 0
    image_size: int = 224
    oracle_fraction: float = 0.5  # share of episodes driven by the (noisy) scripted oracle; the rest act randomly
    action_noise: float = 0.3  # std of the Gaussian noise on oracle actions (off-expert states)
    held_out_cameras: tuple[str, ...] = ("corner3",)  # views never come within exclude_deg of these
    exclude_deg: float = 20.0
    render_quality: str = "fast"  # MuJoCo only; PyBullet's Tiny renderer has one quality
    episode_seed: int = 1000  # first episode seed (0-19: mini training, 100-104: evaluation)
    scenes_per_episode: int = 4
    success_tail: int = 25  # oracle steps kept after the first success

    @property
    def n_scenes(self) -> int:
        return self.images // self.views


@dataclass
class MultiView:
    """A loaded data set; arrays are in manifest (scene-major, view-minor) order."""

    images: np.ndarray  # uint8 (N, H, W, 3)
    scene: np.ndarray  # int64 (N,): scene id
    view: np.ndarray  # int64 (N,): view id (the same camera pose wherever it occurs)
    task: np.ndarray  # int64 (N,): index into task_names
    task_names: list[str]
    instructions: list[str]  # one per task name
    views: list[dict[str, Any]]
    scenes: list[dict[str, Any]]
    manifest: dict[str, Any]
    path: Path

    def __len__(self) -> int:
        return len(self.images)


# --- the plan -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Episode:
    task: str
    seed: int
    source: str
    scene_ids: tuple[int, ...]  # the scenes this episode yields, in time order


def _check_config(config: CollectConfig) -> None:
    reg = catalog.registry()
    if not config.tasks:
        raise DatasetError("CollectConfig.tasks is empty; name at least one task (e.g. the paper's 8: PAPER_TASKS)")
    for task in config.tasks:
        if task not in reg.tasks:
            raise unknown_choice("task", task, reg.tasks, "see `marvl list`")
    if len(set(config.tasks)) != len(config.tasks):
        raise DatasetError(f"CollectConfig.tasks lists a task twice: {list(config.tasks)}")
    if config.views < 2:
        raise DatasetError(f"views={config.views}: scene-view decomposition needs at least 2 views per scene")
    if config.images < config.views:
        raise DatasetError(f"images={config.images} < views={config.views}: not even one scene fits; raise --images")
    if config.image_size < 16:
        raise DatasetError(f"image_size={config.image_size}: too small to render (use at least 16)")
    if not 0.0 <= config.oracle_fraction <= 1.0:
        raise DatasetError(f"oracle_fraction={config.oracle_fraction}: expected a share in [0, 1]")
    if config.action_noise < 0 or config.exclude_deg < 0 or config.success_tail < 0:
        raise DatasetError("action_noise, exclude_deg and success_tail must not be negative")
    if config.scenes_per_episode < 1:
        raise DatasetError(f"scenes_per_episode={config.scenes_per_episode}: expected at least 1")
    if config.render_quality not in RENDER_QUALITIES:
        raise unknown_choice("render_quality", config.render_quality, RENDER_QUALITIES)


def _is_oracle(episode: int, task_index: int, n_tasks: int, fraction: float) -> bool:
    # An even spread of oracle episodes (Bresenham), phase-shifted per task so that with few episodes per
    # task the tasks still differ (a shared phase would give every task's first episode the same source).
    phase = task_index / n_tasks
    return math.floor((episode + 1) * fraction + phase) > math.floor(episode * fraction + phase)


def _plan(config: CollectConfig) -> list[_Episode]:
    """Every episode to roll out, task by task, with the scene ids it yields (round robin over tasks)."""
    n_tasks = len(config.tasks)
    episodes = []
    for t, task in enumerate(config.tasks):
        ids = list(range(t, config.n_scenes, n_tasks))
        per = config.scenes_per_episode
        for e, start in enumerate(range(0, len(ids), per)):
            source = "oracle" if _is_oracle(e, t, n_tasks, config.oracle_fraction) else "random"
            episodes.append(_Episode(task, config.episode_seed + e, source, tuple(ids[start : start + per])))
    return episodes


def _rng(config: CollectConfig, *key: str) -> np.random.Generator:
    # seeded from names, not positions: a task's scenes (a suite's views) do not depend on the other tasks
    return np.random.default_rng([config.seed, *(zlib.crc32(k.encode()) for k in key)])


def sample_views(config: CollectConfig) -> dict[str, list[CameraSpec]]:
    """The ``views`` camera poses of each suite that ``config.tasks`` touches (suites in order of first use)."""
    from marvl_envs.sim.camera_poses import random_pose

    reg = catalog.registry()
    out: dict[str, list[CameraSpec]] = {}
    for task in config.tasks:
        suite = reg.tasks[task].suite
        if suite in out:
            continue
        rng = _rng(config, "views", suite)
        kinds = BACKENDS[reg.suites[suite].backend].camera_kinds
        held_out, exclude = config.held_out_cameras, config.exclude_deg
        declared = list(reg.cameras.get(suite, {}).values())
        cams = [random_pose(rng, suite, kinds, held_out, exclude, declared) for _ in range(config.views)]
        out[suite] = [replace(cam, name=f"view{k}") for k, cam in enumerate(cams)]
    return out


# --- rollouts ---------------------------------------------------------------------------------------------------
def _episode_actions(adapter: Any, episode: _Episode, config: CollectConfig, rng: np.random.Generator) -> list[Any]:
    """The episode's actions: drawn ahead, so the frames can be taken at steps chosen over its whole length."""
    limit = int(adapter.max_episode_steps)
    shape = adapter.action_space.shape
    if episode.source == "random":
        return [rng.uniform(-1.0, 1.0, size=shape).astype(np.float32) for _ in range(limit)]
    adapter.reset(episode.seed, fresh=True)
    oracle = adapter.make_oracle()
    actions: list[Any] = []
    end = limit
    for step in range(1, limit + 1):
        action = oracle()
        if config.action_noise > 0:
            action = np.clip(action + rng.normal(0.0, config.action_noise, size=shape), -1.0, 1.0).astype(np.float32)
        _, info = adapter.step(action)
        actions.append(action)
        if end == limit and adapter.is_success(info):
            # at least as many steps as the episode has scenes, so they can sit at distinct steps
            end = min(limit, max(step + config.success_tail, config.scenes_per_episode - 1))
        if step >= end:
            break
    return actions


def _scenes_of(
    adapter: Any, episode: _Episode, views: list[CameraSpec], config: CollectConfig, rng: np.random.Generator
) -> Iterator[tuple[int, int, list[np.ndarray]]]:
    """(scene id, step, one frame per view) for each scene of ``episode``."""
    actions = _episode_actions(adapter, episode, config, rng)
    if len(actions) + 1 < len(episode.scene_ids):
        raise DatasetError(
            f"{episode.task}: episodes of {len(actions)} steps cannot hold {len(episode.scene_ids)} scenes at "
            "distinct steps; lower scenes_per_episode"
        )
    steps = np.sort(rng.choice(len(actions) + 1, size=len(episode.scene_ids), replace=False)).tolist()
    # replaying the same actions from the same seeded (fresh) reset reproduces the pre-roll exactly
    adapter.reset(episode.seed, fresh=True)
    done = 0
    for scene_id, step in zip(episode.scene_ids, steps, strict=True):
        for action in actions[done:step]:
            adapter.step(action)
        done = step
        yield scene_id, int(step), [adapter.render(cam) for cam in views]


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    # no timestamp or other varying chunk: equal pixels give equal bytes
    Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8), mode="RGB").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def _software(suites: Sequence[str]) -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    reg = catalog.registry()
    names = ["marvl-envs", "numpy", "pillow"]
    for suite in suites:
        names += [n for n in BACKENDS[reg.suites[suite].backend].distributions if n not in names]
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    if any("mujoco" in BACKENDS[reg.suites[s].backend].requires for s in suites):
        out["MUJOCO_GL"] = os.environ.get("MUJOCO_GL")  # the GL stack changes MuJoCo's pixels
    return out


# --- writing ----------------------------------------------------------------------------------------------------
def _existing_state(out_dir: Path) -> str:
    """``absent`` | ``empty`` | ``dataset`` | ``other`` (a file, or a folder that is not a data set)."""
    if not out_dir.exists():
        return "absent"
    if not out_dir.is_dir():
        return "other"
    if not any(out_dir.iterdir()):
        return "empty"
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "other"
    return "dataset" if isinstance(manifest, dict) and manifest.get("format") == FORMAT else "other"


def _check_target(out_dir: Path, overwrite: bool) -> None:
    state = _existing_state(out_dir)
    if state in ("absent", "empty"):
        return
    if state == "other":
        # never delete something that is not one of ours, even with overwrite=True
        raise DatasetError(f"{out_dir} exists and is not a {FORMAT} data set; choose another --out or remove it")
    if not overwrite:
        raise DatasetError(f"{out_dir} already holds a data set; pass --overwrite (overwrite=True) to replace it")


_PARTIAL_LOCK = ".collect.lock"  # inside DIR.partial-*; flock-ed by the live writer, freed when it dies
_UNLOCKED_GRACE_S = 60.0  # a partial folder without a lock file this young may be one just being created


def _lock_partial(partial: Path) -> int:
    fd = os.open(partial / _PARTIAL_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


def _remove_dead_partials(out_dir: Path) -> list[Path]:
    """Delete the ``DIR.partial-*`` folders that no living collect writes (a killed one leaves its folder)."""
    removed = []
    for partial in sorted(out_dir.parent.glob(f"{glob.escape(out_dir.name)}.partial-*")):
        if not partial.is_dir():
            continue
        try:
            fd = os.open(partial / _PARTIAL_LOCK, os.O_RDWR)
        except FileNotFoundError:  # left by an older version, or being created this instant
            if time.time() - partial.stat().st_mtime < _UNLOCKED_GRACE_S:
                continue
            fd = -1
        try:
            if fd >= 0:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # its writer is alive while this fails
        except BlockingIOError:
            continue
        finally:
            if fd >= 0:
                os.close(fd)
        shutil.rmtree(partial, ignore_errors=True)
        removed.append(partial)
    return removed


def _move_into_place(partial: Path, out_dir: Path, overwrite: bool) -> None:
    _check_target(out_dir, overwrite)  # again: something may have appeared while we rendered
    if not out_dir.exists():
        os.rename(partial, out_dir)
        return
    if out_dir.is_dir() and not any(out_dir.iterdir()):
        os.rename(partial, out_dir)  # POSIX rename replaces an empty folder
        return
    old = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f"{out_dir.name}.old-"))
    os.rename(out_dir, old / "data")
    try:
        os.rename(partial, out_dir)
    except BaseException:
        os.rename(old / "data", out_dir)  # put the old data set back
        raise
    shutil.rmtree(old, ignore_errors=True)


def _collect_task(
    task: str, episodes: list[_Episode], views: list[CameraSpec], view_ids: list[int], config: CollectConfig,
    folder: Path, bar: Any,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:  # fmt: skip
    """Roll out one task's episodes and write its PNGs under ``folder``; returns (scene, image) records."""
    from marvl_envs.env import make_adapter

    reg = catalog.registry()
    spec = reg.tasks[task]
    rng = _rng(config, "task", task)
    size = (config.image_size, config.image_size)
    # rendered directly at image_size (the adapter sizes its renderer), as an env made with image_size=(s, s)
    # renders: no resampling of the pixels
    adapter = make_adapter(spec, reg.camera(task, None), size, config.render_quality, "flat")
    scenes, images = [], []
    try:
        for episode in episodes:
            bar.set_postfix_str(f"{task} seed {episode.seed} ({episode.source})")
            for scene_id, step, frames in _scenes_of(adapter, episode, views, config, rng):
                scenes.append(
                    {"id": scene_id, "task": task, "seed": episode.seed, "step": step, "source": episode.source}
                )
                for view_id, frame in zip(view_ids, frames, strict=True):
                    name = f"images/s{scene_id:05d}_v{view_id:02d}.png"
                    data = _png(frame)
                    atomic_write(folder / name, data)
                    sha = hashlib.sha256(data).hexdigest()
                    images.append({"file": name, "scene": scene_id, "view": view_id, "sha256": sha})
                bar.update()
    finally:
        adapter.close()
    return scenes, images


def collect_multiview(
    config: CollectConfig, out_dir: str | os.PathLike[str], overwrite: bool = False, *, progress: bool = True
) -> Path:
    """Render the multi-view data set of ``config`` into ``out_dir`` (see the module doc); returns its path.

    An existing data set there is refused unless ``overwrite``, which replaces it once the new one is
    complete. Raises :class:`DatasetError` for a bad config or target.
    """
    from tqdm.auto import tqdm

    _check_config(config)
    out_dir = Path(out_dir)
    _check_target(out_dir, overwrite)  # before rendering anything: fail in a second, not after minutes
    reg = catalog.registry()
    views = sample_views(config)
    view_ids: dict[str, list[int]] = {}
    view_records: list[dict[str, Any]] = []
    for suite, cams in views.items():
        view_ids[suite] = []
        for cam in cams:
            view_ids[suite].append(len(view_records))
            view_records.append({"id": len(view_records), "suite": suite, "camera": cam.pose_dict()})
    plan = _plan(config)
    scenes: list[dict[str, Any]] = []
    images: list[dict[str, Any]] = []

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_partials(out_dir)
    partial = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f"{out_dir.name}.partial-"))
    lock = -1
    try:
        lock = _lock_partial(partial)
        (partial / "images").mkdir()
        with (
            tqdm(total=config.n_scenes, desc="marvl collect", unit="scene", disable=not progress) as bar,
            warnings.catch_warnings(),
        ):
            warnings.filterwarnings("ignore", message="Constant", module="metaworld")  # its experts warn every step
            for task in config.tasks:  # one simulator per task at a time
                suite = reg.tasks[task].suite
                episodes = [e for e in plan if e.task == task]
                s, i = _collect_task(task, episodes, views[suite], view_ids[suite], config, partial, bar)
                scenes += s
                images += i
        scenes.sort(key=lambda r: r["id"])
        images.sort(key=lambda r: (r["scene"], r["view"]))  # scene-major, view-minor: the loader's order
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "config": asdict(config),
            "software": _software(list(views)),
            "image_size": config.image_size,
            "tasks": {t: {"instruction": reg.tasks[t].instruction, "suite": reg.tasks[t].suite} for t in config.tasks},
            "views": view_records,
            "scenes": scenes,
            "images": images,
        }
        atomic_write(partial / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
        (partial / _PARTIAL_LOCK).unlink()  # not part of the data set; the fresh mtime keeps cleaners off
        _move_into_place(partial, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        if lock >= 0:
            os.close(lock)
    return out_dir


# --- reading ----------------------------------------------------------------------------------------------------
def _fail(path: Path, what: str, fix: str) -> DatasetError:
    return DatasetError(f"{path}: {what}; {fix}")


def _read_manifest(folder: Path, recollect: str) -> dict[str, Any]:
    """``folder``'s manifest.json, checked for format, version and the keys :func:`load_multiview` reads."""
    manifest_path = folder / "manifest.json"
    if not folder.is_dir():
        partials = sorted(folder.parent.glob(f"{folder.name}.partial-*")) if folder.parent.is_dir() else []
        hint = f" (an interrupted collect left {partials[0].name}; the next collect removes it)" if partials else ""
        raise _fail(folder, f"no such data set folder{hint}", recollect)
    if not manifest_path.is_file():
        raise _fail(manifest_path, "missing", f"the folder is not a complete {FORMAT} data set; {recollect}")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(
            manifest_path, f"not valid JSON ({exc})", f"the data set is corrupt; {recollect} --overwrite"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise _fail(manifest_path, f"format {got!r}, expected {FORMAT!r}", f"not a multi-view data set; {recollect}")
    if manifest.get("version") != VERSION:
        raise _fail(
            manifest_path, f"version {manifest.get('version')!r}, this marvl_envs reads version {VERSION}",
            f"{recollect} --overwrite with this version (or use the marvl_envs that wrote it)",
        )  # fmt: skip
    missing = [k for k in ("tasks", "views", "scenes", "images") if not isinstance(manifest.get(k), (dict, list))]
    if missing:
        raise _fail(manifest_path, f"lacks {missing}", f"the data set is corrupt; {recollect} --overwrite")
    return manifest


def _read_image(file: Path, entry: dict[str, Any], recollect: str) -> np.ndarray:
    """One data-set image as uint8 RGB, after checking its sha256 against the manifest entry."""
    from PIL import Image

    try:
        data = file.read_bytes()
    except OSError:
        raise _fail(file, "image missing", f"the data set is incomplete; {recollect} --overwrite") from None
    if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
        raise _fail(file, "sha256 mismatch (corrupt image)", f"{recollect} --overwrite")
    try:
        with Image.open(io.BytesIO(data)) as im:
            frame = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except OSError as exc:
        raise _fail(file, f"cannot be decoded ({exc})", f"{recollect} --overwrite") from None
    return frame


def load_multiview(path: str | os.PathLike[str]) -> MultiView:
    """Read and check a data set written by :func:`collect_multiview` (every image's sha256 included)."""

    folder = Path(path)
    recollect = f"run `marvl collect --out {folder}`"
    manifest_path = folder / "manifest.json"
    manifest = _read_manifest(folder, recollect)

    task_names = list(manifest["tasks"])
    task_index = {t: i for i, t in enumerate(task_names)}
    instructions = [str(manifest["tasks"][t].get("instruction", "")) for t in task_names]
    scene_task = {}
    for s in manifest["scenes"]:
        if s.get("task") not in task_index:
            raise _fail(manifest_path, f"scene {s.get('id')} names unknown task {s.get('task')!r}", "it is corrupt")
        scene_task[int(s["id"])] = task_index[s["task"]]
    view_set = {int(v["id"]) for v in manifest["views"]}
    root = folder.resolve()
    frames: list[np.ndarray] = []
    scene: list[int] = []
    view: list[int] = []
    for entry in manifest["images"]:
        file = folder / str(entry.get("file", ""))
        if root not in file.resolve().parents:
            raise _fail(manifest_path, f"image path {entry.get('file')!r} leaves the data set folder", "it is corrupt")
        if int(entry.get("scene", -1)) not in scene_task or int(entry.get("view", -1)) not in view_set:
            raise _fail(manifest_path, f"{entry.get('file')}: unknown scene or view id", "it is corrupt")
        frame = _read_image(file, entry, recollect)
        if frames and frame.shape != frames[0].shape:
            raise _fail(file, f"shape {frame.shape} differs from the others' {frames[0].shape}", "it is corrupt")
        frames.append(frame)
        scene.append(int(entry["scene"]))
        view.append(int(entry["view"]))
    size = manifest.get("image_size")
    if frames and size is not None and frames[0].shape[:2] != (size, size):
        raise _fail(manifest_path, f"images are {frames[0].shape[:2]}, manifest says {size}", "it is corrupt")
    empty = (0, size or 0, size or 0, 3)
    return MultiView(
        images=np.stack(frames) if frames else np.zeros(empty, np.uint8),
        scene=np.asarray(scene, np.int64),
        view=np.asarray(view, np.int64),
        task=np.asarray([scene_task[s] for s in scene], np.int64),
        task_names=task_names,
        instructions=instructions,
        views=list(manifest["views"]),
        scenes=list(manifest["scenes"]),
        manifest=manifest,
        path=folder,
    )


__all__ = [
    "FORMAT",
    "VERSION",
    "CollectConfig",
    "DatasetError",
    "MultiView",
    "collect_multiview",
    "load_multiview",
    "sample_views",
]
