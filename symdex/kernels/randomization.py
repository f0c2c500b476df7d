"""Per-world episode resets and curriculum domain randomisation, sampled on device.

Friction is drawn per episode. Mass is drawn per world when the curriculum stage changes (and at
start-up): MuJoCo re-derives its mass-dependent constants for every world on each mass change,
which per episode would cost as much as the physics itself (measured: 74 ms per call at 64 CPU
worlds against 155 ms for the six substeps).

A randomised quantity with range [lo, hi] is drawn, as in the release, from a normal around the
midpoint whose standard deviation widens with the curriculum, clipped to the range; at the last
stage it is uniform over the range. Stage 0 is therefore deterministic at the midpoint.
"""

import warp as wp

MAX_STAGE = 10

# One random stream per purpose. The counters behind them (resets, steps, stage changes) take the
# same values at times, so two purposes sharing a stream would draw the same numbers: observation
# noise once repeated the box's reset pose that way.
STREAM_MIRROR = wp.constant(0)
STREAM_MASS = wp.constant(1)
STREAM_OBJECT_FORCE = wp.constant(2)
STREAM_OBJECT_POSE = wp.constant(4)
STREAM_FRICTION = wp.constant(5)
STREAM_OBSERVATION_NOISE = wp.constant(6)  # + subtask index: 6 .. 15


@wp.func
def stage_fraction(stage: int) -> float:
    """How far the curriculum is, 0 at stage 0 to 1 from the last stage on."""
    return float(wp.min(stage, MAX_STAGE)) / float(MAX_STAGE)


@wp.func
def curriculum_sample(uniform: float, normal: float, lo: float, hi: float, stage: int) -> float:
    """The curriculum's draw in [lo, hi] from a U(0, 1) and an N(0, 1) number drawn by the caller:
    a wp.func gets the RNG state by value, so draws made in here would repeat call after call."""
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    if stage >= MAX_STAGE:
        return lo + (hi - lo) * uniform
    sigma = half * stage_fraction(stage)
    return wp.clamp(mid + sigma * normal, lo, hi)


@wp.func
def world_rng(seed: int, counter: wp.array(dtype=int), world: int, stream: int, orbit: int) -> wp.uint32:
    """An independent stream per (reset round, world, purpose): reproducible from (seed, counter).

    With ``orbit`` set, worlds 2i and 2i + 1 share their draws: world 2i + 1 is then the mirror
    image of world 2i (the mirror flag is forced, mirrored quantities are transformed).
    """
    source = world
    if orbit != 0:
        source = world // 2
    return wp.rand_init(seed, ((counter[0] * 65536 + source) * 16 + stream))


@wp.kernel
def reset_episodes(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    mirror_probability: float,
    allow_mirror: wp.array(dtype=bool),  # False in worlds whose first reset must not be mirrored
    joint_perm: wp.array(dtype=int),  # the generator's joint representation (signed permutation)
    joint_sign: wp.array(dtype=float),
    start_pose: wp.array(dtype=float),
    agent_perm: wp.array(dtype=int),  # the generator's permutation of agents
    orbit: int,
    mirrored: wp.array(dtype=bool),
    subtask_agent: wp.array2d(dtype=int),
    robot_reset_q: wp.array2d(dtype=float),
    episode_length: wp.array(dtype=int),
    success_steps: wp.array(dtype=int),
    last_actions: wp.array2d(dtype=float),
):
    w = wp.tid()
    if not reset_mask[w]:
        return
    state = world_rng(seed, counter, w, STREAM_MIRROR, orbit)
    m = allow_mirror[w] and wp.randf(state) < mirror_probability
    if orbit != 0:
        m = w % 2 == 1
    mirrored[w] = m
    # The group action on agent-task pairs: mirroring a two-arm scene swaps which arm holds which subtask.
    for k in range(agent_perm.shape[0]):
        if m:
            subtask_agent[w, k] = agent_perm[k]
        else:
            subtask_agent[w, k] = k
    for j in range(start_pose.shape[0]):
        if m:
            robot_reset_q[w, j] = joint_sign[j] * start_pose[joint_perm[j]]
        else:
            robot_reset_q[w, j] = start_pose[j]
        last_actions[w, j] = 0.0
    episode_length[w] = 0
    success_steps[w] = 0


@wp.func
def set_object_mass(b: int, mass: float, nominal_inertia: wp.mat33, nominal_mass: float,
                    body_mass: wp.array(dtype=float), body_inv_mass: wp.array(dtype=float),
                    body_inertia: wp.array(dtype=wp.mat33), body_inv_inertia: wp.array(dtype=wp.mat33)):
    inertia = nominal_inertia * (mass / nominal_mass)
    body_mass[b] = mass
    body_inv_mass[b] = 1.0 / mass
    body_inertia[b] = inertia
    body_inv_inertia[b] = wp.inverse(inertia)


@wp.func
def set_world_friction(w: int, mu: float, friction_shapes: wp.array2d(dtype=int), shape_mu: wp.array(dtype=float)):
    for i in range(friction_shapes.shape[1]):
        shape_mu[friction_shapes[w, i]] = mu


@wp.kernel
def apply_object_params(
    params: wp.array2d(dtype=float),  # (worlds, 2): mass, friction
    object_body: wp.array(dtype=int),
    nominal_inertia: wp.mat33,
    nominal_mass: float,
    friction_shapes: wp.array2d(dtype=int),
    body_mass: wp.array(dtype=float),
    body_inv_mass: wp.array(dtype=float),
    body_inertia: wp.array(dtype=wp.mat33),
    body_inv_inertia: wp.array(dtype=wp.mat33),
    shape_mu: wp.array(dtype=float),
):
    """Write saved per-world draws back into the model (checkpoints keep the draws, not the model)."""
    w = wp.tid()
    set_object_mass(object_body[w], params[w, 0], nominal_inertia, nominal_mass, body_mass, body_inv_mass,
                    body_inertia, body_inv_inertia)
    set_world_friction(w, params[w, 1], friction_shapes, shape_mu)


@wp.kernel
def randomize_object_mass(
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    object_body: wp.array(dtype=int),  # (worlds,) global body index of the randomised object
    mass_range: wp.vec2,
    nominal_inertia: wp.mat33,  # at nominal_mass; inertia scales with mass for a fixed shape
    nominal_mass: float,
    body_mass: wp.array(dtype=float),
    body_inv_mass: wp.array(dtype=float),
    body_inertia: wp.array(dtype=wp.mat33),
    body_inv_inertia: wp.array(dtype=wp.mat33),
    sampled: wp.array2d(dtype=float),  # (worlds, 2): mass, friction, for privileged observations
    orbit: int,
):
    w = wp.tid()
    state = world_rng(seed, counter, w, STREAM_MASS, orbit)
    mass = curriculum_sample(wp.randf(state), wp.randn(state), mass_range[0], mass_range[1], stage[0])
    set_object_mass(object_body[w], mass, nominal_inertia, nominal_mass, body_mass, body_inv_mass, body_inertia,
                    body_inv_inertia)
    sampled[w, 0] = mass


@wp.kernel
def randomize_friction(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    friction_range: wp.vec2,
    friction_shapes: wp.array2d(dtype=int),  # (worlds, shapes) that share the sampled friction
    shape_mu: wp.array(dtype=float),
    sampled: wp.array2d(dtype=float),
    orbit: int,
):
    w = wp.tid()
    if not reset_mask[w]:
        return
    state = world_rng(seed, counter, w, STREAM_FRICTION, orbit)
    mu = curriculum_sample(wp.randf(state), wp.randn(state), friction_range[0], friction_range[1], stage[0])
    set_world_friction(w, mu, friction_shapes, shape_mu)
    sampled[w, 1] = mu


@wp.kernel
def random_object_force(
    seed: int,
    step_counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    max_force: float,
    object_body: wp.array(dtype=int),
    body_f_a: wp.array(dtype=wp.spatial_vector),
    body_f_b: wp.array(dtype=wp.spatial_vector),
    orbit: int,
):
    """A fresh random push on the object every policy step, written to both state buffers."""
    w = wp.tid()
    state = world_rng(seed, step_counter, w, STREAM_OBJECT_FORCE, orbit)
    scale = max_force * stage_fraction(stage[0])
    f = wp.vec3(wp.randf(state) * 2.0 - 1.0, wp.randf(state) * 2.0 - 1.0, wp.randf(state) * 2.0 - 1.0) * scale
    if orbit != 0 and w % 2 == 1:
        f = wp.vec3(f[0], -f[1], f[2])  # a force is a polar vector: mirrored like a position
    wrench = wp.spatial_vector(f, wp.vec3(0.0))
    b = object_body[w]
    body_f_a[b] = wrench
    body_f_b[b] = wrench


@wp.kernel
def advance_counter(counter: wp.array(dtype=int)):
    counter[0] = counter[0] + 1
