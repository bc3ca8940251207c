"""Seconds per fine-tuning batch, and the full run they imply (not a test).

    python bench/bench_finetune.py --data mv-data [--backbone openclip:ViT-B-32@random] [--batches 3]

Times stage-1 batches (decoder only, encoders frozen) and stage-2 batches (last four blocks of both
towers + decoder, full loss) at the paper's batch size on the data set's images, then prints the time of
the paper's schedule (30/30/30 epochs over the data set). Uses CUDA when present and names the device.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from marvl_envs.encoders.resize import resize_uint8
from marvl_envs.training.finetune.collect import load_multiview
from marvl_envs.training.finetune.losses import compute_losses, perceptual_loss
from marvl_envs.training.finetune.train import FinetuneConfig, TripletSampler, build_parts, make_batch, set_trainable


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a folder written by `marvl collect`")
    parser.add_argument("--backbone", default="openclip:ViT-B-32@random")
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    config = FinetuneConfig(backbone=args.backbone)
    data = load_multiview(args.data)
    parts = build_parts(config, data, args.device)
    inputs = resize_uint8(data.images, parts.info.input_size).to(args.device)
    batches = TripletSampler(data, 0).epoch(0, config.batch_size)
    perceptual = perceptual_loss(args.device, "ssim")
    optimizer = torch.optim.AdamW(parts.model.parameters(), lr=config.lr)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=args.device.startswith("cuda"))
    seconds = {}
    for stage in (1, 2):
        set_trainable(parts.model, stage)
        parts.model.eval()
        parts.model.decoder.train()
        times = []
        for idx in batches[: args.batches + 1]:
            t = time.perf_counter()
            with autocast:
                losses = compute_losses(
                    parts.model, make_batch(data, inputs, idx), parts.texts, weights=config.weights,
                    lambda_clip=0.5, perceptual=perceptual, full=stage >= 2, target_size=parts.decoder_cfg.image_size,
                )  # fmt: skip
            losses["total"].backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
        seconds[stage] = sorted(times[1:])[len(times[1:]) // 2]  # median, first batch (warm-up) dropped
    device = (
        torch.cuda.get_device_name(0) if args.device.startswith("cuda") else f"CPU, {torch.get_num_threads()} threads"
    )
    per_epoch = math.ceil(len(data) / config.batch_size)
    total = per_epoch * (30 * seconds[1] + 60 * seconds[2])
    print(f"backbone {args.backbone}, {parts.info.n_params / 1e6:.1f} M-parameter tower, {device}")
    print(f"stage 1 batch ({config.batch_size} triplets): {seconds[1]:.2f} s; stage 2/3 batch: {seconds[2]:.2f} s")
    print(f"paper schedule (30/30/30 epochs of {len(data)} images, {per_epoch} batches each): {total / 3600:.2f} h")


if __name__ == "__main__":
    main()
