"""1-D convolutional motion VAE with a forward-kinematics reconstruction loss (paper App. C.1).

Input: (B, T, 66) normalized `vae_features` (the model holds the per-dimension mean/std as
buffers to undo it). Encoder: conv(k3, 64) -> 4 residual blocks -> conv to (mean, log-std) of a
32-d latent per frame, no striding (one latent per frame). Decoder: conv(k3, 64) -> 4 residual
blocks -> transposed conv back to 66 features; it reads ``tanh(z)``. Receptive field: 10 frames
each side for the encoder (10 convolutions of kernel 3), 20 end to end.

Loss per valid frame, through `V2020ForwardKinematics` (CoMic's tracking reward, App. C.1):

    recon = -1/2 (1 - (d_jpos + d_jrot) / 0.6 + 0.1 r_root + 0.15 r_app + 0.65 r_bq)

  d_jpos  mean |body position error| over the 31 tracked bodies x 3 (m, world frame)
  d_jrot  mean |hinge angle error| over the 56 joints (rad)
  r_root  exp(-10 |root position error|^2)
  r_app   exp(-40 sum |appendage error|^2), 5 appendages in the root frame (as dm_control)
  r_bq    exp(-2 sum_b dist_b^2), dist = dm_control's bounded quaternion distance (angle / 2)

recon is -0.95 (`RECON_OPTIMUM`) for a perfect reconstruction. Both poses are integrated from
the same start (XY 0, yaw 0), so world errors are errors relative to the window start; the root
is added once, at the root (not at every joint, the public code's defect). Total loss:
``recon + kl_weight * KL`` with KL(q(z|x) || N(0, I)) averaged over latent dims and valid
frames (a per-dim mean keeps beta = 0.2 on the reconstruction's scale; a sum over 32 dims
would be 32x stronger). Padded frames are zeroed at the input and excluded from every mean.

Settings beyond the paper (all off by default; `train vae --preset cpu` turns them on):

  loss_frame_stride    the FK terms on every k-th frame of a window (a random phase per window
                       and step), an unbiased estimate of the per-frame mean at 1/k of the FK cost
  feature_loss_weight  + w(step) * mean squared error of the normalized features (all 66),
  feature_loss_steps   w annealed linearly from feature_loss_weight to 0 over that many steps:
                       gradients on every dimension while the exp() rewards are still flat
  heading_loss_weight  + w(step) * mean |integrated heading error| (rad) over the window frames,
  heading_loss_steps   annealed the same way (0 steps: constant): yaw-rate bias accumulates
  joint_offset_std     augmentation: each training window's hinge angles shifted by one normal
                       draw per hinge (std in units of that hinge's training std), input and
                       target alike: more poses than the few training trials hold

Each annealed weight is ``weight * max(0, 1 - step / steps)`` (`annealed_weight`); the trainer
tells the model its step (`MotionVAE.set_training_step`), so once both are 0 the objective is
the paper's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mocapkit.checks import Rule, above, at_least, check_fields
from mocapkit.kinematics.motion_arrays import VAE_FEATURES_SPEC
from mocapkit.kinematics.torch_fk import V2020ForwardKinematics, quat_angle, quat_conj, quat_rotate
from mocapkit.kinematics.vae_features import FEATURE_SLICES, NUM_VAE_FEATURES, integrate_root
from mocapkit.models.losses import gaussian_kl, masked_mean

RECON_OPTIMUM = -0.95
"""The reconstruction loss of a perfect reconstruction: -1/2 (1 + 0.1 + 0.15 + 0.65)."""
VAE_FEATURES_KEY = VAE_FEATURES_SPEC.name
"""Batch key of the (B, T, 66) normalized features: the dataset feature's name."""


@dataclass
class VAEConfig:
    """Architecture and loss of `MotionVAE` (defaults: the paper's, App. C.1)."""

    num_features: int = NUM_VAE_FEATURES
    channels: int = 64
    latent_dim: int = 32
    num_res_blocks: int = 4
    kernel_size: int = 3
    kl_weight: float = 0.2
    dt: float = 0.03  # s per frame, for integrating velocities
    loss_frame_stride: int = 1  # FK terms on every k-th window frame (1: all, the paper)
    feature_loss_weight: float = 0.0  # auxiliary normalized-feature MSE, weight at step 0
    feature_loss_steps: int = 0  # its linear anneal to 0 (0: constant)
    heading_loss_weight: float = 0.0  # auxiliary |integrated heading error| (rad), at step 0
    heading_loss_steps: int = 0  # its linear anneal to 0 (0: constant)
    joint_offset_std: float = 0.0  # training windows' hinges offset by N(0, (std x s_j)^2)

    def __post_init__(self) -> None:
        check_fields(self, num_features=at_least(1), channels=at_least(1),
                     latent_dim=at_least(1), num_res_blocks=at_least(0),
                     kernel_size=Rule(lambda k: isinstance(k, int) and k >= 1 and k % 2 == 1,
                                      "an odd number >= 1"),
                     kl_weight=at_least(0.0), dt=above(0.0),
                     loss_frame_stride=Rule(lambda k: isinstance(k, int) and k >= 1,
                                            "an integer >= 1"),
                     feature_loss_weight=at_least(0.0), feature_loss_steps=at_least(0),
                     heading_loss_weight=at_least(0.0), heading_loss_steps=at_least(0),
                     joint_offset_std=at_least(0.0))


def annealed_weight(weight: float, steps: int, step: int) -> float:
    """``weight`` decayed linearly to 0 at ``step == steps`` (and 0 after); ``weight`` at every
    step when ``steps`` is 0."""
    if steps <= 0:
        return weight
    return weight * max(0.0, 1.0 - step / steps)


class ResidualBlock(nn.Module):
    """x + conv(relu(conv(relu(x)))), same length (kernel k, padding k // 2)."""

    def __init__(self, channels: int, kernel_size: int):
        super().__init__()
        pad = kernel_size // 2
        self.conv1 = nn.Conv1d(channels, channels, kernel_size, padding=pad)
        self.conv2 = nn.Conv1d(channels, channels, kernel_size, padding=pad)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(torch.relu(self.conv1(torch.relu(x))))


def _conv_stack(in_ch: int, out: nn.Module, config: VAEConfig) -> nn.Sequential:
    pad = config.kernel_size // 2
    return nn.Sequential(
        nn.Conv1d(in_ch, config.channels, config.kernel_size, padding=pad),
        *[ResidualBlock(config.channels, config.kernel_size) for _ in range(config.num_res_blocks)],
        nn.ReLU(),
        out,
    )


class MotionVAE(nn.Module):
    """The motion VAE. ``feature_mean`` / ``feature_std`` (66,) are the normalization statistics
    (defaults 0 / 1; a checkpoint's state dict restores them)."""

    def __init__(self, config: VAEConfig = VAEConfig(), feature_mean: Tensor | None = None,
                 feature_std: Tensor | None = None):
        super().__init__()
        self.config = config
        d = config.num_features
        pad = config.kernel_size // 2
        mean = torch.zeros(d) if feature_mean is None else torch.as_tensor(feature_mean)
        std = torch.ones(d) if feature_std is None else torch.as_tensor(feature_std)
        self.register_buffer("feature_mean", mean.float().clone())
        self.register_buffer("feature_std", std.float().clone())
        self.encoder = _conv_stack(
            d, nn.Conv1d(config.channels, 2 * config.latent_dim, config.kernel_size, padding=pad),
            config)
        self.decoder = _conv_stack(
            config.latent_dim,
            nn.ConvTranspose1d(config.channels, d, config.kernel_size, padding=pad), config)
        self.fk = V2020ForwardKinematics()
        # FK outputs the root then the 31 tracked bodies; appendages index the tracked ones.
        tracked = self.fk.tracked_bodies.tolist()
        self.register_buffer("pose_bodies", torch.tensor([self.fk.root_body] + tracked),
                             persistent=False)
        self.register_buffer("appendage_rows", torch.tensor(
            [tracked.index(b) for b in self.fk.appendage_bodies.tolist()]), persistent=False)
        self.training_step = 0  # what the annealed loss weights are evaluated at

    def set_training_step(self, step: int) -> None:
        """The optimizer step the next `loss` call belongs to (0-based; the training loop calls
        this before every step), for the annealed auxiliary weights."""
        self.training_step = int(step)

    def loss_weights(self) -> dict[str, float]:
        """The auxiliary terms' weights at the current training step."""
        c = self.config
        return {"feature_mse": annealed_weight(c.feature_loss_weight, c.feature_loss_steps,
                                               self.training_step),
                "heading_error": annealed_weight(c.heading_loss_weight, c.heading_loss_steps,
                                                 self.training_step)}

    # -- the model ------------------------------------------------------------------------------
    def encode(self, features: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Posterior q(z|x): mean and std, (B, T, latent_dim) pre-tanh, from (B, T, 66)
        normalized features. Deterministic (no sampling, no dropout/batch-norm)."""
        if mask is not None:
            features = features * mask[..., None].to(features.dtype)
        out = self.encoder(features.transpose(1, 2)).transpose(1, 2)
        mean, log_std = out.chunk(2, dim=-1)
        return mean, torch.exp(log_std.clamp(-10.0, 4.0))

    def decode(self, latents: Tensor) -> Tensor:
        """(B, T, latent_dim) latents in (-1, 1) (= tanh(z)) -> (B, T, 66) normalized features."""
        return self.decoder(latents.transpose(1, 2)).transpose(1, 2)

    def forward(self, features: Tensor, mask: Tensor | None = None, sample: bool = True
                ) -> dict[str, Tensor]:
        """Encode, draw z ~ q(z|x) (or take the mean), decode tanh(z)."""
        mean, std = self.encode(features, mask)
        z = mean + std * torch.randn_like(std) if sample else mean
        return {"mean": mean, "std": std, "z": z, "reconstruction": self.decode(torch.tanh(z))}

    # -- features <-> poses ---------------------------------------------------------------------
    def denormalize(self, features: Tensor) -> Tensor:
        return features * self.feature_std + self.feature_mean

    def normalize(self, features: Tensor) -> Tensor:
        return (features - self.feature_mean) / self.feature_std

    def pose(self, features: Tensor, mask: Tensor | None = None, frames: Tensor | None = None
             ) -> dict[str, Tensor]:
        """Poses of (B, T, 66) *normalized* features, integrated from XY 0 / yaw 0:
        ``root_pos`` (B,T,3), ``root_quat`` (B,T,4), ``joints`` (B,T,56), ``body_pos``
        (B,T,31,3) and ``body_quat`` (B,T,31,4) of the tracked bodies (world), and
        ``appendages`` (B,T,5,3) in the root frame. ``frames`` (B, K) int64: only those
        frames of each window (T becomes K; the integration still runs over all T)."""
        root_pos, root_quat, joints = integrate_root(self.denormalize(features), self.config.dt,
                                                     mask=mask)
        if frames is not None:
            root_pos, root_quat, joints = (select_frames(x, frames)
                                           for x in (root_pos, root_quat, joints))
        positions, quats = self.fk(root_pos, root_quat, joints, self.pose_bodies)
        body_pos, body_quat = positions[..., 1:, :], quats[..., 1:, :]
        root_quat = quats[..., 0, :]
        appendages = quat_rotate(quat_conj(root_quat)[..., None, :],
                                 body_pos.index_select(-2, self.appendage_rows)
                                 - root_pos[..., None, :])
        return {"root_pos": root_pos, "root_quat": root_quat, "joints": joints,
                "body_pos": body_pos, "body_quat": body_quat, "appendages": appendages}

    # -- loss -----------------------------------------------------------------------------------
    def reconstruction_terms(self, reference: dict[str, Tensor], pose: dict[str, Tensor]
                             ) -> dict[str, Tensor]:
        """Per-frame (B, T) loss terms between two `pose` dicts (see the module docstring)."""
        d_jpos = (pose["body_pos"] - reference["body_pos"]).abs().mean((-1, -2))
        d_jrot = (pose["joints"] - reference["joints"]).abs().mean(-1)
        r_root = torch.exp(-10.0 * (pose["root_pos"] - reference["root_pos"]).square().sum(-1))
        r_app = torch.exp(-40.0 * (pose["appendages"] - reference["appendages"])
                          .square().sum((-1, -2)))
        r_bq = torch.exp(-2.0 * bounded_quat_dist_squared(pose["body_quat"],
                                                          reference["body_quat"]).sum(-1))
        recon = -0.5 * (1.0 - (d_jpos + d_jrot) / 0.6 + 0.1 * r_root + 0.15 * r_app + 0.65 * r_bq)
        return {"recon": recon, "d_jpos": d_jpos, "d_jrot": d_jrot, "r_root": r_root,
                "r_app": r_app, "r_bq": r_bq}

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Training loss of a batch ``{"vae_features": (B, T, 66) normalized, "mask": (B, T)
        bool (optional, True = valid)}`` (`MotionWindows` items): ``loss`` (to minimise) and its
        terms, scalars averaged over valid frames (``kl`` per latent dim; ``feature_mse`` and
        ``heading_error`` when their weights are set)."""
        features, mask = self.augment(batch[VAE_FEATURES_KEY]), batch.get("mask")
        out = self(features, mask)
        frames = self.loss_frames(features.shape[0], features.shape[1], features.device)
        reference, pose = self.loss_poses(features, out["reconstruction"], mask, frames)
        return self.loss_terms(features, mask, out, reference, pose, frames)

    def augment(self, features: Tensor) -> Tensor:
        """(B, T, 66) normalized training windows with every hinge angle j of a window offset
        by one N(0, (``joint_offset_std`` s_j)^2) draw, s_j its training std (normalized units,
        so hinges that never move stay put): nearby poses doing the same motion, input and
        target alike; unchanged when ``joint_offset_std`` is 0 or in eval mode."""
        if self.config.joint_offset_std <= 0 or not self.training:
            return features
        joints = FEATURE_SLICES["joints"]
        offset = self.config.joint_offset_std * torch.randn(
            features.shape[0], 1, joints.stop - joints.start, device=features.device,
            dtype=features.dtype)
        return torch.cat((features[..., :joints.start], features[..., joints] + offset,
                          features[..., joints.stop:]), dim=-1)

    def loss_frames(self, batch: int, frames: int, device: torch.device | None = None
                    ) -> Tensor | None:
        """(batch, K) frame indices the FK terms are evaluated on: every
        ``loss_frame_stride``-th frame from a random phase per window (K = frames // stride),
        or None (every frame) when the stride is 1."""
        stride = min(self.config.loss_frame_stride, frames)
        if stride == 1:
            return None
        phase = torch.randint(stride, (batch, 1), device=device)
        return phase + stride * torch.arange(frames // stride, device=device)

    def loss_poses(self, features: Tensor, reconstruction: Tensor, mask: Tensor | None,
                   frames: Tensor | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The reference (no gradient) and reconstructed `pose` dicts on ``frames``."""
        with torch.no_grad():
            reference = self.pose(features, mask, frames)
        return reference, self.pose(reconstruction, mask, frames)

    def loss_terms(self, features: Tensor, mask: Tensor | None, out: dict[str, Tensor],
                   reference: dict[str, Tensor], pose: dict[str, Tensor],
                   frames: Tensor | None) -> dict[str, Tensor]:
        """The scalar loss terms (see `loss`) from the forward pass ``out`` and the poses."""
        frame_mask = mask if mask is None or frames is None else select_frames(mask, frames)
        terms = self.reconstruction_terms(reference, pose)
        result = {name: masked_mean(value, frame_mask) for name, value in terms.items()}
        result["kl"] = masked_mean(gaussian_kl(out["mean"], out["std"]).mean(-1), mask)
        result["loss"] = result["recon"] + self.config.kl_weight * result["kl"]
        weights = self.loss_weights()
        if self.config.feature_loss_weight > 0:
            result["feature_mse"] = masked_mean(
                (out["reconstruction"] - features).square().mean(-1), mask)
        if self.config.heading_loss_weight > 0:
            result["heading_error"] = masked_mean(self.heading_error(
                features, out["reconstruction"], mask), mask)
        for name, weight in weights.items():
            if name in result and weight > 0:
                result["loss"] = result["loss"] + weight * result[name]
        return result

    def heading_error(self, features: Tensor, reconstruction: Tensor,
                      mask: Tensor | None = None) -> Tensor:
        """(B, T) rad: |integrated yaw of ``reconstruction`` - that of ``features``| (both
        (B, T, 66) normalized, integrated from the window start as in `pose`)."""
        rate = FEATURE_SLICES["yaw_rate"].start
        error = (reconstruction[..., rate] - features[..., rate]) * self.feature_std[rate]
        if mask is not None:
            error = error * mask
        return (torch.cumsum(error, dim=-1) - error).abs() * self.config.dt

    @torch.no_grad()
    def reconstruct(self, features: Tensor, mask: Tensor | None = None) -> Tensor:
        """Encode to the posterior mean and decode: (B, T, 66) normalized -> normalized."""
        mean, _ = self.encode(features, mask)
        return self.decode(torch.tanh(mean))


def select_frames(values: Tensor, frames: Tensor) -> Tensor:
    """(B, T, ...) -> (B, K, ...): the frames ``frames`` (B, K) int64 of each window."""
    index = frames.reshape(frames.shape + (1,) * (values.dim() - 2))
    return torch.take_along_dim(values, index, dim=1)


def bounded_quat_dist_squared(a: Tensor, b: Tensor) -> Tensor:
    """Square of dm_control's `bounded_quat_dist` (half the rotation angle, <= pi/2) of
    (..., 4) unit quaternions: d = arccos |a.b| = 2 atan2(|a - b'|, |a + b'|) with
    b' = sign(a.b) b (accurate for small angles). Its gradient is the closed form
    d(d^2)/da = -2 (d / sin d) b' (tangent to the unit sphere where it matters), finite at d = 0.
    """
    return _BoundedQuatDistSquared.apply(a, b)


class _BoundedQuatDistSquared(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a: Tensor, b: Tensor) -> Tensor:
        sign = torch.where((a * b).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        b_aligned = b * sign
        minus = (a - b_aligned).square().sum(-1).sqrt()
        plus = (a + b_aligned).square().sum(-1).sqrt()
        dist = 2.0 * torch.atan2(minus, plus)
        # d / sin(d) -> 1 + d^2 / 6 near 0
        ratio = torch.where(dist > 1e-3, dist / torch.sin(dist).clamp_min(1e-12),
                            1.0 + dist.square() / 6.0)
        ctx.save_for_backward(a, b_aligned, ratio, sign)
        return dist.square()

    @staticmethod
    def backward(ctx, grad: Tensor):
        a, b_aligned, ratio, sign = ctx.saved_tensors
        scale = (-2.0 * grad * ratio)[..., None]
        grad_a = scale * b_aligned if ctx.needs_input_grad[0] else None
        grad_b = scale * a * sign if ctx.needs_input_grad[1] else None
        return grad_a, grad_b


# ---------------------------------------------------------------------------------------------
# Evaluation metrics on pose dicts (as returned by `MotionVAE.pose`)

def mpjpe_root_frame_cm(reference: dict[str, Tensor], pose: dict[str, Tensor]) -> Tensor:
    """(...,) cm: per frame, mean over the 31 tracked bodies of the position error with each
    pose expressed in its own root frame (root position and orientation removed)."""
    def local(p: dict[str, Tensor]) -> Tensor:
        return quat_rotate(quat_conj(p["root_quat"])[..., None, :],
                           p["body_pos"] - p["root_pos"][..., None, :])
    return 100.0 * (local(pose) - local(reference)).norm(dim=-1).mean(-1)


def root_orientation_error_deg(reference: dict[str, Tensor], pose: dict[str, Tensor]) -> Tensor:
    """(...,) degrees: rotation angle between the world root orientations."""
    return torch.rad2deg(quat_angle(reference["root_quat"], pose["root_quat"]))


def joint_angle_error_deg(reference: dict[str, Tensor], pose: dict[str, Tensor]) -> Tensor:
    """(...,) degrees: mean absolute hinge angle error over the 56 joints."""
    return torch.rad2deg((pose["joints"] - reference["joints"]).abs().mean(-1))


HEADING_WINDOW = 256
"""Frames per window of the windowed root-orientation error (the paper's training window)."""


def windowed_root_orientation_error_deg(reference: Tensor, reconstruction: Tensor, dt: float,
                                        window: int = HEADING_WINDOW) -> Tensor:
    """(T,) degrees: root orientation error of (T, 66) *un-normalized* features with both
    integrated afresh from the same start (XY 0, yaw 0) at frames 0, window, 2 window, ...:
    the heading drift a window accumulates, not the whole clip's (the last window may be
    shorter)."""
    frames = reference.shape[0]
    pad = (-frames) % window

    def windows(features: Tensor) -> Tensor:
        padded = torch.cat((features, features[-1:].expand(pad, -1))) if pad else features
        return padded.reshape(-1, window, features.shape[-1])

    mask = (torch.arange(frames + pad, device=reference.device) < frames).reshape(-1, window)
    _, reference_quat, _ = integrate_root(windows(reference), dt, mask=mask)
    _, quat, _ = integrate_root(windows(reconstruction), dt, mask=mask)
    return torch.rad2deg(quat_angle(reference_quat, quat)).reshape(-1)[:frames]


@torch.no_grad()
def reconstruction_metrics(vae: MotionVAE, clips, heading_window: int = HEADING_WINDOW
                           ) -> dict[str, float]:
    """Whole clips encoded and decoded at once (posterior mean), metrics averaged over all
    frames of all clips: ``mpjpe_cm``, ``root_orientation_error_deg``,
    ``window_root_orientation_error_deg`` and ``joint_angle_error_deg``. ``clips``: iterable
    of (T, 66) normalized feature tensors. ``root_orientation_error_deg`` integrates the
    reconstruction from the clip's true start, so it includes the heading drift accumulated
    over the whole clip; the windowed figure restarts both integrations every
    ``heading_window`` frames (`windowed_root_orientation_error_deg`)."""
    was_training = vae.training
    vae.eval()
    metrics = {"mpjpe_cm": mpjpe_root_frame_cm,
               "root_orientation_error_deg": root_orientation_error_deg,
               "joint_angle_error_deg": joint_angle_error_deg}
    sums = dict.fromkeys([*metrics, "window_root_orientation_error_deg"], 0.0)
    frames = 0
    for clip in clips:
        features = torch.as_tensor(clip, dtype=vae.feature_mean.dtype,
                                   device=vae.feature_mean.device)[None]
        reconstruction = vae.reconstruct(features)
        reference, pose = vae.pose(features), vae.pose(reconstruction)
        for name, metric in metrics.items():
            sums[name] += metric(reference, pose).sum().item()
        sums["window_root_orientation_error_deg"] += windowed_root_orientation_error_deg(
            vae.denormalize(features[0]), vae.denormalize(reconstruction[0]), vae.config.dt,
            heading_window).sum().item()
        frames += features.shape[1]
    vae.train(was_training)
    return {name: (value / frames if frames else math.nan) for name, value in sums.items()}
