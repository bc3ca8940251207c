"""Stage goal images: shipped (fixed), user-supplied, or rendered for the current episode.

Layout of the shipped set (``goals/`` in the source tree, ``marvl_envs/data/goals/`` in the wheel)::

    goals/<task>/<camera>/frames.webp, manifest.json

``frames.webp`` is one lossless WebP holding the set's frames stacked top to bottom: the start frame, then
stage 0, stage 1, ... (each ``image_shape``, so the file is ``(1 + stages) * H`` pixels tall). One file per set
is ~2.8x smaller than a PNG per frame (the shipped sets: 46 MB of PNGs, 16.3 MB of WebP; WebP's back references
reach the frame above, which differs only where the robot and objects moved); the pixels are the same.
The manifest records the seed, backend version, camera pose, the step of every boundary and
each frame's sha256 (of its decoded pixels, not of a file's bytes), so a stale or edited image is detected,
never silently used. Sets written by marvl-envs 0.1.0 (``start.png``, ``stage-<i>.png``, a ``file`` per manifest
entry; maybe in a user's cache or beside a registry file) still load.

Goal frames come from the task's scripted oracle: roll it out, and capture the frame at the first
step where each stage's ``until`` condition holds (checked in order). ``episode`` goals do the same
in a scratch simulator seeded like the current episode, so a goal that moves every episode (Panda
targets, Meta-World's task variations) is rendered where it is in *this* episode.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.digest import sha256_image
from marvl_envs.errors import GoalError
from marvl_envs.fileio import atomic_write
from marvl_envs.specs import CameraSpec, TaskSpec

MANIFEST = "manifest.json"
FRAMES = "frames.webp"  # a set's frames, start first, stacked top to bottom
# consecutive stage boundaries closer than this many steps would give near-identical goal images
MIN_STAGE_GAP = 3


@dataclass(frozen=True)
class GoalFrames:
    start: np.ndarray  # (H, W, 3) uint8
    stages: tuple[np.ndarray, ...]  # one per stage
    steps: tuple[int, ...]  # oracle step at which each stage ended (-1: user-supplied)
    reached: int  # stages the oracle reached (== len(stages) unless a fallback was used)


def goals_dir() -> Path:
    return catalog.data_dir("goals")


image_sha256 = sha256_image  # of the pixels, not the PNG bytes (manifests record it)


def read_png(path: Path, what: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError:
        raise GoalError(f"{what}: goal image {path} does not exist") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise GoalError(f"{what}: goal image {path} cannot be read as an image ({exc})") from None


def png_bytes(image: np.ndarray) -> bytes:
    """Lossless PNG, Pillow's ``optimize`` at zlib level 9: ~4% smaller than its defaults, the same pixels
    (goal sets are stored with :func:`frames_bytes`; this is for single images, e.g. a user's goal)."""
    from PIL import Image

    buf = io.BytesIO()
    pixels = np.ascontiguousarray(image, dtype=np.uint8)
    Image.fromarray(pixels).save(buf, format="PNG", optimize=True, compress_level=9)
    return buf.getvalue()


def frames_bytes(images: Sequence[np.ndarray]) -> bytes:
    """A goal set's frames (all one shape), stacked top to bottom, as lossless WebP (:data:`FRAMES`).

    Deterministic for a given Pillow/libwebp build; decoded again here, so a codec that changed one pixel would
    raise instead of writing a goal set whose frames differ from what was rendered."""
    from PIL import Image

    shapes = {np.shape(i) for i in images}
    if len(shapes) != 1:
        raise GoalError(f"goal frames differ in shape: {sorted(shapes)}")
    strip = np.ascontiguousarray(np.concatenate(images, axis=0), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(strip).save(buf, format="WEBP", lossless=True, quality=100, method=5, exact=True)
    data = buf.getvalue()
    with Image.open(io.BytesIO(data)) as img:
        if not np.array_equal(np.asarray(img.convert("RGB")), strip):
            raise GoalError("this Pillow's WebP encoder is not lossless on goal frames")
    return data


def read_frames(path: Path, count: int, shape: Sequence[int], what: str) -> list[np.ndarray]:
    """The ``count`` frames of ``shape`` (H, W, 3) stacked top to bottom in ``path`` (:func:`frames_bytes`)."""
    strip = read_png(path, what)  # Pillow reads WebP as it reads PNG
    height, width = int(shape[0]), int(shape[1])
    if strip.shape != (count * height, width, 3):
        raise GoalError(
            f"{what}: {path} is {strip.shape[1]}x{strip.shape[0]} pixels, not {count} frames of {width}x{height}"
        )
    return [strip[i * height : (i + 1) * height] for i in range(count)]


def cache_goals_dir() -> Path:
    """``$MARVL_CACHE/goals``: where ``marvl goals`` writes built-in tasks' goal sets for an installed package."""
    return catalog.cache_dir() / "goals"


def goals_root_for(task: TaskSpec, camera: str) -> Path:
    """Where a task's goal set for ``camera`` lives: ``goals/`` beside a user's registry file if it has one; for
    an installed package the one ``marvl goals`` wrote to the cache, if any; else the package's.

    Chosen per camera: ``marvl goals <task> --camera <one>`` caches that camera's set only, and the task's other
    cameras keep the package's sets. A set counts once its manifest is written (the manifest commits a set).
    A user's task with the set nowhere gets its registry file's folder, where ``marvl goals`` would write it."""
    user = bool(task.source) and not catalog.is_builtin(task.source)
    beside = Path(task.source).parent / "goals" if user else None
    installed = is_installed(goals_dir())  # a source checkout uses its own sets only
    for root in (beside, cache_goals_dir() if installed else None, goals_dir()):
        if root is not None and _has_goal_set(root, task, camera):
            return root
    return beside or goals_dir()


def _has_goal_set(root: Path, task: TaskSpec, camera: str) -> bool:
    return (root / task.name / camera / MANIFEST).is_file()


def is_installed(path: Path) -> bool:
    """Whether ``path`` lies inside an installed package (site-packages / dist-packages)."""
    return any(part in ("site-packages", "dist-packages") for part in path.resolve().parts)


def default_goals_root(task: TaskSpec) -> Path:
    """Where ``marvl goals`` writes a task's goal sets without ``--out`` (and :func:`goals_root_for` finds them):
    beside a user's registry file; the package's ``goals/`` in a source checkout; the cache when the package
    is installed (a wheel's files belong to pip, and are overwritten or lost at the next install)."""
    if task.source and not catalog.is_builtin(task.source):
        return Path(task.source).parent / "goals"
    return cache_goals_dir() if is_installed(goals_dir()) else goals_dir()


def regenerate_hint(task: TaskSpec, camera: str | None = None) -> str:
    """The ``marvl goals`` command that writes this task's goal sets (a user's task needs its registry file)."""
    cmd = f"marvl goals {task.name}" + (f" --camera {camera}" if camera else "")
    if task.source and not catalog.is_builtin(task.source):
        cmd += f" --registry {task.source}"
    return f"`{cmd}`"


def load_fixed_goals(task: TaskSpec, camera: CameraSpec, root: Path | None = None) -> GoalFrames:
    """The shipped (or user-supplied) goal images of a task seen from a camera, hash-checked.

    ``root`` defaults to :func:`goals_root_for`: a user's registry file may keep its goal sets beside
    it, written there by ``marvl goals <task> --registry <that file>``.
    """
    folder = (root or goals_root_for(task, camera.name)) / task.name / camera.name
    what = f"task {task.name!r}, camera {camera.name!r}"
    fix = f"regenerate with {regenerate_hint(task, camera.name)}"
    user = [s.goal for s in task.stages]
    manifest: dict[str, Any] | None = None
    manifest_path = folder / MANIFEST
    if not all(user):
        try:
            manifest = json.loads(manifest_path.read_text())
        except FileNotFoundError:
            raise GoalError(f"{what}: no goal images at {folder} (missing {MANIFEST}); {fix}") from None
        except json.JSONDecodeError as exc:
            raise GoalError(f"{what}: {manifest_path} is not valid JSON ({exc}); {fix}") from None
        made_for = [(s.get("text"), s.get("until")) for s in manifest.get("stages", [])]
        declared = [(s.text, s.until.text) for s in task.stages]
        if made_for != declared:
            raise GoalError(
                f"{what}: {manifest_path} was made for stages (text, until) {made_for}, the registry "
                f"declares {declared}; {fix}"
            )
        if manifest.get("camera_pose") != camera.pose_dict():
            raise GoalError(
                f"{what}: {manifest_path} was made for camera pose {manifest.get('camera_pose')}, the "
                f"registry declares {camera.pose_dict()}; {fix}"
            )

    strip: list[np.ndarray] = []  # the set's frames, start first, when the manifest names a FRAMES file
    if manifest is not None and "frames" in manifest:
        count = 1 + len(manifest["stages"])
        strip = read_frames(folder / manifest["frames"], count, manifest["image_shape"], f"{what}, goal frames")

    def shipped(entry: dict[str, Any], index: int, label: str) -> np.ndarray:
        assert manifest is not None
        if strip:
            path, image = folder / manifest["frames"], strip[index]
        else:  # a set written before FRAMES: one PNG per frame
            path = folder / entry["file"]
            image = read_png(path, f"{what}, {label}")
        if image_sha256(image) != entry["sha256"]:
            raise GoalError(f"{what}, {label}: {path} does not match its manifest hash; {fix}")
        return image

    start = shipped(manifest["start"], 0, "start frame") if manifest else None
    stages, steps = [], []
    for i, stage in enumerate(task.stages):
        if stage.goal is not None:
            stages.append(read_png(stage.goal, f"{what}, stage {i} ({stage.text!r}), user goal"))
            steps.append(-1)
        else:
            assert manifest is not None
            entry = manifest["stages"][i]
            stages.append(shipped(entry, 1 + i, f"stage {i} ({stage.text!r})"))
            steps.append(int(entry["step"]))
    if start is None:  # every stage user-supplied: no shipped start frame, use the first goal's size
        start = np.zeros_like(stages[0])
    return GoalFrames(start=start, stages=tuple(stages), steps=tuple(steps), reached=len(stages))


def oracle_goal_frames(
    adapter: Any, task: TaskSpec, seed: int, cameras: Sequence[CameraSpec], max_steps: int | None = None
) -> dict[str, GoalFrames]:
    """Roll the oracle from ``adapter.reset(seed)``; frames at each stage boundary, per camera.

    Raises GoalError naming the task and the first stage the oracle did not reach.
    """
    adapter.reset(seed, fresh=True)
    oracle = adapter.make_oracle()
    start = {c.name: adapter.render(c) for c in cameras}
    frames: dict[str, list[np.ndarray]] = {c.name: [] for c in cameras}
    steps: list[int] = []
    limit = max_steps or adapter.max_rollout_steps
    for step in range(1, limit + 1):
        adapter.step(oracle())
        signals = adapter.signals()
        # at most one stage ends per step, in order
        if task.stages[len(steps)].until.holds(signals):
            if steps and step - steps[-1] < MIN_STAGE_GAP:
                raise GoalError(
                    f"task {task.name!r}, seed {seed}: stage {len(steps)} ({task.stages[len(steps)].text!r}) ends "
                    f"{step - steps[-1]} step(s) after stage {len(steps) - 1}; its goal image would not differ"
                )
            for c in cameras:
                frames[c.name].append(adapter.render(c))
            steps.append(step)
            if len(steps) == len(task.stages):
                break
    if len(steps) < len(task.stages):
        missing = task.stages[len(steps)]
        raise GoalError(
            f"task {task.name!r}, seed {seed}: the oracle did not reach stage {len(steps)} ({missing.text!r}, "
            f"until {missing.until.text!r}) within {limit} steps"
        )
    return {c.name: GoalFrames(start[c.name], tuple(frames[c.name]), tuple(steps), len(steps)) for c in cameras}


def write_goal_set(
    task: TaskSpec, camera: CameraSpec, frames: GoalFrames, seed: int, backend_version: str, root: Path
) -> Path:
    """Write one (task, camera) goal set: :data:`FRAMES` first, manifest last (the manifest commits the set)."""
    folder = root / task.name / camera.name
    atomic_write(folder / FRAMES, frames_bytes([frames.start, *frames.stages]))
    manifest = {
        "task": task.name,
        "camera": camera.name,
        "camera_pose": camera.pose_dict(),
        "seed": seed,
        "backend": backend_version,
        "image_shape": list(frames.start.shape),
        "frames": FRAMES,
        "start": {"step": 0, "sha256": image_sha256(frames.start)},
        "stages": [
            {
                "index": i,
                "text": s.text,
                "until": s.until.text,
                "step": frames.steps[i],
                "sha256": image_sha256(frames.stages[i]),
            }
            for i, s in enumerate(task.stages)
        ],
    }
    atomic_write(folder / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    return folder


__all__ = [
    "FRAMES",
    "MANIFEST",
    "MIN_STAGE_GAP",
    "GoalError",
    "GoalFrames",
    "cache_goals_dir",
    "default_goals_root",
    "frames_bytes",
    "goals_dir",
    "goals_root_for",
    "image_sha256",
    "is_installed",
    "load_fixed_goals",
    "oracle_goal_frames",
    "png_bytes",
    "read_frames",
    "read_png",
    "regenerate_hint",
    "write_goal_set",
]
