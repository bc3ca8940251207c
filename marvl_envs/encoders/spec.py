"""Backbone spec strings, the backbone-kind registry, and the per-process encoder cache.

Forms: ``openclip:<arch>@<pretrained-tag>``, ``openclip:<arch>@<path-to-weights-file>``,
``openclip:<arch>@random``, ``tiny-random``, plus kinds other modules add with
:func:`register_backbone_kind`. A kind ``foo`` not registered yet is looked for in the module
``marvl_envs.encoders.foo`` (or ``_PLUGIN_MODULES``), which registers it on import.
Parsing never imports torch.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from marvl_envs.errors import MarvlInputError

from .base import ENV_RUNTIME, BackboneError, BackboneUnavailable, Encoder, check_precision, check_runtime

DEFAULT_BACKBONE = "openclip:ViT-B-32@laion2b_s34b_b79k"
ENV_BACKBONE = "MARVL_BACKBONE"
ENV_PRECISION = "MARVL_PRECISION"
RUNTIME_KINDS = ("openclip", "tiny-random")  # open_clip image towers: their factories take runtime=
_WEIGHT_SUFFIXES = (".pt", ".bin", ".safetensors", ".pth")


@dataclass(frozen=True)
class BackboneSpec:
    """A parsed spec: ``kind``, and for openclip ``arch`` + ``weights`` (tag, path or ``random``).

    Other kinds with an argument (``finetuned:<dir>``) get it in ``weights``; ``arch`` is None.
    """

    kind: str
    arch: str | None = None
    weights: str | None = None

    @property
    def weights_kind(self) -> str | None:
        """``"random"``, ``"path"``, ``"tag"``, or None when there is no weights part."""
        w = self.weights
        if w is None:
            return None
        if w == "random":
            return "random"
        if "/" in w or os.sep in w or w.startswith("~") or w.lower().endswith(_WEIGHT_SUFFIXES):
            return "path"
        return "tag"

    def __str__(self) -> str:
        if self.arch is not None:
            return f"{self.kind}:{self.arch}@{self.weights}"
        return self.kind if self.weights is None else f"{self.kind}:{self.weights}"


Factory = Callable[..., Encoder]  # factory(parsed: BackboneSpec, *, device: str, precision: str) -> Encoder


@dataclass(frozen=True)
class _Kind:
    factory: Factory
    forms: tuple[str, ...]
    takes_arg: bool
    optional_arg: bool = False  # a form `kind[:<arg>]`: the bare kind is valid too


_KINDS: dict[str, _Kind] = {}
_OWN_MODULES = {"base", "spec", "openclip", "tiny", "torch_base", "mini_tower", "image_towers", "resize"}  # not plugins


def register_backbone_kind(
    kind: str, factory: Factory, *, forms: Sequence[str] | None = None, replace: bool = False
) -> None:
    """Add a backbone kind. ``forms`` are usage strings shown in errors (default: just ``kind``);
    a form ``kind:<...>`` means the kind takes an argument after the colon (``BackboneSpec.weights``).
    """
    kind = kind.strip().lower()
    if not kind or ":" in kind or "@" in kind:
        raise MarvlInputError(f"bad backbone kind name {kind!r}")
    forms = tuple(forms) if forms else (kind,)
    old = _KINDS.get(kind)
    if old is not None and old.factory is not factory and not replace:
        raise MarvlInputError(f"backbone kind {kind!r} is already registered; pass replace=True to override")
    optional = any(f.startswith(kind + "[:") for f in forms)
    _KINDS[kind] = _Kind(factory, forms, optional or any(f.startswith(kind + ":") for f in forms), optional)


def _lazy(module: str, name: str) -> Factory:
    """A factory that imports ``module`` (torch, open_clip) only when a backbone is built."""

    def factory(parsed: BackboneSpec, *, device: str, precision: str, **options: str) -> Encoder:
        try:
            builder = getattr(importlib.import_module(module, __package__), name)
        except ModuleNotFoundError as exc:  # torch / open_clip are optional extras
            raise BackboneUnavailable(
                f"backbone {str(parsed)!r} needs the package {exc.name!r}, which is not installed: "
                "pip install 'marvl-envs[clip]' (torch + open_clip), or choose reward='sparse'/'dense'"
            ) from exc
        return builder(parsed, device=device, precision=precision, **options)

    return factory


register_backbone_kind(
    "openclip",
    _lazy(".openclip", "build_openclip_encoder"),
    forms=(
        "openclip:<arch>@<pretrained-tag>  (e.g. openclip:ViT-B-32@laion2b_s34b_b79k)",
        "openclip:<arch>@<path-to-weights-file>  (e.g. openclip:ViT-B-32@/path/to/open_clip_pytorch_model.bin)",
        "openclip:<arch>@random  (random weights, deterministic)",
    ),
)
register_backbone_kind(
    "tiny-random", _lazy(".tiny", "build_tiny_encoder"), forms=("tiny-random  (small random CLIP for tests, offline)",)
)


# Plugin kinds listed in a bad spec's error even before their module is imported, and where that module is
# (importing it registers the kind); other kinds ``foo`` are found in ``marvl_envs.encoders.foo``.
_PLUGIN_MODULES = {"mini": f"{__package__}.mini", "mini-v2": f"{__package__}.mini"}


def _import_plugin(kind: str, strict: bool) -> None:
    mod = kind.replace("-", "_")
    names = [_PLUGIN_MODULES[kind]] if kind in _PLUGIN_MODULES else []
    if mod.isidentifier() and mod not in _OWN_MODULES and f"{__package__}.{mod}" not in names:
        names.append(f"{__package__}.{mod}")
    for name in names:
        try:
            if importlib.util.find_spec(name) is not None:
                importlib.import_module(name)
        except ImportError as e:  # e.g. the plugin's optional dependencies are not installed
            if strict:
                raise BackboneUnavailable(f"backbone kind {kind!r} lives in {name}, which failed to import: {e}") from e
        if kind in _KINDS:
            return


def _lookup_kind(kind: str) -> _Kind | None:
    if kind not in _KINDS:
        _import_plugin(kind, strict=True)
    return _KINDS.get(kind)


def _valid_forms(near: str = "") -> str:
    for kind in _PLUGIN_MODULES:  # so the list shows plugin kinds that are installed
        if kind not in _KINDS:
            _import_plugin(kind, strict=False)
    kinds = difflib.get_close_matches(near, list(_KINDS), n=len(_KINDS), cutoff=0.0) if near else list(_KINDS)
    kinds += [k for k in _KINDS if k not in kinds]
    return "\n".join(f"  {form}" for k in kinds for form in _KINDS[k].forms)


def _spec_error(spec: object, why: str, near: str = "") -> BackboneError:
    return BackboneError(f"bad backbone spec {spec!r}: {why}\nvalid forms:\n{_valid_forms(near)}")


def resolve_backbone(spec: str | None) -> str:
    """``spec`` stripped; None -> env ``MARVL_BACKBONE`` if set, else :data:`DEFAULT_BACKBONE`."""
    if spec is None:
        spec = os.environ.get(ENV_BACKBONE, "").strip() or DEFAULT_BACKBONE
    if not isinstance(spec, str):
        raise _spec_error(spec, "a backbone spec must be a string")
    return spec.strip()


def parse_backbone(spec: str | BackboneSpec | None) -> BackboneSpec:
    """Parse a spec string (None resolves as in :func:`resolve_backbone`) into a :class:`BackboneSpec`."""
    if isinstance(spec, BackboneSpec):
        return spec
    text = resolve_backbone(spec)
    if not text:
        raise _spec_error(spec, "empty spec")
    kind, sep, rest = text.partition(":")
    kind = kind.strip().lower()
    entry = _lookup_kind(kind)
    if entry is None:
        hint = f" (did you mean 'openclip:{text}'?)" if "@" in text and not sep else ""
        raise _spec_error(text, f"unknown backbone kind {kind!r}{hint}", near=kind)
    if kind == "openclip":
        arch, at, weights = rest.partition("@")
        arch, weights = arch.strip(), weights.strip()
        if not (at and arch and weights):
            raise _spec_error(
                text, "expected 'openclip:<arch>@<pretrained-tag | path-to-weights-file | random>'", near=kind
            )
        if BackboneSpec(kind, arch, weights).weights_kind == "path":
            weights = os.path.abspath(os.path.expanduser(weights))  # one cache key per file
        return BackboneSpec(kind, arch, weights)
    rest = rest.strip()
    if entry.takes_arg and not rest and not entry.optional_arg:
        raise _spec_error(text, f"backbone kind {kind!r} needs an argument after ':'", near=kind)
    if sep and not entry.takes_arg:
        raise _spec_error(text, f"backbone kind {kind!r} takes no argument", near=kind)
    return BackboneSpec(kind, None, rest or None)


def _resolve_device(device: str | None) -> str:
    import torch  # lazy: only get_encoder needs it

    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    device = str(device).strip().lower()
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise BackboneError(f"device {device!r} requested but torch sees no CUDA device; use device='cpu'")
    return device


_CACHE: dict[tuple[str, str, str, str], Encoder] = {}
_CACHE_LOCK = threading.Lock()
_BUILD_LOCKS: dict[tuple[str, str, str, str], threading.Lock] = {}
# the keys this thread is building right now, outermost first: a backbone built from another one
# (finetuned:<dir> -> its base) that leads back to itself would otherwise wait on its own build lock forever
_BUILDING = threading.local()


def get_encoder(
    spec: str | None = None, *, device: str | None = None, precision: str | None = None, runtime: str | None = None
) -> Encoder:
    """The process-wide encoder for ``spec`` (None -> ``MARVL_BACKBONE`` or the default), built once.

    ``device``: default "cuda" if available else "cpu". ``precision``: "fp32" (default, or env
    ``MARVL_PRECISION``), "bf16", or "fp16" (CUDA only); half precisions run under torch.autocast.
    ``runtime``: what runs an ``openclip`` image tower: "torch" (default, or env ``MARVL_RUNTIME``) or
    "openvino" (CPU, fp32; docs/site/performance.md, "Encoders"). Each (spec, device, precision, runtime) is built once.

    Example:
        >>> enc = get_encoder("tiny-random", device="cpu")
        >>> enc.encode_texts(["open the drawer"]).shape
        (1, 64)
        >>> get_encoder("tiny-random", device="cpu") is enc
        True
    """
    parsed = parse_backbone(spec)
    dev = _resolve_device(device)
    # fp32 is the default on every device, so rewards stay comparable across machines.
    wanted = precision if precision is not None else os.environ.get(ENV_PRECISION, "").strip() or "fp32"
    try:
        prec = check_precision(dev, wanted)
    except BackboneError as e:
        src = "" if precision is not None else f" (from env {ENV_PRECISION})"
        raise BackboneError(f"{e}{src}") from None
    rt_source = "" if runtime is not None else f" (from env {ENV_RUNTIME})"
    try:
        rt = check_runtime(runtime or os.environ.get(ENV_RUNTIME, "").strip() or "torch", dev, prec)
    except BackboneError as e:
        raise BackboneError(f"{e}{rt_source}") from None
    if rt != "torch" and parsed.kind not in RUNTIME_KINDS:
        if runtime is not None:
            raise BackboneError(f"runtime {rt!r} is for openclip backbones; {str(parsed)!r} runs in torch only")
        rt = "torch"  # MARVL_RUNTIME names the openclip towers' runtime; other kinds have only torch
    key = (str(parsed), dev, prec, rt)
    with _CACHE_LOCK:
        if key in _CACHE:
            return _CACHE[key]
        build_lock = _BUILD_LOCKS.setdefault(key, threading.Lock())
    building: list[tuple[str, str, str, str]] = _BUILDING.__dict__.setdefault("keys", [])
    if key in building:
        chain = " -> ".join(k[0] for k in [*building[building.index(key) :], key])
        raise BackboneError(
            f"backbone {key[0]!r} is its own base ({chain}): a finetuned:<dir> whose config.json names itself, "
            "or a run that leads back to it, as base_backbone; give that run its real base backbone "
            "(re-run `marvl finetune ... --overwrite`)"
        )
    building.append(key)
    try:
        with build_lock:  # per-key lock: building one backbone does not block lookups of others
            with _CACHE_LOCK:
                if key in _CACHE:
                    return _CACHE[key]
            extra = {"runtime": rt} if parsed.kind in RUNTIME_KINDS else {}
            encoder = _KINDS[parsed.kind].factory(parsed, device=dev, precision=prec, **extra)
            if not isinstance(encoder, Encoder):
                raise TypeError(f"factory for kind {parsed.kind!r} returned {type(encoder).__name__}, not an Encoder")
            with _CACHE_LOCK:
                _CACHE[key] = encoder
    finally:
        building.pop()
    return encoder


def clear_encoder_cache() -> None:
    """Forget all cached encoders (tests; freeing memory)."""
    with _CACHE_LOCK:
        _CACHE.clear()
        _BUILD_LOCKS.clear()


__all__ = [
    "DEFAULT_BACKBONE",
    "ENV_BACKBONE",
    "ENV_PRECISION",
    "RUNTIME_KINDS",
    "BackboneSpec",
    "Factory",
    "clear_encoder_cache",
    "get_encoder",
    "parse_backbone",
    "register_backbone_kind",
    "resolve_backbone",
]
