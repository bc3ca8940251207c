"""examples/train.py end to end with sbx: periodic evaluation rows, a pause at a checkpoint, and a resume."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def load_train_module():
    spec = importlib.util.spec_from_file_location("marvl_train_example", REPO / "examples" / "train.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_pauses_at_a_checkpoint_and_resumes_to_the_budget(tmp_path, capsys):
    pytest.importorskip("sbx")
    train = load_train_module()
    argv = [
        "--env",
        "MARVL-reach-v0",
        "--reward",
        "sparse",
        "--lib",
        "sbx",
        "--steps",
        "300",
        "--learning-starts",
        "100",
        "--eval-every",
        "100",
        "--eval-episodes",
        "1",
        "--out",
        str(tmp_path),
        "--name",
        "run",
        "--log-interval",
        "1000",
        "--threads",
        "0",
    ]  # fmt: skip (0: no global pool caps here)
    run = tmp_path / "run"
    train.main([*argv, "--pause-at", "200"])
    assert (run / "checkpoint" / "state.json").exists() and not (run / "done.json").exists()
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["steps"] == 200
    train.main(argv)  # the same command: resumes from the checkpoint
    out = capsys.readouterr().out
    assert "resuming" in out and "from step 200" in out
    done = json.loads((run / "done.json").read_text())
    assert done["steps"] == 300
    with (run / "evals.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 100, 200, 300]  # each evaluation once, none lost or repeated
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    walls = [float(r["wall_s"]) for r in rows]
    # the clock goes on across the resume: no restart at 0, and the whole run's time in done.json
    assert walls == sorted(walls) and walls[-1] >= state["wall_s"]
    assert done["wall_s"] >= max(state["wall_s"], done["wall_s_this_part"])
    assert not (run / "checkpoint").exists()  # the replay buffer is not kept after a finished run
    train.main(argv)  # a finished run is skipped
    assert "skip" in capsys.readouterr().out
