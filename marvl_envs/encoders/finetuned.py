"""``finetuned:<dir>``: a backbone whose image tower is the scene encoder E_s of a ``marvl finetune`` run.

The folder holds ``model.safetensors`` (E_s, E_v and the decoder) and ``config.json`` (written last, so
its presence means the run finished; it records the base backbone and the weights' sha256, and carries
``config_sha256``, the sha256 of everything else in it, so an edited config is refused like edited
weights). Texts go
through the base backbone's own, unchanged text tower; images through E_s, preprocessed exactly as in
training. Reward settings: the registry's ``by_backbone`` entry of the base backbone applies (see
``reward_key``), e.g. ``mini``'s stage threshold for a fine-tuned ``mini``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.digest import sha256_json

from .base import BackboneError, BackboneUnavailable
from .spec import BackboneSpec, get_encoder, register_backbone_kind
from .torch_base import TorchEncoder

FORMAT = "marvl-finetuned"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CHECKSUM_KEY = "config_sha256"


def config_sha256(config: dict[str, Any]) -> str:
    """sha256 of a run's config without its own checksum entry (canonical JSON: sorted keys, no spaces)."""
    body = {k: v for k, v in config.items() if k != CHECKSUM_KEY}
    return sha256_json(body)


def read_finetuned_dir(folder: Path) -> dict[str, Any]:
    """The config of a finished fine-tune folder, checked (files present, format, weights hash)."""
    what = f"backbone 'finetuned:{folder}'"
    if not folder.is_dir():
        raise BackboneUnavailable(f"{what}: no such folder; write one with `marvl finetune --data DATA --out {folder}`")
    cfg_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    if not cfg_path.is_file():
        hint = " (an interrupted run: re-run the same `marvl finetune` to resume it)" if (
            folder / "checkpoint.pt").is_file() else ""  # fmt: skip
        raise BackboneUnavailable(f"{what}: {cfg_path} is missing, so the fine-tune did not finish{hint}")
    try:
        config = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise BackboneError(f"{what}: {cfg_path} is not valid JSON ({e})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        got = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise BackboneError(f"{what}: {cfg_path} is not a `marvl finetune` config (format {got!r})")
    if CHECKSUM_KEY not in config:
        raise BackboneError(
            f"{what}: {cfg_path} has no {CHECKSUM_KEY} (written by an older `marvl finetune`, or edited); "
            f"re-run `marvl finetune ... --out {folder} --overwrite`"
        )
    if config_sha256(config) != config[CHECKSUM_KEY]:
        raise BackboneError(
            f"{what}: {cfg_path} does not match its {CHECKSUM_KEY} (edited after the run, e.g. its base_backbone); "
            f"restore it or re-run `marvl finetune ... --out {folder} --overwrite`"
        )
    if not weights.is_file():
        raise BackboneUnavailable(f"{what}: {weights} is missing; re-run `marvl finetune ... --overwrite`")
    from .mini import file_sha256

    if file_sha256(weights) != config.get("weights_sha256"):
        raise BackboneError(f"{what}: {weights} does not match the sha256 in {cfg_path} (corrupt or replaced)")
    return config


class FinetunedEncoder(TorchEncoder):
    """E_s for images, the base backbone's text tower for texts."""

    def __init__(self, folder: str, *, device: str = "cpu", precision: str = "fp32", spec: str | None = None) -> None:
        from safetensors.torch import load_file

        from .image_towers import frames_to_input, image_tower

        path = Path(folder).expanduser().resolve()
        config = read_finetuned_dir(path)
        base = get_encoder(_canonical_base(config["base_backbone"]), device=device, precision=precision)
        super().__init__(spec=spec or f"finetuned:{path}", embed_dim=base.embed_dim, device=device, precision=precision)
        self.base, self.config, self.folder = base, config, path
        tower, info = image_tower(base)
        state = load_file(str(path / WEIGHTS_FILE))
        scene = {k.removeprefix("scene."): v for k, v in state.items() if k.startswith("scene.")}
        try:
            tower.load_state_dict(scene, strict=True)
        except RuntimeError as e:
            raise BackboneError(f"finetuned:{path}: its scene encoder does not fit {base.spec!r}: {e}") from None
        self.tower = tower.to(device).eval().requires_grad_(False)
        self.input_size = self._side = int(info.input_size)
        self._to_input = frames_to_input

    @property
    def reward_key(self) -> str:
        """The spec whose registry ``by_backbone`` reward settings apply: the base backbone's own key (the shipped
        ``mini``'s is ``mini-v2``, the table of towers trained on the expert's clock), else its spec."""
        return str(getattr(self.base, "reward_key", self.base.spec))

    @property
    def weights_id(self) -> str:
        """The scene encoder's sha256 (the folder can be fine-tuned again in place), with the base's own id
        when it has one (its text tower embeds the stage texts)."""
        base = self.base.weights_id
        return str(self.config["weights_sha256"]) + (f"+{base}" if base else "")

    def _encode_image_batch(self, images: np.ndarray) -> np.ndarray:
        return self._features(self.tower, self._to_input(images, self._side))

    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        return self.base._encode_text_batch(texts)


def _canonical_base(spec: str) -> str:
    """A ``finetuned:<dir>`` base spelled with its absolute folder, so a chain back to a folder named another
    way (relative, ``~``) meets the same encoder-cache key and get_encoder reports the cycle."""
    kind, sep, rest = str(spec).partition(":")
    if kind.strip().lower() == "finetuned" and sep and rest.strip():
        return f"finetuned:{Path(rest.strip()).expanduser().resolve()}"
    return spec


def build_finetuned_encoder(parsed: BackboneSpec, *, device: str, precision: str) -> FinetunedEncoder:
    assert parsed.weights is not None
    return FinetunedEncoder(parsed.weights, device=device, precision=precision, spec=str(parsed))


register_backbone_kind(
    "finetuned",
    build_finetuned_encoder,
    forms=("finetuned:<dir>  (the scene encoder of a `marvl finetune` run, with its base backbone's text tower)",),
)


__all__ = [
    "CHECKSUM_KEY",
    "CONFIG_FILE",
    "FORMAT",
    "WEIGHTS_FILE",
    "FinetunedEncoder",
    "build_finetuned_encoder",
    "config_sha256",
    "read_finetuned_dir",
]
