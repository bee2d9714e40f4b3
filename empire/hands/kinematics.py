"""Joints-only MANO forward pass at beta = 0.

With the mean shape the rest joints are constants, so the 16 posed joints need only forward
kinematics along the kinematic tree, and the 5 fingertips need linear blend skinning of just
their 5 template vertices (with their pose blend shapes). The other 773 vertices never enter.
The result equals smplx's `MANO` joints + tip vertices (tests/test_hands.py, 1e-5 m) at a
fraction of the cost (benchmarks/bench_mano.py).

MANO pose convention (as smplx): `full_pose = [global_orient, hand_pose] (+ hands_mean)`, axis-angle
per joint, 16 x 3; PCA coefficients map to the 45 finger numbers by `pca @ hands_components[:n]`.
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


def rodrigues_batch_last(rotvec: torch.Tensor) -> torch.Tensor:
    """(3, ..., B) axis-angles -> (3, 3, ..., B) rotations; angle + 1e-8 as smplx, so the
    gradient exists at zero."""
    angle = torch.linalg.norm(rotvec + 1e-8, dim=0, keepdim=True)
    x, y, z = rotvec / angle
    c, s = torch.cos(angle[0]), torch.sin(angle[0])
    v = 1 - c
    return torch.stack([
        c + v * x * x, v * x * y - s * z, v * x * z + s * y,
        v * x * y + s * z, c + v * y * y, v * y * z - s * x,
        v * x * z - s * y, v * y * z + s * x, c + v * z * z,
    ]).reshape(3, 3, *rotvec.shape[1:])


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(3, 3, ...) @ (3, 3, ...), batch last."""
    return (a[:, :, None] * b[None]).sum(1)


def _mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(3, 3, ...) @ (3, ...), batch last."""
    return (a * v[None]).sum(1)


class ManoJoints(nn.Module):
    """21 MANO joints (OpenPose order) from poses, with beta = 0, for one or several hands.

    Built from one `ManoModel`, it maps (..., 45) poses to (..., 21, 3). Built from a list (the
    left and right models), it maps (..., H, 45) to (..., H, 21, 3), hand h through model h, in
    one pass: half the operations of two separate calls, which matters at fitting batch sizes.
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
        # Tip vertices in chain order (index, middle, pinky, ring, thumb), so that each chain's
        # tip follows its three joints without a reordering in the forward pass.
        tips = [FINGERTIP_VERTICES[i] for i in (1, 2, 4, 3, 0)]
        parents = np.array(MANO_PARENTS[1:])

        def stack(values) -> torch.Tensor:
            return torch.as_tensor(np.stack(values), dtype=dtype)

        rest = stack([m.rest_joints for m in models])  # (H, 16, 3)
        offsets = rest.clone()
        offsets[:, 1:] -= rest[:, parents]  # bone vectors; the root keeps its position
        self.register_buffer("rest_joints", rest)
        # posedirs (V, 3, 135) -> (135, 5 * 3) for the tips, as smplx lays out pose blend shapes.
        self.register_buffer("tip_posedirs", stack([m.posedirs[tips].reshape(-1, 135) for m in models]))  # (H, 15, 135)
        weights = np.stack([m.weights[tips] for m in models])  # (H, 5, 16)
        # Only joints that move some tip enter the skinning blend (in MANO, a few per tip).
        skin = np.flatnonzero((weights != 0).any(axis=(0, 1)))
        self.skin_list = [int(j) for j in skin]
        self.register_buffer("rest_skin_bl", rest[:, skin].permute(2, 1, 0)[..., None].contiguous())  # (3, K, H, 1)
        self.register_buffer("tip_weights", torch.as_tensor(weights[:, :, skin], dtype=dtype))  # (H, 5, J')
        self.register_buffer("hands_components", stack([m.hands_components[:num_pca_comps] for m in models]))
        self.register_buffer("hands_mean", stack([m.hands_mean for m in models]))  # (H, 45)
        # The output order (below) is checked against MANO_TO_OPENPOSE.
        chain_order = [0] + [j for c in (4, 0, 1, 3, 2) for j in (*(1 + 3 * c + i for i in range(3)),
                                                                   16 + (1, 2, 4, 3, 0)[c])]  # tip ids in MANO_TO_OPENPOSE
        assert tuple(chain_order) == MANO_TO_OPENPOSE, chain_order
        # Batch-last layouts (xyz first, then joints, hands, batch) for the forward pass.
        self.register_buffer("offsets_bl", offsets[:, 1:].reshape(-1, 5, 3, 3).permute(3, 1, 2, 0)[..., None].contiguous())
        self.register_buffer("root_bl", rest[:, 0].T[:, None, :, None].contiguous())  # (3, 1, H, 1)
        self.register_buffer("tips_bl", stack([m.v_template[tips] for m in models]).permute(2, 1, 0)[..., None].contiguous())

    def full_hand_pose(self, pca: torch.Tensor) -> torch.Tensor:
        """(..., [H,] n) PCA coefficients -> (..., [H,] 45) finger axis-angles, mean included."""
        if self.single:
            return pca @ self.hands_components[0] + self.hands_mean[0]
        return torch.einsum("...hk,hkd->...hd", pca, self.hands_components) + self.hands_mean

    def forward(self, global_orient: torch.Tensor | None, hand_pose: torch.Tensor,
                transl: torch.Tensor | None = None) -> torch.Tensor:
        """Joints from `global_orient` (..., [H,] 3) and full `hand_pose` (..., [H,] 45).

        `hand_pose` is the finger pose with the mean already included (see `full_hand_pose`);
        `global_orient=None` means no root rotation (cheaper); `transl` is added as in smplx.

        Internally every array keeps the batch as its last axis (rotations (3, 3, joints, H, B)):
        the 3x3 products then run over contiguous memory, several times faster on the CPU
        than batched matrix multiplies of tiny matrices.
        """
        h = len(self.sides)
        batch_shape = hand_pose.shape[:-1] if self.single else hand_pose.shape[:-2]
        fingers = hand_pose.reshape(-1, h, 15, 3)
        b = fingers.shape[0]
        local = rodrigues_batch_last(fingers.permute(3, 2, 1, 0))  # (3, 3, 15, H, B)
        chains = local.reshape(3, 3, 5, 3, h, b)
        offsets = self.offsets_bl  # (3, 5, 3, H, 1)

        # Forward kinematics along the five chains at once (root at its rest position, unrotated).
        g1 = chains[:, :, :, 0]
        g2 = _mm(g1, chains[:, :, :, 1])
        g3 = _mm(g2, chains[:, :, :, 2])
        t0 = self.root_bl  # (3, 1, H, 1)
        t1 = (t0 + offsets[:, :, 0]).expand(3, 5, h, b)
        t2 = t1 + _mv(g1, offsets[:, :, 1])
        t3 = t2 + _mv(g2, offsets[:, :, 2])
        eye = torch.eye(3, dtype=local.dtype, device=local.device)[:, :, None, None, None]
        rotations, positions = (g1, g2, g3), (t1, t2, t3)
        root_r, root_t = eye[:, :, 0].expand(3, 3, h, b), t0[:, 0].expand(3, h, b)

        def joint_rotation(j: int) -> torch.Tensor:  # (3, 3, H, B) global rotation of MANO joint j
            return root_r if j == 0 else rotations[(j - 1) % 3][:, :, (j - 1) // 3]

        def joint_position(j: int) -> torch.Tensor:
            return root_t if j == 0 else positions[(j - 1) % 3][:, (j - 1) // 3]

        # Skinned fingertips (smplx's LBS on 5 vertices): blend the rigid transforms
        # [R_k | t_k - R_k J_k] of the joints that move a tip by the skinning weights, then apply
        # them to the pose-corrected tips. Stacking only those joints keeps the copies small.
        pose_feature = (local - eye).permute(3, 2, 0, 1, 4).reshape(h, 135, b)
        tips = self.tips_bl + torch.bmm(self.tip_posedirs, pose_feature).reshape(h, 5, 3, b).permute(2, 1, 0, 3)
        skin = self.skin_list
        rot_s = torch.stack([joint_rotation(j) for j in skin], 2)  # (3, 3, K, H, B)
        trans_s = torch.stack([joint_position(j) for j in skin], 1)  # (3, K, H, B)
        k = len(skin)
        blend_r = torch.bmm(self.tip_weights, rot_s.permute(3, 2, 0, 1, 4).reshape(h, k, 9 * b))
        blend_r = blend_r.reshape(h, 5, 3, 3, b).permute(2, 3, 1, 0, 4)  # (3, 3, 5, H, B)
        moved = (trans_s - _mv(rot_s, self.rest_skin_bl)).permute(2, 1, 0, 3).reshape(h, k, 3 * b)
        blend_t = torch.bmm(self.tip_weights, moved).reshape(h, 5, 3, b).permute(2, 1, 0, 3)
        tips = _mv(blend_r, tips) + blend_t  # (3, 5, H, B), chain order

        # OpenPose order, stacked from views (a gather's backward is a slow scatter): the wrist,
        # then per finger its three joints and its tip; chains are index, middle, pinky, ring, thumb.
        joints = torch.stack([root_t] + [p for c in (4, 0, 1, 3, 2) for p in (t1[:, c], t2[:, c], t3[:, c], tips[:, c])],
                             1)  # (3, 21, H, B)
        if global_orient is not None:
            root = self.root_bl
            rotation = rodrigues_batch_last(global_orient.reshape(b, h, 3).permute(2, 1, 0))  # (3, 3, H, B)
            joints = _mv(rotation[:, :, None], joints - root) + root
        joints = joints.permute(3, 2, 1, 0)  # (B, H, 21, 3)
        if transl is not None:
            joints = joints + transl.reshape(b, h, 1, 3)
        return joints.reshape(*batch_shape, *(() if self.single else (h,)), 21, 3)

    def forward_pca(self, global_orient: torch.Tensor | None, pca: torch.Tensor,
                    transl: torch.Tensor | None = None) -> torch.Tensor:
        return self(global_orient, self.full_hand_pose(pca), transl)
