"""The actor's inputs and outputs, written once (as a processor beside its model).

Window rows and current hands -> the tensors the Stage II actor receives; its normalised
samples -> MANO states and joints. Stage II's training batch (`empire.train.stage2`), the
evaluation and Serve (`empire.inference.Acting`) all go through one `ActorProcessor`, so the
actor is given the same tensors in training and at inference: nothing else turns states into
actor inputs (tests/test_actor.py checks both paths give equal tensors on the same windows).

    s_0 (B, 2, 51), its validity (B, 2)     -> state: z_state (B, 2d), state mask [m] (B, 2d)
    states (B, 61, 2, 51), valid (B, 61, 2) -> actions: z (B, 60, 2d), action mask (B, 60, 2d)
    H_plan spans [(L_i, D)]                 -> condition (B, L, D), its validity (B, L)
    samples (B, K, 60, 2d)                  -> states (B, K, 60, 2, 51), joints (B, K, 60, 2, 21, 3)

`d` is the representation's size per hand (`actor.representation`, empire.hands.representation);
the state mask multiplies the state inside the actor (`[s * m, m]`, empire.models.actor), so a
hand not tracked at the observation is all zeros. What training adds on top (the mirror, masking
the whole state at random) is Stage II's, applied to these tensors.
"""

from __future__ import annotations

import numpy as np
import torch

from empire.hands.representation import Representation, representation
from empire.hands.state import state_to_joints
from empire.models.actor import Normaliser, pad_spans


class ActorProcessor:
    def __init__(self, representation_name: str, normaliser: Normaliser, depth: bool = False):
        self.representation: Representation = representation(representation_name)
        self.normaliser, self.uses_depth = normaliser, depth

    @property
    def dim(self) -> int:
        return self.representation.dim

    def state(self, s0: np.ndarray, state_valid: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """s_0 as MANO states (B, 2, 51) and their validity (B, 2) -> the normalised state in the
        representation's absolute form (B, 2d) and its mask (B, 2d)."""
        encoded = self.representation.from_pose(np.asarray(s0, np.float64))
        z_state = self.normaliser.normalise(torch.from_numpy(encoded).float(), "state")
        mask = torch.from_numpy(np.repeat(np.asarray(state_valid, bool), self.dim, axis=-1).astype(np.float32))
        return z_state, mask

    def actions(self, states: np.ndarray, valid: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """A window's states (B, 61, 2, 51) and validity (B, 61, 2) -> the normalised actions
        (B, 60, 2d) and their mask (B, 60, 2d): the flow-matching target."""
        valid = np.asarray(valid, bool)
        _, actions = self.representation.encode(states, valid)
        return self.normaliser.normalise(torch.from_numpy(actions).float(), "action"), self.future_mask(valid)

    def future_mask(self, valid: np.ndarray) -> torch.Tensor:
        """The action mask (B, 60, 2d) of windows' validity (B, 61, 2): each hand's future frames,
        tracked or not. Training's target mask; at inference only under `eval.leak_future_mask`
        (the public evaluation's leak: a deployed model does not know the future's tracking)."""
        return torch.from_numpy(np.repeat(np.asarray(valid, bool)[:, 1:], self.dim, axis=-1).astype(np.float32))

    def depth(self, rows: list[dict]) -> torch.Tensor | None:
        """The depth features the depth cross-attention ablation reads (None for the others)."""
        if not self.uses_depth:
            return None
        return torch.from_numpy(np.stack([np.asarray(r["depth_features"], np.float32) for r in rows]))

    @staticmethod
    def condition(spans: list[torch.Tensor], plan_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """H_plan spans (one per window) -> the padded condition and its validity."""
        return pad_spans([s.float().cpu() for s in spans], plan_dim)

    def __call__(self, rows: list[dict]) -> dict[str, torch.Tensor]:
        """Window rows (`states`, `valid`, and `depth_features` for the depth ablation) -> the
        actor's state, state mask, actions and action mask (and depth): a training batch before
        Stage II's own augmentation."""
        states = np.stack([r["states"] for r in rows])
        valid = np.stack([r["valid"] for r in rows]).astype(bool)
        state, state_mask = self.state(states[:, 0], valid[:, 0])
        actions, mask = self.actions(states, valid)
        batch = {"actions": actions, "mask": mask, "state": state, "state_mask": state_mask}
        depth = self.depth(rows)
        if depth is not None:
            batch["depth"] = depth
        return batch

    def trajectories(self, samples: torch.Tensor, s0: np.ndarray, state_valid: np.ndarray, hands
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised samples (B, K, 60, 2d) -> MANO states (B, K, 60, 2, 51) and joints
        (B, K, 60, 2, 21, 3), from s_0 (B, 2, 51) with its validity (B, 2), where deltas start."""
        k = samples.shape[1]
        actions = self.normaliser.denormalise(samples.float().cpu()).numpy()
        states = self.representation.decode(np.repeat(s0[:, None], k, 1), np.repeat(state_valid[:, None], k, 1),
                                            actions)
        with torch.no_grad():
            joints = state_to_joints(hands, torch.from_numpy(states).float()).numpy()
        return states, joints
