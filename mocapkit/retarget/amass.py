"""AMASS (SMPL+H / SMPL-X body) -> V2020 hinge angles, by per-body orientation matching.

The solver (`retarget_local_rotations`) drives V2020 from any `smpl.Skeleton` in SMPL's 22-joint
layout: the mean-shape SMPL skeleton here, the DeepMimic humanoid in `retarget.deepmimic`.

Pipeline (vectorised over frames; the Python loops run over joints and bodies only):

1. Resample first: the 22 SMPL local rotations are slerped and ``trans`` is lerped to the
   output times t_k = k * dt (`kinematics.resample.output_times`), so everything after runs at
   the output rate (3.6x fewer frames than a 120 Hz source at dt = 0.03 s).
2. Mean-shape SMPL forward kinematics (`retarget.smpl`): world joint orientations G_j;
   pelvis_world = trans + J0 (J0 not rotated by the root orientation).
3. Each V2020 body b driven by SMPL joint s(b) (`BODY_MAP`, the paper's table) gets the desired
   world orientation D_b = G_s(b) * A_b, A_b being b's orientation in the *aligned rest pose*
   (`aligned_rest_hinges`, below): the SMPL zero pose maps exactly to that pose, not to V2020's
   own rest pose.
4. Walking the V2020 tree from the root, b's local rotation is taken relative to its parent's
   *achieved* orientation (after the parent's dof projection and clipping), so residuals do not
   accumulate down the chain. 3-dof bodies: intrinsic Z-Y-X decomposition; 2- and 1-dof
   bodies: the closest rotation about their hinge axes (`quaternions.closest_two_axis`,
   `quaternions.twist_angle`), except knees and elbows (`AIMED_HINGES`), whose angle aims the
   shank / forearm (the twist about the bone goes to the foot rz / wrist ry instead of being
   mixed into the flexion). Angles are clipped to the V2020 ranges (to the end nearer on the
   circle) and counted. Head, finger and thumb hinges stay 0.
5. Root orientation = G_pelvis: ``root_orient`` already holds the body model's Y-up -> Z-up
   turn and both body frames are x = left, y = up, z = forward, so the source heading is kept
   (the AMASS zero pose faces world -y). Root position: V2020's hip centre is put at SMPL's
   hip centre scaled by `leg_scale` (V2020 / SMPL mean-shape hip-knee-ankle length, about the
   world origin). Not placed on the ground (`retarget.ground` does that).

Aligned rest pose, from the SMPL zero-pose bone directions: thighs and upper arms are swung
from V2020's rest direction (legs splayed 20 deg, SMPL's 5.2 deg) onto SMPL's and twisted about
the bone so the knee hinge is closest to SMPL's x axis and the elbow hinge to SMPL's vertical
y axis (the T-pose elbow flexion axis; V2020's humerus rest is twisted 30 deg away from it);
shanks and forearms take the knee / elbow angle closest to SMPL's bone; feet are flat (the foot
under a straight leg, pitched until its sole capsules are level: foot rx ~ -16 deg, as in CMU
data) and point where V2020's foot points (SMPL's ankle -> toe-base line is not the foot axis);
the wrist twist keeps V2020's rest palm-down hand, which is SMPL's T-pose hand. Trunk, neck,
clavicles, toes and hands keep V2020's rest. One-hinge knees and elbows cannot reproduce the
sideways kinks of the SMPL mean-shape zero pose (shanks 7-8 deg, forearms 5 deg out of the
hinge plane), nor the elbow carrying angle of nearly straight arms in real fits (the forearm
then deviates up to ~15 deg).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics import v2020
from mocapkit.kinematics.resample import check_dt, lerp, output_times
from mocapkit.retarget import smpl
from mocapkit.sources.amass import AmassMotion
from mocapkit.sources.base import Retargeted, SourceMotion

CLIP_TOLERANCE = 1e-6
"""Radians beyond a joint range that count as clipped."""
KEYPOINT_FRAMES = 1000
"""The keypoint error is averaged over at most this many evenly spaced frames."""


@dataclass(frozen=True)
class BodyMap:
    """V2020 ``body`` follows the world orientation of SMPL ``joint``; with ``fraction`` < 1 it
    follows the joint's parent turned by that fraction of the joint's local rotation."""

    body: str
    joint: str
    fraction: float = 1.0


BODY_MAP: tuple[BodyMap, ...] = tuple(
    [BodyMap(f"{v}{part}", f"{s}_{joint}") for v, s in (("l", "L"), ("r", "R"))
     for part, joint in (("femur", "hip"), ("tibia", "knee"), ("foot", "ankle"), ("toes", "foot"),
                         ("clavicle", "collar"), ("humerus", "shoulder"), ("radius", "elbow"),
                         ("wrist", "wrist"), ("hand", "wrist"))]
    + [BodyMap("lowerback", "spine1"), BodyMap("upperback", "spine2"),
       BodyMap("thorax", "spine3"), BodyMap("lowerneck", "neck", 0.5),
       BodyMap("upperneck", "neck")]
)
"""The per-body mapping (design.md section 3): hips -> femur, knee -> tibia, ankle -> foot,
toe -> toes, spine1/2 -> lower/upperback, chest (spine3) -> thorax, neck -> lower (half) and
upper neck, collar -> clavicle, shoulder -> humerus, elbow -> radius, wrist -> wrist (twist)
and hand; head, fingers and thumbs are not driven (hinges 0)."""

AIMED_HINGES: dict[str, str] = {"ltibia": "lfoot", "rtibia": "rfoot", "lradius": "lwrist",
                                "rradius": "rwrist"}
"""Knee and elbow hinge bodies -> the body ending their bone. Their angle aims the bone (shank,
forearm) at SMPL's; the twist about the bone is not lost but taken by the foot rz / wrist ry
(the closest rotation would mix that twist into the flexion angle)."""

KEYPOINTS: tuple[tuple[str, str], ...] = (
    ("lwrist", "L_wrist"), ("rwrist", "R_wrist"), ("lfoot", "L_ankle"), ("rfoot", "R_ankle"),
    ("head", "head"),
)
"""(V2020 body, SMPL joint) pairs of the keypoint error: wrists, ankles, head."""


@dataclass(frozen=True)
class _Body:
    name: str
    parent: int  # index into _Chain.bodies, -1 for the root
    offset: np.ndarray  # (3,) m, position in the parent frame
    rest_quat: np.ndarray  # (4,) wxyz, orientation in the parent frame at zero hinges
    hinges: np.ndarray  # indices into v2020.JOINT_NAMES, in the model's (z, y, x) order
    axes: np.ndarray  # (k, 3) hinge axes in the body frame
    ranges: np.ndarray  # (k, 2) radians
    rest_map: np.ndarray  # (4, 4): rest_quat * q == rest_map @ q
    bone: np.ndarray | None = None  # (3,) unit, body frame: aim this bone (knee, elbow hinges)


@dataclass(frozen=True)
class _Chain:
    """The V2020 tree from ``root`` down (parents before children) and the alignment."""

    bodies: tuple[_Body, ...]
    index: dict[str, int]
    drivers: dict[int, BodyMap]  # body index -> mapping
    aligned: np.ndarray  # (B, 4) A_b: orientations of the aligned rest pose, root = identity
    to_local: dict[int, np.ndarray]  # driven body -> (4, 4), see _local_maps
    aligned_hinges: np.ndarray  # (56,) radians
    hip_centre: np.ndarray  # (3,) m, root frame
    leg_scale: float


def _hinge_angles(local: np.ndarray, body: _Body) -> np.ndarray:
    """Hinge angles (k, T) of a body's local rotations (4, T): intrinsic Z-Y-X for 3 dofs, the
    closest rotation about the axes for 1 and 2 dofs, the bone-aiming angle for knees/elbows."""
    if body.bone is not None:
        aimed = quat.rotate(local, body.bone)
        normal = np.cross(body.axes[0], body.bone)
        return np.arctan2(normal @ aimed, body.bone @ aimed)[None]
    return quat.hinge_angles(local, body.axes)


def _clip(angles: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Angles (k, T) in [-pi, pi] clipped to ranges (k, 2), an out-of-range value going to the
    end nearer on the circle (179 deg against [-160, 20] deg gives -160, not 20)."""
    low, high = ranges[:, :1], ranges[:, 1:]
    below, above = angles < low, angles > high
    if not (below.any() or above.any()):
        return angles
    to_low = np.where(below, (low - angles) <= (angles + 2 * np.pi - high),
                      (low + 2 * np.pi - angles) < (angles - high))
    return np.where(below | above, np.where(to_low, low, high), angles)


def _solve(bodies: tuple[_Body, ...], root: np.ndarray, drivers: dict[int, np.ndarray],
           to_local: dict[int, np.ndarray]) -> tuple[np.ndarray, dict[int, np.ndarray], np.ndarray]:
    """Walk the tree from the root orientation (4, T) and set the hinges of every body in
    ``drivers``: its local rotation is to_local[b] @ (conj(parent) * drivers[b]), the parent
    being its *achieved* orientation (to_local folds the constant rest and alignment
    rotations, see `_local_maps`). Other bodies keep zero hinges.

    Returns ``(hinges (56, T), orientations {body index: (4, T)} of the driven bodies and their
    ancestors, clip_excess (56, T) radians each hinge was moved by clipping)``.
    """
    num_frames = root.shape[1]
    hinges = np.zeros((v2020.NUM_JOINTS, num_frames))
    excess = np.zeros((v2020.NUM_JOINTS, num_frames))
    needed = set()
    for b in drivers:
        while b > 0:
            needed.add(b)
            b = bodies[b].parent
    orientations = {0: root}
    for b in sorted(needed):
        body = bodies[b]
        parent = orientations[body.parent]
        if b not in drivers or not len(body.hinges):
            orientations[b] = quat.multiply(parent, body.rest_quat)
            continue
        local = to_local[b] @ quat.multiply(quat.conjugate(parent), drivers[b])
        wanted = _hinge_angles(local, body)
        angles = _clip(wanted, body.ranges)
        hinges[body.hinges] = angles
        excess[body.hinges] = np.abs(angles - wanted)
        turned = body.rest_map @ quat.from_axis_angles(body.axes, angles)
        orientations[b] = quat.multiply(parent, turned)
    return hinges, orientations, excess


def _local_maps(bodies: tuple[_Body, ...], alignment: dict[int, np.ndarray]
                ) -> dict[int, np.ndarray]:
    """Body -> (4, 4) M with local = M @ (conj(parent) * driver): local = conj(rest) *
    conj(parent) * driver * alignment."""
    return {b: quat.linear_map(left=quat.conjugate(bodies[b].rest_quat), right=a)
            for b, a in alignment.items()}


def _positions(bodies: tuple[_Body, ...], root_position: np.ndarray,
               orientations: dict[int, np.ndarray], targets: list[int]) -> np.ndarray:
    """(3, len(targets), T) world positions of the target bodies' origins (their ancestors'
    orientations must be in ``orientations``)."""
    positions: dict[int, np.ndarray] = {0: root_position}

    def position(b: int) -> np.ndarray:
        if b not in positions:
            parent = bodies[b].parent
            positions[b] = position(parent) + quat.rotate(orientations[parent], bodies[b].offset)
        return positions[b]

    return np.stack([position(b) for b in targets], axis=1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _twist_to_axis(bone: np.ndarray, axis: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation about unit ``bone`` taking ``axis`` closest to ``target`` (both projected
    perpendicular to the bone)."""
    a = _unit(axis - bone * (axis @ bone))
    t = _unit(target - bone * (target @ bone))
    return quat.about_axis(bone, np.arctan2(np.cross(a, t) @ bone, a @ t))


def _aligned_targets(bodies: tuple[_Body, ...], index: dict[str, int],
                     soles: dict[str, np.ndarray], skeleton: smpl.Skeleton
                     ) -> dict[int, np.ndarray]:
    """World orientations (root = identity) of the aligned rest pose for the bodies whose
    hinges it sets (all other hinges stay 0), from ``skeleton``'s zero pose. ``soles``: foot
    body -> heel-to-toe direction of its sole geoms in the body frame."""
    rest = [quat.IDENTITY]
    for body in bodies[1:]:
        rest.append(quat.multiply(rest[body.parent], body.rest_quat))
    rest = np.array(rest)
    zero_pose = skeleton.zero_pose_positions()

    def smpl_bone(joint: str) -> np.ndarray:
        """Zero-pose direction of the bone ending at ``joint``."""
        child = smpl.joint_index(joint)
        return _unit(zero_pose[child] - zero_pose[smpl.PARENTS[child]])

    def v2020_bone(child: str, orientation: np.ndarray) -> np.ndarray:
        """Direction of ``child``'s offset from its parent body posed at ``orientation``."""
        return _unit(quat.rotate(orientation, bodies[index[child]].offset))

    targets = {}
    for v, s in (("l", "L"), ("r", "R")):
        # (upper body, lower body, end body, SMPL joints ending the two bones, hinge axis target)
        for upper, lower, end, middle_joint, end_joint, hinge_target in (
                ("femur", "tibia", "foot", "knee", "ankle", quat.AXES[0]),
                ("humerus", "radius", "wrist", "elbow", "wrist", skeleton.elbow_axis)):
            u, m = index[v + upper], index[v + lower]
            upper_bone, lower_bone = smpl_bone(f"{s}_{middle_joint}"), smpl_bone(f"{s}_{end_joint}")
            swung = quat.multiply(quat.swing(v2020_bone(v + lower, rest[u]), upper_bone), rest[u])
            hinge_axis = quat.rotate(quat.multiply(swung, bodies[m].rest_quat), bodies[m].axes[0])
            hinge_target = hinge_target * np.sign(hinge_axis @ hinge_target)
            targets[u] = quat.multiply(_twist_to_axis(upper_bone, hinge_axis, hinge_target), swung)
            straight = quat.multiply(targets[u], bodies[m].rest_quat)
            bend = quat.swing(v2020_bone(v + end, straight), lower_bone)
            targets[m] = quat.multiply(bend, straight)
        # Feet: flat -- V2020's foot under a straight leg (the femur's 20 deg splay removed),
        # pitched until its sole capsules are level. Not turned to SMPL's ankle -> toe-base line
        # (12.5 deg toe-out), which is not the foot's axis: on the real AMASS sample it points
        # 14-18 deg more outward than the heel -> toe markers, V2020's own foot within 2 deg.
        under_leg = quat.multiply(quat.conjugate(rest[index[v + "femur"]]), rest[index[v + "foot"]])
        sole = quat.rotate(under_leg, soles[v + "foot"])
        level = quat.about_axis(quat.AXES[0], np.arctan2(sole[1], sole[2]))
        targets[index[v + "foot"]] = quat.multiply(level, under_leg)
        # Wrist twist: V2020's rest hand (palm down, as SMPL's T-pose) carried onto SMPL's forearm.
        forearm = quat.swing(v2020_bone(v + "wrist", rest[index[v + "radius"]]),
                             smpl_bone(f"{s}_wrist"))
        targets[index[v + "wrist"]] = quat.multiply(forearm, rest[index[v + "wrist"]])
    return targets


def _soles(model, bodies: tuple[_Body, ...], index: dict[str, int]) -> dict[str, np.ndarray]:
    """Foot body -> unit heel-to-toe direction (body frame): the mean axis of its capsules."""
    soles = {}
    for foot in ("lfoot", "rfoot"):
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, v2020.WALKER_PREFIX + foot)
        capsules = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body_id
                    and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        axis = np.mean([quat.rotate(model.geom_quat[g], quat.AXES[2]) for g in capsules], axis=0)
        toes = bodies[index[foot[0] + "toes"]].offset
        soles[foot] = _unit(axis * np.sign(axis @ toes))
    return soles


@functools.lru_cache(maxsize=4)
def _chain(skeleton: smpl.Skeleton = smpl.MEAN_SHAPE) -> _Chain:
    """The V2020 tree and its alignment to ``skeleton``'s zero pose (cached per skeleton)."""
    model, model_index = v2020.shared_model()
    joint_of = {int(j): k for k, j in enumerate(model_index.joint_ids)}
    root_id = model_index.root_body
    ids = [root_id] + [b for b in range(root_id + 1, model.nbody)
                       if model.body_rootid[b] == model.body_rootid[root_id]]
    position = {body_id: k for k, body_id in enumerate(ids)}
    bodies = []
    for body_id in ids:
        first = model.body_jntadr[body_id]
        joints = [joint_of[j] for j in range(first, first + model.body_jntnum[body_id])
                  if j in joint_of]
        bodies.append(_Body(
            name=v2020.strip_prefix(model.body(body_id).name),
            parent=-1 if body_id == root_id else position[model.body_parentid[body_id]],
            offset=model.body_pos[body_id].copy(), rest_quat=model.body_quat[body_id].copy(),
            hinges=np.array(joints, dtype=np.int64),
            axes=model.jnt_axis[model_index.joint_ids[joints]].reshape(-1, 3),
            ranges=model_index.joint_range[joints].reshape(-1, 2),
            rest_map=quat.linear_map(left=model.body_quat[body_id]),
        ))
    index = {body.name: k for k, body in enumerate(bodies)}
    for hinge_body, child in AIMED_HINGES.items():
        bodies[index[hinge_body]] = dataclasses.replace(
            bodies[index[hinge_body]], bone=_unit(bodies[index[child]].offset))
    bodies = tuple(bodies)
    drivers = {index[m.body]: m for m in BODY_MAP}
    targets = _aligned_targets(bodies, index, _soles(model, bodies, index), skeleton)
    aligned_hinges, achieved, _ = _solve(bodies, quat.IDENTITY[:, None],
                                         {b: t[:, None] for b, t in targets.items()},
                                         _local_maps(bodies, {b: quat.IDENTITY for b in targets}))
    aligned = np.tile(quat.IDENTITY, (len(bodies), 1))
    for b, orientation in achieved.items():
        aligned[b] = orientation[:, 0]
    # Bodies the aligned pose does not turn follow their parent (e.g. toes, hands, spine).
    for b, body in enumerate(bodies[1:], start=1):
        if b not in achieved:
            aligned[b] = quat.multiply(aligned[body.parent], body.rest_quat)
    hips = [(bodies[index[s + "hipjoint"]], bodies[index[s + "femur"]]) for s in "lr"]
    hip_centre = np.mean([joint.offset + quat.rotate(joint.rest_quat, femur.offset)
                          for joint, femur in hips], axis=0)
    leg = np.mean([np.linalg.norm(bodies[index[s + "tibia"]].offset)
                   + np.linalg.norm(bodies[index[s + "foot"]].offset) for s in "lr"])
    return _Chain(bodies=bodies, index=index, drivers=drivers, aligned=aligned,
                  to_local=_local_maps(bodies, {b: aligned[b] for b in drivers}),
                  aligned_hinges=aligned_hinges[:, 0],
                  hip_centre=hip_centre,
                  leg_scale=float(leg / skeleton.leg_length))


def aligned_rest_hinges(skeleton: smpl.Skeleton = smpl.MEAN_SHAPE) -> np.ndarray:
    """(56,) radians: the V2020 hinges of the aligned rest pose (what ``skeleton``'s zero pose
    maps to; nonzero only for femur, tibia, foot, humerus, radius and wrist hinges)."""
    return _chain(skeleton).aligned_hinges.copy()


def leg_scale(skeleton: smpl.Skeleton = smpl.MEAN_SHAPE) -> float:
    """V2020 leg length / the skeleton's leg length (hip->knee->ankle); SMPL mean shape ~1.26."""
    return _chain(skeleton).leg_scale


def _resampled_local_rotations(motion: AmassMotion, fps: float, times: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """SMPL local rotations slerped to ``times`` (s), (4, 22, T) wxyz (`quaternions` layout),
    and trans lerped, (3, T) m."""
    num_frames = len(motion.trans)
    position = lerp(np.arange(num_frames, dtype=np.float64), fps, times)
    left = np.minimum(np.floor(position).astype(np.int64), max(num_frames - 2, 0))
    right = np.minimum(left + 1, num_frames - 1)

    def rotations(frames: np.ndarray) -> np.ndarray:
        rotvecs = np.concatenate([motion.root_orient[frames].T[:, None],
                                  motion.body_pose[frames].transpose(2, 1, 0)], axis=1)
        return quat.from_rotvec(rotvecs)

    local = quat.slerp(rotations(left), rotations(right), np.clip(position - left, 0.0, 1.0))
    return local, lerp(motion.trans, fps, times).T


def _keypoint_error_cm(chain: _Chain, skeleton: smpl.Skeleton, root_position: np.ndarray,
                       orientations: dict[int, np.ndarray], source_orientations: np.ndarray,
                       pelvis: np.ndarray, frames: np.ndarray) -> float:
    """Mean distance (cm) of wrists, ankles and head, V2020 vs the source skeleton scaled by
    ``leg_scale``, each relative to its hip centre, over the given frames."""
    bodies = [chain.index[name] for name in ("lfemur", "rfemur") + tuple(b for b, _ in KEYPOINTS)]
    v2020_points = _positions(chain.bodies, root_position[:, frames],
                              {b: o[:, frames] for b, o in orientations.items()}, bodies)
    v2020_points = v2020_points[:, 2:] - v2020_points[:, :2].mean(axis=1, keepdims=True)
    source_points = skeleton.joint_positions(source_orientations[:, :, frames], pelvis[:, frames])
    hips = source_points[:, [smpl.joint_index("L_hip"), smpl.joint_index("R_hip")]]
    hips = hips.mean(axis=1, keepdims=True)
    source_points = source_points[:, [smpl.joint_index(j) for _, j in KEYPOINTS]] - hips
    error = np.linalg.norm(v2020_points - chain.leg_scale * source_points, axis=0)
    return float(100.0 * error.mean())


def retarget_amass(source: SourceMotion, dt: float) -> Retargeted:
    """V2020 qpos (T, 63) at t_k = k * dt of an AMASS clip (`load_amass`), hinges clipped to the
    V2020 ranges, heading and world position kept (positions scaled by `leg_scale`), not yet
    placed on the ground (`retarget_local_rotations` gives the ``report``)."""
    dt = check_dt(dt)
    motion: AmassMotion = source.data
    times = output_times(source.num_frames, source.fps, dt)
    local, trans = _resampled_local_rotations(motion, source.fps, times)
    return retarget_local_rotations(local, trans, smpl.MEAN_SHAPE)


def retarget_local_rotations(local: np.ndarray, trans: np.ndarray,
                             skeleton: smpl.Skeleton) -> Retargeted:
    """V2020 qpos (T, 63) from a ``skeleton``'s motion at the output times: ``local`` (4, 22, T)
    wxyz local rotations in `smpl.JOINT_NAMES` order (joint 0: the root orientation in the
    Z-up world), ``trans`` (3, T) m (pelvis_world = trans + J0).

    ``report``: ``keypoint_error_cm`` (mean distance of wrists, ankles and head between the
    V2020 clip and the source skeleton scaled by `leg_scale`, both relative to their hip
    centre; on at most `KEYPOINT_FRAMES` evenly spaced frames), ``clipped_fraction`` (share
    of hinge values clipped) and ``max_clip_deg`` (largest clipping).
    """
    chain = _chain(skeleton)
    orientations = smpl.global_orientations(local)

    drivers = {}
    for b, mapping in chain.drivers.items():
        joint = smpl.joint_index(mapping.joint)
        if mapping.fraction == 1.0:
            drivers[b] = orientations[:, joint]
        else:
            partial = quat.slerp(quat.IDENTITY[:, None], local[:, joint], mapping.fraction)
            drivers[b] = quat.multiply(orientations[:, smpl.PARENTS[joint]], partial)
    root = orientations[:, 0]  # the aligned root is V2020's rest root: A_root = identity
    hinges, body_orientations, clip_excess = _solve(chain.bodies, root, drivers, chain.to_local)
    clipped = clip_excess > CLIP_TOLERANCE

    pelvis = trans + skeleton.pelvis_j0[:, None]
    source_hips = pelvis + quat.rotate(root, skeleton.hip_centre)
    root_position = chain.leg_scale * source_hips - quat.rotate(root, chain.hip_centre)
    qpos = np.ascontiguousarray(np.concatenate([root_position, root, hinges]).T)

    num_frames = qpos.shape[0]
    frames = np.linspace(0, num_frames - 1, min(num_frames, KEYPOINT_FRAMES))
    frames = np.unique(frames.round().astype(np.int64))
    report = {
        "keypoint_error_cm": _keypoint_error_cm(chain, skeleton, root_position,
                                                body_orientations, orientations, pelvis,
                                                frames),
        "clipped_fraction": float(clipped.mean()),
        "max_clip_deg": float(np.degrees(clip_excess.max())),
    }
    return Retargeted(
        qpos=qpos, clipped_frames=int(clipped.any(axis=0).sum()),
        clipped_joints=[v2020.JOINT_NAMES[j] for j in np.flatnonzero(clipped.any(axis=1))],
        report=report,
    )
