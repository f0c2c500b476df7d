"""The paper's reward and observation building blocks as ``wp.func``s, shared by the task kernels.

Each task keeps one fused kernel per phase (observations, success, rewards) for speed and composes
these inside it; each function is checked against a NumPy reference in tests/test_terms.py.
Functions take world ``w`` and arm ``agent`` and read the simulation through ``SimView``; arm
``agent``'s robot dofs are ``agent * view.agent_dofs ...``, its arm joints first, then its hand.
"""

import warp as wp

from .geometry import body_position, body_rotation, normalized_joint, rotation_angle, write_mat33, write_vec3
from .randomization import STREAM_OBSERVATION_NOISE, stage_fraction, world_rng
from .state import SimView


# --- observations ---------------------------------------------------------------------------------
@wp.struct
class ObservationNoise:
    """What every observation kernel needs to add its noise and clip (``TaskEnv.observation_noise``):
    the noise widens with the curriculum, none at stage 0, to these half-widths at the last."""

    seed: int
    counter: wp.array(dtype=int)  # the env's step counter: fresh draws every step
    stage: wp.array(dtype=int)
    object_position: float  # uniform half-width on object positions at the last stage [m]
    joint_position: float  # standard deviation on joint positions at the last stage [rad]
    clip: float


@wp.func
def noise_rng(observation: ObservationNoise, w: int, k: int) -> wp.uint32:
    """Subtask ``k``'s observation-noise stream in world ``w``."""
    return world_rng(observation.seed, observation.counter, w, STREAM_OBSERVATION_NOISE + k, 0)


@wp.func
def object_noise(observation: ObservationNoise) -> float:
    return observation.object_position * stage_fraction(observation.stage[0])


@wp.func
def joint_noise(observation: ObservationNoise) -> float:
    return observation.joint_position * stage_fraction(observation.stage[0])


@wp.func
def noisy_position(p: wp.vec3, scale: float, rng: wp.uint32):
    """``p`` plus uniform noise of half-width ``scale`` on each axis, and the RNG state after the
    draws: a wp.func gets the state by value, so the caller passes the returned one on (to its next
    object, then to ``write_arm_block``'s joints) and every observed quantity draws apart."""
    x = 2.0 * wp.randf(rng) - 1.0
    y = 2.0 * wp.randf(rng) - 1.0
    z = 2.0 * wp.randf(rng) - 1.0
    return p + scale * wp.vec3(x, y, z), rng


@wp.func
def noisy_table_position(p: wp.vec3, scale: float, rng: wp.uint32):
    """As ``noisy_position``, across the table only (x and y): for an object standing on it."""
    x = 2.0 * wp.randf(rng) - 1.0
    y = 2.0 * wp.randf(rng) - 1.0
    return p + scale * wp.vec3(x, y, 0.0), rng


@wp.func
def clip_policy_columns(obs: wp.array2d(dtype=float), critic: wp.array2d(dtype=float), row: int, end: int,
                        clip: float):
    """Clip the policy's columns 0 .. end - 1 and copy them into the critic's row (whose first
    columns are the policy's: ``subtask_columns`` checks each critic layout starts with its policy's)."""
    for i in range(end):
        obs[row, i] = wp.clamp(obs[row, i], -clip, clip)
        critic[row, i] = obs[row, i]


@wp.func
def clip_columns(values: wp.array2d(dtype=float), row: int, start: int, end: int, clip: float):
    for i in range(start, end):
        values[row, i] = wp.clamp(values[row, i], -clip, clip)


@wp.func
def write_arm_block(view: SimView, obs: wp.array2d(dtype=float), row: int, palm_position: int, palm_rotation: int,
                    joint_position: int, joint_velocity: int, w: int, agent: int, palm_body: int, joint_noise: float,
                    rng: wp.uint32):
    """The arm's own terms of every task's observation, each from its column: palm position and
    rotation (world frame), its joints normalised to [-1, 1] by their limits (plus N(0,
    joint_noise) on the positions), and its joint velocities (``agent_dofs`` entries each)."""
    palm = w * view.bodies_per_world + palm_body
    write_vec3(obs, row, palm_position, body_position(view.body_q, palm))
    write_mat33(obs, row, palm_rotation, body_rotation(view.body_q, palm))
    first = agent * view.agent_dofs
    for j in range(view.agent_dofs):
        d = first + j
        q = view.joint_q[view.coord_index[w, d]] + joint_noise * wp.randn(rng)
        obs[row, joint_position + j] = normalized_joint(q, view.joint_lower[d], view.joint_upper[d])
        obs[row, joint_velocity + j] = view.joint_qd[view.dof_index[w, d]]


@wp.func
def write_arm_actions(actions: wp.array2d(dtype=float), obs: wp.array2d(dtype=float), row: int, col: int, w: int,
                      agent: int, agent_dofs: int):
    """The arm's last (clipped) action, from column ``col``."""
    for j in range(agent_dofs):
        obs[row, col + j] = actions[w, agent * agent_dofs + j]


# --- rewards --------------------------------------------------------------------------------------
@wp.func
def frame_alignment(point: wp.vec3, rotation: wp.mat33, target_point: wp.vec3, target_rotation: wp.mat33):
    """Distance from a point on a body to its target point, and the geodesic angle between the
    body's frame and its target frame (the paper's palm-alignment terms, before their weights)."""
    return wp.length(point - target_point), rotation_angle(rotation, target_rotation)


@wp.func
def goal_progress(goal: wp.vec3, start: wp.vec3, now: wp.vec3) -> float:
    """How much nearer the goal an object is than where it started, never negative."""
    return wp.max(wp.length(goal - start) - wp.length(goal - now), 0.0)


@wp.func
def any_link_contact(link_force: wp.array(dtype=wp.vec3), first: int, count: int, threshold: float) -> float:
    """1 if any of ``count`` sensed bodies from row ``first`` feels more than ``threshold`` newtons."""
    touching = float(0.0)
    for i in range(count):
        if wp.length(link_force[first + i]) > threshold:
            touching = 1.0
    return touching


@wp.func
def hand_joint_power(view: SimView, w: int, agent: int) -> float:
    """Sum over the arm's hand joints of |tau * qdot|, with tau the PD torque (the energy term)."""
    power = float(0.0)
    for j in range(view.arm_dofs, view.agent_dofs):
        d = agent * view.agent_dofs + j
        qi = view.coord_index[w, d]
        vi = view.dof_index[w, d]
        qd = view.joint_qd[vi]
        torque = view.joint_ke[vi] * (view.joint_target_q[qi] - view.joint_q[qi]) - view.joint_kd[vi] * qd
        power = power + wp.abs(torque * qd)
    return power


@wp.func
def weighted_fingertip_reach(view: SimView, w: int, tips: wp.array(dtype=int), first_tip: int, target: wp.vec3,
                             thumb_weight: float) -> float:
    """1 / mean_i(w_i * |target - tip_i|) over four fingertips (bodies ``tips[first_tip ...]``, the
    thumb last, weighted ``thumb_weight``, the others 1): the release's dense reach reward."""
    total = float(0.0)
    for i in range(4):
        weight = float(1.0)
        if i == 3:
            weight = thumb_weight
        tip = body_position(view.body_q, w * view.bodies_per_world + tips[first_tip + i])
        total = total + weight * wp.length(target - tip)
    return 4.0 / wp.max(total, 1e-6)


@wp.func
def grasped(tip_force: wp.array2d(dtype=wp.vec3), first: int, column: int, threshold: float) -> bool:
    """The release's grasp: the thumb (the fourth of four fingertip rows from ``first`` of a contact
    sensor's per-counterpart force matrix) and at least one other fingertip press on the object
    (counterpart ``column``) with more than ``threshold`` newtons."""
    finger = bool(False)
    for i in range(3):
        if wp.length(tip_force[first + i, column]) > threshold:
            finger = True
    return finger and wp.length(tip_force[first + 3, column]) > threshold


@wp.func
def released(tip_force: wp.array2d(dtype=wp.vec3), first: int, column: int, threshold: float) -> bool:
    """No fingertip of the four rows from ``first`` presses on the object (counterpart ``column``)
    with more than ``threshold`` newtons."""
    free = bool(True)
    for i in range(4):
        if wp.length(tip_force[first + i, column]) > threshold:
            free = False
    return free


@wp.func
def touches_other_than(tip_force: wp.array2d(dtype=wp.vec3), tip_total: wp.array(dtype=wp.vec3), first: int,
                       column: int, threshold: float) -> float:
    """1 if a fingertip of the four rows from ``first`` feels contact but not from the object
    (counterpart ``column``): the release's fingertip collision (the table, the other hand, ...)."""
    touching = float(0.0)
    for i in range(4):
        if wp.length(tip_total[first + i]) > threshold and wp.length(tip_force[first + i, column]) <= threshold:
            touching = 1.0
    return touching


@wp.func
def lift_fraction(height: float, start_height: float, goal_height: float, margin: float) -> float:
    """How far an object has risen from ``start_height`` towards ``goal_height + margin``, in
    [0, 1]: 0 at or above the top as well (the release stops paying the lift there)."""
    top = goal_height + margin
    if height >= top:
        return 0.0
    return wp.clamp((height - start_height) / (top - start_height), 0.0, 1.0)


@wp.func
def axis_alignment(axis: wp.vec3, goal_axis: wp.vec3) -> float:
    """sqrt(2) * max(0, cos) of the angle between two unit axes (the release's axis term)."""
    return 1.4142135 * wp.max(wp.dot(axis, goal_axis), 0.0)


@wp.func
def axis_agreement(axis: wp.vec3, goal_axis: wp.vec3) -> float:
    """sqrt(2) * (1 + cos) / 2 of the angle between two unit axes: the release's axis term where the
    axes agree, but still paying, and still with a gradient, where they point more than 90 degrees
    apart (where the release's pays 0 whichever way the object turns)."""
    return 1.4142135 * 0.5 * (1.0 + wp.dot(axis, goal_axis))


@wp.func
def hold_count(count: int, holding: bool) -> int:
    """Consecutive steps a success condition has held: +1 while it holds, 0 when it breaks."""
    if holding:
        return count + 1
    return 0


@wp.struct
class EpisodeEnd:
    """How a task's episodes end, and the per-world flags its success kernel leaves for the env
    (TaskEnv.episode_end builds it): success once the task's condition has held ``hold_steps``
    steps in a row, termination on success (unless ``ends_on_success`` is off), on an object below
    ``drop_height`` or on a diverged simulation, and a time-out at ``max_length`` steps otherwise."""

    length: wp.array(dtype=int)  # policy steps of the episode so far
    max_length: int
    diverged: wp.array(dtype=bool)  # the world's simulation diverged this step (TaskEnv's DIVERGED_SPEED)
    hold_steps: int
    drop_height: float  # m: an object below it has fallen off the table
    ends_on_success: bool
    success_steps: wp.array(dtype=int)  # consecutive steps the condition has held
    success: wp.array(dtype=bool)
    terminated: wp.array(dtype=bool)
    time_out: wp.array(dtype=bool)


@wp.func
def end_step(episode: EpisodeEnd, w: int, holding: bool, fell: bool):
    """World ``w``'s step is over: count it, and whether the success condition ``holding`` held;
    settle success, termination (``fell``: an object dropped) and time-out."""
    episode.length[w] = episode.length[w] + 1
    episode.success_steps[w] = hold_count(episode.success_steps[w], holding)
    # A diverged world's numbers may still be finite, and so satisfy a success condition.
    episode.success[w] = episode.success_steps[w] >= episode.hold_steps and not episode.diverged[w]
    episode.terminated[w] = (episode.success[w] and episode.ends_on_success) or fell or episode.diverged[w]
    episode.time_out[w] = (not episode.terminated[w]) and episode.length[w] >= episode.max_length
