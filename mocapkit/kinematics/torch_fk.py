"""Differentiable, batched forward kinematics of the V2020 humanoid in torch, and the rotation
helpers it is built from (quaternions are wxyz, as MuJoCo's).

`V2020ForwardKinematics` reproduces MuJoCo's `mj_kinematics` for the model of
`mocapkit.kinematics.v2020.shared_model()`: a free root joint, then a tree of bodies with fixed
offsets (``body_pos``), rest orientations (``body_quat``) and up to three hinges each
(``jnt_axis``, angles relative to ``qpos0``, rotating about the anchor ``jnt_pos``). Every
leading dimension is a batch dimension, so (B, T) windows go through in one call.

For speed (`benchmarks/train.py` times it: ``fk_forward_backward_ms``) the layer works on
"structure of arrays" tensors, (component, body, frame), so every op is one contiguous
elementwise kernel; the local rotations of all bodies are computed at once in closed form
(V2020's hinges are, per body, a subsequence of the ASF order rz, ry, rx); only the composition
with the parent loops, once per *tree level* (10 levels); and the backward is analytic
(`_ForwardKinematics`): each hinge's gradient is its world axis dotted with the moment of the
position/orientation gradients of its subtree about its anchor, accumulated level by level
(far fewer ops than autograd through the same forward).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import Tensor, addcmul, nn

# ---------------------------------------------------------------------------------------------
# Rotation helpers on (..., 4) wxyz quaternions / (..., 3, 3) matrices (any leading dims)

def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of (..., 4) wxyz quaternions (broadcasting)."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.stack(_qmul(_components(a), _components(b)), dim=-1)


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate (= inverse of a unit quaternion), (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (broadcasting)."""
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    q, v = q.expand(shape + (4,)), v.expand(shape + (3,))
    return torch.stack(_qrot(_components(q), _components(v)), dim=-1)


def quat_z(angle: Tensor) -> Tensor:
    """(..., 4) quaternions of rotations by ``angle`` (radians) about the world z axis."""
    half = 0.5 * angle
    zero = torch.zeros_like(half)
    return torch.stack((torch.cos(half), zero, zero, torch.sin(half)), dim=-1)


def quat_yaw(q: Tensor) -> Tensor:
    """(...,) radians: the twist about world z of the swing-twist split ``q = quat_z(yaw) * s``
    (s a rotation about a horizontal axis). Undefined only for a 180-degree swing."""
    return 2.0 * torch.atan2(q[..., 3], q[..., 0])


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    w, x, y, z = q.unbind(-1)
    return torch.stack((
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ), dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(m: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with w >= 0.

    Of the four algebraically equal solutions it keeps, per matrix, the one with the largest
    pivot (Shepperd's method), so it is accurate and differentiable everywhere.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    squares = torch.stack((  # 4 * (w^2, x^2, y^2, z^2)
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
    ), dim=-1)
    rows = torch.stack((  # row k = 4 q_k q
        torch.stack((squares[..., 0], m21 - m12, m02 - m20, m10 - m01), dim=-1),
        torch.stack((m21 - m12, squares[..., 1], m10 + m01, m02 + m20), dim=-1),
        torch.stack((m02 - m20, m10 + m01, squares[..., 2], m21 + m12), dim=-1),
        torch.stack((m10 - m01, m02 + m20, m21 + m12, squares[..., 3]), dim=-1),
    ), dim=-2)
    best = squares.argmax(dim=-1, keepdim=True)
    row = torch.take_along_dim(rows, best[..., None], dim=-2).squeeze(-2)
    pivot = torch.take_along_dim(squares, best, dim=-1)
    q = row / (2.0 * pivot.clamp_min(1e-12).sqrt())
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0)


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """(..., 6) = first two matrix columns (c0, c1) -> (..., 3, 3) by Gram-Schmidt (Zhou et al.
    2019). Inverse of `matrix_to_rotation_6d` on rotation matrices."""
    a, b = d6[..., :3], d6[..., 3:]
    c0 = nn.functional.normalize(a, dim=-1)
    c1 = nn.functional.normalize(b - (c0 * b).sum(-1, keepdim=True) * c0, dim=-1)
    return torch.stack((c0, c1, torch.linalg.cross(c0, c1)), dim=-1)


def matrix_to_rotation_6d(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): the first column, then the second."""
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Rotation angle (radians, [0, pi]) between (..., 4) unit quaternions, sign-invariant.
    Accurate for small angles (uses the vector part of ``conj(a) * b``); for metrics."""
    rel = quat_mul(quat_conj(a), b)
    return 2.0 * torch.atan2(rel[..., 1:].norm(dim=-1), rel[..., 0].abs())


# ---------------------------------------------------------------------------------------------
# Component-wise kernels: tuples of same-shaped tensors, one per quaternion / vector component.

def _components(x: Tensor) -> tuple[Tensor, ...]:
    """The last-dim components of x as contiguous tensors (elementwise ops on them are
    several times faster than on strided views)."""
    return x.movedim(-1, 0).contiguous().unbind(0)

def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        addcmul(addcmul(addcmul(aw * bw, ax, bx, value=-1), ay, by, value=-1), az, bz, value=-1),
        addcmul(addcmul(addcmul(aw * bx, ax, bw), ay, bz), az, by, value=-1),
        addcmul(addcmul(addcmul(aw * by, ax, bz, value=-1), ay, bw), az, bx),
        addcmul(addcmul(addcmul(aw * bz, ax, by), ay, bx, value=-1), az, bw),
    )


def _cross(a, b):
    ax, ay, az = a
    bx, by, bz = b
    return (addcmul(ay * bz, az, by, value=-1), addcmul(az * bx, ax, bz, value=-1),
            addcmul(ax * by, ay, bx, value=-1))


def _qrot(q, v):
    """v + 2 (w (u x v) + u x (u x v)) for q = (w, u)."""
    w, u = q[0], q[1:]
    uv = _cross(u, v)
    uuv = _cross(u, uv)
    return tuple(vi + 2.0 * addcmul(di, w, ci) for vi, ci, di in zip(v, uv, uuv))


# ---------------------------------------------------------------------------------------------
# Forward kinematics

_EULER_SLOT = {2: 0, 1: 1, 0: 2}  # hinge axis z, y, x -> slot 0, 1, 2 (R = Rz Ry Rx)


def _warm_up_trigonometry() -> None:
    """Resolve MKL VML's kernel dispatch for cos/sin with single-threaded 1-element calls.

    The first call of a VML function in a process, run on several intra-op threads at once, can
    use a low-accuracy kernel for one thread's chunk (pytorch/pytorch#188792: measured here as
    ~7e-9 errors in float64 cos in ~1 of 12 fresh processes); calling once first avoids it.
    """
    for dtype in (torch.float32, torch.float64):
        x = torch.zeros(1, dtype=dtype)
        torch.cos(x), torch.sin(x)


def _tree_levels(parent: np.ndarray, start: int) -> list[np.ndarray]:
    """Body ids of the subtree of ``start`` grouped by depth (``start`` alone at level 0)."""
    depth = {start: 0}
    for body in range(len(parent)):  # MuJoCo orders bodies parents-first
        if body != start and parent[body] in depth:
            depth[body] = depth[parent[body]] + 1
    levels: list[list[int]] = [[] for _ in range(max(depth.values()) + 1)]
    for body, d in depth.items():
        levels[d].append(body)
    return [np.array(sorted(level)) for level in levels]


class V2020ForwardKinematics(nn.Module):
    """World positions and orientations of every model body from root pose + 56 hinge angles.

    Built from a compiled V2020 `mujoco.MjModel` (default `v2020.shared_model()`). Outputs cover
    all ``model.nbody`` bodies in MuJoCo order (= ``MjData.xpos`` / ``xquat``; body 0 is the
    world); the buffers ``tracked_bodies`` (31,) and ``appendage_bodies`` (5,) index them in the
    orders of `v2020.TRACKED_BODY_NAMES` / `APPENDAGE_BODY_NAMES`, ``root_body`` is the walker
    root. Constants are kept in float64 and cast to the input's dtype/device per call, so one
    instance serves float32 and float64.

    Requirements checked at construction (V2020 meets them): one free joint (the root), all
    other joints hinges about coordinate axes, each body's hinges in the order z, y, x (any
    subsequence), hinges of one body sharing one anchor.
    """

    def __init__(self, model: mujoco.MjModel | None = None):
        super().__init__()
        from mocapkit.kinematics import v2020

        _warm_up_trigonometry()
        if model is None:
            model, index = v2020.shared_model()
        else:
            index = v2020.ModelIndex.of(model)
        free = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
        if len(free) != 1:
            raise ValueError("model must have exactly one free joint (the root)")
        free_body = int(model.jnt_bodyid[free[0]])
        column_of_joint = {int(j): c for c, j in enumerate(index.joint_ids)}  # qpos[7:] order
        num_joints = len(index.joint_ids)

        levels = _tree_levels(model.body_parentid, free_body)
        if len(np.concatenate(levels)) != model.nbody - 1:
            raise ValueError("every body but the world must hang below the free root")
        moving = np.concatenate(levels[1:])  # bodies below the free root, level by level
        num_moving = len(moving)

        # Hinge angle column per (Euler slot, body); column num_joints is a padding zero.
        slot_column = np.full((3, num_moving), num_joints, dtype=np.int64)
        anchor = np.zeros((num_moving, 3))
        for s, body in enumerate(moving):
            joints = range(model.body_jntadr[body],
                           model.body_jntadr[body] + model.body_jntnum[body])
            previous_slot = -1
            for joint in joints:
                axis = model.jnt_axis[joint]
                if model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE or not (
                        np.isclose(np.abs(axis).max(), 1.0) and np.isclose(axis.max(), 1.0)):
                    raise ValueError(f"joint {joint}: only hinges about +x, +y or +z supported")
                slot = _EULER_SLOT[int(np.argmax(axis))]
                if slot <= previous_slot:
                    raise ValueError(f"body {body}: hinges must be ordered z, y, x")
                previous_slot = slot
                slot_column[slot, s] = column_of_joint[joint]
                if joint != joints[0] and not np.allclose(model.jnt_pos[joint], anchor[s]):
                    raise ValueError(f"body {body}: hinges with different anchors")
                anchor[s] = model.jnt_pos[joint]
        anchored = np.flatnonzero(np.abs(anchor).sum(1) > 0)
        rest = model.body_quat[moving]
        rotated = np.flatnonzero(np.abs(rest - [1.0, 0.0, 0.0, 0.0]).sum(1) > 1e-12)

        def buffer(name: str, value: np.ndarray) -> None:
            self.register_buffer(name, torch.as_tensor(np.ascontiguousarray(value)),
                                 persistent=False)

        buffer("slot_column", slot_column.reshape(-1))
        buffer("hinge_zero", model.qpos0[model.jnt_qposadr[index.joint_ids]])
        buffer("rotated_slots", rotated)
        buffer("rest_quat", rest[rotated].T[:, :, None])  # (4, nrotated, 1)
        buffer("offset", model.body_pos[moving].T[:, :, None])  # (3, nmoving, 1)
        buffer("anchored_slots", anchored)
        buffer("anchor", anchor[anchored].T[:, :, None])  # (3, nanchored, 1)
        buffer("anchor_rest", rest[anchored].T[:, :, None])  # (4, nanchored, 1)

        # Per level (below the root): its slice of `moving`, where each body's parent sits in
        # the previous level and, if it holds anchored bodies, their places in level and anchor.
        self.levels: list[tuple[int, int]] = []
        self.anchored_levels: set[int] = set()
        start = 0
        for depth, level in enumerate(levels[1:], start=1):
            previous = list(levels[depth - 1])
            buffer(f"parent_{depth}", np.array([previous.index(model.body_parentid[b])
                                                for b in level]))
            stop = start + len(level)
            inside = (anchored >= start) & (anchored < stop)
            if inside.any():
                self.anchored_levels.add(depth)
                buffer(f"anchored_in_level_{depth}", anchored[inside] - start)
                buffer(f"anchor_rows_{depth}", np.flatnonzero(inside))
            self.levels.append((start, stop))
            start = stop
        order = np.concatenate(([free_body], moving))
        row_of_body = np.zeros(model.nbody, dtype=np.int64)
        row_of_body[order] = np.arange(1, len(order) + 1)  # row 0: the world
        buffer("row_of_body", row_of_body)
        buffer("tracked_bodies", index.tracked_bodies)
        buffer("appendage_bodies", index.appendage_bodies)
        self.root_body = int(index.root_body)
        self.nbody = int(model.nbody)
        self.num_joints = num_joints

    def _local_quats(self, half_cos: Tensor, half_sin: Tensor) -> Tensor:
        """(4, nmoving, N) body orientations in the parent frame, rest * Rz * Ry * Rx in closed
        form, from the (3, nmoving, N) cosines / sines of the half hinge angles per Euler slot."""
        cz, cy, cx = half_cos.unbind(0)
        sz, sy, sx = half_sin.unbind(0)
        czcy, szsy, czsy, szcy = cz * cy, sz * sy, cz * sy, sz * cy
        local = torch.stack((
            addcmul(czcy * cx, szsy, sx), addcmul(czcy * sx, szsy, cx, value=-1),
            addcmul(czsy * cx, szcy, sx), addcmul(szcy * cx, czsy, sx, value=-1),
        ))
        euler = local.index_select(1, self.rotated_slots).unbind(0)
        rest = self.rest_quat.to(half_cos).unbind(0)
        return local.index_copy(1, self.rotated_slots, torch.stack(_qmul(rest, euler)))

    def _world_poses(self, root_pos: Tensor, root_quat: Tensor, joints: Tensor
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Structure-of-arrays forward pass on (N, 3), unit (N, 4), (N, 56) inputs.

        Returns positions (3, R, N), quaternions (4, R, N) in *row* order (row 0 the world,
        row 1 the free root, then the moving bodies level by level) and the half-angle cosines
        and sines (3, nmoving, N) per Euler slot.
        """
        num = joints.shape[0]
        angles = torch.cat((joints - self.hinge_zero.to(joints), joints.new_zeros(num, 1)), 1)
        half = 0.5 * angles.t().contiguous().index_select(0, self.slot_column).view(3, -1, num)
        half_cos, half_sin = torch.cos(half), torch.sin(half)
        local = self._local_quats(half_cos, half_sin)
        offset = self.offset.to(joints)
        positions = [root_pos.t().reshape(3, 1, num)]
        quats = [root_quat.t().reshape(4, 1, num)]
        if self.anchored_levels:
            # MuJoCo rotates about the anchor p: the origin moves by rest p - local p.
            anchor = self.anchor.to(joints).unbind(0)
            shift = (torch.stack(_qrot(self.anchor_rest.to(joints).unbind(0), anchor))
                     - torch.stack(_qrot(local.index_select(1, self.anchored_slots).unbind(0),
                                         anchor)))
        for depth, (start, stop) in enumerate(self.levels, start=1):
            parent = getattr(self, f"parent_{depth}")
            parent_quat = quats[-1].index_select(1, parent).unbind(0)
            quats.append(torch.stack(_qmul(parent_quat, local[:, start:stop].unbind(0))))
            level_offset = offset[:, start:stop]
            if depth in self.anchored_levels:
                level_offset = level_offset.expand(-1, -1, num).index_add(
                    1, getattr(self, f"anchored_in_level_{depth}"),
                    shift.index_select(1, getattr(self, f"anchor_rows_{depth}")))
            moved = torch.stack(_qrot(parent_quat, level_offset.unbind(0)))
            positions.append(positions[-1].index_select(1, parent) + moved)
        world_pos = joints.new_zeros(3, 1, num)
        world_quat = torch.cat((joints.new_ones(1, 1, num), joints.new_zeros(3, 1, num)))
        return (torch.cat([world_pos] + positions, 1), torch.cat([world_quat] + quats, 1),
                half_cos, half_sin)

    def _backward(self, positions: Tensor, quats: Tensor, half_cos: Tensor, half_sin: Tensor,
                  grad_pos: Tensor, grad_quat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Vector-Jacobian products for the root position, the *unit* root quaternion (as a
        world-frame torque) and the hinge angles, from (3|4, R, N) row-order upstream grads.

        A hinge j of body b (world axis a_j, anchor o_j) rotates b's subtree: dL/dtheta_j =
        a_j . (M_b - o_j x F_b), with F_b the sum of position grads f_c over the subtree and
        M_b the sum of p_c x f_c + tau_c, tau_c the world torque of body c's quaternion grad.
        """
        w, v = quats[0], quats[1:]
        gw, gv = grad_quat[0], grad_quat[1:]
        torque = 0.5 * (torch.stack(_cross(v.unbind(0), gv.unbind(0))) + w * gv - gw * v)
        moment = torch.stack(_cross(positions.unbind(0), grad_pos.unbind(0))) + torque
        # Subtree sums, deepest level first (rows: 1 = free root, 2.. = moving by level).
        forces = [grad_pos[:, 1:2]] + [grad_pos[:, 2 + a:2 + b] for a, b in self.levels]
        moments = [moment[:, 1:2]] + [moment[:, 2 + a:2 + b] for a, b in self.levels]
        for depth in range(len(self.levels), 0, -1):
            parent = getattr(self, f"parent_{depth}")
            forces[depth - 1] = forces[depth - 1].index_add(1, parent, forces[depth])
            moments[depth - 1] = moments[depth - 1].index_add(1, parent, moments[depth])
        force, moment = torch.cat(forces[1:], 1), torch.cat(moments[1:], 1)
        moving_pos, moving_quat = positions[:, 2:], quats[:, 2:]
        torque = moment - torch.stack(_cross(moving_pos.unbind(0), force.unbind(0)))
        if len(self.anchored_slots):
            slots = self.anchored_slots
            arm = torch.stack(_qrot(moving_quat.index_select(1, slots).unbind(0),
                                    self.anchor.to(force).unbind(0)))
            torque = torque.index_add(1, slots, -torch.stack(
                _cross(arm.unbind(0), force.index_select(1, slots).unbind(0))))
        # Hinge axes in the body frame (R = Rz Ry Rx): x = e_x, y = Rx^T e_y,
        # z = Rx^T Ry^T e_z; project the body-frame torque on them.
        conj = torch.cat((moving_quat[:1], -moving_quat[1:]))
        tx, ty, tz = _qrot(conj.unbind(0), torque.unbind(0))
        cos = half_cos.square() - half_sin.square()
        sin = 2.0 * half_sin * half_cos
        cy, cx = cos[1], cos[2]
        sy, sx = sin[1], sin[2]
        grad_slots = torch.stack((addcmul(addcmul(-sy * tx, sx * cy, ty), cx * cy, tz),
                                  addcmul(cx * ty, sx, tz, value=-1), tx))
        grad_angles = grad_slots.new_zeros(self.num_joints + 1, grad_slots.shape[-1]).index_add(
            0, self.slot_column, grad_slots.reshape(-1, grad_slots.shape[-1]))
        root_force, root_moment = forces[0][:, 0], moments[0][:, 0]
        root_torque = root_moment - torch.stack(_cross(positions[:, 1].unbind(0),
                                                       root_force.unbind(0)))
        return root_force, root_torque, grad_angles[:-1]

    def forward(self, root_pos: Tensor, root_quat: Tensor, joints: Tensor,
                bodies: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """World body poses (differentiable in all inputs; analytic backward, no double
        backward).

        Args:
          root_pos: (..., 3) m, world position of the free root (qpos[0:3]).
          root_quat: (..., 4) wxyz world orientation of the root (qpos[3:7]); normalized here.
          joints: (..., 56) radians, hinge angles in `v2020.JOINT_NAMES` order (qpos[7:]).
          bodies: (K,) distinct body ids to return (default: all, in MuJoCo order).
        Returns:
          positions (..., K, 3) m and unit quaternions (..., K, 4) wxyz, world frame (K = nbody
          without ``bodies``: = ``MjData.xpos`` / ``xquat``).
        """
        batch_shape = joints.shape[:-1]
        rows = self.row_of_body if bodies is None else self.row_of_body[bodies]
        positions, quats = _ForwardKinematics.apply(
            self, rows, root_pos.reshape(-1, 3), root_quat.reshape(-1, 4),
            joints.reshape(-1, self.num_joints))
        return (positions.reshape(batch_shape + (len(rows), 3)),
                quats.reshape(batch_shape + (len(rows), 4)))

    def from_qpos(self, qpos: Tensor) -> tuple[Tensor, Tensor]:
        """`forward` on (..., 63) MuJoCo qpos."""
        return self.forward(qpos[..., 0:3], qpos[..., 3:7], qpos[..., 7:])


class _ForwardKinematics(torch.autograd.Function):
    """`V2020ForwardKinematics` on flat (N, .) inputs with the analytic backward."""

    @staticmethod
    def forward(ctx, layer: V2020ForwardKinematics, rows: Tensor, root_pos: Tensor,
                root_quat: Tensor, joints: Tensor) -> tuple[Tensor, Tensor]:
        norm = root_quat.norm(dim=-1, keepdim=True)
        unit = root_quat / norm
        positions, quats, half_cos, half_sin = layer._world_poses(root_pos, unit, joints)
        ctx.layer = layer
        ctx.save_for_backward(rows, positions, quats, half_cos, half_sin, unit, norm)
        return (positions.index_select(1, rows).permute(2, 1, 0).contiguous(),
                quats.index_select(1, rows).permute(2, 1, 0).contiguous())

    @staticmethod
    def backward(ctx, grad_pos: Tensor, grad_quat: Tensor):
        rows, positions, quats, half_cos, half_sin, unit, norm = ctx.saved_tensors
        layer = ctx.layer

        def to_rows(grad: Tensor) -> Tensor:  # (N, K, C) -> (C, R, N), zeros elsewhere
            grad = grad.permute(2, 1, 0).contiguous()
            return grad.new_zeros(grad.shape[0], positions.shape[1], grad.shape[2]).index_copy(
                1, rows, grad)

        force, torque, grad_angles = layer._backward(positions, quats, half_cos, half_sin,
                                                     to_rows(grad_pos), to_rows(grad_quat))
        # Unit quaternion q = (w, u) turned by a world-frame d(omega): dq = 1/2 (0, d omega) q,
        # so dL/dq = 2 (-T.u, w T + T x u); the normalization divides by |q| (tangent already).
        torque = torque.t()
        w, u = unit[:, :1], unit[:, 1:]
        grad_unit = 2.0 * torch.cat(((-torque * u).sum(-1, keepdim=True),
                                     w * torque + torch.linalg.cross(torque, u)), dim=-1)
        return None, None, force.t(), grad_unit / norm, grad_angles.t()
