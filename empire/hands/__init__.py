"""Hand model: MANO loading, joints-only kinematics, skeleton-to-MANO fitting."""
