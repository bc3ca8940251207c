"""CTS calibration files: round trip, staleness, corruption and atomic writes."""

from __future__ import annotations

import json
import os
from datetime import datetime

import numpy as np
import pytest

from marvl_envs.reward import (
    CalibrationCorrupt,
    CalibrationError,
    CalibrationKey,
    CalibrationNotFound,
    CalibrationStale,
    load_calibration,
    read_calibration,
    save_calibration,
)
from marvl_envs.reward import calibration as calmod

THETA = [0.2134567891234, 0.25, -0.0375]


def make_key(**params) -> CalibrationKey:
    base = {"alpha": 0.8, "quantile": 0.97, "n_steps": 10000, "stages_sha": "ab12"}
    return CalibrationKey("drawer-open", "corner", "clip-vit-b32", "marvl", base | params)


def test_round_trip_and_file_layout(tmp_path):
    path = tmp_path / "nested" / "dir" / "cal.json"  # parents are created
    save_calibration(path, make_key(), THETA, n_steps=10000, extra={"note": "oracle"})
    theta = load_calibration(path, make_key(), n_stages=3)
    assert theta.dtype == np.float64 and theta.tolist() == THETA  # bit-exact through JSON
    rec = json.loads(path.read_text())
    assert (rec["format"], rec["version"], rec["n_steps"]) == ("marvl-calibration", 1, 10000)
    assert rec["key_digest"] == make_key().digest() and rec["extra"] == {"note": "oracle"}
    assert datetime.fromisoformat(rec["created"]).tzinfo is not None
    assert read_calibration(path)["key"] == make_key()
    assert [p.name for p in path.parent.iterdir()] == ["cal.json"]  # no temp file left behind


def test_key_is_canonical_and_hashable():
    a = CalibrationKey("t", "c", "b", "m", {"x": 1, "y": "s", "z": True})
    b = CalibrationKey("t", "c", "b", "m", {"z": True, "y": "s", "x": 1})
    assert a == b and hash(a) == hash(b) and a.digest() == b.digest()
    assert a.params == (("x", 1), ("y", "s"), ("z", True))
    assert make_key(n_steps=10000.0).digest() != make_key().digest()  # int vs float is a different key
    assert len({a, b, make_key()}) == 2
    with pytest.raises(ValueError, match="nan"):
        make_key(alpha=float("nan"))
    with pytest.raises(AttributeError):
        a.task = "other"  # type: ignore[misc]


def test_stale_key_lists_differing_fields(tmp_path):
    path = tmp_path / "cal.json"
    save_calibration(path, make_key(), THETA, n_steps=10000)
    with pytest.raises(CalibrationStale) as exc:
        load_calibration(path, make_key(alpha=0.5), env_id="marvl/DrawerOpen-v0")
    msg = str(exc.value)
    assert "params.alpha: 0.8 -> 0.5" in msg and "quantile" not in msg
    assert str(path) in msg and "marvl calibrate marvl/DrawerOpen-v0" in msg
    new = CalibrationKey("drawer-open", "topview", "clip-vit-b32", "marvl", {"alpha": 0.8, "quantile": 0.97})
    with pytest.raises(CalibrationStale, match="camera: 'corner' -> 'topview'") as exc:
        load_calibration(path, new)
    assert "params.n_steps: 10000 -> '<missing>'" in str(exc.value)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(CalibrationNotFound) as exc:
        load_calibration(path, make_key())
    assert str(path) in str(exc.value) and "marvl calibrate" in str(exc.value)
    assert isinstance(exc.value, CalibrationError) and isinstance(exc.value, ValueError)


def _rewrite(path, mutate, fix_checksum: bool):
    rec = json.loads(path.read_text())
    mutate(rec)
    if fix_checksum:
        rec["checksum"] = calmod._sha256({k: v for k, v in rec.items() if k != "checksum"})
    path.write_text(json.dumps(rec))


@pytest.mark.parametrize(
    ("mutate", "fix_checksum", "match"),
    [
        (lambda r: r["theta"].__setitem__(0, 0.9), False, "checksum"),  # tampered theta
        (lambda r: r.__setitem__("version", 2), True, "version"),
        (lambda r: r.__setitem__("format", "other"), True, "marvl-calibration"),
        (lambda r: r.__setitem__("theta", []), True, "theta"),
        (lambda r: r.__setitem__("key_digest", "0" * 64), True, "key_digest"),
    ],
)
def test_corrupt_contents_detected(tmp_path, mutate, fix_checksum, match):
    path = tmp_path / "cal.json"
    save_calibration(path, make_key(), THETA, n_steps=10000)
    _rewrite(path, mutate, fix_checksum)
    with pytest.raises(CalibrationCorrupt, match=match) as exc:
        load_calibration(path, make_key())
    assert str(path) in str(exc.value) and "marvl calibrate" in str(exc.value)


def test_truncated_json_and_nan_theta_are_corrupt(tmp_path):
    path = tmp_path / "cal.json"
    save_calibration(path, make_key(), THETA, n_steps=10000)
    good = path.read_text()
    path.write_text(good[: len(good) // 2])
    with pytest.raises(CalibrationCorrupt, match="not JSON"):
        load_calibration(path, make_key())
    path.write_text(good.replace("0.25", "NaN"))
    with pytest.raises(CalibrationCorrupt):
        load_calibration(path, make_key())


def test_wrong_theta_length_is_corrupt(tmp_path):
    path = tmp_path / "cal.json"
    save_calibration(path, make_key(), THETA, n_steps=10000)
    with pytest.raises(CalibrationCorrupt, match="3 thresholds, expected 2"):
        load_calibration(path, make_key(), n_stages=2)


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "cal.json"
    save_calibration(path, make_key(), THETA, n_steps=10000)
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full (injected)")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="injected"):
        save_calibration(path, make_key(), [0.9, 0.9, 0.9], n_steps=10000)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert load_calibration(path, make_key()).tolist() == THETA
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]  # temp file cleaned up


def test_invalid_save_arguments_write_nothing(tmp_path):
    path = tmp_path / "cal.json"
    with pytest.raises(ValueError, match="theta"):
        save_calibration(path, make_key(), [0.1, float("inf")], n_steps=10)
    with pytest.raises(ValueError, match="n_steps"):
        save_calibration(path, make_key(), [0.1], n_steps=0)
    with pytest.raises(ValueError, match="extra"):
        save_calibration(path, make_key(), [0.1], n_steps=10, extra={"bad": object()})
    assert not path.exists()
