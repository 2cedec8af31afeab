"""Continuing real motion with the latent prior and decoding it with the VAE (`mocapkit sample`).

1. The context frames (un-normalized `vae_features`, (C, 66)) are encoded on their own, so no
   frame after the context informs the latents (the encoder sees 10 frames each side).
2. The prior continues the context latents tanh(mean) autoregressively, K samples at once.
3. Context and continuation latents are decoded together (the decoder's receptive field spans
   the boundary as it did in training) into features.
4. The root is integrated from the real pose of the last context frame: the decoded velocities
   from that frame on move the root, heights / tilt / hinge angles are the decoded absolute
   values. The continuation's qpos follow the real context without a jump in XY or heading.
"""

from __future__ import annotations

import numpy as np
import torch

from mocapkit.kinematics.vae_features import integrate_root, start_pose
from mocapkit.models.encoding import encode_features
from mocapkit.models.prior import LatentPrior
from mocapkit.models.vae import MotionVAE


@torch.no_grad()
def continue_latents(vae: MotionVAE, prior: LatentPrior, context_features: np.ndarray,
                     steps: int, num_samples: int, temperature: float = 1.0,
                     seed: int = 0) -> torch.Tensor:
    """(num_samples, C + steps, latent_dim) latents: the context's tanh(mean) (C frames of
    un-normalized `vae_features`, (C, 66)), then ``steps`` sampled by the prior (``seed``: the
    sampling generator's; ``temperature`` 0: the most likely component's mean)."""
    mean, _ = encode_features(vae, context_features)
    context = torch.tanh(torch.as_tensor(mean)).to(next(prior.parameters()).device)
    context = context[None].expand(num_samples, -1, -1)
    generator = torch.Generator(device=context.device).manual_seed(seed)
    generated = prior.generate(context, steps, temperature, generator)
    return torch.cat((context, generated), dim=1)


@torch.no_grad()
def decode_motion(vae: MotionVAE, latents: torch.Tensor, start_qpos: np.ndarray,
                  first: int = 0) -> np.ndarray:
    """(K, T - first, 63) float64 qpos of ``latents`` (K, T, latent_dim) decoded together, the
    root integrated from frame ``first``, which is put at the pose of ``start_qpos`` (63,)
    (heights, tilt and hinges are the decoded absolute values)."""
    features = vae.denormalize(vae.decode(latents.to(vae.feature_mean.device))).double()
    xy, yaw = start_pose(np.asarray(start_qpos, dtype=np.float64)[None])
    count = len(latents)
    root_pos, root_quat, joints = integrate_root(
        features[:, first:].cpu(), vae.config.dt,
        start_xy=torch.as_tensor(xy, dtype=torch.float64).expand(count, 2),
        start_yaw=torch.full((count,), yaw, dtype=torch.float64))
    return torch.cat((root_pos, root_quat, joints), dim=-1).numpy()


def continue_motion(vae: MotionVAE, prior: LatentPrior, context_features: np.ndarray,
                    context_qpos: np.ndarray, steps: int, num_samples: int,
                    temperature: float = 1.0, seed: int = 0) -> np.ndarray:
    """(num_samples, steps, 63) float64 qpos continuing a real context.

    Args:
      context_features: (C, 66) un-normalized `vae_features` of the context frames.
      context_qpos: (C, 63) their qpos (the root integration starts at the last one).
      steps: frames to generate after the context.
      temperature: the prior's sampling temperature (0: most likely component's mean).
      seed: seeds the sampling generator (same seed, same continuations).
    """
    if len(context_features) != len(context_qpos) or not len(context_qpos):
        raise ValueError("context features and qpos need the same, non-zero number of frames")
    latents = continue_latents(vae, prior, context_features, steps, num_samples, temperature,
                               seed)
    # integrate from the last context frame: its decoded velocity moves the root to frame C
    return decode_motion(vae, latents, context_qpos[-1], first=len(context_qpos) - 1)[:, 1:]
