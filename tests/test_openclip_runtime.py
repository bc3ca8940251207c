"""runtime="openvino" for the OpenCLIP image tower: same embeddings as torch, IR cached on disk, clear errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("open_clip")

from marvl_envs.encoders import BackboneError, BackboneUnavailable
from marvl_envs.encoders import openclip as oc
from marvl_envs.encoders.spec import BackboneSpec
from marvl_envs.encoders.tiny import TINY_ARCH, TINY_SEED


def tiny_encoder(runtime: str = "torch", precision: str = "fp32") -> oc.OpenClipEncoder:
    model, preprocess, tokenizer, dim = oc.load_openclip(TINY_ARCH, "random", seed=TINY_SEED)
    return oc.OpenClipEncoder(
        model, preprocess, tokenizer, spec="tiny", embed_dim=dim, precision=precision, runtime=runtime
    )


def test_openvino_matches_torch_and_reuses_its_cached_ir(tmp_path, monkeypatch) -> None:
    ov = pytest.importorskip("openvino")
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    frames = np.random.default_rng(0).integers(0, 256, (5, 80, 96, 3), dtype=np.uint8)
    ref = tiny_encoder().encode_images(frames)
    enc = tiny_encoder("openvino")
    assert enc.runtime == "openvino"
    irs = list((tmp_path / "openvino").glob("visual-*/visual.xml"))
    assert len(irs) == 1 and irs[0].with_suffix(".bin").is_file()
    for got, want in [(enc.encode_images(frames), ref), (enc.encode_images(frames[:1]), ref[:1])]:
        assert got.shape == want.shape and got.dtype == np.float32
        assert np.min(np.sum(got * want, axis=-1)) >= 0.999  # unit vectors: the cosine
    # the text tower stays in torch
    np.testing.assert_allclose(enc.encode_texts(["open the drawer"]), tiny_encoder().encode_texts(["open the drawer"]))

    # a second encoder with the same weights loads the cached IR instead of converting again
    def no_convert(*_a: object, **_k: object) -> None:
        raise AssertionError("converted again despite the cached IR")

    monkeypatch.setattr(ov, "convert_model", no_convert)
    again = tiny_encoder("openvino")
    assert np.min(np.sum(again.encode_images(frames) * ref, axis=-1)) >= 0.999
    assert list((tmp_path / "openvino").iterdir()) == [irs[0].parent]  # no leftover temporary folders


def test_missing_openvino_names_the_extra(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    with pytest.raises(BackboneUnavailable, match=r"needs the package 'openvino'.*marvl-envs\[openvino\]"):
        tiny_encoder("openvino")


def test_runtime_is_validated(monkeypatch) -> None:
    with pytest.raises(BackboneError, match="unknown runtime 'onnx'"):
        tiny_encoder("onnx")
    with pytest.raises(BackboneError, match="fp32 on the CPU"):
        oc.check_runtime("openvino", "cpu", "bf16")
    with pytest.raises(BackboneError, match="fp32 on the CPU"):
        oc.check_runtime("openvino", "cuda:0", "fp32")
    assert oc.check_runtime(" OpenVINO ", "cpu", "fp32") == "openvino"
    # the factory reads MARVL_RUNTIME and rejects a bad value before loading any weights
    monkeypatch.setenv(oc.ENV_RUNTIME, "tensorrt")
    with pytest.raises(BackboneError, match="from env MARVL_RUNTIME"):
        oc.build_openclip_encoder(BackboneSpec("openclip", "ViT-B-32", "random"), device="cpu", precision="fp32")


def test_runtime_is_a_make_option_and_part_of_the_encoder_cache_key():
    pytest.importorskip("openvino")
    import gymnasium as gym

    import marvl_envs  # noqa: F401
    from marvl_envs.encoders import get_encoder

    torch_enc = get_encoder("tiny-random", device="cpu")
    ov_enc = get_encoder("tiny-random", device="cpu", runtime="openvino")
    assert ov_enc is not torch_enc and ov_enc.runtime == "openvino" and torch_enc.runtime == "torch"
    assert get_encoder("tiny-random", device="cpu", runtime="openvino") is ov_enc  # built once
    env = gym.make("MARVL-drawer-open-v0", backbone="tiny-random", device="cpu", runtime="openvino")
    try:
        assert env.unwrapped.reward_model.encoder is ov_enc
    finally:
        env.close()
    with pytest.raises(BackboneError, match="openclip backbones"):
        get_encoder("mini", device="cpu", runtime="openvino")
    with pytest.raises(BackboneError, match="unknown runtime"):
        get_encoder("tiny-random", device="cpu", runtime="onnx")
