"""Encoders: spec parsing, the tiny-random CLIP, caches, precision, offline fail-fast (CPU, no network)."""

from __future__ import annotations

import doctest
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from marvl_envs.encoders import (
    DEFAULT_BACKBONE,
    BackboneError,
    BackboneSpec,
    BackboneUnavailable,
    Encoder,
    clear_encoder_cache,
    get_encoder,
    parse_backbone,
    register_backbone_kind,
    resolve_backbone,
)
from marvl_envs.encoders import spec as spec_mod

REPO = Path(__file__).resolve().parents[1]
UNREACHABLE = "http://127.0.0.1:9"  # discard port: refused at once, so tests never touch the real hub


def frames(n: int, h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def tiny():
    from marvl_envs.encoders.tiny import TinyRandomEncoder

    return TinyRandomEncoder()


@pytest.fixture
def offline_hub(tmp_path, monkeypatch):
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_HUB_OFFLINE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_ENDPOINT", UNREACHABLE)
    clear_encoder_cache()
    return tmp_path / "hf" / "hub"


# -- import cost --------------------------------------------------------------------------------
def test_import_does_not_import_torch():
    code = "import marvl_envs.encoders as e, sys; e.parse_backbone('tiny-random'); assert 'torch' not in sys.modules"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


# -- spec parsing -------------------------------------------------------------------------------
def test_parse_all_forms(tmp_path):
    assert parse_backbone("openclip:ViT-B-32@laion2b_s34b_b79k") == BackboneSpec(
        "openclip", "ViT-B-32", "laion2b_s34b_b79k"
    )
    assert parse_backbone(" openclip:ViT-B-32@random ").weights_kind == "random"
    p = parse_backbone("openclip:ViT-B-32@/x/open_clip_pytorch_model.bin")
    assert (p.weights, p.weights_kind) == ("/x/open_clip_pytorch_model.bin", "path")
    rel = parse_backbone("openclip:ViT-B-32@weights.safetensors")  # a bare file name counts as a path
    assert rel.weights_kind == "path" and os.path.isabs(rel.weights)
    assert parse_backbone("openclip:ViT-B-32@laion2b_s34b_b79k").weights_kind == "tag"
    assert parse_backbone("tiny-random") == BackboneSpec("tiny-random")
    for s in ("tiny-random", "openclip:ViT-B-32@random", DEFAULT_BACKBONE):
        assert str(parse_backbone(s)) == s


def test_resolve_backbone(monkeypatch):
    monkeypatch.delenv("MARVL_BACKBONE", raising=False)
    assert resolve_backbone(None) == DEFAULT_BACKBONE == "openclip:ViT-B-32@laion2b_s34b_b79k"
    monkeypatch.setenv("MARVL_BACKBONE", "tiny-random")
    assert resolve_backbone(None) == "tiny-random" and parse_backbone(None).kind == "tiny-random"
    assert resolve_backbone(" openclip:ViT-B-32@random ") == "openclip:ViT-B-32@random"


def test_unknown_kind_lists_forms_closest_first():
    with pytest.raises(BackboneError) as ei:
        parse_backbone("tiny-randm")
    msg = str(ei.value)
    assert "'tiny-randm'" in msg and "valid forms" in msg and "openclip:<arch>@<pretrained-tag>" in msg
    assert msg.split("valid forms:\n")[1].lstrip().startswith("tiny-random")
    assert isinstance(ei.value, ValueError)


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        ("openclip:ViT-B-32", "expected 'openclip:<arch>@"),
        ("openclip:@random", "expected 'openclip:<arch>@"),
        ("openclip:ViT-B-32@", "expected 'openclip:<arch>@"),
        ("tiny-random:foo", "takes no argument"),
        ("ViT-B-32@openai", "did you mean 'openclip:ViT-B-32@openai'"),
        ("", "empty"),
    ],
)
def test_malformed_specs(bad, needle):
    with pytest.raises(BackboneError, match="valid forms") as ei:
        parse_backbone(bad)
    assert needle in str(ei.value) and repr(bad.strip()) in str(ei.value)


class HashEncoder(Encoder):
    """Torch-free encoder: shows the base class alone gives caching, chunking and normalisation."""

    def __init__(self, **kw):
        super().__init__(spec="hash", embed_dim=8, **kw)
        self.image_batches: list[int] = []

    def _encode_image_batch(self, images):
        self.image_batches.append(len(images))
        return images.reshape(len(images), -1)[:, :8].astype(np.float32) + 1.0

    def _encode_text_batch(self, texts):
        return np.array([[len(t), *map(ord, t[:7].ljust(7))] for t in texts], np.float32)


@pytest.fixture
def plugin_kind():
    register_backbone_kind("hash-test", lambda parsed, **kw: HashEncoder(**kw), forms=("hash-test:<name>",))
    yield "hash-test"
    del spec_mod._KINDS["hash-test"]
    clear_encoder_cache()


def test_register_backbone_kind_plugs_in(plugin_kind):
    assert parse_backbone("hash-test:abc") == BackboneSpec("hash-test", None, "abc")
    with pytest.raises(BackboneError, match="needs an argument"):
        parse_backbone("hash-test")
    with pytest.raises(BackboneError) as ei:
        parse_backbone("hash-tst:abc")
    assert "hash-test:<name>" in str(ei.value).split("valid forms:\n")[1].splitlines()[0]
    enc = get_encoder("hash-test:abc", device="cpu")
    assert isinstance(enc, HashEncoder) and get_encoder("hash-test:abc", device="cpu") is enc
    with pytest.raises(ValueError, match="already registered"):
        register_backbone_kind("hash-test", lambda parsed, **kw: None)


def test_base_chunks_and_caches_without_torch():
    enc = HashEncoder(max_batch=3)
    out = enc.encode_images(frames(7, 4, 4))
    assert enc.image_batches == [3, 3, 1] and out.shape == (7, 8) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)
    texts = [f"t{i}" for i in range(5)]
    enc.encode_texts(texts + texts[:2])
    assert enc.text_cache_info().tower_calls == 2  # 5 unique texts, 3 per call


# -- tiny-random --------------------------------------------------------------------------------
def test_tiny_shape_norm_distinct(tiny):
    emb = tiny.encode_images(frames(5))
    assert emb.shape == (5, 64) and emb.dtype == np.float32 and tiny.embed_dim == 64
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert np.abs(emb[:, None] - emb[None]).sum(-1)[~np.eye(5, dtype=bool)].min() > 1e-3
    txt = tiny.encode_texts(["open the drawer", "close the drawer"])
    assert txt.shape == (2, 64) and not np.allclose(txt[0], txt[1])
    np.testing.assert_allclose(np.linalg.norm(txt, axis=1), 1.0, atol=1e-5)


def test_tiny_batch_equals_singles_and_chunks(tiny):
    x = frames(6, 64, 64, seed=1)
    batch = tiny.encode_images(x)
    singles = np.stack([tiny.encode_image(f) for f in x])
    np.testing.assert_allclose(batch, singles, atol=1e-5)
    assert tiny.encode_images(x[0]).shape == (1, 64)
    old, tiny.max_batch = tiny.max_batch, 4
    try:
        np.testing.assert_allclose(tiny.encode_images(x), batch, atol=1e-5)
    finally:
        tiny.max_batch = old


def test_tiny_rejects_bad_frames(tiny):
    with pytest.raises(TypeError, match="uint8"):
        tiny.encode_images(np.zeros((2, 64, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        tiny.encode_images(np.zeros((2, 64, 64, 4), np.uint8))
    assert tiny.encode_images(np.zeros((0, 64, 64, 3), np.uint8)).shape == (0, 64)


def test_tiny_deterministic_and_leaves_global_rng(tiny):
    import torch

    from marvl_envs.encoders.tiny import TinyRandomEncoder

    state = torch.get_rng_state()
    other = TinyRandomEncoder()
    assert torch.equal(state, torch.get_rng_state())
    x = frames(3, seed=2)
    np.testing.assert_array_equal(other.encode_images(x), tiny.encode_images(x))
    np.testing.assert_array_equal(other.encode_texts(["a robot arm"]), tiny.encode_texts(["a robot arm"]))


def test_tiny_arch_is_the_shipped_config(tiny):
    """marvl-tiny is open_clip's reading of the package-data JSON (no copy of it in the code)."""
    import json

    import open_clip

    from marvl_envs.encoders import openclip as oc
    from marvl_envs.encoders.tiny import TINY_ARCH

    path = oc.MODEL_CONFIGS_DIR / f"{TINY_ARCH}.json"
    assert open_clip.get_model_config(TINY_ARCH) == json.loads(path.read_text())
    assert tiny.embed_dim == json.loads(path.read_text())["embed_dim"] == 64


def test_tiny_identical_across_processes(tiny):
    code = (
        "import numpy as np, sys; from marvl_envs.encoders.tiny import TinyRandomEncoder as T;"
        "x = np.random.default_rng(3).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8);"
        "e = T(); np.save(sys.argv[1], np.concatenate([e.encode_images(x), e.encode_texts(['push the puck'])]))"
    )
    out = Path(os.environ.get("TMPDIR", "/tmp")) / f"marvl_tiny_{os.getpid()}.npy"
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    theirs = np.load(out)
    out.unlink()
    x = np.random.default_rng(3).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    mine = np.concatenate([tiny.encode_images(x), tiny.encode_texts(["push the puck"])])
    np.testing.assert_allclose(mine, theirs, atol=1e-6)


def test_tiny_uses_open_clip_eval_transform(tiny):
    import open_clip
    import torch
    from PIL import Image

    ref = open_clip.image_transform(64, is_train=False)
    f = frames(1, 120, 160)[0]
    assert torch.allclose(tiny.preprocess(Image.fromarray(f)), ref(Image.fromarray(f)))


def test_text_cache_skips_tower(tiny):
    tiny.clear_text_cache()
    before = tiny.text_cache_info()
    a = tiny.encode_texts(["pick the cube", "place the cube", "pick the cube"])
    mid = tiny.text_cache_info()
    assert mid.tower_calls == before.tower_calls + 1 and mid.size == 2
    b = tiny.encode_texts(["place the cube", "pick the cube"])
    after = tiny.text_cache_info()
    assert after.tower_calls == mid.tower_calls and after.hits == mid.hits + 2
    np.testing.assert_array_equal(a[[1, 0]], b)
    np.testing.assert_array_equal(tiny.encode_texts("pick the cube"), a[:1])  # a bare str is one text
    b[:] = 0  # callers get copies: the cache is not corrupted
    np.testing.assert_array_equal(tiny.encode_texts(["pick the cube"]), a[:1])


def test_get_encoder_is_cached_per_spec_device_precision():
    clear_encoder_cache()
    results = []
    threads = [
        threading.Thread(target=lambda: results.append(get_encoder("tiny-random", device="cpu"))) for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r is results[0] for r in results) and results[0].spec == "tiny-random"
    assert get_encoder(" tiny-random ", device="cpu") is results[0]
    bf16 = get_encoder("tiny-random", device="cpu", precision="bf16")
    assert bf16 is not results[0] and bf16.precision == "bf16"


# -- precision ----------------------------------------------------------------------------------
def test_bf16_close_to_fp32(tiny):
    from marvl_envs.encoders.tiny import TinyRandomEncoder

    half = TinyRandomEncoder(precision="bf16")
    x = frames(4, seed=4)
    cos = (half.encode_images(x) * tiny.encode_images(x)).sum(1)
    texts = ["open the door", "turn the faucet"]
    cos_t = (half.encode_texts(texts) * tiny.encode_texts(texts)).sum(1)
    assert cos.min() > 0.98 and cos_t.min() > 0.98, (cos, cos_t)


def test_precision_errors(monkeypatch):
    with pytest.raises(BackboneError, match=r"fp16.*CUDA"):
        get_encoder("tiny-random", device="cpu", precision="fp16")
    with pytest.raises(BackboneError, match="unknown precision"):
        get_encoder("tiny-random", device="cpu", precision="fp8")
    monkeypatch.setenv("MARVL_PRECISION", "half")
    with pytest.raises(BackboneError, match="MARVL_PRECISION"):
        get_encoder("tiny-random", device="cpu")
    monkeypatch.setenv("MARVL_PRECISION", "bf16")
    assert get_encoder("tiny-random", device="cpu").precision == "bf16"


# -- openclip -----------------------------------------------------------------------------------
def test_openclip_random_vit_b32_encodes_224_frame():
    enc = get_encoder("openclip:ViT-B-32@random", device="cpu")
    assert enc.embed_dim == 512
    emb = enc.encode_images(frames(1, 224, 224))
    assert emb.shape == (1, 512)
    np.testing.assert_allclose(np.linalg.norm(emb), 1.0, atol=1e-5)


def test_pretrained_tag_offline_fails_fast(offline_hub):
    t0 = time.monotonic()
    with pytest.raises(BackboneUnavailable) as ei:
        get_encoder("openclip:ViT-B-32@laion2b_s34b_b79k", device="cpu")
    assert time.monotonic() - t0 < 60  # hang guard (takes ~0.1 s once open_clip is imported)
    msg = str(ei.value)
    for needle in ("ViT-B-32@laion2b_s34b_b79k", "HF_HOME", "open_clip_pytorch_model.bin", "'mini'", "tiny-random"):
        assert needle in msg, needle


def test_pretrained_tag_hf_hub_offline_skips_probe(offline_hub, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(BackboneUnavailable, match="HF_HUB_OFFLINE"):
        get_encoder("openclip:ViT-B-32@laion2b_s34b_b79k", device="cpu")


def test_unknown_arch_and_tag_list_valid_ones():
    with pytest.raises(BackboneError, match=r"unknown open_clip arch 'ViT-B-33'.*ViT-B-32"):
        get_encoder("openclip:ViT-B-33@random", device="cpu")
    with pytest.raises(BackboneError, match=r"unknown pretrained tag 'laion2b_s34b_b79x'.*laion2b_s34b_b79k"):
        get_encoder("openclip:ViT-B-32@laion2b_s34b_b79x", device="cpu")


def test_missing_weights_file_names_path(tmp_path):
    path = tmp_path / "nope" / "open_clip_pytorch_model.bin"
    with pytest.raises(BackboneUnavailable, match="not found") as ei:
        get_encoder(f"openclip:ViT-B-32@{path}", device="cpu")
    assert str(path) in str(ei.value)


def test_weights_file_round_trip(tiny, tmp_path):
    import torch

    path = tmp_path / "tiny.pt"  # marvl-tiny is a registered open_clip arch, so any saved copy loads
    torch.save(tiny.model.state_dict(), path)
    loaded = get_encoder(f"openclip:marvl-tiny@{path}", device="cpu")
    x = frames(2, seed=5)
    np.testing.assert_allclose(loaded.encode_images(x), tiny.encode_images(x), atol=1e-6)
    np.testing.assert_allclose(loaded.encode_texts(["a"]), tiny.encode_texts(["a"]), atol=1e-6)
    bad = tmp_path / "garbage.bin"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(BackboneError, match="could not load") as ei:
        get_encoder(f"openclip:marvl-tiny@{bad}", device="cpu")
    assert str(bad) in str(ei.value)


def test_cached_tag_loads_with_no_network(tiny, offline_hub, monkeypatch):
    """A tag whose weights sit in the HF cache loads offline (endpoint unreachable, no probe needed)."""
    import open_clip.pretrained as pre
    import torch

    monkeypatch.setitem(pre._PRETRAINED, "marvl-tiny", {"cachetest": pre._pcfg(hf_hub="marvl/tiny-test/")})
    snap = offline_hub / "models--marvl--tiny-test" / "snapshots" / ("0" * 40)
    snap.mkdir(parents=True)
    (snap.parents[1] / "refs").mkdir()
    (snap.parents[1] / "refs" / "main").write_text("0" * 40)
    torch.save(tiny.model.state_dict(), snap / "open_clip_pytorch_model.bin")
    enc = get_encoder("openclip:marvl-tiny@cachetest", device="cpu")
    x = frames(2, seed=6)
    np.testing.assert_allclose(enc.encode_images(x), tiny.encode_images(x), atol=1e-6)


def test_docstring_examples():
    import marvl_envs.encoders as pkg

    for mod in (pkg, spec_mod):
        res = doctest.testmod(mod, extraglobs={"np": np})
        assert res.failed == 0 and res.attempted > 0


def test_resizing_a_frozen_frame_neither_warns_nor_shares_its_memory():
    import warnings

    from marvl_envs.encoders.resize import resize_uint8

    frame = np.random.default_rng(0).integers(0, 255, (1, 64, 64, 3), dtype=np.uint8)
    frame.flags.writeable = False  # as the cached goal images are
    before = frame.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "not writable" UserWarning would fail here
        same, smaller = resize_uint8(frame, 64), resize_uint8(frame, 32)
    assert smaller.shape == (1, 3, 32, 32)
    assert np.array_equal(same.permute(0, 2, 3, 1).numpy(), frame)
    same += 1  # a caller's in-place change must not reach the frozen frame
    assert np.array_equal(frame, before)
