"""``finetuned:<dir>``: a backbone whose image tower is the scene encoder E_s of a ``marvl finetune`` run.

The folder holds ``model.safetensors`` (E_s, E_v and the decoder) and ``config.json`` (written last, so
its presence means the run finished; it records the base backbone and the weights' sha256). Texts go
through the base backbone's own, unchanged text tower; images through E_s, preprocessed exactly as in
training. Reward settings: the registry's ``by_backbone`` entry of the base backbone applies (see
``reward_key``), e.g. ``mini``'s stage threshold for a fine-tuned ``mini``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .base import BackboneError, BackboneUnavailable, Encoder
from .spec import BackboneSpec, get_encoder, register_backbone_kind

FORMAT = "marvl-finetuned"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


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
    if config.get("format") != FORMAT:
        raise BackboneError(f"{what}: {cfg_path} is not a `marvl finetune` config (format {config.get('format')!r})")
    if not weights.is_file():
        raise BackboneUnavailable(f"{what}: {weights} is missing; re-run `marvl finetune ... --overwrite`")
    from .mini import file_sha256

    if file_sha256(weights) != config.get("weights_sha256"):
        raise BackboneError(f"{what}: {weights} does not match the sha256 in {cfg_path} (corrupt or replaced)")
    return config


class FinetunedEncoder(Encoder):
    """E_s for images, the base backbone's text tower for texts."""

    def __init__(self, folder: str, *, device: str = "cpu", precision: str = "fp32", spec: str | None = None) -> None:
        import torch
        from safetensors.torch import load_file

        from marvl_envs.finetune.towers import frames_to_input, image_tower

        path = Path(folder).expanduser().resolve()
        config = read_finetuned_dir(path)
        base = get_encoder(config["base_backbone"], device=device, precision=precision)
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
        self.input_size = info.input_size
        self._torch, self._to_input = torch, frames_to_input
        self._dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[self.precision]

    @property
    def reward_key(self) -> str:
        """The spec whose registry ``by_backbone`` reward settings apply: the base backbone's."""
        return self.base.spec

    def _encode_image_batch(self, images: np.ndarray) -> np.ndarray:
        torch = self._torch
        x = self._to_input(images, self.input_size).to(self.device)
        dev = "cuda" if self.device.startswith("cuda") else "cpu"
        with torch.inference_mode(), torch.autocast(dev, dtype=self._dtype or torch.bfloat16,
                                                    enabled=self._dtype is not None):  # fmt: skip
            feats = self.tower(x)
        return feats.float().cpu().numpy()

    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        return self.base._encode_text_batch(texts)


def build_finetuned_encoder(parsed: BackboneSpec, *, device: str, precision: str) -> FinetunedEncoder:
    assert parsed.weights is not None
    return FinetunedEncoder(parsed.weights, device=device, precision=precision, spec=str(parsed))


register_backbone_kind(
    "finetuned",
    build_finetuned_encoder,
    forms=("finetuned:<dir>  (the scene encoder of a `marvl finetune` run, with its base backbone's text tower)",),
)
