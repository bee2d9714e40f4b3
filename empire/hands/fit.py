"""Sequence-level skeleton-to-MANO fitting (paper, Dataset (A)).

For each hand of each sequence, in the ARKit wrist frame (so global motion drops out):

    min_{r, theta_1..T}  w_joint * mean_{t,j valid} || J(r, theta_t)_j - J_root - x_{t,j} ||^2
                       + w_smooth * mean_t || theta_{t+1} - theta_t ||^2

`theta_t` are 15 PCA pose coefficients per frame, beta = 0, `r` one constant axis-angle rotation
from the ARKit wrist frame to the MANO root (ARKit's and MANO's wrist axes differ; the left hand
uses the left model, whose own constant rotation absorbs ARKit's point-reflected left frame).
Adam, 500 iterations, lr 0.01, weights 100 and 0.2. The ARKit wrist SE(3) is kept for the
global motion (`empire.hands.state`). Low-confidence joints and invalid frames are masked out.
Every sequence and hand is optimised independently, all in one batch. Adam starts from a
Kabsch fit of the palm (the rotation) and inverse kinematics (the pose); docs/HANDS.md says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from empire.config import HandsConfig
from empire.geometry import axis_angle_to_matrix_np, matrix_to_axis_angle_np
from empire.hands.kinematics import NATIVE_ORDER, OPENPOSE_ORDER, ManoJoints, rodrigues, rotate
from empire.hands.mano import FINGERTIP_VERTICES, MANO_TO_OPENPOSE, ManoModel
from empire.hands.state import hand_state

SIDES = ("left", "right")
PALM_JOINTS = (0, 1, 5, 9, 13, 17)  # wrist and the five base joints: rigid, for initialisation


@dataclass
class FitResult:
    """Arrays over (sequences N, hands 2, frames T); hand 0 = left."""

    wrist_to_mano: np.ndarray  # (N, 2, 3) axis-angle of the constant ARKit-wrist -> MANO rotation
    pca: np.ndarray  # (N, 2, T, 15)
    hand_pose: np.ndarray  # (N, 2, T, 45) finger axis-angles, mean included
    joints: np.ndarray  # (N, 2, T, 21, 3) fitted joints in the ARKit wrist frame
    error: np.ndarray  # (N, 2, T, 21) per-joint distance to the target; NaN where masked
    final_loss: np.ndarray  # (N, 2)


def wrist_frame_targets(joints: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """Joints (..., 21, 3) expressed in their wrist frame (..., 4, 4): inv(T_wrist) @ x."""
    rotation, origin = wrist[..., :3, :3], wrist[..., :3, 3]
    return np.einsum("...ji,...kj->...ki", rotation, joints - origin[..., None, :])


def window_fit_inputs(joints: np.ndarray, wrist: np.ndarray, valid: np.ndarray, confidence: np.ndarray,
                      min_joint_confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """One window's fit targets (2, T, 21, 3) in each hand's wrist frame and mask (2, T, 21),
    from its source-rate joints (T, 2, 21, 3), wrists (T, 2, 4, 4), valid frames (T, 2) and
    joint confidences (T, 2, 21)."""
    targets = np.moveaxis(wrist_frame_targets(joints, wrist), 1, 0)
    mask = np.moveaxis(valid[..., None] & (confidence >= min_joint_confidence), 1, 0)
    return targets, mask


def _kabsch(source: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Rotations (B, 3, 3) best mapping centred `source` (B, K, 3) onto `target`, weighted."""
    h = torch.einsum("bk,bki,bkj->bij", weight, source, target)
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vt.transpose(1, 2) @ u.transpose(1, 2)))
    fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return vt.transpose(1, 2) @ fix @ u.transpose(1, 2)


def _matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(matrix_to_axis_angle_np(r.detach().cpu().double().numpy()), dtype=r.dtype)


def _swing(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) smallest rotations taking directions u onto v (identity where v is zero)."""
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v_norm = np.linalg.norm(v, axis=-1, keepdims=True)
    v = v / np.maximum(v_norm, 1e-12)
    axis = np.cross(u, v)
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    cos = np.sum(u * v, axis=-1, keepdims=True)
    rotvec = axis / np.maximum(sin, 1e-12) * np.arctan2(sin, cos)
    rotvec = np.where(v_norm > 1e-9, rotvec, 0.0)
    return axis_angle_to_matrix_np(rotvec)


# The fit of a sequence must not depend on which sequences share its batch (a dataset built on
# one node or two, in batches of any size, holds the same states). Adam amplifies last-bit
# differences of a gradient into ~1e-4 rad, and autograd's own sums over broadcast or repeated
# axes round differently with the batch's width, so the two sums over a batch-last axis in the
# objective are written out, in a fixed order (tests/test_hands.py checks the invariance).
class _PerFrame(torch.autograd.Function):
    """(H, 3, 3, N) one rotation per sequence -> (H, 3, 3, N * T) one per frame; the backward
    adds each sequence's T frame gradients with `sum(-1)` on a (.., N, T) view, which rounds
    alike for every N (`repeat_interleave`'s and `expand`'s backward do not when N is 1)."""

    @staticmethod
    def forward(ctx, rotation, frames: int):
        ctx.frames = frames
        return rotation[..., None].expand(*rotation.shape, frames).reshape(*rotation.shape[:-1], -1)

    @staticmethod
    def backward(ctx, grad):
        return grad.contiguous().view(*grad.shape[:-1], -1, ctx.frames).sum(-1), None


class _TurnTargets(torch.autograd.Function):
    """R^T x_j for one rotation per frame, R (H, 3, 3, B), and the joints x (H, J, 3, B) of that
    frame; the backward adds the joints' gradients of R one joint after another (autograd's sum
    over the broadcast joint axis rounds differently with B)."""

    @staticmethod
    def forward(ctx, rotation, x):
        ctx.save_for_backward(x)
        return rotate(rotation.transpose(-3, -2)[:, None], x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        # d(R^T x)/dR: x g^T for each joint, summed over the joints.
        total = x[:, 0, :, None, :] * grad[:, 0, None, :, :]
        for j in range(1, x.shape[1]):
            total.addcmul_(x[:, j, :, None, :], grad[:, j, None, :, :])
        return total, None


class HandFitter:
    """Fits MANO (left and right models) to 21-joint skeletons in their wrist frames."""

    def __init__(self, models: dict[str, ManoModel], cfg: HandsConfig, device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.models = models
        self.hands = ManoJoints([models[side] for side in SIDES], cfg.num_pca_comps).to(self.device)

    def local_joints(self, rotvec: torch.Tensor, pca: torch.Tensor) -> torch.Tensor:
        """Root-centred joints R (J - J_root) (N, 2, T, 21, 3), OpenPose order, for per-sequence
        rotations (N, 2, 3) and pca (N, 2, T, k).

        MANO's global rotation turns every joint about the root, so the constant rotation is
        applied once per sequence after an unrotated forward pass of both hands together.
        """
        n, h, t, k = pca.shape
        fingers = self.hands.full_hand_pose_batch_last(pca.permute(1, 3, 0, 2).reshape(h, k, n * t))
        joints = self.hands.joints_batch_last(fingers)[:, list(OPENPOSE_ORDER)] - self.hands.rest_joints[:, :1, :, None]
        rotation = rodrigues(rotvec.permute(1, 2, 0)).repeat_interleave(t, dim=-1)  # (2, 3, 3, N * T)
        return rotate(rotation[:, None], joints).view(h, 21, 3, n, t).permute(3, 0, 4, 1, 2)

    def _initial_pca(self, side: str, rotation: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """PCA coefficients (N, T, k) from inverse kinematics on the target skeleton.

        Each joint's local rotation is the swing that turns its rest bone onto the target bone
        (no twist); the 45 angles are projected onto the PCA basis. Adam starts here, near the
        optimum, instead of at the mean pose.
        """
        model = self.models[side]
        rest = model.rest_joints
        tips_rest = model.v_template[list(FINGERTIP_VERTICES)]
        openpose = np.asarray(MANO_TO_OPENPOSE)
        # Targets in the canonical MANO frame, absolute (root at its rest position).
        canonical = np.einsum("nji,ntkj->ntki", rotation, targets) + rest[0]
        valid = mask
        n, t = targets.shape[:2]
        local = np.tile(np.eye(3), (n, t, 15, 1, 1))
        position_of = {int(m): i for i, m in enumerate(openpose)}  # MANO index (0..20) -> OpenPose index
        for chain in range(5):
            joints = [1 + 3 * chain, 2 + 3 * chain, 3 + 3 * chain]
            tip = 16 + (1, 2, 4, 3, 0)[chain]  # chain order index, middle, pinky, ring, thumb -> tip slot
            points_rest = [rest[j] for j in joints] + [tips_rest[tip - 16]]
            ids = [position_of[j] for j in joints] + [position_of[tip]]
            parent = np.tile(np.eye(3), (n, t, 1, 1))
            for i in range(3):
                bone_rest = points_rest[i + 1] - points_rest[i]
                target = canonical[:, :, ids[i + 1]] - canonical[:, :, ids[i]]
                ok = valid[:, :, ids[i + 1]] & valid[:, :, ids[i]]
                target_local = np.einsum("ntji,ntj->nti", parent, target)
                swing = _swing(np.broadcast_to(bone_rest, target_local.shape), target_local)
                swing[~ok] = np.eye(3)
                local[:, :, joints[i] - 1] = swing
                parent = parent @ swing
        theta = matrix_to_axis_angle_np(local).reshape(n, t, 45)
        components = model.hands_components[: self.cfg.num_pca_comps]
        return (theta - model.hands_mean) @ components.T

    def _objective(self, rotvec: torch.Tensor, pca: torch.Tensor, x: torch.Tensor, m: torch.Tensor,
                   valid: torch.Tensor) -> torch.Tensor:
        """Per-hand, per-sequence loss (2, N), all batch-last: rotvec (2, 3, N), pca (2, k, N, T),
        targets x (2, 21, 3, N * T) and mask m (2, 21, 1, N * T), joints in `NATIVE_ORDER`.

        Batch-last in the native order is the layout of `ManoJoints.joints_batch_last`: no copies
        between the hand model and the loss.

        |R (J - J_root) - x| = |J - (R^T x + J_root)|: the targets are turned into the MANO frame
        instead of the joints out of it, which spares the backward a rotation of every joint's
        gradient (the rotation's own gradient comes from the targets).
        """
        h, k, n, t = pca.shape
        joints = self.hands.joints_batch_last(self.hands.full_hand_pose_batch_last(pca.reshape(h, k, n * t)))
        rotation = _PerFrame.apply(rodrigues(rotvec), t)  # (2, 3, 3, N * T)
        target = _TurnTargets.apply(rotation, x) + self.hands.rest_joints[:, :1, :, None]
        joint = (((joints - target) ** 2) * m).sum(dim=(1, 2)).view(h, n, t).sum(-1) / valid
        smooth = ((pca[..., 1:] - pca[..., :-1]) ** 2).sum(1).mean(-1) if t > 1 else torch.zeros_like(joint)
        return self.cfg.weight_joint * joint + self.cfg.weight_smooth * smooth

    def fit(self, targets: np.ndarray, mask: np.ndarray, iterations: int | None = None) -> FitResult:
        """`targets` (N, 2, T, 21, 3) in each hand's ARKit wrist frame; `mask` (N, 2, T, 21) bool."""
        cfg = self.cfg
        iterations = cfg.fit_iterations if iterations is None else iterations
        x = torch.as_tensor(targets, dtype=torch.float32, device=self.device)
        m = torch.as_tensor(mask, dtype=torch.float32, device=self.device)
        n, _, t, _, _ = x.shape
        k = cfg.num_pca_comps

        rotvec = torch.zeros(n, 2, 3, device=self.device)
        with torch.no_grad():  # start from the rotation that aligns the mean-pose palm
            mean_pose = self.local_joints(torch.zeros(1, 2, 3, device=self.device),
                                           torch.zeros(1, 2, 1, k, device=self.device))[0, :, 0]
            for h in range(2):
                rest = mean_pose[h, list(PALM_JOINTS)]
                w = m[:, h][:, :, list(PALM_JOINTS)]
                target = (x[:, h][:, :, list(PALM_JOINTS)] * w[..., None]).sum(1) / w.sum(1).clamp(min=1)[..., None]
                weight = (w.sum(1) > 0).float()
                rotvec[:, h] = _matrix_to_axis_angle(_kabsch(rest.expand(n, -1, -1), target, weight))
        rotation = axis_angle_to_matrix_np(rotvec.double().cpu().numpy())
        pca0 = np.stack([self._initial_pca(side, rotation[:, h], targets[:, h], mask[:, h])
                         for h, side in enumerate(SIDES)], 1)
        # Batch-last and in the hand model's native joint order from here on (see `_objective`).
        rotvec = rotvec.permute(1, 2, 0).contiguous().requires_grad_(True)  # (2, 3, N)
        pca = torch.tensor(pca0.transpose(1, 3, 0, 2), dtype=torch.float32, device=self.device,
                           requires_grad=True)  # (2, k, N, T)
        native = list(NATIVE_ORDER)
        # Contiguous: with N = 1 the reshape is a strided view, the kernels would follow its
        # layout, and their sums round differently (see `_PerFrame`).
        x_bl = x.permute(1, 3, 4, 0, 2)[:, native].reshape(2, 21, 3, n * t).contiguous()
        m_bl = m.permute(1, 3, 0, 2)[:, native].reshape(2, 21, 1, n * t).contiguous()
        valid = m.sum(dim=(2, 3)).T.clamp(min=1.0)  # (2, N)
        optimiser = torch.optim.Adam([rotvec, pca], lr=cfg.fit_lr)

        for _ in range(iterations):
            optimiser.zero_grad(set_to_none=True)
            loss = self._objective(rotvec, pca, x_bl, m_bl, valid)
            loss.sum().backward()  # sequences are independent: the sum keeps each one's gradient
            optimiser.step()

        with torch.no_grad():
            loss = self._objective(rotvec, pca, x_bl, m_bl, valid)
            pred = self.local_joints(rotvec.permute(2, 0, 1), pca.permute(2, 0, 3, 1))  # (N, 2, T, 21, 3)
            error = torch.linalg.norm(pred - x, dim=-1)
            error = torch.where(m > 0, error, torch.full_like(error, float("nan")))
            pca = pca.detach().permute(2, 0, 3, 1)  # (N, 2, T, k)
            hand_pose = self.hands.full_hand_pose(pca.transpose(1, 2)).transpose(1, 2)
        return FitResult(
            wrist_to_mano=rotvec.detach().permute(2, 0, 1).cpu().numpy(),
            pca=pca.cpu().numpy(),
            hand_pose=hand_pose.cpu().numpy(),
            joints=pred.cpu().numpy(),
            error=error.cpu().numpy(),
            final_loss=loss.T.cpu().numpy(),
        )


def states_from_joints(fitter: HandFitter, joints: np.ndarray, valid: np.ndarray,
                       iterations: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MANO states (N, 2, 51) of single frames of 21 joints per hand (N, 2, 21, 3), camera frame,
    OpenPose order, metres; `valid` (N, 2) says which hands are given. -> (states, fit error mm (N, 2)).

    Without an ARKit wrist transform the wrist frame is the camera frame moved to the wrist
    joint, so the fit's constant rotation is the hand's global orientation in the camera frame;
    the wrist translation is the given wrist joint. An absent hand gets a zero state."""

    joints = np.asarray(joints, np.float64)
    valid = np.asarray(valid, bool)
    n = len(joints)
    wrist = np.tile(np.eye(4), (n, 2, 1, 1))
    wrist[..., :3, 3] = joints[:, :, 0]
    targets = wrist_frame_targets(joints, wrist)[:, :, None]  # (N, 2, T = 1, 21, 3)
    mask = np.repeat(valid[:, :, None, None], 21, axis=-1)
    result = fitter.fit(targets, mask, iterations)
    states = np.stack([hand_state(wrist[i][None], result.wrist_to_mano[i], result.hand_pose[i].transpose(1, 0, 2))[0]
                       for i in range(n)])
    states[~valid] = 0.0
    with np.errstate(invalid="ignore"):
        error = np.where(valid, np.nanmean(result.error[:, :, 0], axis=-1) * 1000, np.nan)
    return states, error
