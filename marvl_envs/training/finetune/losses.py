"""The fine-tuning losses of the paper's Appendix C, with its coefficients (fine-tuning table).

A training example is a triplet of images: the anchor o(i, m) (scene i, view m), o(i, n) (the same
scene from another view) and o(j, m) (another scene from the same view). With z_s = E_s(o), z_v = E_v(o):

- ``recon``: D(z_s(i, n), z_v(j, m)) must reconstruct o(i, m): L1 + 0.05 * LPIPS (cross reconstruction);
- ``shuffle``: with base = D(z_s(i, m), z_v(i, m)), the scene swap D(z_s(i, n), z_v(i, m)) and the view swap
  D(z_s(i, m), z_v(j, m)) must equal base (squared error);
- ``consistency``: 1 - cos(z_s(i, m), z_s(i, n)) (weight 1.0) + 1 - cos(z_v(i, m), z_v(j, m)) (weight 0.25);
- ``contrastive``: InfoNCE over the batch, scene codes of one scene against other scenes (1.0) and view codes of
  one view against other views (0.25), temperature 0.07, label smoothing 0.1 (the table's scene/view
  contrastive coefficients; the appendix's text leaves their form open, this is the standard one);
- ``clip``: InfoNCE of z_s against the instruction texts of every task in the data (temperature 0.07, label
  smoothing 0.1), weighted by lambda_clip, which the schedule ramps 0 -> 0.5 -> 1.

Codes are L2-normalised before the decoder and the similarity terms: CLIP rewards only use directions.
The perceptual term is LPIPS (AlexNet) when its weights are on this machine; otherwise 1 - SSIM, and
the log says so (see :func:`perceptual_loss`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch.nn import functional as F

from .model import SceneViewModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LossWeights:
    """The paper's coefficients (fine-tuning table)."""

    lpips: float = 0.05
    shuffle: float = 1.0
    scene_consistency: float = 1.0
    view_consistency: float = 0.25
    scene_contrastive: float = 1.0
    view_contrastive: float = 0.25
    temperature: float = 0.07
    label_smoothing: float = 0.1

    def to_json(self) -> dict[str, float]:
        return asdict(self)


# --- the perceptual term ---------------------------------------------------------------------------------------
ALEXNET_FILE = "alexnet-owt-7be5be79.pth"  # torchvision's AlexNet IMAGENET1K_V1 weights, as torch.hub caches them


class Perceptual:
    """LPIPS(x, y) when available, else 1 - SSIM(x, y); inputs in [0, 1]. ``name`` says which one runs."""

    def __init__(self, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], name: str, why: str = "") -> None:
        self.fn, self.name, self.why = fn, name, why

    def __call__(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.fn(x, y)


def _alexnet_weights() -> str | None:
    path = os.path.join(torch.hub.get_dir(), "checkpoints", ALEXNET_FILE)
    return path if os.path.isfile(path) else None


def perceptual_loss(device: str, prefer: str = "lpips") -> Perceptual:
    """LPIPS with AlexNet features if the ``lpips`` package and torchvision's AlexNet weights are both on this
    machine (nothing is downloaded: the weights are looked up in the torch hub cache); otherwise 1 - SSIM,
    logged as a warning. ``prefer="ssim"`` skips LPIPS."""
    why = "ssim was asked for"
    if prefer == "lpips":
        weights = _alexnet_weights()
        try:
            import lpips  # noqa: F401  (optional: pip install lpips)
        except ImportError:
            why = "the 'lpips' package is not installed (pip install lpips)"
        else:
            if weights is None:
                why = (
                    f"torchvision's AlexNet weights are not in {os.path.join(torch.hub.get_dir(), 'checkpoints')} "
                    f"(copy {ALEXNET_FILE} there from a machine with network access)"
                )
            else:
                return _lpips(weights, device)
    log.warning("LPIPS unavailable: %s; using 1 - SSIM as the perceptual term", why)
    return Perceptual(_one_minus_ssim, "1-ssim", why)


def _lpips(weights: str, device: str) -> Perceptual:
    import lpips

    # pnet_rand=True builds AlexNet without torchvision's download; its ImageNet weights come from the cache file
    net = lpips.LPIPS(net="alex", pretrained=True, pnet_rand=True, verbose=False)
    state = torch.load(weights, map_location="cpu", weights_only=True)
    features = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
    slices = [net.net.slice1, net.net.slice2, net.net.slice3, net.net.slice4, net.net.slice5]
    for s in slices:  # lpips splits alexnet.features into slices that keep the original layer indices
        s.load_state_dict({k: features[k] for k in (f"{n}.{p}" for n, m in s.named_children() for p, _ in
                                                    m.named_parameters())}, strict=True)  # fmt: skip
    net = net.to(device).eval().requires_grad_(False)

    def fn(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return net(x * 2 - 1, y * 2 - 1).mean()

    return Perceptual(fn, "lpips-alex")


def _gaussian_window(size: int, sigma: float, device: torch.device) -> torch.Tensor:
    g = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2
    g = torch.exp(-(g**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).expand(3, 1, size, size).contiguous()


def _one_minus_ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """1 - SSIM (Wang et al. 2004; Gaussian window 11, sigma 1.5, 7 below 64 px), averaged over the batch."""
    size = 11 if min(x.shape[-2:]) >= 64 else 7
    w = _gaussian_window(size, 1.5, x.device)

    def blur(t: torch.Tensor) -> torch.Tensor:
        return F.conv2d(t, w, groups=3)

    c1, c2 = 0.01**2, 0.03**2
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    ssim = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return 1 - ssim.mean()


# --- the terms --------------------------------------------------------------------------------------------------
def info_nce(
    queries: torch.Tensor, keys: torch.Tensor, positives: torch.Tensor, temperature: float, smoothing: float
) -> torch.Tensor:
    """Cross entropy of softmax(q . k / T) against the positives (a boolean (B, B) mask, rows not empty),
    spread evenly over a row's positives, with label smoothing."""
    logits = F.normalize(queries, dim=-1) @ F.normalize(keys, dim=-1).T / temperature
    target = positives.float() / positives.float().sum(1, keepdim=True)
    target = (1 - smoothing) * target + smoothing / target.shape[1]
    return -(target * F.log_softmax(logits, dim=1)).sum(1).mean()


@dataclass
class Batch:
    """A batch of triplets: ``anchor`` o(i, m), ``same_scene`` o(i, n), ``same_view`` o(j, m), float in [0, 1]."""

    anchor: torch.Tensor
    same_scene: torch.Tensor
    same_view: torch.Tensor
    scene: torch.Tensor  # (B,) scene ids of anchor / same_scene
    view: torch.Tensor  # (B,) view ids of anchor / same_view
    task: torch.Tensor  # (B,) task index of anchor / same_scene
    other_task: torch.Tensor  # (B,) task index of same_view

    def to(self, device: str) -> Batch:
        return Batch(**{k: v.to(device) for k, v in self.__dict__.items()})


def compute_losses(
    model: SceneViewModel, batch: Batch, texts: torch.Tensor, *, weights: LossWeights, lambda_clip: float,
    perceptual: Perceptual, full: bool, target_size: int,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """Every term and ``total``. ``full=False`` (stage 1) computes only the reconstruction, with the
    encoders run without gradients. ``texts``: (T, D) instruction embeddings, one row per task index."""
    x = torch.cat([batch.anchor, batch.same_scene, batch.same_view])
    b = batch.anchor.shape[0]
    with torch.set_grad_enabled(full and torch.is_grad_enabled()):
        z_s, z_v = model.encode(x)
    z_s, z_v = F.normalize(z_s.float(), dim=-1), F.normalize(z_v.float(), dim=-1)
    zs_a, zs_p = z_s[:b], z_s[b : 2 * b]  # z_s of o(j, m) enters only the clip term, via z_s
    zv_a, zv_q = z_v[:b], z_v[2 * b :]  # the view code of o(i, n) enters no term
    target = batch.anchor
    if target.shape[-1] != target_size:
        target = F.interpolate(target, size=(target_size, target_size), mode="bilinear", antialias=True)
    cross = model.decoder(zs_p, zv_q)  # scene i seen from n, view m taken from scene j -> o(i, m)
    l1 = (cross - target).abs().mean()
    perc = perceptual(cross, target)
    out: dict[str, torch.Tensor] = {"recon_l1": l1, "recon_perceptual": perc}
    out["recon"] = l1 + weights.lpips * perc
    if not full:
        out["total"] = out["recon"]
        return out
    base = model.decoder(zs_a, zv_a)
    scene_swap = model.decoder(zs_p, zv_a)
    view_swap = model.decoder(zs_a, zv_q)
    out["shuffle"] = F.mse_loss(scene_swap, base) + F.mse_loss(view_swap, base)
    scene_cons = (1 - (zs_a * zs_p).sum(-1)).mean()
    view_cons = (1 - (zv_a * zv_q).sum(-1)).mean()
    out["consistency"] = weights.scene_consistency * scene_cons + weights.view_consistency * view_cons
    t, s = weights.temperature, weights.label_smoothing
    same_scene = batch.scene[:, None] == batch.scene[None, :]  # anchors of one scene are all positives
    same_view = batch.view[:, None] == batch.view[None, :]  # o(j, m) of row k is seen from the anchor's view
    out["contrastive"] = weights.scene_contrastive * info_nce(zs_a, zs_p, same_scene, t, s) + (
        weights.view_contrastive * info_nce(zv_a, zv_q, same_view, t, s)
    )
    tasks = torch.cat([batch.task, batch.task, batch.other_task])
    out["clip"] = F.cross_entropy(z_s @ F.normalize(texts, dim=-1).T / t, tasks, label_smoothing=s)
    out["total"] = (
        out["recon"] + weights.shuffle * out["shuffle"] + out["consistency"] + out["contrastive"]
        + lambda_clip * out["clip"]
    )  # fmt: skip
    return out


def loss_items(losses: dict[str, Any]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in losses.items()}


__all__ = [
    "ALEXNET_FILE",
    "Batch",
    "LossWeights",
    "Perceptual",
    "compute_losses",
    "info_nce",
    "loss_items",
    "perceptual_loss",
]
