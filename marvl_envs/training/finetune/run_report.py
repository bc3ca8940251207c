"""``marvl finetune --report``: embeds a multi-view data set with the base backbone and with the fine-tuned
scene encoder, and writes the evidence (:mod:`marvl_envs.training.finetune.report`): t-SNE before/after, the
text-image similarity matrices, silhouettes by task vs by view, and decoder reconstructions.

Use a data set collected with another ``--seed`` than the training one (``--data``) to measure on scenes
and views the fine-tune never saw; by default the training data is used and the report says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from marvl_envs.encoders import get_encoder
from marvl_envs.encoders.image_towers import frames_to_input, image_tower

from .collect import MultiView, load_multiview
from .model import Decoder, DecoderConfig, SceneViewModel
from .report import write_report

RECON_COLUMNS = 6


def load_model(run_dir: str | Path, device: str = "cpu") -> tuple[SceneViewModel, int, dict[str, Any]]:
    """(E_s + E_v + D with the run's weights, the towers' input size, the run's config)."""
    from safetensors.torch import load_file

    from marvl_envs.encoders.finetuned import WEIGHTS_FILE, read_finetuned_dir

    folder = Path(run_dir).expanduser().resolve()
    config = read_finetuned_dir(folder)
    base = get_encoder(config["base_backbone"], device=device)
    scene, info = image_tower(base)
    view, _ = image_tower(base)
    model = SceneViewModel(scene, view, Decoder(DecoderConfig.from_json(config["decoder"])))
    model.load_state_dict(load_file(str(folder / WEIGHTS_FILE)), strict=True)
    return model.to(device).eval(), info.input_size, config


def embed(tower: torch.nn.Module, images: np.ndarray, size: int, batch: int = 64) -> np.ndarray:
    """L2-normalised embeddings of uint8 frames through ``tower``."""
    device = next(tower.parameters()).device
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            out.append(tower(frames_to_input(images[i : i + batch], size).to(device)).float().cpu())
    return torch.nn.functional.normalize(torch.cat(out), dim=-1).numpy()


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    return (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


def reconstructions(model: SceneViewModel, data: MultiView, size: int, k: int = RECON_COLUMNS) -> dict[str, np.ndarray]:
    """Rows of the reconstruction figure for ``k`` anchors o(i, m) of different tasks."""
    rng = np.random.default_rng(0)
    index = {(int(s), int(v)): i for i, (s, v) in enumerate(zip(data.scene, data.view, strict=True))}
    anchors: list[tuple[int, int, int]] = []
    for t in range(len(data.task_names)):
        for a in rng.permutation(np.flatnonzero(data.task == t)):
            s, v = int(data.scene[a]), int(data.view[a])
            others_n = [vv for (ss, vv) in index if ss == s and vv != v]
            others_j = [ss for (ss, vv) in index if vv == v and ss != s and data.task[index[(ss, vv)]] != t]
            if others_n and others_j:
                anchors.append((int(a), index[(s, others_n[0])], index[(others_j[0], v)]))
                break
        if len(anchors) == k:
            break
    if not anchors:
        return {}
    a, p, q = (np.array(x) for x in zip(*anchors, strict=True))
    x = {name: frames_to_input(data.images[idx], size) for name, idx in (("a", a), ("p", p), ("q", q))}
    with torch.inference_mode():
        (zs_a, zv_a), (zs_p, _), (_, zv_q) = (model.encode(x[n]) for n in ("a", "p", "q"))
        norm = torch.nn.functional.normalize
        zs_a, zv_a, zs_p, zv_q = norm(zs_a, dim=-1), norm(zv_a, dim=-1), norm(zs_p, dim=-1), norm(zv_q, dim=-1)
        rows = {
            "input o(i,m)": x["a"], "D(z_s, z_v) of o(i,m)": model.decoder(zs_a, zv_a),
            "o(i,n): same scene, other view": x["p"], "o(j,m): other scene, same view": x["q"],
            "D(z_s of o(i,n), z_v of o(j,m))": model.decoder(zs_p, zv_q),
        }  # fmt: skip
    return {name: _to_uint8(t) for name, t in rows.items()}


def write_finetune_report(run_dir: str | Path, data_dir: str | Path | None = None, out_dir: str | Path | None = None,
                          device: str = "cpu") -> dict[str, Any]:  # fmt: skip
    """Embed ``data_dir`` (default: the run's training data) before and after; write the report to
    ``out_dir`` (default ``<run_dir>/report``); returns the report dict."""
    run = Path(run_dir).expanduser().resolve()
    model, size, config = load_model(run, device)
    data_path = Path(data_dir) if data_dir is not None else Path(config["data"]["path"])
    data = load_multiview(data_path)
    base = get_encoder(config["base_backbone"], device=device)
    original, _ = image_tower(base)  # "before" goes through the same preprocessing as "after"
    before, after = embed(original.to(device).eval(), data.images, size), embed(model.scene, data.images, size)
    texts = base.encode_texts(data.instructions)  # the text tower is not fine-tuned: one set for both
    meta = {
        "run": str(run), "base_backbone": config["base_backbone"], "data": str(data_path.resolve()),
        "data_is_training_data": data_path.resolve() == Path(config["data"]["path"]).resolve(),
        "perceptual": config.get("perceptual", {}).get("used"),
    }  # fmt: skip
    return write_report(
        Path(out_dir) if out_dir is not None else run / "report", before=before, after=after, task=data.task,
        view=data.view, task_names=data.task_names, text_before=texts, text_after=texts,
        reconstructions=reconstructions(model, data, size) or None, meta=meta,
    )  # fmt: skip


__all__ = [
    "RECON_COLUMNS",
    "embed",
    "load_model",
    "reconstructions",
    "write_finetune_report",
]
