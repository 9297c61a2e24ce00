"""MuJoCo / MJX scene of a grasped object pressed on a floor, built from any ``ObjectModel``.

The validation physics is deliberately not the estimator's model: the grasp is a planar 3-DOF joint with
dry joint friction (a box-shaped limit surface), the floor is real MuJoCo contact with friction and
soft-constraint compliance, and the object has mass and inertia.

Frame mapping (our planar world W -> MuJoCo's world, z up):

* MuJoCo ``X`` = our ``x`` (horizontal), MuJoCo ``Z`` = our ``y`` (up), our grasp-plane normal ``z``
  (toward the tactile finger) = MuJoCo ``-Y``. It is the rotation of +90 deg about ``X``, so a planar
  angle ``theta`` (counter-clockwise in x-y) is a rotation by ``theta`` about MuJoCo's ``-Y`` axis.
  Gravity is MuJoCo's ``-Z`` = our ``-y``; the floor is the plane ``Z = floor_height``.
* Bodies: ``gripper`` hangs from the world with ``quat`` = that rotation and three joints in its own frame
  (``gripper_x``: slide along x, ``gripper_y``: slide along y, ``gripper_theta``: hinge about z), so
  ``qpos[0:3]`` is the gripper pose ``g = [x, y, theta]`` in W; its frame's origin is the sensor pad's
  centre. Its motion is prescribed: :mod:`texterity_jax.sim.rollout` overwrites its ``qpos`` and ``qvel``
  each substep, and a large armature makes the contact loads' effect on it negligible within a substep
  (an infinitely stiff robot), while its velocity still reaches the contacts (a mocap body would not).
* ``object`` is the gripper's child, in the mesh convention of ``texterity_jax.objects`` (grasp plane = its
  x-y plane, +z toward the tactile finger), with
  ``grasp_theta`` (hinge about z at the pad centre), then ``grasp_a`` and ``grasp_b`` (slides along the
  object's own x and y axes). ``qpos[3:6] = [theta, a, b]`` gives the relative pose
  ``X = g^-1 o = [R(theta) [a, b], theta]`` (see :func:`relative_from_qpos`). The object is planar by
  construction; nothing else holds it in the plane.

Grasp friction: ``frictionloss`` ``M_max`` on the hinge (moment about the pad centre) and ``F_max`` on
each slide, a box limit surface ``|M| <= M_max, |F . a| <= F_max, |F . b| <= F_max`` in the object's axes
(the estimator assumes an ellipsoid centred at the pad centre). Pressing the gripper into the floor makes
the floor force exceed the grasp's limits, so the object slides in the grasp.

Solver settings (the defaults of :class:`SceneParams`, chosen for MJX stability and speed; the
validation behind them is in ``benchmarks/README.md``, Design history): Euler integrator, ``timestep``
1 ms, 20 substeps per control step (50 Hz control); Newton solver with ``iterations`` 6 (it converges in
1-3 on this 6-DOF scene) and ``ls_iterations`` 20 (fewer let it stop short on stiff friction, and the
object blows up); elliptic friction cones with ``impratio`` 10, so that a sticking floor contact barely
creeps; floor contacts ``condim`` 3 with ``solref`` (``contact_timeconst`` = 10 ms, 1) and ``solimp``
(0.99, 0.999, 0.1 mm), stiff enough to penetrate ~0.07 mm at ``F_max`` = 5 N, soft enough not to chatter
while the grasp slips; joint friction with ``solreffriction`` (``friction_timeconst`` = 2 ms, 1) and
``solimpfriction`` (0.999, 0.9999, 1 mm), so that a grasp loaded below its limits holds (MuJoCo's default
impedance lets it creep under the object's weight alone). Time constants must be at least twice the
timestep (MuJoCo's safety clamp).

Floor contact geometry: a tiny sphere (radius ``CONTACT_RADIUS``) at every vertex of the object's
silhouette hull (``ObjectModel.hull``). In this planar world the floor is a line in the grasp plane, so
the object's point nearest to it is always a silhouette-hull vertex, for any mesh, convex or not: the
spheres are exact where the object's convex pieces are not in MJX, whose plane-mesh collision keeps four
points of roughly maximal area within a 1 mm skin and so misses the lowest vertex of rounded parts (the
pin sank ~0.25 mm and its contact flickered). Only the spheres collide, only with the floor. Mass and
inertia come from the object's watertight mesh (uniform density, ``SceneParams.mass``); the built-in
objects' convex parts (``assets/<name>_parts/part_k.stl``, mm) or a user mesh's convex hull are visual
geoms for MuJoCo's viewer, with the sensor pad.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints that the optional warp (unused) is missing
    from mujoco import mjx

from texterity_jax.geometry import Floor
from texterity_jax.objects import BUILTIN_OBJECTS, ObjectModel, builtin_asset

__all__ = [
    "SceneParams",
    "Scene",
    "CONTACT_RADIUS",
    "build_scene",
    "object_mesh",
    "object_reference",
    "qpos_from_poses",
    "relative_from_qpos",
    "GRIPPER_DOFS",
    "OBJECT_DOFS",
]

GRIPPER_DOFS = slice(0, 3)
"""``qpos`` / ``qvel`` entries of the gripper: ``[x, y, theta]`` in W."""
OBJECT_DOFS = slice(3, 6)
"""``qpos`` / ``qvel`` entries of the grasp joint: ``[theta, a, b]`` (see :func:`relative_from_qpos`)."""

CONTACT_RADIUS = 1e-5
"""Radius (m) of the contact spheres at the silhouette-hull vertices (they dilate the object by this)."""
_GRIPPER_ARMATURE = 1e4
"""Armature (kg, kg m^2) of the gripper joints: contact loads of a few N move it ~1e-9 m per substep."""
_PAD_THICKNESS = 1e-3
"""Thickness (m) of the visual pad box (the default ``SensorModel`` pad, 24 x 18 mm)."""


@dataclasses.dataclass(frozen=True)
class SceneParams:
    """Physical and numerical parameters of the simulated scene (SI units).

    Attributes:
        F_max: grasp force limit (N): ``frictionloss`` of each of the two grasp slides.
        M_max: grasp moment limit (N m) about the pad centre: ``frictionloss`` of the grasp hinge.
        mu: floor friction coefficient (object-floor contacts).
        floor_height: height of the (level) floor, our y = MuJoCo Z (m).
        mass: object mass (kg), spread uniformly over its mesh.
        timestep: physics timestep (s).
        substeps: physics steps per control step; a control step lasts ``timestep * substeps``.
        contact_timeconst: floor contact ``solref`` time constant (s), at least ``2 * timestep``.
        friction_timeconst: grasp joint friction ``solreffriction`` time constant (s), at least
            ``2 * timestep``.
        impratio: ratio of the floor contacts' frictional to normal impedance (elliptic cones): larger
            values make floor friction stiffer (less creep of a sticking contact).
        iterations: Newton solver iterations per step.
        ls_iterations: line-search iterations per Newton iteration.
    """

    F_max: float = 5.0
    M_max: float = 0.02
    mu: float = 0.8
    floor_height: float = 0.0
    mass: float = 0.02
    timestep: float = 0.001
    substeps: int = 20
    contact_timeconst: float = 0.01
    friction_timeconst: float = 0.002
    impratio: float = 10.0
    iterations: int = 6
    ls_iterations: int = 20

    def __post_init__(self):
        for name in ("F_max", "M_max", "mass", "timestep"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SceneParams field '{name}' must be a positive number, got {value!r}")
        if not (np.isfinite(self.impratio) and self.impratio >= 1):
            raise ValueError(f"SceneParams field 'impratio' must be >= 1, got {self.impratio!r}")
        if not (np.isfinite(self.mu) and self.mu >= 0):
            raise ValueError(f"SceneParams field 'mu' must be >= 0, got {self.mu!r}")
        if not np.isfinite(self.floor_height):
            raise ValueError(f"SceneParams field 'floor_height' must be finite, got {self.floor_height!r}")
        for name in ("substeps", "iterations", "ls_iterations"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"SceneParams field '{name}' must be an int >= 1, got {value!r}")
        for name in ("contact_timeconst", "friction_timeconst"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 2 * self.timestep):
                raise ValueError(
                    f"SceneParams field '{name}' must be >= 2 * timestep = {2 * self.timestep:g} s "
                    f"(MuJoCo would silently stiffen it otherwise), got {value!r}"
                )

    @property
    def control_dt(self) -> float:
        """Duration of one control step (s)."""
        return self.timestep * self.substeps

    @property
    def floor(self) -> Floor:
        """The floor as a ``geometry.Floor`` (level: normal pointing up)."""
        return Floor(height=float(self.floor_height), normal_angle=float(np.pi / 2))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene: the classic MuJoCo model, its MJX copy and what rollouts need.

    Attributes:
        params: the parameters it was built with.
        xml: the MJCF text (load it in MuJoCo's viewer to look at the scene).
        mj_model: the classic ``mujoco.MjModel`` (for ``mujoco.mj_step`` and the viewer).
        model: the ``mjx.Model`` on the default device (pass it to jitted functions as an argument).
        hull: ``(K, 2)`` the object's silhouette hull in the object frame (m): contact sphere ``k`` sits at
            vertex ``k``.
        object_ref: the log's object reference, ``{"name": ...}`` or ``{"mesh": path, "scale": s}``.
    """

    params: SceneParams
    xml: str
    mj_model: mujoco.MjModel
    model: mjx.Model
    hull: jax.Array
    object_ref: dict


def object_reference(obj: ObjectModel) -> dict:
    """The log's object reference: ``{"name": ...}`` for a built-in, else ``{"mesh": path, "scale": s}``."""
    if obj.source in BUILTIN_OBJECTS:
        return {"name": obj.source}
    return {"mesh": obj.source, "scale": obj.scale}


def object_mesh(obj: ObjectModel) -> trimesh.Trimesh:
    """The object's 3-D mesh in the object frame (m): a built-in's ``assets/<name>.stl`` or the user mesh
    re-read from ``obj.source`` with ``obj.scale``.

    Raises:
        ValueError: ``obj`` was built from an in-memory mesh (its source is no file): pass ``mesh`` to
            :func:`build_scene` instead.
    """
    if obj.source in BUILTIN_OBJECTS:
        path, scale = builtin_asset(f"{obj.source}.stl"), 1e-3
    else:
        path, scale = Path(obj.source), obj.scale
        if not path.is_file():
            raise ValueError(
                f"object {obj.name!r}: its source {obj.source!r} is not a mesh file, so its mass properties "
                "cannot be computed; pass mesh=<trimesh.Trimesh in metres> to build_scene"
            )
    mesh = trimesh.load(path, force="mesh")
    mesh.apply_scale(scale)
    return mesh


def _visual_parts(obj: ObjectModel, mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """``(N_k, 3)`` vertices (m) of the visual convex pieces: a built-in's shipped parts, else the hull."""
    if obj.source in BUILTIN_OBJECTS:
        files = sorted(builtin_asset(f"{obj.source}_parts").glob("part_*.stl"))
        return [np.asarray(trimesh.load(f, force="mesh").vertices, np.float64) * 1e-3 for f in files]
    return [np.asarray(mesh.convex_hull.vertices, np.float64)]


def _mass_properties(name: str, mesh: trimesh.Trimesh, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass ``(3,)`` and inertia ``(3, 3)`` about it (object frame) of ``mesh`` with total ``mass``;
    an open mesh uses its convex hull, with a warning."""
    if not mesh.is_watertight:
        warnings.warn(
            f"object {name!r}: its mesh is open, so its mass properties are those of its convex hull", stacklevel=3
        )
        mesh = mesh.convex_hull
    mesh = mesh.copy()
    mesh.density = mass / mesh.volume
    return np.asarray(mesh.center_mass, np.float64), np.asarray(mesh.moment_inertia, np.float64)


def build_scene(obj: ObjectModel, params: SceneParams | None = None, mesh: trimesh.Trimesh | None = None) -> Scene:
    """Build the MuJoCo and MJX models of ``obj`` held in the gripper over the floor.

    Args:
        obj: the grasped object (its frame is the mesh frame; grasp plane = x-y).
        params: physical and solver parameters (default ``SceneParams()``).
        mesh: the object's mesh in the object frame (m), for its mass properties and looks; default
            :func:`object_mesh` (needed only for an ``ObjectModel`` built from an in-memory mesh).

    Returns:
        The compiled :class:`Scene`.
    """
    params = SceneParams() if params is None else params
    mesh = object_mesh(obj) if mesh is None else mesh
    com, inertia = _mass_properties(obj.name, mesh, params.mass)
    z_mid = float(np.mean(np.asarray(obj.z_extent)))
    xml = _mjcf(obj, _visual_parts(obj, mesh), com, inertia, z_mid, params)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    return Scene(
        params=params,
        xml=xml,
        mj_model=mj_model,
        model=mjx.put_model(mj_model),
        hull=jnp.asarray(obj.hull),
        object_ref=object_reference(obj),
    )


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _mjcf(
    obj: ObjectModel, parts: list[np.ndarray], com: np.ndarray, inertia: np.ndarray, z_mid: float, p: SceneParams
) -> str:
    contact = (
        f'contype="1" conaffinity="0" condim="3" friction="{p.mu:.9g} 0 0" '
        f'solref="{p.contact_timeconst:.9g} 1" solimp="0.99 0.999 0.0001"'
    )
    spheres = "\n".join(
        f'        <geom name="contact_{k}" type="sphere" size="{CONTACT_RADIUS:g}" pos="{_fmt([x, y, z_mid])}" '
        f'{contact} rgba="0.9 0.2 0.2 1"/>'
        for k, (x, y) in enumerate(np.asarray(obj.hull, np.float64))
    )
    meshes = "\n".join(f'    <mesh name="part_{k}" vertex="{_fmt(v)}"/>' for k, v in enumerate(parts))
    visuals = "\n".join(
        f'        <geom name="part_{k}" type="mesh" mesh="part_{k}" contype="0" conaffinity="0" '
        f'rgba="0.7 0.7 0.7 0.6"/>'
        for k in range(len(parts))
    )
    full = inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]  # MuJoCo's order: xx yy zz xy xz yz
    fric = f'solreffriction="{p.friction_timeconst:.9g} 1" solimpfriction="0.999 0.9999 0.001"'
    arm = f'armature="{_GRIPPER_ARMATURE:g}"'
    z_top = float(obj.z_extent[1])
    return f"""<mujoco model="texterity_{obj.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep:.9g}" integrator="Euler" solver="Newton" cone="elliptic"
          impratio="{p.impratio:.9g}" iterations="{p.iterations}" ls_iterations="{p.ls_iterations}"
          gravity="0 0 -9.81"/>
  <asset>
{meshes}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 {p.floor_height:.9g}" contype="0" conaffinity="1"
          condim="3" friction="{p.mu:.9g} 0 0" solref="{p.contact_timeconst:.9g} 1" solimp="0.99 0.999 0.0001"/>
    <body name="gripper" quat="0.707106781 0.707106781 0 0">
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-5 1e-5 1e-5"/>
      <joint name="gripper_x" type="slide" axis="1 0 0" {arm}/>
      <joint name="gripper_y" type="slide" axis="0 1 0" {arm}/>
      <joint name="gripper_theta" type="hinge" axis="0 0 1" {arm}/>
      <geom name="pad" type="box" size="0.012 0.009 {_PAD_THICKNESS / 2:g}" pos="0 0 {z_top + _PAD_THICKNESS / 2:.9g}"
            contype="0" conaffinity="0" rgba="0.3 0.5 0.8 0.4"/>
      <body name="object">
        <inertial pos="{_fmt(com)}" mass="{p.mass:.9g}" fullinertia="{_fmt(full)}"/>
        <joint name="grasp_theta" type="hinge" axis="0 0 1" frictionloss="{p.M_max:.9g}" {fric}/>
        <joint name="grasp_a" type="slide" axis="1 0 0" frictionloss="{p.F_max:.9g}" {fric}/>
        <joint name="grasp_b" type="slide" axis="0 1 0" frictionloss="{p.F_max:.9g}" {fric}/>
{spheres}
{visuals}
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def qpos_from_poses(g: jax.Array, X: jax.Array) -> jax.Array:
    """``(3,)`` gripper pose in W and ``(3,)`` relative pose ``X = g^-1 o`` -> ``(6,)`` MuJoCo ``qpos``."""
    c, s = jnp.cos(X[2]), jnp.sin(X[2])
    a = c * X[0] + s * X[1]
    b = -s * X[0] + c * X[1]
    return jnp.concatenate([g, jnp.stack([X[2], a, b])])


def relative_from_qpos(qpos: jax.Array) -> jax.Array:
    """``(6,)`` ``qpos`` -> ``(3,)`` relative pose ``X = [R(theta) [a, b], theta]`` in the gripper frame."""
    theta, a, b = qpos[OBJECT_DOFS]
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * a - s * b, s * a + c * b, theta])
