"""Training throughput at paper sizes: full optimiser steps (loss, backward, Adam) on random
inputs, after one warm-up step. ``python -m mocapkit.train.throughput [--device cuda] [--json]``.

Keys: ``vae_windows_per_s`` (batch 128 x 256 frames, FK loss), ``vae_conv_only_windows_per_s``
(the same network with a plain MSE loss: the cost of the convolutions alone),
``fk_forward_backward_ms`` (the FK layer on 128 x 256 frames, forward + backward) and
``prior_windows_per_s`` (batch 32 x 65 frames).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Callable

import torch

from mocapkit.kinematics.vae_features import NUM_VAE_FEATURES
from mocapkit.models.prior import LatentPrior, PriorConfig
from mocapkit.models.vae import MotionVAE, VAEConfig


def _seconds_per_call(step: Callable[[], None], repeats: int, device: torch.device) -> float:
    step()  # warm-up (allocations, kernel selection)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]  # median: robust to a noisy shared machine


def _optimiser_step(model: torch.nn.Module, loss: Callable[[], torch.Tensor]) -> Callable[[], None]:
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        loss().backward()
        optimizer.step()
    return step


def vae_throughput(device: torch.device, batch_size: int = 128, window: int = 256,
                   repeats: int = 3) -> dict[str, float]:
    torch.manual_seed(0)
    model = MotionVAE(VAEConfig()).to(device)
    features = 0.3 * torch.randn(batch_size, window, NUM_VAE_FEATURES, device=device)
    batch = {"vae_features": features, "mask": torch.ones(batch_size, window, dtype=torch.bool,
                                                       device=device)}
    full = _seconds_per_call(_optimiser_step(model, lambda: model.loss(batch)["loss"]),
                             repeats, device)
    conv = _seconds_per_call(_optimiser_step(
        model, lambda: (model(features)["reconstruction"] - features).square().mean()),
        repeats, device)
    pose = model.pose(features)
    root_pos, root_quat, joints = (pose["root_pos"].detach().requires_grad_(),
                                   pose["root_quat"].detach().requires_grad_(),
                                   pose["joints"].detach().requires_grad_())

    def fk_step() -> None:
        positions, quats = model.fk(root_pos, root_quat, joints)
        (positions.sum() + quats.sum()).backward()
    fk = _seconds_per_call(fk_step, repeats, device)
    return {"vae_windows_per_s": batch_size / full,
            "vae_conv_only_windows_per_s": batch_size / conv,
            "fk_forward_backward_ms": 1000 * fk}


VAE_PARTS = ("encoder_decoder_forward_ms", "fk_forward_ms", "loss_forward_ms",
             "loss_fk_backward_ms", "encoder_decoder_backward_ms", "optimizer_ms")
"""The parts of a VAE step `vae_step_parts` times, in the order they run."""


def vae_step_parts(device: torch.device, config: VAEConfig = VAEConfig(), batch_size: int = 128,
                   window: int = 256, repeats: int = 3) -> dict[str, float]:
    """Where a VAE optimiser step's time goes, ms per part (`VAE_PARTS`: the median of each
    over ``repeats`` steps after a warm-up), and ``windows_per_s`` of the whole step (median).

    encoder_decoder_forward: encode, sample, decode; fk_forward: both poses (reference without
    gradient) integrated and through the FK layer; loss_forward: the C.1 terms, KL and any
    auxiliary terms; loss_fk_backward: backward from the loss until the reconstruction's
    gradient is complete (through the terms and the FK layer); encoder_decoder_backward: the
    rest of the backward; optimizer: Adam's update.
    """
    torch.manual_seed(0)
    model = MotionVAE(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    features = 0.3 * torch.randn(batch_size, window, NUM_VAE_FEATURES, device=device)
    mask = torch.ones(batch_size, window, dtype=torch.bool, device=device)

    def now() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    def step() -> list[float]:
        marks = [now()]
        out = model(features, mask)
        marks.append(now())
        frames = model.loss_frames(batch_size, window, device)
        reference, pose = model.loss_poses(features, out["reconstruction"], mask, frames)
        marks.append(now())
        terms = model.loss_terms(features, mask, out, reference, pose, frames)
        marks.append(now())
        reached: list[float] = []
        out["reconstruction"].register_hook(lambda grad: reached.append(now()))
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        marks += [reached[0], now()]
        optimizer.step()
        marks.append(now())
        return marks

    step()  # warm-up
    runs = [step() for _ in range(repeats)]
    median = lambda values: sorted(values)[len(values) // 2]  # noqa: E731
    parts = {name: 1000 * median([r[i + 1] - r[i] for r in runs])
             for i, name in enumerate(VAE_PARTS)}
    parts["step_ms"] = 1000 * median([r[-1] - r[0] for r in runs])
    parts["windows_per_s"] = batch_size / (parts["step_ms"] / 1000)
    return parts


def prior_throughput(device: torch.device, batch_size: int = 32, repeats: int = 5
                     ) -> dict[str, float]:
    torch.manual_seed(0)
    config = PriorConfig()
    model = LatentPrior(config).to(device)
    shape = (batch_size, config.seq_len + 1, config.latent_dim)
    batch = {"mean": torch.randn(shape, device=device),
             "std": torch.full(shape, 0.1, device=device)}
    seconds = _seconds_per_call(_optimiser_step(model, lambda: model.loss(batch)["loss"]),
                                repeats, device)
    return {"prior_windows_per_s": batch_size / seconds}


def measure(device: str = "cpu") -> dict[str, float]:
    """All figures on one device (``cpu`` or ``cuda``), plus the device and thread count."""
    torch_device = torch.device(device)
    out: dict[str, float] = {}
    out.update(vae_throughput(torch_device))
    out.update(prior_throughput(torch_device))
    out["torch_threads"] = torch.get_num_threads()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    figures = measure(args.device)
    if args.json:
        print(json.dumps({"device": args.device, **figures}))
        return
    for name, value in figures.items():
        print(f"{name:32s} {value:12.2f}")


if __name__ == "__main__":
    main()
