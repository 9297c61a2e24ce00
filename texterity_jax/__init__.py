"""In-hand pose estimation and control by touch in JAX (TEXterity: Tactile Extrinsic deXterity).

A parallel gripper with an image-based tactile sensor pushes a held object against a floor. From the
tactile frames and the gripper's own pose the library estimates the object's pose in the hand (single
shot -> discrete Viterbi on a pose grid -> continuous least squares with a friction model) and plans
gripper motion toward a goal. Everything on the estimation path is jitted, batched and differentiable.

Frames and units, the same in every module: the world frame W has x horizontal and y up. ``g`` is the
gripper pose in W (origin at the centre of the sensor pad, x along the pad's width, y up), ``o`` the
object pose in W and ``X = g^-1 o`` the relative pose (the object in the gripper frame). At the API
boundary a pose is a ``(..., 3)`` array ``[x, y, theta]`` in metres and radians; a batch of ``T`` steps
is ``(T, 3)``. Contact masks are ``(T, rows, cols)`` images of the pad, image rows going down.

Modules (import them directly; this package imports nothing):

* `texterity_jax.geometry`: SE(2) helpers (``compose``, ``relative``, ``between``) and the ``Floor`` line.
* `texterity_jax.objects`, `texterity_jax.tactile`: object models from meshes, the sensor model, RGB
  rendering and RGB -> mask reconstruction.
* `texterity_jax.grid`, `texterity_jax.single_shot`, `texterity_jax.discrete`: the pose grid, the
  single-shot likelihood over its cells and the discrete estimator (native Viterbi; PGMax for comparison).
* `texterity_jax.friction`, `texterity_jax.factors`, `texterity_jax.solver`, `texterity_jax.estimator`:
  the friction model, the factor residuals, Levenberg-Marquardt on SE(2) and the continuous
  estimator-controller.
* `texterity_jax.pipeline`, `texterity_jax.estimate_logs`, `texterity_jax.fit_logs`, `texterity_jax.logs`:
  offline estimation and friction fitting on log files, and the log format.
* `texterity_jax.closed_loop`, `texterity_jax.goals`, `texterity_jax.sim`, `texterity_jax.validate`:
  closed-loop episodes on the friction-model and MuJoCo MJX plants, the goal set, validation.
* `texterity_jax.metrics`, `texterity_jax.plots`, `texterity_jax.outputs`, `texterity_jax.cli`: errors
  (normalized, mm, deg), figures, atomic writers and the ``texterity`` command line.
* `texterity_jax.sharding`, `texterity_jax.cpu_threads`: batches over several devices, and XLA's CPU thread
  pool sized for online use.

A minimal offline estimate from log files (see ``examples/`` for more):

    from texterity_jax.logs import load
    from texterity_jax.pipeline import estimate_discrete, prepare

    logs = [load(p) for p in sorted(log_dir.glob("*.npz"))]
    prep = prepare(logs[0].object_model(log_dir), logs[0].sensor_model(), logs[0].floor_model())
    estimates = estimate_discrete(prep, logs)  # per log: single-shot and discrete (T, 3) poses X
"""
