"""Joints-only MANO forward pass at beta = 0, with its backward written out.

With the mean shape the rest joints are constants, so the 16 posed joints need only forward
kinematics along the kinematic tree, and the 5 fingertips need linear blend skinning of just
their 5 template vertices (with their pose blend shapes). The other 773 vertices never enter.
The result equals smplx's `MANO` joints + tip vertices (tests/test_hands.py, 1e-5 m) at a
fraction of the cost (benchmarks/bench_mano.py).

MANO pose convention (as smplx): `full_pose = [global_orient, hand_pose] (+ hands_mean)`, axis-angle
per joint, 16 x 3; PCA coefficients map to the 45 finger numbers by `pca @ hands_components[:n]`.

Layout. Every array inside is hand-first and batch-last: (H, joints, 3[, 3], B). The 3x3
products are then three fused multiply-adds over contiguous rows of B numbers, several times
faster on the CPU than batched products of tiny matrices, and the pose blend shapes and the
skinning blend are plain batched matrix products without copies. The fitter works in this
layout all through (`ManoJoints.joints_batch_last`).

Why the backward is written out: on the CPU, autograd's graph of this pass is ~200 small
elementwise ops whose bookkeeping (views, zero-filled gradients of every select, copies)
cost more than the arithmetic. `_Joints.backward` is the same chain rule in ~60 ops
(checked against autograd by gradcheck in tests/test_hands.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from empire.hands.mano import FINGERTIP_VERTICES, MANO_TO_OPENPOSE, ManoModel


# MANO's kinematic tree: the root, then five chains of three joints stored consecutively
# (index 1-3, middle 4-6, pinky 7-9, ring 10-12, thumb 13-15). The forward pass walks the
# five chains in parallel, which needs this layout.
MANO_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# Each chain's tip as a position in FINGERTIP_VERTICES, chains in MANO order (index, middle,
# pinky, ring, thumb).
_CHAIN_TIPS = (1, 2, 4, 3, 0)


def _contract(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """sum_k a[.., k, ..] * b[.., k, ..] over a size-3 axis `dim` (broadcasting the others).

    Three fused multiply-adds: no (.., 3, 3, 3, ..) product is materialised (3x faster on the
    CPU than `(a * b).sum(dim)` for the 3x3 products here). The first product must already
    have the full output shape.
    """
    (a0, a1, a2), (b0, b1, b2) = a.unbind(dim), b.unbind(dim)
    return (a0 * b0).addcmul_(a1, b1).addcmul_(a2, b2)


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(.., 3, 3, B) @ (.., 3, 3, B)."""
    return _contract(a[..., None, :], b[..., None, :, :, :], -3)


def _mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(.., 3, 3, B) @ (.., 3, B)."""
    return _contract(a, v[..., None, :, :], -2)


def _mtv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(.., 3, 3, B)^T @ (.., 3, B)."""
    return _contract(a, v[..., :, None, :], -3)


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(.., 3, B) . (.., 3, B) -> (.., 1, B), added in a fixed order: `.sum(-2)` rounds
    differently when B is 1 (a contiguous reduction), and the fit must not depend on B."""
    (u0, u1, u2), (v0, v1, v2) = u.unbind(-2), v.unbind(-2)
    return (u0 * v0).addcmul_(u1, v1).addcmul_(u2, v2).unsqueeze(-2)


def _outer(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(.., 3, B) u, (.., 3, B) v -> (.., 3, 3, B) u v^T: the gradient of A from that of A v."""
    return u[..., :, None, :] * v[..., None, :, :]


# Rodrigues' formula, R = cos(a) I + sin(a) [k]x + (1 - cos(a)) k k^T with a = |r|, k = r / a.
# The angle gets +1e-8 per component, as in smplx, so that R is differentiable at r = 0.
_EPS = 1e-8


def _rodrigues_forward(r: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """(.., 3, B) axis-angles -> (.., 3, 3, B) rotations, and what `_rodrigues_backward` needs."""
    shifted = r + _EPS
    angle = _dot(shifted, shifted).sqrt()
    k = r / angle
    c, s = torch.cos(angle), torch.sin(angle)
    rotation = _outer(k, k * (1 - c))
    # + sin(a) [k]x and cos(a) I, entry by entry on row views (far cheaper than an index).
    e = rotation.flatten(-3, -2).unbind(-2)
    x, y, z = (s * k).unbind(-2)
    e[1].sub_(z), e[2].add_(y), e[3].add_(z), e[5].sub_(x), e[6].sub_(y), e[7].add_(x)
    cos = c.squeeze(-2)
    e[0].add_(cos), e[4].add_(cos), e[8].add_(cos)
    return rotation, (r, k, angle, c, s)


def _rodrigues_backward(grad: torch.Tensor, saved: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """dL/dr (.., 3, B) from dL/dR (.., 3, 3, B): the chain rule through cos a, sin a, k and a."""
    r, k, angle, c, s = saved
    g = grad.flatten(-3, -2).unbind(-2)
    w = torch.stack([g[7] - g[5], g[2] - g[6], g[3] - g[1]], -2)  # <G, [k]x> = k . w
    grad_c = (g[0] + g[4] + g[8]).unsqueeze(-2)  # trace(G)
    gk, gtk = _mv(grad, k), _mtv(grad, k)  # G k, G^T k
    grad_s = _dot(k, w)
    grad_v = _dot(k, gk)  # k^T G k, v = 1 - cos a
    grad_k = s * w + (1 - c) * (gk + gtk)
    grad_angle = -s * grad_c + c * grad_s + s * grad_v
    # k = r / a with a = |r + eps|: dk/dr = I / a - k (r + eps)^T / a^2 and da/dr = (r + eps) / a.
    radial = (grad_angle - _dot(k, grad_k) / angle) / angle
    return grad_k / angle + (r + _EPS) * radial


class _Rodrigues(torch.autograd.Function):
    @staticmethod
    def forward(ctx, r):
        rotation, saved = _rodrigues_forward(r)
        ctx.save_for_backward(*saved)
        return rotation

    @staticmethod
    def backward(ctx, grad):
        return _rodrigues_backward(grad, ctx.saved_tensors)


def rodrigues(rotvec: torch.Tensor) -> torch.Tensor:
    """(.., 3, B) axis-angles -> (.., 3, 3, B) rotations, batch last (differentiable)."""
    return _Rodrigues.apply(rotvec)


def rotate(rotation: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(.., 3, 3, B) rotations applied to (.., 3, B) points, batch last."""
    return _mv(rotation, points)


def _native_order() -> tuple[int, ...]:
    """The OpenPose slot of each joint in the kernel's native order: the root, MANO joints
    1-15 (chain by chain), then the tips in chain order. `native = openpose[NATIVE_ORDER]`."""
    slot = {m: o for o, m in enumerate(MANO_TO_OPENPOSE)}
    return tuple(slot[m] for m in (*range(16), *(16 + q for q in _CHAIN_TIPS)))


NATIVE_ORDER = _native_order()
OPENPOSE_ORDER = tuple(int(i) for i in np.argsort(NATIVE_ORDER))  # openpose = native[OPENPOSE_ORDER]


class _Joints(torch.autograd.Function):
    """(H, 15, 3, B) finger axis-angles -> (H, 21, 3, B) joints in `NATIVE_ORDER`, the root
    unrotated at its rest position.

    Forward kinematics walks the five chains in parallel, g_i = g_{i-1} R_i and
    t_i = t_{i-1} + g_{i-1} o_i (o_i the rest bone, g_0 = I), then the fingertips are skinned
    (smplx's LBS on their 5 vertices): v = v_rest + P (R - I) with the pose blend shapes P, and
    tip = sum_k w_k (G_k v + t_k - G_k J_k) over the joints k that move a tip.
    """

    @staticmethod
    def forward(ctx, fingers: torch.Tensor, layer: ManoJoints) -> torch.Tensor:
        h, b = fingers.shape[0], fingers.shape[-1]
        local, rodrigues = _rodrigues_forward(fingers)  # (H, 15, 3, 3, B)
        r0, r1, r2 = local.view(h, 5, 3, 3, 3, b).unbind(2)  # each chain's local rotations by level
        off = layer.offsets  # (H, 5, 3 levels, 3, 1)
        g1 = r0
        g2 = _mm(g1, r1)
        g3 = _mm(g2, r2)
        t1 = (layer.rest_joints[:, :1, :, None] + off[:, :, 0]).expand(h, 5, 3, b)
        t2 = t1 + _mv(g1, off[:, :, 1])
        t3 = t2 + _mv(g2, off[:, :, 2])
        rotations, positions = (g1, g2, g3), (t1, t2, t3)

        eye = torch.eye(3, dtype=local.dtype, device=local.device)[:, :, None]
        pose_feature = (local - eye).view(h, 135, b)
        tips_posed = layer.tips_rest + torch.bmm(layer.tip_posedirs, pose_feature).view(h, 5, 3, b)
        rot_s, trans_s = [], []
        for j in layer.skin_list:  # the global transform of each skinning joint
            if j == 0:
                rot_s.append(eye.expand(h, 3, 3, b))
                trans_s.append(layer.rest_joints[:, 0, :, None].expand(h, 3, b))
            else:
                c, i = divmod(j - 1, 3)
                rot_s.append(rotations[i][:, c])
                trans_s.append(positions[i][:, c])
        rot_s, trans_s = torch.stack(rot_s, 1), torch.stack(trans_s, 1)  # (H, K, 3, 3, B), (H, K, 3, B)
        k = rot_s.shape[1]
        moved = trans_s - _mv(rot_s, layer.rest_skin)  # t_k - G_k J_k
        blend_r = torch.bmm(layer.tip_weights, rot_s.view(h, k, 9 * b)).view(h, 5, 3, 3, b)
        blend_t = torch.bmm(layer.tip_weights, moved.view(h, k, 3 * b)).view(h, 5, 3, b)
        tips = _mv(blend_r, tips_posed) + blend_t

        out = local.new_empty(h, 21, 3, b)  # native order: slices, no gather
        out[:, 0] = layer.rest_joints[:, 0, :, None]
        body = out[:, 1:16].view(h, 5, 3, 3, b)
        for i in range(3):
            body[:, :, i] = positions[i]
        out[:, 16:] = tips
        ctx.layer = layer
        ctx.save_for_backward(local, g2, blend_r, tips_posed, *rodrigues)
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        layer = ctx.layer
        local, g2, blend_r, tips_posed, *rodrigues = ctx.saved_tensors
        h, b = local.shape[0], local.shape[-1]
        r0, r1, r2 = local.view(h, 5, 3, 3, 3, b).unbind(2)
        g1 = r0
        grad_out = grad_out.contiguous()
        grad_tips = grad_out[:, 16:]  # (H, 5, 3, B)

        # tip = B_R v + B_t with [B_R | B_t] = W [G | t - G J]
        weights_t = layer.tip_weights.transpose(1, 2)
        k = weights_t.shape[1]
        grad_posed = _mtv(blend_r, grad_tips)
        grad_moved = torch.bmm(weights_t, grad_tips.view(h, 5, 3 * b)).view(h, k, 3, b)
        grad_rot_s = torch.bmm(weights_t, _outer(grad_tips, tips_posed).view(h, 5, 9 * b)).view(h, k, 3, 3, b)
        grad_rot_s -= _outer(grad_moved, layer.rest_skin)
        grad_g = local.new_zeros(h, 5, 3, 3, 3, b)  # dL/dg per chain and level
        grad_t = grad_out[:, 1:16].reshape(h, 5, 3, 3, b).clone()  # dL/dt per chain and level
        for slot, j in enumerate(layer.skin_list):
            if j:  # the root's transform is constant
                c, i = divmod(j - 1, 3)
                grad_g[:, c, i] += grad_rot_s[:, slot]
                grad_t[:, c, i] += grad_moved[:, slot]

        # v = v_rest + P (R - I)
        grad_local = torch.bmm(layer.tip_posedirs.transpose(1, 2), grad_posed.view(h, 15, b)).view(h, 15, 3, 3, b)

        # t_3 = t_2 + g_2 o_3 and t_2 = t_1 + g_1 o_2 (t_1 is constant)
        off = layer.offsets
        grad_g1, grad_g2, grad_g3 = grad_g.unbind(2)
        grad_t2, grad_t3 = grad_t[:, :, 1], grad_t[:, :, 2]
        grad_t2 += grad_t3
        grad_g2 += _outer(grad_t3, off[:, :, 2])
        grad_g1 += _outer(grad_t2, off[:, :, 1])
        # g_3 = g_2 R_2, g_2 = g_1 R_1, g_1 = R_0
        grad_r0, grad_r1, grad_r2 = grad_local.view(h, 5, 3, 3, 3, b).unbind(2)
        grad_r2 += _mm(g2.transpose(-3, -2), grad_g3)
        grad_g2 += _mm(grad_g3, r2.transpose(-3, -2))
        grad_r1 += _mm(g1.transpose(-3, -2), grad_g2)
        grad_g1 += _mm(grad_g2, r1.transpose(-3, -2))
        grad_r0 += grad_g1
        return _rodrigues_backward(grad_local, tuple(rodrigues)), None


class ManoJoints(nn.Module):
    """21 MANO joints (OpenPose order) from poses, with beta = 0, for one or several hands.

    Built from one `ManoModel`, it maps (..., 45) poses to (..., 21, 3). Built from a list (the
    left and right models), it maps (..., H, 45) to (..., H, 21, 3), hand h through model h, in
    one pass: half the operations of two separate calls, which matters at fitting batch sizes.
    First-order differentiable (the backward is hand-written, see the module docstring).
    """

    def __init__(self, models: ManoModel | Sequence[ManoModel], num_pca_comps: int = 15,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.single = isinstance(models, ManoModel)
        models = [models] if self.single else list(models)
        self.sides = tuple(m.side for m in models)
        self.num_pca_comps = num_pca_comps
        for m in models:
            if tuple(int(p) for p in m.parents) != MANO_PARENTS:
                raise ValueError(f"{m.side} MANO model has kinematic tree {m.parents.tolist()}, "
                                 f"expected MANO's {MANO_PARENTS}")
        tips = [FINGERTIP_VERTICES[i] for i in _CHAIN_TIPS]
        parents = np.array(MANO_PARENTS[1:])

        def stack(values) -> torch.Tensor:
            return torch.as_tensor(np.stack(values), dtype=dtype)

        rest = stack([m.rest_joints for m in models])  # (H, 16, 3)
        self.register_buffer("rest_joints", rest)
        # Rest bones (H, 5 chains, 3 levels, 3, 1); a chain's first bone starts at the root.
        bones = rest[:, 1:] - rest[:, parents]
        self.register_buffer("offsets", bones.reshape(-1, 5, 3, 3, 1).contiguous())
        # posedirs (V, 3, 135) -> (5 * 3, 135) for the tips, as smplx lays out pose blend shapes.
        self.register_buffer("tip_posedirs", stack([m.posedirs[tips].reshape(-1, 135) for m in models]))  # (H, 15, 135)
        self.register_buffer("tips_rest", stack([m.v_template[tips] for m in models])[..., None])  # (H, 5, 3, 1)
        weights = np.stack([m.weights[tips] for m in models])  # (H, 5, 16)
        # Only joints that move some tip enter the skinning blend (in MANO, a few per tip).
        skin = np.flatnonzero((weights != 0).any(axis=(0, 1)))
        self.skin_list = [int(j) for j in skin]
        self.register_buffer("rest_skin", rest[:, skin, :, None].contiguous())  # (H, K, 3, 1)
        self.register_buffer("tip_weights", torch.as_tensor(weights[:, :, skin], dtype=dtype))  # (H, 5, K)
        self.register_buffer("hands_components", stack([m.hands_components[:num_pca_comps] for m in models]))
        self.register_buffer("hands_mean", stack([m.hands_mean for m in models]))  # (H, 45)

    def full_hand_pose(self, pca: torch.Tensor) -> torch.Tensor:
        """(..., [H,] n) PCA coefficients -> (..., [H,] 45) finger axis-angles, mean included."""
        if self.single:
            return pca @ self.hands_components[0] + self.hands_mean[0]
        return torch.einsum("...hk,hkd->...hd", pca, self.hands_components) + self.hands_mean

    def full_hand_pose_batch_last(self, pca: torch.Tensor) -> torch.Tensor:
        """(H, n, B) PCA coefficients -> (H, 15, 3, B) finger axis-angles, mean included."""
        pose = torch.baddbmm(self.hands_mean[:, :, None], self.hands_components.transpose(1, 2), pca)
        return pose.view(pose.shape[0], 15, 3, pose.shape[-1])

    def joints_batch_last(self, fingers: torch.Tensor) -> torch.Tensor:
        """(H, 15, 3, B) full finger poses -> (H, 21, 3, B) joints in `NATIVE_ORDER`, no root rotation."""
        return _Joints.apply(fingers.contiguous(), self)

    def forward(self, global_orient: torch.Tensor | None, hand_pose: torch.Tensor,
                transl: torch.Tensor | None = None) -> torch.Tensor:
        """Joints from `global_orient` (..., [H,] 3) and full `hand_pose` (..., [H,] 45).

        `hand_pose` is the finger pose with the mean already included (see `full_hand_pose`);
        `global_orient=None` means no root rotation (cheaper); `transl` is added as in smplx.
        """
        h = len(self.sides)
        batch_shape = hand_pose.shape[:-1] if self.single else hand_pose.shape[:-2]
        fingers = hand_pose.reshape(-1, h, 15, 3)
        b = fingers.shape[0]
        joints = self.joints_batch_last(fingers.permute(1, 2, 3, 0))[:, list(OPENPOSE_ORDER)]  # (H, 21, 3, B)
        if global_orient is not None:  # about the root joint
            root = self.rest_joints[:, :1, :, None]
            rotation = rodrigues(global_orient.reshape(b, h, 3).permute(1, 2, 0))  # (H, 3, 3, B)
            joints = rotate(rotation[:, None], joints - root) + root
        joints = joints.permute(3, 0, 1, 2)  # (B, H, 21, 3)
        if transl is not None:
            joints = joints + transl.reshape(b, h, 1, 3)
        return joints.reshape(*batch_shape, *(() if self.single else (h,)), 21, 3)

    def forward_pca(self, global_orient: torch.Tensor | None, pca: torch.Tensor,
                    transl: torch.Tensor | None = None) -> torch.Tensor:
        return self(global_orient, self.full_hand_pose(pca), transl)
