"""Bad command lines fail at once with a message naming the flag and what to do (no traceback, nothing half
written, nothing expensive started), and examples/train.py keeps its logs and its run folder to one run."""

from __future__ import annotations

import csv
import importlib.util
import os
from pathlib import Path

import gymnasium as gym
import pytest

import marvl_envs.training.mini.data as mini_data
from marvl_envs.cli import main

REPO = Path(__file__).resolve().parents[1]
TINY = "tiny-random"
DRAWER = "MARVL-drawer-open-v0"


def load_train_example():
    spec = importlib.util.spec_from_file_location("marvl_train_example_cli", REPO / "examples" / "train.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def error_of(capsys: pytest.CaptureFixture[str], command: str) -> str:
    """The CLI's one-line error: printed as ``marvl <command>: error: ...``, without a traceback."""
    err = capsys.readouterr().err
    assert f"marvl {command}: error:" in err and "Traceback" not in err, err
    return err


# --- marvl calibrate ---------------------------------------------------------------------------------------------
@pytest.mark.usefixtures("torch_first")
@pytest.mark.parametrize(("option", "flag"), [("reward=clip", "--reward clip"), ("backbone=mini", "--backbone mini")])
def test_calibrate_option_that_has_its_own_flag_names_the_flag(capsys, option, flag):
    assert main(["calibrate", DRAWER, "--backbone", TINY, "--steps", "5", "--option", option]) == 2
    assert flag in error_of(capsys, "calibrate")


@pytest.mark.usefixtures("torch_first")
def test_calibrate_out_folder_is_refused_before_any_step(tmp_path, capsys):
    assert main(["calibrate", DRAWER, "--backbone", TINY, "--steps", "5", "--out", str(tmp_path)]) == 2
    err = error_of(capsys, "calibrate")
    assert f"--out {tmp_path} is a folder" in err and str(tmp_path / "calibration.json") in err
    assert "calibrating" not in err  # no step ran (tqdm's bar would show on stderr)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.usefixtures("torch_first")
def test_calibrate_out_under_a_file_is_refused_before_any_step(tmp_path, capsys):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("not a folder")
    out = blocker / "cal" / "c.json"
    assert main(["calibrate", DRAWER, "--backbone", TINY, "--steps", "5", "--out", str(out)]) == 2
    err = error_of(capsys, "calibrate")
    assert f"{blocker} is a file, not a folder" in err and "calibrating" not in err
    assert blocker.read_text() == "not a folder"


# --- marvl train-backbone ----------------------------------------------------------------------------------------
@pytest.fixture
def no_collection(tmp_path, monkeypatch):
    """The mini data cache in tmp_path; collecting at all fails the test (a real collection takes up to an hour)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("MARVL_CACHE", str(cache))

    def collect(*args, **kwargs):
        raise AssertionError("train-backbone started collecting data before refusing its arguments")

    monkeypatch.setattr(mini_data, "collect", collect)
    yield cache
    assert not (cache / "mini-data").exists()


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--steps", "0"], "--steps 0"),
        (["--steps", "-1"], "--steps -1"),
        (["--lr", "-1"], "--lr -1.0"),
        (["--lr", "nan"], "--lr nan"),
        (["--seconds", "-5"], "--seconds -5.0"),
        (["--seconds", "nan"], "--seconds nan"),
        (["--backend-weight", "panda=inf"], "--backend-weight panda=inf"),
        (["--backend-weight", "panda=0"], "--backend-weight panda=0.0"),
        (["--seed", "-1"], "--seed -1"),
    ],
    ids=["steps0", "steps-1", "lr-1", "lr-nan", "seconds-5", "seconds-nan", "weight-inf", "weight-0", "seed-1"],
)
def test_train_backbone_refuses_bad_numbers_before_collecting(tmp_path, capsys, no_collection, argv, named):
    out = tmp_path / "weights"
    assert main(["train-backbone", "--out", str(out), *argv]) == 2
    err = error_of(capsys, "train-backbone")
    assert named in err and "must be" in err, err
    assert not out.exists()


def test_train_backbone_refuses_an_out_that_is_a_file(tmp_path, capsys, no_collection):
    out = tmp_path / "weights.bin"
    out.write_bytes(b"keep me")
    assert main(["train-backbone", "--out", str(out)]) == 2
    assert f"{out} is a file, not a folder" in error_of(capsys, "train-backbone")
    assert out.read_bytes() == b"keep me"


@pytest.fixture(scope="module")
def finetune_run(tmp_path_factory) -> Path:
    """A real `marvl finetune` run folder (the smoke recipe on 2 scenes x 2 views of one task, ~3 s)."""
    from marvl_envs.training.finetune.collect import CollectConfig, collect_multiview
    from marvl_envs.training.finetune.train import FinetuneConfig, finetune

    root = tmp_path_factory.mktemp("ft")
    data = collect_multiview(CollectConfig(tasks=("reach",), images=4, views=2, image_size=64), root / "data",
                             progress=False)  # fmt: skip
    return finetune(data, root / "run", FinetuneConfig.smoke(), progress=False)


@pytest.mark.usefixtures("torch_first")
def test_train_backbone_init_from_a_finetune_run_says_how_to_use_it(tmp_path, capsys, no_collection, finetune_run):
    assert main(["train-backbone", "--out", str(tmp_path / "w"), "--init", str(finetune_run)]) == 2
    err = error_of(capsys, "train-backbone")
    assert f"--init {finetune_run} is a `marvl finetune` run" in err and f"finetuned:{finetune_run}" in err


def test_train_backbone_init_from_a_folder_without_architecture_is_refused(tmp_path, capsys, no_collection):
    import shutil

    from marvl_envs.encoders.mini import shipped_weights_dir

    folder = tmp_path / "other"
    shutil.copytree(shipped_weights_dir(), folder)
    config = (folder / "config.json").read_text().replace('"architecture"', '"arch"', 1)
    (folder / "config.json").write_text(config)
    assert main(["train-backbone", "--out", str(tmp_path / "w"), "--init", str(folder)]) == 2
    assert "lacks ['architecture']" in error_of(capsys, "train-backbone")


# --- marvl demo --------------------------------------------------------------------------------------------------
def test_demo_unknown_id_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "NOPE-v0", "--out", str(out)]) == 2
    assert not out.exists()
    err = error_of(capsys, "demo")
    assert "unknown env id 'NOPE-v0'" in err and "marvl list --ids" in err


def test_demo_out_that_is_a_file_is_refused_before_the_rollouts(tmp_path, capsys):
    out = tmp_path / "demo.png"
    out.write_bytes(b"x")
    assert main(["demo", DRAWER, "--out", str(out)]) == 2
    assert f"{out} is a file, not a folder" in error_of(capsys, "demo")


# --- examples/train.py -------------------------------------------------------------------------------------------
def log_rows(logger, steps, **extra):
    for step in steps:
        logger.record("time/total_timesteps", step)
        logger.record("rollout/ep_rew_mean", step / 100)
        for key, value in extra.items():
            logger.record(key, value)
        logger.dump(step)


def test_progress_csv_keeps_its_rows_across_a_resume(tmp_path):
    train = load_train_example()
    progress = tmp_path / "progress.csv"
    first = train.configure_logger(tmp_path, resume_from=None)
    log_rows(first, [100, 200, 300])
    with progress.open("a") as f:
        f.write("400,4.")  # SIGKILL in the middle of a row: SB3 flushes each row, this one was cut short
    # killed: no close(); the resumed process starts from the checkpoint at step 200
    resumed = train.configure_logger(tmp_path, resume_from=200)
    log_rows(resumed, [300, 400], **{"train/actor_loss": 0.5})  # a column the first part never logged
    resumed.close()
    first.close()
    text = progress.read_text()
    assert text.count("time/total_timesteps") == 1  # one header
    with progress.open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["time/total_timesteps"]) for r in rows] == [100, 200, 300, 400]  # step 300 once: measured again
    assert [r["train/actor_loss"] for r in rows] == ["", "", "0.5", "0.5"]
    assert [float(r["rollout/ep_rew_mean"]) for r in rows] == [1.0, 2.0, 3.0, 4.0]


def test_a_fresh_run_starts_progress_csv_over(tmp_path):
    train = load_train_example()
    (tmp_path / "progress.csv").write_text("time/total_timesteps\n999\n")  # from a run that never checkpointed
    logger = train.configure_logger(tmp_path, resume_from=None)
    log_rows(logger, [100])
    logger.close()
    with (tmp_path / "progress.csv").open() as f:
        assert [r["time/total_timesteps"] for r in csv.DictReader(f)] == ["100"]


def test_a_second_run_of_the_same_folder_is_refused(tmp_path):
    train = load_train_example()
    argv = ["--env", "MARVL-reach-v0", "--reward", "sparse", "--lib", "sb3", "--steps", "10", "--out", str(tmp_path),
            "--name", "run", "--threads", "0"]  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    with train.run_lock(run):  # the first run, still going
        with pytest.raises(SystemExit) as exc:
            train.main(argv)
        message = str(exc.value)
        assert str(run) in message and f"pid {os.getpid()}" in message and "--name" in message
        assert not (run / "args.json").exists()  # the second run touched nothing
    with train.run_lock(run):  # released when the first run ends
        pass


@pytest.mark.usefixtures("torch_first")
def test_image_size_help_states_the_default_envs_use(capsys):
    train = load_train_example()
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "twice the backbone's input size" in help_text
    env = gym.make("MARVL-reach-v0", backbone=TINY)  # no image_size: what train.py passes without --image-size
    try:
        side = env.unwrapped.reward_model.encoder.input_size
        assert env.unwrapped.image_size == (2 * side, 2 * side)
    finally:
        env.close()
