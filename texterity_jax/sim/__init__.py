"""Synthetic data: kinematic sliding trajectories (no physics) and MuJoCo MJX rollouts."""
