"""CTS calibration files: theta per stage, keyed by everything theta depends on, written atomically.

A file is trusted only if its checksum verifies and its key equals the caller's expected key; otherwise
``load_calibration`` raises a ``CalibrationError`` that says which file and how to regenerate it.

Example:
    >>> import tempfile, pathlib
    >>> key = CalibrationKey("drawer-open", "corner", "clip-vit-b32", "marvl", {"alpha": 0.8})
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "cal.json"
    >>> save_calibration(p, key, [0.21, 0.25], n_steps=10000)
    >>> load_calibration(p, key).tolist()
    [0.21, 0.25]
"""

from __future__ import annotations

import glob
import json
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.digest import canonical_json, sha256_json
from marvl_envs.errors import (
    CalibrationCorrupt,
    CalibrationError,
    CalibrationNotFound,
    CalibrationStale,
    MarvlInputError,
)
from marvl_envs.fileio import atomic_write
from marvl_envs.paths import cache_dir

FORMAT, VERSION = "marvl-calibration", 1
ParamValue = bool | int | float | str
PathArg = str | os.PathLike


def _canonical(obj: Any) -> str:
    return canonical_json(obj, allow_nan=False)


def _sha256(obj: Any) -> str:
    return sha256_json(obj, allow_nan=False)  # NaN has no canonical JSON: refuse it rather than hash "NaN"


def _reject_constant(name: str) -> None:
    raise MarvlInputError(f"non-finite constant {name}")


def _finite_number(t: Any) -> bool:
    return isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t)


@dataclass(frozen=True)
class CalibrationKey:
    """What theta depends on. ``params`` may be given as a dict; it is stored as a sorted tuple of items."""

    task: str
    camera: str
    backbone: str
    mode: str
    params: Mapping[str, ParamValue] | tuple[tuple[str, ParamValue], ...] = ()

    def __post_init__(self) -> None:
        items = tuple(sorted(dict(self.params).items()))
        for k, v in items:
            if not isinstance(k, str) or not (isinstance(v, str | bool) or _finite_number(v)):
                raise MarvlInputError(
                    f"calibration key param {k!r}={v!r}: need a str name and a str/bool/int/finite float value"
                )
        object.__setattr__(self, "params", items)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able dict (params as a sorted dict)."""
        return {f: getattr(self, f) for f in ("task", "camera", "backbone", "mode")} | {"params": dict(self.params)}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> CalibrationKey:
        return cls(str(d["task"]), str(d["camera"]), str(d["backbone"]), str(d["mode"]), dict(d.get("params", {})))

    def digest(self) -> str:
        """sha256 hex of the canonical JSON; 10000 and 10000.0 differ on purpose (types are part of the key)."""
        return _sha256(self.to_json())

    def diff(self, other: CalibrationKey) -> list[str]:
        """Human-readable 'field: old -> new' lines for every field that differs (params per entry)."""
        a, b = self._flat(), other._flat()
        keys = [k for k in sorted(a.keys() | b.keys()) if _canonical(a.get(k)) != _canonical(b.get(k))]
        return [f"{k}: {a.get(k, '<missing>')!r} -> {b.get(k, '<missing>')!r}" for k in keys]

    def _flat(self) -> dict[str, Any]:
        fields = {f: getattr(self, f) for f in ("task", "camera", "backbone", "mode")}
        items: tuple[tuple[str, Any], ...] = tuple(self.params)  # type: ignore[arg-type]  # sorted in __post_init__
        return fields | {f"params.{k}": v for k, v in items}


def save_calibration(
    path: PathArg, key: CalibrationKey, theta: Sequence[float], n_steps: int, extra: dict | None = None
) -> None:
    """Atomically write a checksummed calibration file (temp file + fsync + os.replace); creates parents."""
    path = Path(path)
    th = [float(t) for t in np.asarray(theta, dtype=np.float64).reshape(-1)]
    if not th or not all(map(_finite_number, th)):
        raise MarvlInputError(f"theta must be a non-empty list of finite floats, got {th!r}")
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise MarvlInputError(f"n_steps must be a positive integer, got {n_steps!r}")
    record: dict[str, Any] = {"format": FORMAT, "version": VERSION, "key": key.to_json(), "key_digest": key.digest(),
                              "theta": th, "n_steps": int(n_steps), "extra": dict(extra or {}),
                              "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}  # fmt: skip
    try:
        record["checksum"] = _sha256(record)  # also proves `extra` is JSON-able before we touch the disk
    except (TypeError, ValueError) as e:
        raise MarvlInputError(f"calibration `extra` must be JSON-able with finite floats: {e}") from e
    text = json.dumps(record, indent=2, sort_keys=True, allow_nan=False) + "\n"

    atomic_write(path, text.encode("utf-8"))  # temp file + fsync + os.replace: never half a file


def read_calibration(path: PathArg, env_id: str | None = None, rebuild: str | None = None) -> dict[str, Any]:
    """Parse and verify a file (format, version, checksum, theta); no key check. ``key`` is a CalibrationKey.
    ``rebuild``: the ``marvl calibrate`` command that remakes it, for the messages."""
    path = Path(path)
    command = rebuild or f"marvl calibrate {env_id or '<env-id>'}"
    fix = f"re-run `{command}` to regenerate it"

    def corrupt(why: str) -> CalibrationCorrupt:
        return CalibrationCorrupt(f"calibration file {path} is corrupt ({why}); delete it and {fix}")

    def not_calibration(why: str) -> CalibrationCorrupt:
        # someone else's file: never suggest deleting it
        return CalibrationCorrupt(
            f"{path} is not a `marvl calibrate` file ({why}); pass the path of one (made by `{command}`), "
            'calibration="auto" or None'
        )

    if path.is_dir():
        raise not_calibration("it is a directory")
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationNotFound(f"no calibration file at {path}; {fix}") from None
    except UnicodeDecodeError as e:
        raise not_calibration(f"not UTF-8 text: {e}") from e
    except OSError as e:
        raise corrupt(f"unreadable: {e}") from e
    try:
        rec = json.loads(raw, parse_constant=_reject_constant)  # NaN/Infinity are not valid JSON
    except ValueError as e:
        if not raw.lstrip().startswith("{") or FORMAT not in raw:
            raise not_calibration(f"not JSON: {e}") from e
        raise corrupt(f"not JSON: {e}") from e
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        raise not_calibration(f'no "format": {FORMAT!r} entry')
    if rec.get("version") != VERSION:
        raise corrupt(f"version {rec.get('version')!r}, this code reads version {VERSION}")
    if rec.get("checksum") != _sha256({k: v for k, v in rec.items() if k != "checksum"}):
        raise corrupt(f"checksum mismatch: {_what_changed(rec)} after `marvl calibrate` wrote it; thresholds "
                      "are measured, not set by hand")  # fmt: skip
    theta = rec.get("theta")
    if not isinstance(theta, list) or not theta or not all(_finite_number(t) for t in theta):
        raise corrupt(f"theta is not a non-empty list of finite numbers: {theta!r}")
    try:
        key = CalibrationKey.from_json(rec["key"])
    except (KeyError, TypeError, ValueError) as e:
        raise corrupt(f"malformed key: {e}") from e
    if key.digest() != rec.get("key_digest"):
        raise corrupt("key_digest does not match key")
    rec["key"] = key
    return rec


def _what_changed(rec: dict[str, Any]) -> str:
    """Which part of a file whose checksum fails was changed, as far as the file itself can tell."""
    if "checksum" not in rec:
        return "its checksum entry was removed"
    try:
        key_intact = CalibrationKey.from_json(rec["key"]).digest() == rec.get("key_digest")
    except (KeyError, TypeError, ValueError):
        key_intact = False
    if not key_intact:
        return "its key (the setup it was made for) was edited"
    return "its theta, n_steps, extra or created entries were edited"


def load_calibration(
    path: PathArg,
    expected_key: CalibrationKey,
    *,
    n_stages: int | None = None,
    env_id: str | None = None,
    rebuild: str | None = None,
) -> np.ndarray:
    """Verified theta (float64, one per stage) for ``expected_key``; ``n_stages`` also checks its length.
    ``rebuild``: the ``marvl calibrate`` command that measures ``expected_key``'s setup, for the messages."""
    rec = read_calibration(path, env_id, rebuild)
    fix = "re-run `" + (rebuild or f"marvl calibrate {env_id or '<env-id>'}") + "`"
    if rec["key"].digest() != expected_key.digest():
        changes = "; ".join(rec["key"].diff(expected_key))
        raise CalibrationStale(f"calibration file {path} was made for a different setup ({changes}); {fix}")
    theta = np.asarray(rec["theta"], dtype=np.float64)
    if n_stages is not None and theta.shape != (n_stages,):
        raise CalibrationCorrupt(f"calibration file {path} has {theta.size} thresholds, expected {n_stages}; {fix}")
    return theta


def default_calibration_path(key: CalibrationKey) -> Path:
    """Where ``marvl calibrate`` writes and ``calibration="auto"`` looks (``$MARVL_CACHE/calibration``):
    ``<task>--<camera>--<backbone>--<mode>--<12 hex digits of the key's digest>.json``."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]+", "_", f"{key.task}--{key.camera}--{key.backbone}--{key.mode}")
    return cache_dir() / "calibration" / f"{safe}--{key.digest()[:12]}.json"


def find_calibration(key: CalibrationKey) -> Path | None:
    """The file ``calibration="auto"`` uses: :func:`default_calibration_path` of ``key`` if it exists (or a file
    under the name used before the digest was part of it, if made for ``key``). When there is none but files
    for other setups of the same task, camera, backbone and mode exist, warn what differs: the env then
    calibrates online, and the user may have meant to calibrate this setup."""
    path = default_calibration_path(key)
    if path.exists():
        return path
    prefix = path.name.rsplit("--", 1)[0]
    legacy = path.with_name(f"{prefix}.json")
    others = [legacy] if legacy.exists() else []
    others += sorted(path.parent.glob(f"{glob.escape(prefix)}--*.json"))
    differences = []
    for other in others:
        try:
            made_for = read_calibration(other)["key"]
        except CalibrationError:
            continue
        if made_for.digest() == key.digest():
            return other
        differences.append(f"{other.name}: {'; '.join(made_for.diff(key))}")
    if differences:
        warnings.warn(
            f'calibration="auto": no calibration file for this setup in {path.parent} (files for other setups: '
            f"{' | '.join(differences[:3])}); calibrating online. Run `marvl calibrate` with this env's options "
            "(--option KEY=VALUE) to make one",
            stacklevel=4,
        )
    return None


__all__ = [
    "FORMAT",
    "VERSION",
    "CalibrationCorrupt",
    "CalibrationError",
    "CalibrationKey",
    "CalibrationNotFound",
    "CalibrationStale",
    "ParamValue",
    "PathArg",
    "default_calibration_path",
    "find_calibration",
    "load_calibration",
    "read_calibration",
    "save_calibration",
]
