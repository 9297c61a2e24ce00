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

Subpackages, in the order data flows (import modules directly; this package imports nothing):

* `texterity_jax.geometry`, `texterity_jax.objects`, `texterity_jax.logs`: SE(2) helpers and the floor,
  object models from meshes, the log format.
* `texterity_jax.sensing`: the tactile sensor model (depth, mask, RGB) and RGB -> contact mask.
* `texterity_jax.perception`: the pose grid, the single-shot likelihood, registration, the mode check
  and the tactile front-end that turns each frame into one tactile measurement.
* `texterity_jax.discrete`: the discrete estimator (native Viterbi; PGMax for comparison).
* `texterity_jax.friction`: the limit-surface friction model and its fit to logs.
* `texterity_jax.estimation`: Levenberg-Marquardt on SE(2), the factors and the sliding-window
  estimator-controller.
* `texterity_jax.control`: goals, plants and the closed loop.
* `texterity_jax.sim`: MuJoCo MJX scenes, rollouts and synthetic logs.
* `texterity_jax.apps`: offline pipelines, validation and the ``texterity`` command line.
* `texterity_jax.metrics`, `texterity_jax.outputs`, `texterity_jax.errors`, `texterity_jax.cache`,
  `texterity_jax.sharding`, `texterity_jax.cpu_threads`: the paper's errors, atomic writers, the bad-input
  error, the disk caches, batches over devices, the XLA CPU thread pool.

A minimal offline estimate from log files (see ``examples/`` for more):

    from texterity_jax.logs import load
    from texterity_jax.apps.pipeline import estimate_discrete
    from texterity_jax.perception.prepare import prepare

    logs = [load(p) for p in sorted(log_dir.glob("*.npz"))]
    prep = prepare(logs[0].object_model(log_dir), logs[0].sensor_model(), logs[0].floor_model())
    estimates = estimate_discrete(prep, logs)  # per log: single-shot and discrete (T, 3) poses X
"""
