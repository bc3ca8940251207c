"""Scene-view decomposition fine-tuning: losses, schedule, the smoke run end to end, resumption, the backbone."""

from __future__ import annotations

import itertools
import json
import logging
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from marvl_envs import catalog  # noqa: E402
from marvl_envs.encoders import BackboneError, BackboneUnavailable, clear_encoder_cache, get_encoder  # noqa: E402
from marvl_envs.encoders.image_towers import image_tower  # noqa: E402
from marvl_envs.training.finetune import losses, train  # noqa: E402
from marvl_envs.training.finetune.collect import CollectConfig, collect_multiview, load_multiview  # noqa: E402
from marvl_envs.training.finetune.model import CBAM, Decoder, DecoderConfig, count_parameters  # noqa: E402
from marvl_envs.training.finetune.train import FinetuneConfig, FinetuneError, TripletSampler, finetune  # noqa: E402

SMOKE_DATA = CollectConfig(tasks=("drawer-open", "reach"), images=12, views=3, image_size=64)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect_multiview(SMOKE_DATA, tmp_path_factory.mktemp("mv") / "data", progress=False)


@pytest.fixture(scope="module")
def smoke_run(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return finetune(data_dir, tmp_path_factory.mktemp("ft") / "run", FinetuneConfig.smoke(), progress=False)


# --- pieces ----------------------------------------------------------------------------------------------------
def test_info_nce_prefers_the_true_positives() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.randn(8, 16, generator=g)
    eye = torch.eye(8, dtype=torch.bool)
    right = losses.info_nce(q, q + 0.01 * torch.randn(8, 16, generator=g), eye, 0.07, 0.1)
    wrong = losses.info_nce(q, q.roll(1, 0), eye, 0.07, 0.1)
    assert right < 2.0 and wrong > 4 * right  # label smoothing keeps even a perfect match above 0


def test_ssim_substitute_is_zero_only_for_equal_images() -> None:
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    assert float(losses._one_minus_ssim(x, x)) == pytest.approx(0.0, abs=1e-5)
    assert float(losses._one_minus_ssim(x, x.flip(-1))) > 0.5


def test_perceptual_falls_back_loudly(caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(losses, "_alexnet_weights", lambda: None)  # no AlexNet weights on this machine either way
    with caplog.at_level(logging.WARNING):
        p = losses.perceptual_loss("cpu")
    assert p.name == "1-ssim" and p.why
    assert "LPIPS unavailable" in caplog.text and "SSIM" in caplog.text


def test_lpips_is_used_when_its_weights_are_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("lpips")
    torchvision = pytest.importorskip("torchvision")
    # a stand-in AlexNet file where torch.hub caches the real one: the loading path is what is tested
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(torchvision.models.alexnet().state_dict(), tmp_path / "hub" / "checkpoints" / losses.ALEXNET_FILE)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    p = losses.perceptual_loss("cpu")
    assert p.name == "lpips-alex"
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    assert float(p(x, x)) == pytest.approx(0.0, abs=1e-6) and float(p(x, x.flip(-1))) > 0


def test_schedule_warms_up_then_decays_to_min_lr() -> None:
    f = [train.lr_factor(s, 100, 10, 1e-4, 1e-6) for s in range(101)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(f[9:]))
    assert f[100] == pytest.approx(0.01)
    cfg = FinetuneConfig(epochs=(2, 2, 4))
    lam = [cfg.lambda_clip(e) for e in range(cfg.total_epochs)]
    assert lam[:4] == [0.0, 0.0, 0.5, 0.5] and lam[-1] == 1.0 and lam[4] < lam[5] < lam[6] < lam[7]


def test_decoder_follows_the_paper_for_vit_b32_and_scales_down() -> None:
    paper = DecoderConfig.scaled(512, 224, encoder_params=87_849_216)  # ViT-B-32's image tower
    assert paper.channels == (256, 128, 64, 32) and paper.start == 7 and paper.blocks == 5
    dec = Decoder(paper)
    with torch.no_grad():
        out = dec.eval()(torch.randn(2, 512), torch.randn(2, 512))
    assert out.shape == (2, 3, 224, 224) and float(out.min()) >= 0 and float(out.max()) <= 1
    assert 0.02 < count_parameters(dec) / 87_849_216 < 0.15
    small = DecoderConfig.scaled(384, 64, encoder_params=930_000)
    assert small.channels[0] < 256
    assert 0.05 < count_parameters(Decoder(small)) / 930_000 < 0.2
    assert CBAM(32)(torch.randn(2, 32, 8, 8)).shape == (2, 32, 8, 8)


def test_triplets_pair_scenes_and_views(data_dir: Path) -> None:
    data = load_multiview(data_dir)
    sampler = TripletSampler(data, seed=0)
    batches = sampler.epoch(0, 5)
    a, p, q = (np.concatenate(x) for x in zip(*batches, strict=True))
    assert len(a) == len(data)
    assert (data.scene[a] == data.scene[p]).all() and (data.view[a] != data.view[p]).all()
    assert (data.view[a] == data.view[q]).all() and (data.scene[a] != data.scene[q]).all()
    again = sampler.epoch(0, 5)
    assert all((x == y).all() for b1, b2 in zip(batches, again, strict=True) for x, y in zip(b1, b2, strict=True))
    assert not all((x == y).all() for x, y in zip(batches[0], sampler.epoch(1, 5)[0], strict=True))


def test_stage_two_unfreezes_only_the_tail() -> None:
    tower, _ = image_tower(get_encoder("tiny-random", device="cpu"))
    tail = {id(p) for p in tower.tail()}
    names = {n for n, p in tower.named_parameters() if id(p) in tail}
    assert any("resblocks" in n for n in names) and any(n.endswith("proj") for n in names)
    assert not any("conv1" in n or "positional_embedding" in n for n in names)  # the stem stays frozen


# --- a run -----------------------------------------------------------------------------------------------------
def test_smoke_run_trains_the_tail_and_drives_an_env(smoke_run: Path) -> None:
    from safetensors.torch import load_file

    config = json.loads((smoke_run / "config.json").read_text())
    assert config["base_backbone"] == "tiny-random" and config["perceptual"]["used"] in ("1-ssim", "lpips-alex")
    assert [h["stage"] for h in json.loads((smoke_run / "history.json").read_text())] == [1, 2, 3]
    assert not (smoke_run / "checkpoint.pt").exists()  # removed once the run finished
    state = load_file(str(smoke_run / "model.safetensors"))
    original, _ = image_tower(get_encoder("tiny-random", device="cpu"))
    before = dict(original.named_parameters())
    tail = {n for n, p in original.named_parameters() if any(p is t for t in original.tail())}
    for name, p in before.items():
        changed = not torch.equal(state[f"scene.{name}"], p.detach())
        assert changed == (name in tail), name  # stage 2/3 moved exactly the unfrozen tail
    assert not torch.equal(state["scene.visual.proj"], state["view.visual.proj"])  # E_s and E_v diverged

    env = gym.make("MARVL-reach-v0", backbone=f"finetuned:{smoke_run}")
    try:
        env.reset(seed=0)
        _, reward, *_, info = env.step(env.action_space.sample())
        assert math.isfinite(reward) and "score" in info
        enc = env.unwrapped.reward_model.encoder
        frame = env.unwrapped.sim.render()
        tuned = enc.encode_images(frame[None])[0]
        assert tuned.shape == (64,) and np.isclose(np.linalg.norm(tuned), 1.0)
        base_text = get_encoder("tiny-random", device="cpu").encode_texts(["open the drawer"])
        np.testing.assert_allclose(enc.encode_texts(["open the drawer"]), base_text, atol=1e-6)  # text tower as is
    finally:
        env.close()


def test_interrupted_run_resumes_to_the_same_weights(data_dir: Path, smoke_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"

    def interrupt(epoch: int, metrics: dict[str, float]) -> None:
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        finetune(data_dir, run, FinetuneConfig.smoke(), on_epoch_end=interrupt, progress=False)
    assert (run / "checkpoint.pt").is_file() and not (run / "config.json").exists()
    with pytest.raises(BackboneUnavailable, match="interrupted"):
        get_encoder(f"finetuned:{run}", device="cpu")
    with pytest.raises(FinetuneError, match="lr"):
        finetune(data_dir, run, FinetuneConfig.from_json({**FinetuneConfig.smoke().to_json(), "lr": 1e-3}))
    before = torch.load(run / "checkpoint.pt", weights_only=True)["seconds"]  # the first part's training time
    assert before > 0
    finetune(data_dir, run, FinetuneConfig.smoke(), progress=False)  # resumes at epoch 3
    assert json.loads((run / "config.json").read_text())["seconds"] >= round(before, 1)  # both parts' time
    history = json.loads((run / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2, 3]
    assert (run / "model.safetensors").read_bytes() == (smoke_run / "model.safetensors").read_bytes()


def test_finished_run_is_not_redone_and_foreign_folders_are_refused(data_dir: Path, smoke_run: Path,
                                                                    tmp_path: Path) -> None:  # fmt: skip
    stamp = (smoke_run / "model.safetensors").stat().st_mtime_ns
    finetune(data_dir, smoke_run, FinetuneConfig.smoke(), progress=False)
    assert (smoke_run / "model.safetensors").stat().st_mtime_ns == stamp
    other = FinetuneConfig.from_json({**FinetuneConfig.smoke().to_json(), "lr": 1e-3})
    with pytest.raises(FinetuneError, match="a finished run with a different settings lr"):
        finetune(data_dir, smoke_run, other, progress=False)  # not "done" under settings it never ran with
    assert (smoke_run / "model.safetensors").stat().st_mtime_ns == stamp
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FinetuneError, match="not empty"):
        finetune(data_dir, tmp_path, FinetuneConfig.smoke(), progress=False)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_finetuned_backbone_errors(smoke_run: Path, tmp_path: Path) -> None:
    with pytest.raises(BackboneUnavailable, match="no such folder"):
        get_encoder(f"finetuned:{tmp_path / 'nope'}", device="cpu")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.json", "model.safetensors"):
        (broken / name).write_bytes((smoke_run / name).read_bytes())
    data = bytearray((broken / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (broken / "model.safetensors").write_bytes(bytes(data))
    clear_encoder_cache()
    with pytest.raises(BackboneError, match="sha256"):
        get_encoder(f"finetuned:{broken}", device="cpu")
    (broken / "config.json").write_text('{"format": "something-else"}')
    with pytest.raises(BackboneError, match="not a `marvl finetune` config"):
        get_encoder(f"finetuned:{broken}", device="cpu")


def test_cli_smoke_with_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from marvl_envs.cli import main

    out = tmp_path / "run"
    assert main(["finetune", "--smoke", "--out", str(out), "--report"]) == 0
    printed = capsys.readouterr().out
    assert f"finetuned:{out}" in printed and "sil task" in printed
    report = json.loads((out / "report" / "report.json").read_text())
    assert {"before", "after"} <= set(report) and report["data_is_training_data"] is True
    for name in ("tsne.png", "similarity.png", "reconstructions.png"):
        assert (out / "report" / name).stat().st_size > 5000
    assert main(["finetune", "--out", str(tmp_path / "x")]) == 2  # no --data and no --smoke
    assert main(["finetune", "--smoke", "--out", str(out)]) == 0  # again: finished, nothing to do
    printed = capsys.readouterr().out
    assert "nothing was written" in printed and "wrote" not in printed
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["finetune", "--smoke", "--out", str(busy)]) == 2  # refused after collecting its images
    assert "not empty" in capsys.readouterr().err
    assert not (tmp_path / "busy-data").exists() and (busy / "notes.txt").read_text() == "mine"


def test_finetuned_mini_keeps_minis_reward_settings(data_dir: Path, tmp_path: Path) -> None:
    run = finetune(data_dir, tmp_path / "mini-run", FinetuneConfig.smoke("mini"), progress=False)
    env = gym.make("MARVL-reach-v0", backbone=f"finetuned:{run}")
    try:
        # the base's own table: the shipped mini's is [reward.by_backbone.mini-v2] (trained on the expert's clock)
        expected = catalog.registry().reward_by_backbone["mini-v2"]["stage_threshold"]
        assert env.unwrapped.params.stage_threshold == expected != 0.997
    finally:
        env.close()
