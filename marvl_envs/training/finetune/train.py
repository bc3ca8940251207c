"""The three-stage scene-view decomposition fine-tune, with checkpoints that survive interruption.

Schedule (paper Appendix C): stage 1 trains the decoder alone on the reconstruction loss with both
encoders frozen; stage 2 unfreezes the last four transformer blocks (for ``mini``: its last four conv
blocks and head) of E_s and E_v and trains on the full loss with lambda_clip = 0.5; stage 3 ramps
lambda_clip from 0.5 to 1 epoch by epoch. One AdamW (weight decay 0.01) and one cosine schedule with
linear warm-up run across all stages; frozen parameters simply get no gradient. Gradients are
accumulated over 2 batches and clipped to norm 1.0. The encoders stay in eval mode (their frozen
layers' batch-norm statistics must not drift); dropout lives in the decoder.

Resumption: after every epoch the whole training state (weights, optimiser, schedule, history) goes
to ``checkpoint.pt`` atomically. Each epoch's data order and dropout draws come from generators
seeded by (seed, epoch), so a resumed run ends bit-identical to an uninterrupted one (CPU). The
finished run writes ``model.safetensors`` and then ``config.json``; a folder with a config is
complete and loads as ``backbone="finetuned:<dir>"``.
"""

from __future__ import annotations

import copy
import io
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marvl_envs.digest import sha256_bytes
from marvl_envs.encoders import get_encoder
from marvl_envs.encoders.base import Encoder
from marvl_envs.encoders.finetuned import CHECKSUM_KEY, FORMAT, config_sha256
from marvl_envs.encoders.finetuned import CONFIG_FILE as CONFIG
from marvl_envs.encoders.finetuned import WEIGHTS_FILE as WEIGHTS
from marvl_envs.encoders.image_towers import TowerInfo, image_tower
from marvl_envs.encoders.resize import resize_uint8
from marvl_envs.errors import FinetuneError
from marvl_envs.fileio import atomic_write

from .collect import MultiView, load_multiview
from .losses import Batch, LossWeights, Perceptual, compute_losses, loss_items, perceptual_loss
from .model import Decoder, DecoderConfig, SceneViewModel, count_parameters

log = logging.getLogger(__name__)

VERSION = 1
CHECKPOINT = "checkpoint.pt"
HISTORY = "history.json"


@dataclass(frozen=True)
class FinetuneConfig:
    """The paper's fine-tuning table; ``smoke()`` is the CPU test configuration."""

    backbone: str = "openclip:ViT-B-32@laion2b_s34b_b79k"
    epochs: tuple[int, int, int] = (30, 30, 30)
    batch_size: int = 32
    lr: float = 1e-4
    min_lr: float = 1e-6
    warmup_epochs: int = 5
    weight_decay: float = 0.01
    grad_accumulation: int = 2
    max_grad_norm: float = 1.0
    clip_coefficients: tuple[float, float, float] = (0.0, 0.5, 1.0)  # lambda_clip per stage (stage 3 ramps to it)
    seed: int = 0
    perceptual: str = "lpips"  # "lpips" (falls back to 1-SSIM when its weights are missing) or "ssim"
    weights: LossWeights = field(default_factory=LossWeights)

    @staticmethod
    def smoke(backbone: str = "tiny-random") -> FinetuneConfig:
        return FinetuneConfig(backbone=backbone, epochs=(1, 1, 1), batch_size=8, warmup_epochs=0)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["epochs"], d["clip_coefficients"] = list(self.epochs), list(self.clip_coefficients)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> FinetuneConfig:
        d = dict(d)
        d["weights"] = LossWeights(**d.get("weights", {}))
        d["epochs"] = tuple(d["epochs"])
        d["clip_coefficients"] = tuple(d["clip_coefficients"])
        return FinetuneConfig(**d)

    @property
    def total_epochs(self) -> int:
        return sum(self.epochs)

    def stage_of(self, epoch: int) -> tuple[int, int]:
        """(stage 1..3, epoch index within it) of a global epoch index."""
        start = 0
        for s, n in enumerate(self.epochs, 1):
            if epoch < start + n:
                return s, epoch - start
            start += n
        raise ValueError(f"epoch {epoch} is past the last stage")

    def lambda_clip(self, epoch: int) -> float:
        stage, k = self.stage_of(epoch)
        c = self.clip_coefficients
        if stage < 3:
            return c[stage - 1]
        return c[1] + (c[2] - c[1]) * (k + 1) / self.epochs[2]  # stage 3: progressively up to c[2]


# --- data ------------------------------------------------------------------------------------------------------
class TripletSampler:
    """Per anchor o(i, m): o(i, n) with n != m drawn from scene i's views, o(j, m) with j != i drawn from the
    scenes seen from view m. Epoch order and draws come from ``default_rng([seed, epoch])``."""

    def __init__(self, data: MultiView, seed: int) -> None:
        self.data, self.seed = data, seed
        self.index = {(int(s), int(v)): i for i, (s, v) in enumerate(zip(data.scene, data.view, strict=True))}
        self.views_of: dict[int, list[int]] = {}
        self.scenes_of: dict[int, list[int]] = {}
        for s, v in self.index:
            self.views_of.setdefault(s, []).append(v)
            self.scenes_of.setdefault(v, []).append(s)
        self.anchors = [i for i, (s, v) in enumerate(self.index) if len(self.views_of[s]) > 1
                        and len(self.scenes_of[v]) > 1]  # fmt: skip
        if not self.anchors:
            raise FinetuneError(
                f"{data.path}: no image has both another view of its scene and another scene in its view; "
                "collect at least 2 scenes x 2 views (`marvl collect --images 4 --views 2` at the very least)"
            )

    def epoch(self, epoch: int, batch_size: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        rng = np.random.default_rng([self.seed, epoch])
        order = rng.permutation(np.asarray(self.anchors))
        triplets = []
        for a in order:
            s, v = int(self.data.scene[a]), int(self.data.view[a])
            n = _other(rng, self.views_of[s], v)
            j = _other(rng, self.scenes_of[v], s)
            triplets.append((a, self.index[(s, n)], self.index[(j, v)]))
        t = np.asarray(triplets, dtype=np.int64)
        return [(t[k : k + batch_size, 0], t[k : k + batch_size, 1], t[k : k + batch_size, 2])
                for k in range(0, len(t), batch_size)]  # fmt: skip


def _other(rng: np.random.Generator, options: list[int], exclude: int) -> int:
    choices = [o for o in options if o != exclude]
    return int(choices[int(rng.integers(len(choices)))])


def make_batch(data: MultiView, inputs: torch.Tensor, idx: tuple[np.ndarray, np.ndarray, np.ndarray]) -> Batch:
    a, p, q = (torch.as_tensor(i) for i in idx)
    scene, view, task = (torch.as_tensor(x) for x in (data.scene, data.view, data.task))
    to_float = lambda t: t.float().div_(255.0)  # noqa: E731
    return Batch(
        anchor=to_float(inputs[a]), same_scene=to_float(inputs[p]), same_view=to_float(inputs[q]),
        scene=scene[a], view=view[a], task=task[a], other_task=task[q],
    )  # fmt: skip


# --- schedule --------------------------------------------------------------------------------------------------
def lr_factor(step: int, total: int, warmup: int, lr: float, min_lr: float) -> float:
    """Linear warm-up to ``lr`` over ``warmup`` optimiser steps, then cosine down to ``min_lr`` (as a factor)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return (min_lr + (lr - min_lr) * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))) / lr


def set_trainable(model: SceneViewModel, stage: int) -> None:
    model.requires_grad_(False)
    model.decoder.requires_grad_(True)
    if stage >= 2:
        for tower in (model.scene, model.view):
            for p in tower.tail():  # type: ignore[operator]
                p.requires_grad_(True)


# --- the run ---------------------------------------------------------------------------------------------------
@dataclass
class Parts:
    """Everything a run builds from its config and data."""

    encoder: Encoder
    model: SceneViewModel
    info: TowerInfo
    decoder_cfg: DecoderConfig
    texts: torch.Tensor


def build_parts(config: FinetuneConfig, data: MultiView, device: str) -> Parts:
    encoder = get_encoder(config.backbone, device=device)
    with torch.random.fork_rng(devices=[]):  # the decoder's init is seeded without touching the caller's RNG
        torch.manual_seed(config.seed)
        scene, info = image_tower(encoder)
        view = copy.deepcopy(scene)
        decoder_cfg = DecoderConfig.scaled(info.embed_dim, info.input_size, info.n_params)
        model = SceneViewModel(scene, view, Decoder(decoder_cfg)).to(device)
    texts = torch.as_tensor(encoder.encode_texts(data.instructions), device=device)
    return Parts(encoder, model, info, decoder_cfg, texts)


def _fingerprint(data: MultiView) -> str:
    blob = json.dumps([im["sha256"] for im in data.manifest["images"]]).encode()
    return sha256_bytes(blob)[:16]


def _held_out_cameras(encoder: Encoder, data: MultiView) -> list[str]:
    """Cameras neither the base backbone's training nor this data set has seen (eval-reward reports them apart)."""
    held = set(data.manifest["config"].get("held_out_cameras", []))
    base = getattr(encoder, "config", None)
    if isinstance(base, dict) and "held_out" in base:
        held &= set(base["held_out"].get("cameras", []))
    return sorted(held)


def _device(device: str | None) -> str:
    return device or ("cuda" if torch.cuda.is_available() else "cpu")


def finetune(
    data_dir: str | Path, out_dir: str | Path, config: FinetuneConfig | None = None, *, device: str | None = None,
    overwrite: bool = False, on_epoch_end: Callable[[int, dict[str, float]], None] | None = None,
    progress: bool = True,
) -> Path:  # fmt: skip
    """Fine-tune on the data set in ``data_dir`` into ``out_dir`` (resuming a run found there); returns ``out_dir``.

    ``on_epoch_end(epoch, metrics)`` runs after each epoch's checkpoint is written (tests interrupt there).
    """
    from tqdm.auto import tqdm

    config = config or FinetuneConfig()
    out = Path(out_dir)
    data = load_multiview(data_dir)
    dev = _device(device)
    state = _resume_state(out, config, data, overwrite)
    if state == "complete":
        log.info("%s is already a finished fine-tune; pass overwrite=True (--overwrite) to redo it", out)
        return out
    parts = build_parts(config, data, dev)
    model = parts.model
    perceptual = perceptual_loss(dev, config.perceptual)
    inputs = resize_uint8(data.images, parts.info.input_size).to(dev)  # kept uint8; batches convert
    sampler = TripletSampler(data, config.seed)
    batches_per_epoch = math.ceil(len(sampler.anchors) / config.batch_size)
    steps_per_epoch = math.ceil(batches_per_epoch / config.grad_accumulation)
    total_steps = steps_per_epoch * config.total_epochs
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    warm = steps_per_epoch * config.warmup_epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, warm, config.lr, config.min_lr)
    )
    history: list[dict[str, Any]] = []
    start_epoch, seconds_before = 0, 0.0
    if isinstance(state, dict):
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        history, start_epoch = state["history"], int(state["epoch"])
        seconds_before = float(state.get("seconds", 0.0))  # the interrupted parts' training time
        log.info("resuming %s at epoch %d of %d", out, start_epoch + 1, config.total_epochs)
    meta = {
        "format": FORMAT, "version": VERSION, "config": config.to_json(), "data": {
            "path": str(Path(data_dir).resolve()), "fingerprint": _fingerprint(data), "n_images": len(data),
            "tasks": data.task_names, "instructions": data.instructions,
        },
        "held_out": {"cameras": _held_out_cameras(parts.encoder, data)},
    }  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=dev.startswith("cuda"))
    t0 = time.perf_counter()
    bar = tqdm(total=config.total_epochs, initial=start_epoch, desc="finetune", unit="epoch", disable=not progress)
    step = _Step(model, parts, config, optimizer, scheduler, perceptual, autocast)
    for epoch in range(start_epoch, config.total_epochs):
        stage, _ = config.stage_of(epoch)
        set_trainable(model, stage)
        model.eval()
        model.decoder.train()
        lam = config.lambda_clip(epoch)
        torch.manual_seed(config.seed * 100_003 + epoch)  # dropout draws: identical whether resumed or not
        metrics = step.epoch(data, inputs, sampler.epoch(epoch, config.batch_size), stage, lam)
        record = {"epoch": epoch + 1, "stage": stage, "lambda_clip": lam, "lr": scheduler.get_last_lr()[0], **metrics}
        history.append(record)
        seconds = seconds_before + time.perf_counter() - t0
        _save_checkpoint(out, model, optimizer, scheduler, history, epoch + 1, meta, seconds)
        bar.set_postfix_str(f"stage {stage} total {metrics['total']:.4f}")
        bar.update()
        if on_epoch_end is not None:
            on_epoch_end(epoch, metrics)
    bar.close()
    _write_final(out, model, parts, meta, history, perceptual, seconds_before + time.perf_counter() - t0)
    return out


class _Step:
    """What one epoch of :func:`finetune` updates and with which settings."""

    def __init__(self, model: Any, parts: Any, config: FinetuneConfig, optimizer: Any, scheduler: Any,
                 perceptual: Any, autocast: Any) -> None:  # fmt: skip
        self.model, self.parts, self.config = model, parts, config
        self.optimizer, self.scheduler, self.perceptual, self.autocast = optimizer, scheduler, perceptual, autocast

    def epoch(self, data: Any, inputs: Any, batches: list[Any], stage: int, lam: float) -> dict[str, float]:
        """One epoch's batches (gradients accumulated over ``grad_accumulation`` batches, clipped, one scheduler
        step per optimizer step); returns the mean of each loss over the batches."""
        config, optimizer = self.config, self.optimizer
        sums: dict[str, float] = {}
        optimizer.zero_grad(set_to_none=True)
        for b, idx in enumerate(batches):
            batch = make_batch(data, inputs, idx)
            with self.autocast:
                losses = compute_losses(
                    self.model, batch, self.parts.texts, weights=config.weights, lambda_clip=lam,
                    perceptual=self.perceptual, full=stage >= 2, target_size=self.parts.decoder_cfg.image_size,
                )  # fmt: skip
            (losses["total"] / config.grad_accumulation).backward()
            if (b + 1) % config.grad_accumulation == 0 or b + 1 == len(batches):
                trainable = [p for p in self.model.parameters() if p.requires_grad]
                torch.nn.utils.clip_grad_norm_(trainable, config.max_grad_norm)
                optimizer.step()
                self.scheduler.step()
                optimizer.zero_grad(set_to_none=True)
            for k, v in loss_items(losses).items():
                sums[k] = sums.get(k, 0.0) + v
        return {k: v / len(batches) for k, v in sums.items()}


# --- files -----------------------------------------------------------------------------------------------------
def _torch_bytes(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _save_checkpoint(
    out: Path, model: SceneViewModel, optimizer: Any, scheduler: Any, history: list, epoch: int, meta: dict,
    seconds: float,
) -> None:  # fmt: skip
    state = {
        "meta_json": json.dumps(meta, sort_keys=True), "epoch": epoch, "history_json": json.dumps(history),
        "seconds": float(seconds),  # training time so far, so a resumed run's config.json records all of it
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
    }  # fmt: skip
    atomic_write(out / CHECKPOINT, _torch_bytes(state))
    atomic_write(out / HISTORY, json.dumps(history, indent=1).encode())


def _resume_state(out: Path, config: FinetuneConfig, data: MultiView, overwrite: bool) -> dict | str | None:
    """None (fresh start), "complete", or the checkpoint to resume; refuses a folder of a different run."""
    if out.exists() and not out.is_dir():
        raise FinetuneError(f"--out {out} is a file; give a folder for the fine-tuned backbone")
    if overwrite:
        for name in (CONFIG, WEIGHTS, CHECKPOINT, HISTORY):
            (out / name).unlink(missing_ok=True)
        return None
    if (out / CONFIG).is_file():
        try:
            done = json.loads((out / CONFIG).read_text(encoding="utf-8"))
            have = (dict(done["config"]), done["data"]["fingerprint"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise FinetuneError(f"{out / CONFIG} cannot be read ({e}); pass --overwrite to redo the run") from None
        _refuse_other_run(out, "a finished", config, data, *have)
        return "complete"
    ckpt = out / CHECKPOINT
    if not ckpt.is_file():
        if out.is_dir() and any(out.iterdir()):
            others = sorted(p.name for p in out.iterdir())[:5]
            raise FinetuneError(
                f"{out} is not empty ({', '.join(others)}) and holds no fine-tuning run; choose an empty --out folder"
            )
        return None
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        meta = json.loads(state["meta_json"])
    except Exception as e:
        raise FinetuneError(
            f"{ckpt} cannot be read ({type(e).__name__}: {e}); delete it to start over, or pass --overwrite"
        ) from None
    _refuse_other_run(out, "an interrupted", config, data, dict(meta["config"]), meta["data"]["fingerprint"])
    state["history"] = json.loads(state["history_json"])
    return state


def _refuse_other_run(out: Path, which: str, config: FinetuneConfig, data: MultiView, have_cfg: dict,
                      fingerprint: str) -> None:  # fmt: skip
    """Raise unless the run in ``out`` was made with ``config`` on ``data`` (so resuming or skipping it is right)."""
    want_cfg = config.to_json()
    if want_cfg != have_cfg or _fingerprint(data) != fingerprint:
        diff = [k for k in want_cfg if want_cfg[k] != have_cfg.get(k)]
        what = ("settings " + ", ".join(diff)) if diff else "data set (different images)"
        again = "resume it" if which == "an interrupted" else "reuse it"
        raise FinetuneError(
            f"{out} holds {which} run with a different {what}; {again} with the same settings, "
            "pick another --out, or pass --overwrite to start over"
        )


def _write_final(
    out: Path, model: SceneViewModel, parts: Parts, meta: dict, history: list, perceptual: Perceptual, seconds: float
) -> None:
    from safetensors.torch import save

    from marvl_envs.encoders.mini import file_sha256

    tensors = {k: v.detach().float().cpu().contiguous() if v.is_floating_point() else v.detach().cpu().contiguous()
               for k, v in model.state_dict().items()}  # fmt: skip
    atomic_write(out / WEIGHTS, save(tensors))
    config = {
        **meta,
        "base_backbone": parts.encoder.spec,
        "tower": asdict(parts.info),
        "decoder": parts.decoder_cfg.to_json(),
        "parameters": {
            "encoder": parts.info.n_params, "decoder": count_parameters(model.decoder),
            "decoder_ratio": round(count_parameters(model.decoder) / max(1, parts.info.n_params), 4),
        },
        "perceptual": {"used": perceptual.name, "why": perceptual.why},
        "final": history[-1] if history else {},
        "seconds": round(seconds, 1),
        "software": {"torch": torch.__version__},
        "weights_sha256": file_sha256(out / WEIGHTS),
    }  # fmt: skip
    config[CHECKSUM_KEY] = config_sha256(config)  # an edited config (its base_backbone) is refused at load
    atomic_write(out / CONFIG, json.dumps(config, indent=1).encode())  # last: its presence marks a finished run
    (out / CHECKPOINT).unlink(missing_ok=True)  # the resume state (optimiser moments) is not needed any more


__all__ = [
    "CHECKPOINT",
    "HISTORY",
    "VERSION",
    "FinetuneConfig",
    "FinetuneError",
    "Parts",
    "TripletSampler",
    "build_parts",
    "finetune",
    "lr_factor",
    "make_batch",
    "set_trainable",
]
