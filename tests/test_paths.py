"""One cache folder for everything marvl_envs writes at run time: $MARVL_CACHE, else the XDG cache, else ~/.cache."""

from __future__ import annotations

from marvl_envs import catalog
from marvl_envs.paths import cache_dir
from marvl_envs.reward.calibration import CalibrationKey, default_calibration_path


def test_marvl_cache_then_xdg_then_home(monkeypatch, tmp_path):
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "mine"
    monkeypatch.delenv("MARVL_CACHE")
    assert cache_dir() == tmp_path / "xdg" / "marvl_envs"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "marvl_envs"


def test_every_writer_uses_it(monkeypatch, tmp_path):
    monkeypatch.delenv("MARVL_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    root = tmp_path / "marvl_envs"
    assert catalog.cache_dir() == root
    key = CalibrationKey("reach", "corner2", "mini", "marvl", {})
    assert default_calibration_path(key).parent == root / "calibration"
    from marvl_envs.goals import cache_goals_dir

    assert cache_goals_dir() == root / "goals"
