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

from .state import GroupView

MAX_STAGE = 10  # the last curriculum stage: randomisation is full there (the learner's curriculum stops there)

# One random stream per purpose. The counters behind them (resets, steps, stage changes) take the
# same values at times, so two purposes sharing a stream would draw the same numbers: observation
# noise once repeated the box's reset pose that way.
STREAM_ELEMENT = wp.constant(0)  # the group element a reset starts from
STREAM_MASS = wp.constant(1)
STREAM_OBJECT_FORCE = wp.constant(2)
STREAM_FIXTURE_POSE = wp.constant(3)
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

    With ``orbit`` (the group's order, 0 when off) the worlds of one orbit, ``orbit * i`` to
    ``orbit * i + orbit - 1``, share their draws: world ``orbit * i + e`` is then the image of world
    ``orbit * i`` under group element ``e`` (the element is forced, transformed quantities follow).
    """
    source = world
    if orbit != 0:
        source = world // orbit
    return wp.rand_init(seed, ((counter[0] * 65536 + source) * 16 + stream))


@wp.func
def transform_position(rotation: wp.mat33, p: wp.vec3) -> wp.vec3:
    """A point (or force) under a group element acting on space by the orthogonal ``rotation``."""
    return rotation * p


@wp.func
def transform_quat(rotation: wp.mat33, det: float, q: wp.quat) -> wp.quat:
    """The orientation of the image of a body whose orientation was R (quaternion q) under Q =
    ``rotation`` of determinant ``det`` (symdex.groups.rotation_rep): Q R for a turn, the body
    carried along; Q R Q^T for a reflection, whose quaternion has the vector part turned with
    det(Q) Q and the scalar part kept, exactly for the signed permutations our groups act by."""
    if det > 0.0:
        return wp.normalize(wp.quat_from_matrix(rotation) * q)
    v = det * (rotation * wp.vec3(q[0], q[1], q[2]))
    return wp.quat(v[0], v[1], v[2], q[3])


@wp.kernel
def reset_episodes(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    transform_probability: float,
    allow_transform: wp.array(dtype=bool),  # False in worlds whose first reset must start untransformed
    group: GroupView,
    start_pose: wp.array(dtype=float),
    element: wp.array(dtype=int),
    subtask_agent: wp.array2d(dtype=int),
    robot_reset_q: wp.array2d(dtype=float),
    episode_length: wp.array(dtype=int),
    success_steps: wp.array(dtype=int),
    last_actions: wp.array2d(dtype=float),
):
    """Draw each reset world's group element (the identity, or with ``transform_probability`` one of
    the others, equally likely) and start it from that element's image of the start state."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    order = group.joint_perm.shape[0]
    state = world_rng(seed, counter, w, STREAM_ELEMENT, group.orbit)
    g = int(0)
    if allow_transform[w] and wp.randf(state) < transform_probability:
        g = 1 + wp.min(int(wp.randf(state) * float(order - 1)), order - 2)
    if group.orbit != 0:
        g = w % group.orbit
    element[w] = g
    # The group acts on agent-task pairs: g hands subtask k to the arm that is g's image of arm k.
    for k in range(group.agent_perm.shape[1]):
        subtask_agent[w, k] = group.agent_perm[g, k]
    for j in range(start_pose.shape[0]):
        robot_reset_q[w, j] = group.joint_sign[g, j] * start_pose[group.joint_perm[g, j]]
        last_actions[w, j] = 0.0
    episode_length[w] = 0
    success_steps[w] = 0


@wp.struct
class ObjectArrays:
    """A task's free rigid objects (symdex.sim.entities.ObjectSet), as the kernels read them."""

    body: wp.array(dtype=int)  # (objects,) world-local body index
    coord: wp.array(dtype=int)  # first of its free joint's 7 coordinates, world-local
    dof: wp.array(dtype=int)  # first of its 6 dofs, world-local
    mass: wp.array(dtype=float)  # nominal
    inertia: wp.array(dtype=wp.mat33)  # nominal, about the centre of mass
    bodies_per_world: int
    coords_per_world: int
    dofs_per_world: int


@wp.struct
class PoseRanges:
    """Per object: the curriculum ranges of its start in the untransformed frame, and its rest height."""

    x: wp.array(dtype=wp.vec2)
    y: wp.array(dtype=wp.vec2)
    yaw: wp.array(dtype=wp.vec2)
    z: wp.array(dtype=float)
    rotation: wp.array(dtype=wp.quat)  # its orientation before the yaw (e.g. a cube rolled onto its side)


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
def reset_object_poses(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    objects: ObjectArrays,
    ranges: PoseRanges,
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    initial_p: wp.array2d(dtype=wp.vec3),  # (worlds, objects): where each object started
):
    """Every object's start, drawn (x, y, yaw, object after object, from one stream) in the
    untransformed frame and moved by the world's group element (for the mirror: y -> -y, and a yaw
    turns the other way), at rest."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    state = world_rng(seed, counter, w, STREAM_OBJECT_POSE, group.orbit)
    g = element[w]
    for i in range(objects.coord.shape[0]):
        x = curriculum_sample(wp.randf(state), wp.randn(state), ranges.x[i][0], ranges.x[i][1], stage[0])
        y = curriculum_sample(wp.randf(state), wp.randn(state), ranges.y[i][0], ranges.y[i][1], stage[0])
        yaw = curriculum_sample(wp.randf(state), wp.randn(state), ranges.yaw[i][0], ranges.yaw[i][1], stage[0])
        p = transform_position(group.rotation[g], wp.vec3(x, y, ranges.z[i]))
        turned = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw) * ranges.rotation[i]
        q = transform_quat(group.rotation[g], group.det[g], turned)
        c = w * objects.coords_per_world + objects.coord[i]
        for j in range(3):
            joint_q[c + j] = p[j]
        for j in range(4):
            joint_q[c + 3 + j] = q[j]
        d = w * objects.dofs_per_world + objects.dof[i]
        for j in range(6):
            joint_qd[d + j] = 0.0
        initial_p[w, i] = p


@wp.kernel
def apply_object_params(
    params: wp.array2d(dtype=float),  # (worlds, objects + 1): each object's mass, then the world's friction
    objects: ObjectArrays,
    friction_shapes: wp.array2d(dtype=int),
    body_mass: wp.array(dtype=float),
    body_inv_mass: wp.array(dtype=float),
    body_inertia: wp.array(dtype=wp.mat33),
    body_inv_inertia: wp.array(dtype=wp.mat33),
    shape_mu: wp.array(dtype=float),
):
    """Write saved per-world draws back into the model (checkpoints keep the draws, not the model)."""
    w = wp.tid()
    count = objects.body.shape[0]
    for i in range(count):
        set_object_mass(w * objects.bodies_per_world + objects.body[i], params[w, i], objects.inertia[i],
                        objects.mass[i], body_mass, body_inv_mass, body_inertia, body_inv_inertia)
    set_world_friction(w, params[w, count], friction_shapes, shape_mu)


@wp.kernel
def randomize_object_mass(
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    objects: ObjectArrays,
    mass_range: wp.array(dtype=wp.vec2),  # (objects,)
    body_mass: wp.array(dtype=float),
    body_inv_mass: wp.array(dtype=float),
    body_inertia: wp.array(dtype=wp.mat33),  # scaled with the mass: a fixed shape of another density
    body_inv_inertia: wp.array(dtype=wp.mat33),
    sampled: wp.array2d(dtype=float),  # (worlds, objects + 1), for privileged observations
    orbit: int,
):
    w = wp.tid()
    state = world_rng(seed, counter, w, STREAM_MASS, orbit)
    for i in range(objects.body.shape[0]):
        mass = curriculum_sample(wp.randf(state), wp.randn(state), mass_range[i][0], mass_range[i][1], stage[0])
        set_object_mass(w * objects.bodies_per_world + objects.body[i], mass, objects.inertia[i], objects.mass[i],
                        body_mass, body_inv_mass, body_inertia, body_inv_inertia)
        sampled[w, i] = mass


@wp.kernel
def randomize_friction(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    friction_range: wp.vec2,
    friction_shapes: wp.array2d(dtype=int),  # (worlds, shapes) that share the sampled friction
    shape_mu: wp.array(dtype=float),
    sampled: wp.array2d(dtype=float),  # (worlds, objects + 1): the friction goes in the last column
    orbit: int,
):
    w = wp.tid()
    if not reset_mask[w]:
        return
    state = world_rng(seed, counter, w, STREAM_FRICTION, orbit)
    mu = curriculum_sample(wp.randf(state), wp.randn(state), friction_range[0], friction_range[1], stage[0])
    set_world_friction(w, mu, friction_shapes, shape_mu)
    sampled[w, sampled.shape[1] - 1] = mu


@wp.kernel
def random_object_force(
    seed: int,
    step_counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    max_force: float,
    objects: ObjectArrays,
    body_mass: wp.array(dtype=float),
    element: wp.array(dtype=int),
    group: GroupView,
    body_f_a: wp.array(dtype=wp.spatial_vector),
    body_f_b: wp.array(dtype=wp.spatial_vector),
):
    """A fresh random push on every object every policy step, written to both state buffers; drawn
    in the world's untransformed frame and turned by its group element (a force is a polar vector),
    so the worlds of an orbit are pushed alike. ``max_force`` is for an object of its nominal mass,
    and scales with its drawn mass: the same push on a cube drawn 5x lighter would slide it off the
    table within the episode."""
    w = wp.tid()
    state = world_rng(seed, step_counter, w, STREAM_OBJECT_FORCE, group.orbit)
    scale = max_force * stage_fraction(stage[0])
    for i in range(objects.body.shape[0]):
        b = w * objects.bodies_per_world + objects.body[i]
        f = wp.vec3(wp.randf(state) * 2.0 - 1.0, wp.randf(state) * 2.0 - 1.0, wp.randf(state) * 2.0 - 1.0) * (
            scale * body_mass[b] / objects.mass[i])
        wrench = wp.spatial_vector(transform_position(group.rotation[element[w]], f), wp.vec3(0.0))
        body_f_a[b] = wrench
        body_f_b[b] = wrench


@wp.kernel
def place_fixture(
    reset_mask: wp.array(dtype=bool),
    seed: int,
    counter: wp.array(dtype=int),
    stage: wp.array(dtype=int),
    element: wp.array(dtype=int),
    group: GroupView,
    x_range: wp.vec2,
    y_range: wp.vec2,
    z: float,
    rotation: wp.quat,  # the fixture's orientation in the untransformed frame (not randomised)
    pose: wp.array(dtype=wp.transform),  # (worlds,): where each world's fixture now stands
):
    """A fixture's place for the episode (an articulated object welded to the world), drawn in the
    untransformed frame and moved by the world's group element; ``set_root_transforms`` writes it."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    state = world_rng(seed, counter, w, STREAM_FIXTURE_POSE, group.orbit)
    x = curriculum_sample(wp.randf(state), wp.randn(state), x_range[0], x_range[1], stage[0])
    y = curriculum_sample(wp.randf(state), wp.randn(state), y_range[0], y_range[1], stage[0])
    g = element[w]
    pose[w] = wp.transform(transform_position(group.rotation[g], wp.vec3(x, y, z)),
                           transform_quat(group.rotation[g], group.det[g], rotation))


@wp.kernel
def reset_object_joint(
    reset_mask: wp.array(dtype=bool),
    coord: int,
    dof: int,
    value: float,
    coords_per_world: int,
    dofs_per_world: int,
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
):
    """One joint of an object back to ``value`` and at rest in the reset worlds (the base resets only
    the robots)."""
    w = wp.tid()
    if not reset_mask[w]:
        return
    joint_q[w * coords_per_world + coord] = value
    joint_qd[w * dofs_per_world + dof] = 0.0


@wp.kernel
def set_root_transforms(
    pose: wp.array(dtype=wp.transform),
    root_joint: int,
    joints_per_world: int,
    joint_X_p: wp.array(dtype=wp.transform),
):
    """Weld each world's articulated fixture where ``pose`` says (its root joint's parent frame)."""
    w = wp.tid()
    joint_X_p[w * joints_per_world + root_joint] = pose[w]


@wp.kernel
def advance_counter(counter: wp.array(dtype=int)):
    counter[0] = counter[0] + 1
