"""VAE input features (layout, inverse, heading invariance), the FK loss, KL and metrics."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocapkit.kinematics import v2020
from mocapkit.kinematics.vae_features import (
    FEATURE_NAMES,
    FEATURE_SLICES,
    NUM_VAE_FEATURES,
    feature_statistics,
    integrate_root,
    start_pose,
    vae_features,
    vae_features_to_qpos,
)
from mocapkit.models.losses import gaussian_kl
from mocapkit.models.vae import (
    RECON_OPTIMUM,
    MotionVAE,
    VAEConfig,
    bounded_quat_dist_squared,
    joint_angle_error_deg,
    mpjpe_root_frame_cm,
    reconstruction_metrics,
    root_orientation_error_deg,
)

DT = 0.03


def smooth_clip(num_frames: int, seed: int = 0, turns: float = 2.0) -> np.ndarray:
    """(T, 63) qpos: the root walks a curve turning ``turns`` full circles (yaw crossing +-pi),
    tilting a little; hinges follow smooth sinusoids inside their ranges."""
    rng = np.random.default_rng(seed)
    _, index = v2020.shared_model()
    t = np.arange(num_frames) * DT
    yaw = 2 * np.pi * turns * t / t[-1] + 0.3
    qpos = np.empty((num_frames, v2020.NQ))
    qpos[:, 0] = 1.5 * np.cos(yaw) + 0.2 * t
    qpos[:, 1] = 1.5 * np.sin(yaw)
    qpos[:, 2] = 1.0 + 0.05 * np.sin(3 * t)
    tilt = Rotation.from_rotvec(0.2 * np.stack((np.sin(2 * t), np.cos(1.3 * t), 0 * t), 1))
    root = Rotation.from_euler("z", yaw[:, None]) * tilt * Rotation.from_quat([0.5, 0.5, 0.5, 0.5])
    qpos[:, 3:7] = root.as_quat(scalar_first=True)
    low, high = index.joint_range.T
    phase = rng.uniform(0, 2 * np.pi, v2020.NUM_JOINTS)
    freq = rng.uniform(0.5, 2.0, v2020.NUM_JOINTS)
    wave = 0.5 + 0.4 * np.sin(freq * t[:, None] + phase)
    qpos[:, 7:] = low + wave * (high - low)
    return qpos


def rotate_clip(qpos: np.ndarray, angle: float, shift=(0.0, 0.0)) -> np.ndarray:
    """The clip turned by ``angle`` about world z (through the origin), then moved by shift."""
    turn = Rotation.from_euler("z", angle)
    out = qpos.copy()
    out[:, 0:3] = turn.apply(qpos[:, 0:3])
    out[:, 0:2] += shift
    out[:, 3:7] = (turn * Rotation.from_quat(qpos[:, 3:7], scalar_first=True)).as_quat(
        scalar_first=True)
    return out


def assert_same_qpos(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    assert np.abs(a[:, :3] - b[:, :3]).max() < tol
    sign = np.sign((a[:, 3:7] * b[:, 3:7]).sum(1, keepdims=True))
    assert np.abs(a[:, 3:7] - sign * b[:, 3:7]).max() < tol
    assert np.abs(a[:, 7:] - b[:, 7:]).max() < tol


# -- features ---------------------------------------------------------------------------------
def test_feature_layout_is_documented_and_complete():
    assert NUM_VAE_FEATURES == 66 == len(FEATURE_NAMES)
    covered = sorted(i for s in FEATURE_SLICES.values() for i in range(s.start, s.stop))
    assert covered == list(range(NUM_VAE_FEATURES))
    assert FEATURE_NAMES[FEATURE_SLICES["joints"]] == v2020.JOINT_NAMES


def test_features_invert_to_the_clip():
    qpos = smooth_clip(200)
    features = vae_features(qpos, DT)
    assert features.shape == (200, NUM_VAE_FEATURES)
    xy, yaw = start_pose(qpos)
    assert_same_qpos(vae_features_to_qpos(features, DT, xy, yaw), qpos, 1e-9)


def test_features_known_values_for_straight_walk():
    qpos = np.tile(v2020.rest_qpos(), (10, 1))
    qpos[:, 0] = 1.2 * DT * np.arange(10)  # 1.2 m/s along +x, facing +x
    features = vae_features(qpos, DT)
    np.testing.assert_allclose(features[:, 0], 1.2, atol=1e-12)  # forward
    np.testing.assert_allclose(features[:, 1:3], 0.0, atol=1e-12)  # no sideways, no turning
    np.testing.assert_allclose(features[:, 3], v2020.UPRIGHT_ROOT_HEIGHT)
    # heading-free orientation of the upright pose: body left = world y, body up = world z
    np.testing.assert_allclose(features[:, 4:10], [[0, 1, 0, 0, 0, 1]] * 10, atol=1e-12)


@pytest.mark.parametrize("angle", [np.pi / 2, -2.5, np.pi])
def test_features_are_heading_invariant(angle):
    qpos = smooth_clip(120, seed=1)
    turned = rotate_clip(qpos, angle, shift=(3.0, -1.0))
    np.testing.assert_allclose(vae_features(turned, DT), vae_features(qpos, DT), atol=1e-9)
    # only the integration start differs: the features of the north clip rebuild the east one
    xy, yaw = start_pose(turned)
    turn = yaw - start_pose(qpos)[1]
    assert np.isclose(np.angle(np.exp(1j * turn)), np.angle(np.exp(1j * angle)))
    assert_same_qpos(vae_features_to_qpos(vae_features(qpos, DT), DT, xy, yaw), turned, 1e-9)


def test_integration_ignores_padded_frames():
    features = torch.from_numpy(vae_features(smooth_clip(50), DT))
    mask = torch.ones(50, dtype=torch.bool)
    mask[40:] = False
    garbage = features.clone()
    garbage[40:] = torch.randn(10, NUM_VAE_FEATURES) * 100
    for a, b in zip(integrate_root(features, DT, mask=mask),
                    integrate_root(garbage, DT, mask=mask)):
        torch.testing.assert_close(a[:40], b[:40])


def test_features_and_inverse_accept_negative_stride_views():
    qpos = smooth_clip(30)[::-1]  # e.g. a clip played backwards: a view, not a copy
    np.testing.assert_array_equal(vae_features(qpos, DT), vae_features(qpos.copy(), DT))
    features = vae_features(qpos.copy(), DT)[::-1]
    np.testing.assert_array_equal(vae_features_to_qpos(features, DT),
                                  vae_features_to_qpos(features.copy(), DT))


def test_feature_statistics_floor_constant_dims():
    features = vae_features(np.tile(v2020.rest_qpos(), (5, 1)), DT)
    mean, std = feature_statistics(features)
    assert mean.shape == std.shape == (NUM_VAE_FEATURES,)
    assert (std >= 1e-3).all()


# -- the VAE ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip_features() -> torch.Tensor:
    """(2, 64, 66) float32 normalized features of two clips, and their statistics."""
    raw = np.stack([vae_features(smooth_clip(64, seed=s), DT) for s in (0, 1)])
    mean, std = feature_statistics(raw.reshape(-1, NUM_VAE_FEATURES))
    return torch.as_tensor((raw - mean) / std, dtype=torch.float32), mean, std


@pytest.fixture(scope="module")
def vae(clip_features) -> MotionVAE:
    _, mean, std = clip_features
    torch.manual_seed(0)
    return MotionVAE(VAEConfig(), torch.as_tensor(mean), torch.as_tensor(std))


def test_pose_reproduces_mujoco_body_positions(vae, clip_features, v2020_model):
    from mocapkit.kinematics.motion_arrays import body_kinematics

    model, index = v2020_model
    features = clip_features[0][:1]
    qpos = vae_features_to_qpos(vae.denormalize(features)[0].double().numpy(), DT)
    pose = vae.pose(features)
    expected = body_kinematics(model, qpos).xpos[:, index.tracked_bodies]
    assert np.abs(pose["body_pos"][0].double().numpy() - expected).max() < 2e-4  # float32


def test_reconstruction_terms_at_optimum_for_identical_poses(vae, clip_features):
    pose = vae.pose(clip_features[0])
    terms = vae.reconstruction_terms(pose, pose)
    torch.testing.assert_close(terms["recon"], torch.full_like(terms["recon"], RECON_OPTIMUM))
    for name in ("d_jpos", "d_jrot"):
        assert terms[name].abs().max() == 0
    for name in ("r_root", "r_app", "r_bq"):
        torch.testing.assert_close(terms[name], torch.ones_like(terms[name]))


def test_reconstruction_terms_grow_with_perturbation(vae, clip_features):
    features = clip_features[0]
    reference = vae.pose(features)
    previous = None
    for scale in (0.01, 0.1, 0.5):
        noise = torch.randn(features.shape, generator=torch.Generator().manual_seed(0))
        noisy = features + scale * noise
        terms = {k: v.mean().item() for k, v in
                 vae.reconstruction_terms(reference, vae.pose(noisy)).items()}
        assert terms["recon"] > RECON_OPTIMUM and terms["d_jpos"] > 0 and terms["d_jrot"] > 0
        assert terms["r_bq"] < 1 and terms["r_app"] < 1 and terms["r_root"] < 1
        if previous is not None:
            assert terms["recon"] > previous["recon"]
            assert terms["d_jpos"] > previous["d_jpos"] and terms["d_jrot"] > previous["d_jrot"]
        previous = terms


def test_bounded_quat_dist_matches_dm_control():
    from dm_control.locomotion.tasks.reference_pose.rewards import bounded_quat_dist

    a = Rotation.random(64, random_state=4).as_quat(scalar_first=True)
    b = Rotation.random(64, random_state=5).as_quat(scalar_first=True)
    expected = bounded_quat_dist(a.copy(), b.copy())[:, 0] ** 2
    got = bounded_quat_dist_squared(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-10)


def test_bounded_quat_dist_gradient_is_the_tangent_gradient():
    """The closed-form backward equals autograd of the same formula on the unit sphere's
    tangent space (the FK backward ignores the radial part), including zero distance."""
    a = torch.tensor(Rotation.random(60, random_state=6).as_quat(scalar_first=True),
                     requires_grad=True)
    b = torch.tensor(Rotation.random(60, random_state=7).as_quat(scalar_first=True))
    b[:5] = a[:5].detach()  # zero distance
    b[5:10] = -a[5:10].detach()  # zero distance, opposite sign
    weights = torch.randn(60, dtype=torch.float64)
    (bounded_quat_dist_squared(a, b) * weights).sum().backward()
    closed_form, a.grad = a.grad, None
    aligned = b * torch.where((a * b).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    dist = 2 * torch.atan2((a - aligned).square().sum(-1).clamp_min(1e-30).sqrt(),
                           (a + aligned).square().sum(-1).sqrt())
    (dist.square() * weights).sum().backward()

    def tangent(g):
        return g - (g * a).sum(-1, keepdim=True) * a

    torch.testing.assert_close(tangent(closed_form), tangent(a.grad), atol=1e-10, rtol=1e-8)


def test_kl_matches_torch_distributions():
    mean, std = torch.randn(100, 32), torch.rand(100, 32) + 0.1
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(mean, std),
                                                 torch.distributions.Normal(0.0, 1.0))
    torch.testing.assert_close(gaussian_kl(mean, std), expected)


def test_loss_kl_term_and_total(vae, clip_features):
    features = clip_features[0]
    torch.manual_seed(0)
    out = vae.loss({"vae_features": features})
    mean, std = vae.encode(features)
    torch.testing.assert_close(out["kl"], gaussian_kl(mean, std).mean())
    torch.testing.assert_close(out["loss"], out["recon"] + 0.2 * out["kl"])


def test_padded_frames_contribute_nothing(vae, clip_features):
    features = clip_features[0].clone()
    mask = torch.ones(features.shape[:2], dtype=torch.bool)
    mask[1, 40:] = False
    garbage = features.clone()
    garbage[1, 40:] = 50.0
    losses = []
    for x in (features, garbage):
        torch.manual_seed(0)
        losses.append(vae.loss({"vae_features": x, "mask": mask}))
    for name in losses[0]:
        torch.testing.assert_close(losses[0][name], losses[1][name])


def test_a_clip_facing_north_reconstructs_facing_east(vae):
    """Features of a turned clip are the same, so the VAE's reconstruction of the east-facing
    clip is its reconstruction of the north-facing one, turned (integrated from its start)."""
    north = smooth_clip(64, seed=3)
    east = rotate_clip(north, -np.pi / 2, shift=(5.0, 2.0))
    def norm(q):
        return vae.normalize(torch.as_tensor(vae_features(q, DT), dtype=torch.float32))

    recon_north = vae.denormalize(vae.reconstruct(norm(north)[None]))[0].double().numpy()
    recon_east = vae.denormalize(vae.reconstruct(norm(east)[None]))[0].double().numpy()
    np.testing.assert_allclose(recon_east, recon_north, atol=1e-5)
    rebuilt = vae_features_to_qpos(recon_north, DT, *start_pose(east))
    turned = rotate_clip(vae_features_to_qpos(recon_north, DT, *start_pose(north)), -np.pi / 2,
                         shift=(5.0, 2.0))
    assert_same_qpos(rebuilt, turned, 1e-6)


def test_encode_is_deterministic_and_local(vae, clip_features):
    features = clip_features[0][:1]
    vae.train()
    mean_train, std_train = vae.encode(features)
    vae.eval()
    mean, std = vae.encode(features)
    torch.testing.assert_close(mean, mean_train, rtol=0, atol=0)
    torch.testing.assert_close(std, std_train, rtol=0, atol=0)
    # whole-clip encoding equals windowed encoding away from the window edges (receptive
    # field: 10 conv layers of kernel 3 = 10 frames each side)
    window_mean, _ = vae.encode(features[:, 10:50])
    torch.testing.assert_close(window_mean[:, 10:-10], mean[:, 20:40], atol=1e-5, rtol=0)


def test_a_gradient_step_lowers_the_loss(clip_features):
    features, mean, std = clip_features
    torch.manual_seed(1)
    model = MotionVAE(VAEConfig(channels=16, num_res_blocks=1), torch.as_tensor(mean),
                      torch.as_tensor(std))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        torch.manual_seed(0)
        loss = model.loss({"vae_features": features})["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.05


# -- metrics ------------------------------------------------------------------------------------
def test_metrics_remove_root_pose_and_measure_joint_errors(vae, clip_features):
    features = clip_features[0][:1]
    reference = vae.pose(features)
    moved = dict(reference)
    # a rigid motion of the whole body leaves the root-frame MPJPE at zero
    turn = torch.tensor([np.cos(0.4), 0, 0, np.sin(0.4)], dtype=torch.float32)
    from mocapkit.kinematics.torch_fk import quat_mul, quat_rotate

    moved["body_pos"] = quat_rotate(turn, reference["body_pos"]) + 1.0
    moved["root_pos"] = quat_rotate(turn, reference["root_pos"]) + 1.0
    moved["root_quat"] = quat_mul(turn.expand_as(reference["root_quat"]), reference["root_quat"])
    assert mpjpe_root_frame_cm(reference, moved).max() < 1e-4
    np.testing.assert_allclose(root_orientation_error_deg(reference, moved).numpy(),
                               np.rad2deg(0.8), rtol=1e-4)
    bent = dict(reference, joints=reference["joints"] + np.deg2rad(3.0))
    np.testing.assert_allclose(joint_angle_error_deg(reference, bent).numpy(), 3.0, rtol=1e-4)


def test_reconstruction_metrics_on_whole_clips(vae, clip_features):
    metrics = reconstruction_metrics(vae, [clip_features[0][0], clip_features[0][1, :30]])
    assert set(metrics) == {"mpjpe_cm", "root_orientation_error_deg", "joint_angle_error_deg",
                            "window_root_orientation_error_deg"}
    assert all(np.isfinite(v) and v > 0 for v in metrics.values())  # untrained: not perfect


def test_reconstruction_terms_are_the_papers_loss_on_dm_control_features():
    """Every term of the C.1 loss computed by hand from dm_control's own `get_features` and
    `bounded_quat_dist` on a real pose pair (two frames 0.12 s apart of the bundled CMU clip)
    equals `MotionVAE.reconstruction_terms`: pins -10, -40, -2, the weights 0.1 / 0.15 / 0.65,
    the 0.6 and the -1/2."""
    from dm_control import mjcf
    from dm_control.locomotion.tasks.reference_pose import utils
    from dm_control.locomotion.tasks.reference_pose.rewards import bounded_quat_dist

    from mocapkit.retarget.cmu import retarget_cmu
    from mocapkit.sources.cmu import bundled_clip, load_cmu

    amc, _ = bundled_clip()
    qpos = retarget_cmu(load_cmu(amc), 0.03).qpos
    arena, walker = v2020.build_dm_control_scene()
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    features = []
    for frame in (100, 104):
        utils.set_walker(physics, walker, qpos[frame], np.zeros(62))
        physics.forward()
        features.append({k: np.ravel(v).astype(np.float64)
                         for k, v in utils.get_features(physics, walker).items()})
    reference, other = features

    def delta(name):
        return other[name] - reference[name]

    d_jpos = np.abs(delta("body_positions")).mean()
    d_jrot = np.abs(delta("joints")).mean()
    r_root = np.exp(-10.0 * np.sum(delta("position") ** 2))
    r_app = np.exp(-40.0 * np.sum(delta("appendages") ** 2))
    quat_distance = bounded_quat_dist(other["body_quaternions"].reshape(31, 4),
                                      reference["body_quaternions"].reshape(31, 4))
    r_bq = np.exp(-2.0 * np.sum(quat_distance ** 2))
    recon = -0.5 * (1.0 - (d_jpos + d_jrot) / 0.6 + 0.1 * r_root + 0.15 * r_app + 0.65 * r_bq)
    assert 0.01 < r_app < 0.99 and 0.01 < r_bq < 0.99  # a pair where every term matters

    def pose(f):
        return {"root_pos": torch.tensor(f["position"]).view(1, 1, 3),
                "joints": torch.tensor(f["joints"]).view(1, 1, 56),
                "body_pos": torch.tensor(f["body_positions"]).view(1, 1, 31, 3),
                "body_quat": torch.tensor(f["body_quaternions"]).view(1, 1, 31, 4),
                "appendages": torch.tensor(f["appendages"]).view(1, 1, 5, 3)}

    terms = MotionVAE(VAEConfig()).reconstruction_terms(pose(reference), pose(other))
    expected = {"d_jpos": d_jpos, "d_jrot": d_jrot, "r_root": r_root, "r_app": r_app,
                "r_bq": r_bq, "recon": recon}
    for name, value in expected.items():
        np.testing.assert_allclose(terms[name].item(), value, rtol=1e-12, atol=1e-14,
                                   err_msg=name)
