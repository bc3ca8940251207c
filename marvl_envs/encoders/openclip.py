"""OpenCLIP backbones: ``openclip:<arch>@<tag | path | random>`` (imports torch + open_clip).

A pretrained tag is loaded from the local Hugging Face cache with no network at all; when it is
not cached we probe the hub once (~3 s timeout) and fail fast with :class:`BackboneUnavailable`
instead of letting huggingface_hub retry for minutes.

``runtime="openvino"`` (or env ``MARVL_RUNTIME=openvino``) runs the image tower through OpenVINO on
the CPU instead of torch: same fp32 embeddings (cosine 1.000000), about 2x faster at batch 8 on the
2-core AVX2 CPU measured in ``bench/bench_encoder_runtimes.py``; the text tower stays in torch.
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import logging
import os
import shutil
import tempfile
import threading
import urllib.error
import urllib.request
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import open_clip
import torch
from PIL import Image

from marvl_envs.paths import cache_dir

from .base import ENV_RUNTIME, BackboneError, BackboneUnavailable, check_runtime
from .spec import BackboneSpec
from .torch_base import TorchEncoder

PROBE_TIMEOUT_S = 3.0
RANDOM_SEED = 0  # "@random" weights are seeded so every process builds the same model
# Our own open_clip archs (marvl-tiny), one JSON each, named after the arch: open_clip's format, shipped as package data
MODEL_CONFIGS_DIR = Path(__file__).resolve().parent / "model_configs"
_CONFIGS_LOCK = threading.Lock()
_configs_added = False

_FIXES = (
    "to fix, either:\n"
    "  (1) run once on a machine with network access to fill the Hugging Face cache "
    "(~/.cache/huggingface, or $HF_HOME), then copy that cache here;\n"
    "  (2) point at a local weights file: openclip:{arch}@/path/to/open_clip_pytorch_model.bin;\n"
    "  (3) use the offline backbone 'mini' (or 'tiny-random' for tests), e.g. MARVL_BACKBONE=mini"
)


def _visual_size(model: torch.nn.Module) -> int:
    side = getattr(getattr(model, "visual", None), "image_size", None)  # an int or (h, w) in open_clip
    if not side:
        raise BackboneError("runtime 'openvino' needs the model's image tower input size (model.visual.image_size)")
    return int(side[0] if isinstance(side, (tuple, list)) else side)


def _cache_root() -> str:
    return str(cache_dir())


def _error_gist(exc: BaseException) -> str:
    """The last non-empty line of an OpenVINO error (its first lines are the C++ source location)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def _weights_digest(module: torch.nn.Module, *extra: str) -> str:
    """A content hash of ``module``'s parameters and buffers (names, shapes, dtypes, values)."""
    h = hashlib.sha256("|".join(extra).encode())
    for name, t in module.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.view(torch.uint8).numpy().data if t.numel() else b"")
    return h.hexdigest()[:20]


class OpenVinoImageTower:
    """``model.visual`` converted to OpenVINO IR (cached under ``$MARVL_CACHE/openvino``) and compiled for the CPU.

    The IR keeps fp32 weights and the compiled model runs in f32 (no bf16/fp16 hint), with the batch dimension
    left dynamic, on ``torch.get_num_threads()`` threads. Measured ~1.5-2x faster than torch eager at batch 8 on
    a 2-core AVX2 CPU, cosine 1.000000 to it (``bench/bench_encoder_runtimes.py``).
    """

    def __init__(self, visual: torch.nn.Module, *, image_size: int, threads: int | None = None) -> None:
        try:
            import openvino as ov
        except ImportError as e:
            raise BackboneUnavailable(
                "runtime='openvino' needs the package 'openvino', which is not installed: "
                "pip install 'marvl-envs[openvino]' (or use runtime='torch')"
            ) from e
        core = ov.Core()
        config = {
            "INFERENCE_NUM_THREADS": int(threads or torch.get_num_threads()),
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": "f32",
        }
        self._compiled = core.compile_model(self._read_cached_ir(core, visual, image_size, ov), "CPU", config)
        self._request = self._compiled.create_infer_request()
        self._lock = threading.Lock()  # one infer request: calls from several threads take turns

    def _read_cached_ir(self, core: Any, visual: torch.nn.Module, image_size: int, ov: Any) -> Any:
        """The cached IR read back; an unreadable one (truncated, corrupt) is deleted and converted again.

        OpenVINO's own error names no file, so a bad cache entry would otherwise fail every run the same way.
        """
        self.path = self._ir_path(visual, image_size, ov)
        try:
            return core.read_model(self.path)
        except RuntimeError as exc:
            folder = os.path.dirname(self.path)
            warnings.warn(
                f"the cached OpenVINO model {folder} is unreadable ({_error_gist(exc)}); deleting it and "
                "converting the image tower again",
                stacklevel=2,
            )
            shutil.rmtree(folder, ignore_errors=True)
        self.path = self._ir_path(visual, image_size, ov)
        try:
            return core.read_model(self.path)
        except RuntimeError as exc:
            raise BackboneError(
                f"the OpenVINO model converted into {os.path.dirname(self.path)} is unreadable even freshly "
                f"written ({_error_gist(exc)}); delete that folder and retry, or use runtime='torch'"
            ) from exc

    @staticmethod
    def _ir_path(visual: torch.nn.Module, image_size: int, ov: Any) -> str:
        key = _weights_digest(visual, type(visual).__name__, str(image_size), ov.__version__)
        folder = os.path.join(_cache_root(), "openvino", f"visual-{key}")
        path = os.path.join(folder, "visual.xml")
        if os.path.isfile(path) and os.path.isfile(path[:-4] + ".bin"):
            return path
        os.makedirs(os.path.dirname(folder), exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=".visual-", dir=os.path.dirname(folder))
        try:
            example = (torch.zeros(2, 3, image_size, image_size),)
            batch = torch.export.Dim("batch", min=1, max=1 << 16)
            exported = torch.export.export(visual, example, dynamic_shapes=({0: batch},))
            converted = ov.convert_model(exported)
            converted.reshape({0: ov.PartialShape([-1, 3, image_size, image_size])})
            ov.save_model(converted, os.path.join(tmp, "visual.xml"), compress_to_fp16=False)
            try:
                os.rename(tmp, folder)  # atomic: a reader sees the whole IR or none
            except OSError:  # another process got there first; its IR is the same
                if not os.path.isfile(path):
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return path

    def __call__(self, batch: torch.Tensor) -> np.ndarray:
        with self._lock:
            self._request.infer({0: batch.detach().cpu().numpy()})
            return np.array(self._request.get_output_tensor(0).data, dtype=np.float32)


class OpenClipEncoder(TorchEncoder):
    """Wraps an open_clip model with its own eval transform and tokenizer."""

    def __init__(
        self,
        model: torch.nn.Module,
        preprocess: Callable[[Image.Image], torch.Tensor],
        tokenizer: Callable[[list[str]], torch.Tensor],
        *,
        spec: str,
        embed_dim: int,
        device: str = "cpu",
        precision: str = "fp32",
        max_batch: int = 64,
        runtime: str = "torch",
    ) -> None:
        super().__init__(spec=spec, embed_dim=embed_dim, device=device, precision=precision, max_batch=max_batch)
        self.runtime = check_runtime(runtime, self.device, self.precision)
        self.model = model.to(self.device).eval().requires_grad_(False)
        self.preprocess = preprocess
        self.tokenizer = tokenizer
        side = getattr(getattr(model, "visual", None), "image_size", None)  # an int or (h, w) in open_clip
        self.input_size = int(side[0] if isinstance(side, (tuple, list)) else side) if side else None
        self._image_tower: OpenVinoImageTower | None = None
        if self.runtime == "openvino":
            side = self.input_size or _visual_size(model)
            self._image_tower = OpenVinoImageTower(model.visual, image_size=side)  # type: ignore[arg-type]

    def preprocess_images(self, images: np.ndarray) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float (N, 3, S, S) exactly as open_clip's eval transform does it.

        A torch batched resize was measured *slower* than PIL on CPU here (bench/bench_encoder.py),
        and PIL is the transform the weights were trained with, so we keep it.
        """
        return torch.stack([self.preprocess(Image.fromarray(np.ascontiguousarray(f))) for f in images])

    def _encode_image_batch(self, images: np.ndarray) -> np.ndarray:
        if self._image_tower is not None:
            return self._image_tower(self.preprocess_images(images))
        return self._features(self.model.encode_image, self.preprocess_images(images))  # type: ignore[arg-type]

    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        return self._features(self.model.encode_text, self.tokenizer(texts))  # type: ignore[arg-type]


def _closest(word: str, options: list[str], n: int = 8) -> str:
    best = difflib.get_close_matches(word, options, n=n, cutoff=0.0)
    more = f", ... ({len(options)} in all)" if len(options) > n else ""
    return ", ".join(best) + more


def add_model_configs() -> None:
    """Register the archs of :data:`MODEL_CONFIGS_DIR` with open_clip, once per process (thread-safe)."""
    global _configs_added
    with _CONFIGS_LOCK:
        if not _configs_added:
            # open_clip keeps the folder and re-reads it whenever its registry is rescanned
            open_clip.add_model_config(MODEL_CONFIGS_DIR)
            _configs_added = True


def _check_arch(arch: str) -> None:
    add_model_configs()  # our own archs (marvl-tiny) are valid everywhere
    models = open_clip.list_models()
    if arch not in models:
        raise BackboneError(f"unknown open_clip arch {arch!r}; closest: {_closest(arch, models)}")


def _hub_cache_dir() -> str:
    # Read at call time (huggingface_hub reads HF_HOME only once, at its import).
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(var):
            return os.path.expanduser(os.environ[var])
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME") or "~/.cache", "huggingface")
    return os.path.join(os.path.expanduser(home), "hub")


def _hub_files(hf_hub: str) -> tuple[str, list[str]]:
    """open_clip's ``org/repo/filename`` -> (repo id, files in the order open_clip tries them)."""
    from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

    repo_id, filename = os.path.split(hf_hub)
    filename = filename or HF_WEIGHTS_NAME
    if filename == HF_WEIGHTS_NAME:
        return repo_id, [HF_SAFE_WEIGHTS_NAME, filename]
    if filename.endswith((".bin", ".pth")):
        return repo_id, [filename[:-4] + ".safetensors", filename]
    return repo_id, [filename]


def _cached_weights(cfg: dict[str, Any]) -> str | None:
    if cfg.get("hf_hub"):
        from huggingface_hub import try_to_load_from_cache

        repo_id, files = _hub_files(cfg["hf_hub"])
        for name in files:
            hit = try_to_load_from_cache(repo_id, name, cache_dir=_hub_cache_dir())
            if isinstance(hit, str) and os.path.isfile(hit):
                return hit
        return None
    url = cfg.get("url", "")  # url-only tags: open_clip caches them in ~/.cache/clip
    path = os.path.join(os.path.expanduser("~/.cache/clip"), os.path.basename(url))
    return path if url and os.path.isfile(path) else None


def _reachable(url: str, timeout: float = PROBE_TIMEOUT_S) -> bool:
    """True if an HTTP server answers at ``url`` within ``timeout`` (any status counts)."""
    result: list[bool] = []

    def probe() -> None:
        try:
            urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=timeout).close()
            result.append(True)
        except urllib.error.HTTPError:
            result.append(True)  # the server (not a proxy or resolver) answered
        except Exception:
            result.append(False)

    # A thread bounds the whole probe: DNS lookups ignore socket timeouts.
    t = threading.Thread(target=probe, daemon=True)
    t.start()
    t.join(timeout + 0.5)
    return bool(result and result[0])


def _hub_offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def _create(arch: str, pretrained: str | None, device: str, **kw: Any) -> tuple[torch.nn.Module, Callable]:
    model, _, preprocess = open_clip.create_model_and_transforms(arch, pretrained=pretrained, device=device, **kw)
    return model, preprocess


@contextlib.contextmanager
def _quiet_open_clip() -> Any:
    log = logging.getLogger("open_clip.factory")
    old = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(old)


def _load_tag(arch: str, tag: str, device: str) -> tuple[torch.nn.Module, Callable]:
    cfg = open_clip.get_pretrained_cfg(arch, tag)
    if not cfg:
        tags = open_clip.list_pretrained_tags_by_model(arch) or ["(none: use a weights file or 'random')"]
        raise BackboneError(f"unknown pretrained tag {tag!r} for open_clip arch {arch!r}; valid: {_closest(tag, tags)}")
    spec = f"openclip:{arch}@{tag}"
    path = _cached_weights(cfg)
    if path is not None:
        # Load the cached file directly (no hub call at all) with the tag's preprocessing, as open_clip would.
        if cfg.get("quick_gelu", False) != open_clip.get_model_config(arch).get("quick_gelu", False):
            warnings.warn(f"{spec}: tag was trained with quick_gelu={cfg.get('quick_gelu')}", stacklevel=3)
        pp = {f"image_{k}": cfg.get(k) for k in ("mean", "std", "interpolation", "resize_mode")}
        return _create(arch, path, device, **pp)
    where = "the Hugging Face cache " + _hub_cache_dir() if cfg.get("hf_hub") else "~/.cache/clip"
    endpoint = os.environ.get("HF_ENDPOINT", "https://huggingface.co") if cfg.get("hf_hub") else cfg["url"]
    if _hub_offline() or not _reachable(endpoint):
        why = "HF_HUB_OFFLINE is set" if _hub_offline() else f"{endpoint} is unreachable"
        raise BackboneUnavailable(
            f"{spec}: weights are not in {where} and {why}.\n" + _FIXES.format(arch=arch)
        ) from None
    try:
        return _create(arch, tag, device, cache_dir=_hub_cache_dir() if cfg.get("hf_hub") else None)
    except Exception as e:  # reachable but the download failed (proxy, auth, rate limit, disk)
        raise BackboneUnavailable(f"{spec}: download failed: {e}\n" + _FIXES.format(arch=arch)) from e


def load_openclip(
    arch: str, weights: str, *, seed: int = RANDOM_SEED
) -> tuple[torch.nn.Module, Callable, Callable, int]:
    """Build (model on CPU, eval transform, tokenizer, embed_dim) for ``arch`` with ``weights``."""
    _check_arch(arch)
    kind = BackboneSpec("openclip", arch, weights).weights_kind
    # Init runs under a forked, seeded CPU RNG: "@random" is identical in every process, and the
    # caller's global RNG (RL seeding) is untouched whatever the weights.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if kind == "random":
            with _quiet_open_clip():  # its "initialized randomly" warning is what we asked for
                model, preprocess = _create(arch, None, "cpu", pretrained_text=False)
        elif kind == "path":
            path = os.path.abspath(os.path.expanduser(weights))
            if not os.path.isfile(path):
                raise BackboneUnavailable(f"openclip:{arch}@{weights}: weights file not found: {path}")
            try:
                model, preprocess = _create(arch, path, "cpu")
            except Exception as e:
                raise BackboneError(f"openclip:{arch}: could not load weights file {path}: {e}") from e
        else:
            model, preprocess = _load_tag(arch, weights, "cpu")
    embed_dim = int(open_clip.get_model_config(arch)["embed_dim"])
    return model, preprocess, open_clip.get_tokenizer(arch), embed_dim


def build_openclip_encoder(
    parsed: BackboneSpec, *, device: str, precision: str, runtime: str | None = None
) -> OpenClipEncoder:
    """Factory for the ``openclip`` kind (see :func:`marvl_envs.encoders.get_encoder`).

    ``runtime``: ``torch`` (default) or ``openvino``; None reads env ``MARVL_RUNTIME``.
    """
    assert parsed.arch is not None and parsed.weights is not None
    from_env = runtime is None
    runtime = runtime or os.environ.get(ENV_RUNTIME, "").strip() or "torch"
    try:
        check_runtime(runtime, device, precision)  # before the weights load: a bad value fails fast
    except BackboneError as e:
        raise BackboneError(f"{e}{f' (from env {ENV_RUNTIME})' if from_env else ''}") from None
    model, preprocess, tokenizer, dim = load_openclip(parsed.arch, parsed.weights)
    return OpenClipEncoder(
        model,
        preprocess,
        tokenizer,
        spec=str(parsed),
        embed_dim=dim,
        device=device,
        precision=precision,
        runtime=runtime,
    )


__all__ = [
    "MODEL_CONFIGS_DIR",
    "PROBE_TIMEOUT_S",
    "RANDOM_SEED",
    "OpenClipEncoder",
    "OpenVinoImageTower",
    "add_model_configs",
    "build_openclip_encoder",
    "load_openclip",
]
