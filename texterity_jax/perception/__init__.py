"""Tactile perception: contact mask -> evidence over the pose grid -> hypotheses -> one tactile measurement
per step (the pose grid, the single-shot likelihood, the registration of the mask, the mode check and the
front-end that runs them with the discrete filter)."""
