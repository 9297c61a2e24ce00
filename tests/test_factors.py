"""Factor residuals against hand computations."""

import jax.numpy as jnp
import numpy as np
import pytest

from texterity_jax import factors
from texterity_jax.geometry import Floor

FLOOR = jnp.array([0.0, Floor().normal_angle])
EPS = jnp.array([3e-5])


def _cm(g_prev, c_prev, g):
    return float(
        factors.contact_maintenance(
            jnp.asarray(g_prev, jnp.float32), jnp.asarray(c_prev, jnp.float32), jnp.asarray(g, jnp.float32), EPS, FLOOR
        )[0]
    )


@pytest.mark.parametrize(
    ("contact_height", "gripper_down", "expected"),
    [
        (0.0, 1e-4, 0.0),  # on the floor, pushed 0.1 mm into it: satisfied
        (0.0, 0.0, 3e-5),  # on the floor, not pushed: short by eps
        (0.0, -2e-4, 2e-4 + 3e-5),  # on the floor, lifted 0.2 mm
        (1e-3, 4e-4, 6e-4 + 3e-5),  # 1 mm above the floor, pushed 0.4 mm: still 0.6 mm above it
        (1e-3, 1.1e-3, 0.0),  # 1 mm above, pushed 1.1 mm: on and into the floor
        (-5e-4, 1e-4, 0.0),  # below the prior floor (the real floor is higher), pushed deeper: satisfied
        (-5e-4, 0.0, 3e-5),  # below the prior floor, not pushed: the paper's relative push still asked
    ],
)
def test_contact_maintenance_pushes_to_the_floor_and_deeper(contact_height, gripper_down, expected):
    """A pure downward gripper translation carries the contact straight down, so the hinge is
    ``max(0, max(-down, height - down) + eps)`` by hand."""
    c = [0.004, contact_height]
    g_prev = [0.0, 0.03, 0.2]
    g = [0.0, 0.03 - gripper_down, 0.2]
    assert _cm(g_prev, c, g) == pytest.approx(expected, abs=2e-7)


def test_contact_maintenance_carries_the_contact_with_a_gripper_rotation():
    """A gripper rotation about its own origin moves the contact on a circle: the hinge sees the carried
    point's height, computed here by hand."""
    g_prev = np.array([0.0, 0.03, 0.0])
    c = np.array([0.01, 0.0])
    dtheta = 0.05
    arm = c - g_prev[:2]
    rot = np.array([[np.cos(dtheta), -np.sin(dtheta)], [np.sin(dtheta), np.cos(dtheta)]])
    carried = g_prev[:2] + rot @ arm
    expected = max(0.0, carried[1] + 3e-5)
    assert expected > 0  # this turn lifts the contact
    assert _cm(g_prev, c, g_prev + [0.0, 0.0, dtheta]) == pytest.approx(expected, abs=2e-7)
