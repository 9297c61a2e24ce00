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


@pytest.mark.parametrize(
    ("height", "angle", "contact", "expected"),
    [
        (0.0, None, [0.004, 2e-4], 2e-4),  # 0.2 mm above the level floor
        (0.0, None, [0.004, -3e-4], 0.0),  # below it (the real floor is lower): not penalised
        (1e-3, None, [0.0, 1.5e-3], 5e-4),  # a floor raised by 1 mm
        (0.0, np.pi / 2 - 0.1, [0.01, 0.0], 0.01 * np.sin(0.1)),  # tilted by 0.1 rad: normal (sin 0.1, cos 0.1)
        (0.0, np.pi / 2 + 0.1, [0.01, 0.0], -0.01 * np.sin(0.1)),  # tilted the other way: below it
    ],
)
def test_contact_on_floor_is_the_height_above_the_floor_or_zero(height, angle, contact, expected):
    """F_floor by hand: the contact's signed distance along the floor normal ``(cos a, sin a)`` above the
    floor line at ``height``, clipped at zero."""
    angle = Floor().normal_angle if angle is None else angle
    assert np.isclose(Floor().normal_angle, np.pi / 2)  # the level floor's normal points up (+y)
    r = factors.contact_on_floor(jnp.asarray(contact, jnp.float32), jnp.array([height, angle], jnp.float32))
    assert r.shape == (1,)
    assert float(r[0]) == pytest.approx(max(0.0, expected), abs=2e-8)
