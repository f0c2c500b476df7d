"""Handover's kernels against NumPy references, its frames under the group element, its success
rule, and a scripted handover through the policy's action interface."""

import numpy as np
import pytest
import torch

from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import EnvConfig
from symdex.tasks.handover import (
    BOTTOM,
    HANDOVER_POINT,
    HANDOVER_ROTATION,
    PREGRASP_POINT,
    PREGRASP_ROTATION,
    RECEIVER_Q,
    TOP,
    HandoverConfig,
    HandoverEnv,
)
from symdex.tasks.handover.kernels import AT_H_STEPS, LET_GO_STEPS
from symdex.tasks.handover.scene import BOTTLE_HEIGHT, BOTTLE_RADIUS, BOTTLE_START
from symdex.tasks.handover.script import CLOSED, CONTACT, scripted_solution
from symdex.tasks.scripting import follow_plans
from holding import assert_finishing_outweighs_holding
from physics import PHYSICS
from world_state import angle, matrix_to_quat, random_quat, write_worlds

H = np.diag([1.0, -1.0, 1.0])
ELEMENT_SPACE = (np.eye(3), H)  # how each group element acts on space


@pytest.fixture(scope="module")
def env() -> HandoverEnv:
    return HandoverEnv(HandoverConfig(env=EnvConfig(num_envs=4, seed=3)))


def set_state(env, q, bottle, element, actions):
    """Robot joints, the bottle's pose (position, quaternion x y z w) per world, group elements."""
    sim, n = env.sim, env.num_envs
    joint_q = sim.state_0.joint_q.numpy()
    coord = env.objects.objects[0].coord
    for w in range(n):
        c = w * sim.coords_per_world + coord
        joint_q[c:c + 7] = bottle[w]
    write_worlds(env, q, joint_q, element, actions)


def handover_frame(element):
    q = ELEMENT_SPACE[element]
    return q @ HANDOVER_POINT, q @ np.asarray(HANDOVER_ROTATION) @ q.T


def random_state(env, seed, near=False):
    """Random robots and bottle poses in plain and mirrored worlds; ``near`` puts the bottle within
    a few centimetres of H and nearly in its orientation, so that the counters and the hold terms
    pay."""
    rng = np.random.default_rng(seed)
    n = env.num_envs
    lower, upper = env.sim.joint_limits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), (n, env.num_actions))
    element = np.array([0, 1, 1, 0])
    bottle = np.zeros((n, 7))
    for w in range(n):
        if near:
            p, r = handover_frame(element[w])
            tilt = rng.normal(size=3) * 0.1
            turn = quat_to_matrix([*np.sin(np.linalg.norm(tilt) / 2) * tilt / np.linalg.norm(tilt),
                                   np.cos(np.linalg.norm(tilt) / 2)])
            bottle[w] = [*(p + rng.uniform(-0.04, 0.04, 3)), *matrix_to_quat(turn @ r)]
        else:
            bottle[w] = [*rng.uniform([-0.1, -0.35, 0.05], [0.3, 0.35, 0.4]), *random_quat(rng)]
    return q, bottle, element, rng.uniform(-1, 1, (n, env.num_actions))


def test_observations_match_the_numpy_reference(env):
    """102 entries per subtask (the release's): the arm block, the bottle's pose, H's pose as the
    world's group element moves it, the own last action; the critic adds the bottle's twist, the
    other palm, the counters and the sampled physics."""
    d, sim = env.agent_action_dim, env.sim
    q, bottle, element, actions = random_state(env, 1)
    set_state(env, q, bottle, element, actions)
    counters = np.array([[0, 0, 0], [3, 0, 0], [16, 12, 4], [25, 30, 40]], np.int32)
    for array, column in ((env.at_handover_steps, 0), (env.reach_middle, 1), (env.success_steps, 2)):
        array.assign(counters[:, column])
    env._task_observations(env.obs, env.critic)
    obs = env.get_observations()
    body_q = sim.body_poses().astype(np.float64)
    body_qd = sim.state_0.body_qd.numpy().reshape(env.num_envs, -1, 6)
    lower, upper = sim.joint_limits()
    joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    params = env.object_params.numpy()
    b = env.layout.bottle_body
    for w in range(env.num_envs):
        goal_p, goal_r = handover_frame(element[w])
        for k, name in enumerate(env.subtask_names):
            agent = int(env.subtask_agent[w, k])
            assert agent == (k if element[w] == 0 else 1 - k)
            own = np.arange(agent * d, agent * d + d)
            palm = body_q[w, sim.robots[agent].palm_body]
            policy = np.concatenate([
                palm[:3], quat_to_matrix(palm[3:]).ravel(),
                2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1,
                joint_qd[sim._robot_dofs[w, own]], body_q[w, b, :3], quat_to_matrix(body_q[w, b, 3:]).ravel(),
                goal_p, goal_r.ravel(), actions[w, own]])
            assert policy.shape == (102,)
            np.testing.assert_allclose(obs[name]["policy"][w].numpy(), policy, atol=3e-5)
            privileged = np.concatenate([
                body_qd[w, b, :3], body_qd[w, b, 3:], body_q[w, sim.robots[1 - agent].palm_body, :3],
                np.minimum(counters[w] / 20.0, 1.0), params[w]])
            np.testing.assert_allclose(obs[name]["critic"][w].numpy(), np.concatenate([policy, privileged]), atol=3e-5)


def test_frames_are_moved_by_the_group_element(env):
    """H's axis points to the receiver (+y unmirrored, -y mirrored) in the observations; each arm's
    retreat point is on its own side, the right arm's the release's."""
    q, bottle, element, actions = random_state(env, 2)
    set_state(env, q, bottle, element, actions)
    env._task_observations(env.obs, env.critic)
    columns = env.obs_layout.offsets(env.agent_action_dim)
    for name in env.subtask_names:
        policy = env.get_observations()[name]["policy"].numpy()
        for w in range(env.num_envs):
            np.testing.assert_allclose(policy[w, columns["handover_position"]], HANDOVER_POINT, atol=1e-6)
            axis = policy[w, columns["handover_rotation"]].reshape(3, 3)[:, 2]
            np.testing.assert_allclose(axis, [0.0, 1.0 if element[w] == 0 else -1.0, 0.0], atol=1e-6)
    retreat = env.layout.retreat.numpy()
    right = env.arm_sides().index(-1.0)
    np.testing.assert_allclose(retreat[right], env.task.retreat_point, atol=1e-6)
    np.testing.assert_allclose(retreat[1 - right], H @ env.task.retreat_point, atol=1e-6)


def reference_rewards(env, w, k):
    """The handover terms of subtask k in world w, from NumPy copies of the kernel's inputs (the
    counters as the success kernel left them)."""
    sim, cfg = env.sim, env.task
    agent = int(env.subtask_agent[w, k])
    g = int(env.element.numpy()[w])
    space = ELEMENT_SPACE[g]
    body_q = sim.body_poses().astype(np.float64)[w]
    bottle = body_q[env.layout.bottle_body]
    p, r = bottle[:3], quat_to_matrix(bottle[3:])
    goal_p, goal_r = handover_frame(g)
    palm = body_q[sim.robots[agent].palm_body]
    palm_p, palm_r = palm[:3], quat_to_matrix(palm[3:])
    tips = body_q[env.tips.numpy()[4 * agent:4 * agent + 4], :3]
    rows = slice((w * 2 + agent) * 4, (w * 2 + agent) * 4 + 4)
    force = env.tip_sensor.force_matrix.numpy()[rows, 0].astype(np.float64)
    on = np.linalg.norm(force, axis=-1) > cfg.contact_threshold
    touching = np.linalg.norm(env.tip_sensor.total_force.numpy()[rows], axis=-1) > cfg.contact_threshold
    holding = on[3] and on[:3].any()
    at_h, passed = int(env.at_handover_steps.numpy()[w]), int(env.reach_middle.numpy()[w])
    axis = np.sqrt(2) * max(r[:, 2] @ goal_r[:, 2], 0.0)
    values = dict.fromkeys(env.term_names, 0.0)
    if k == 0:
        bottom = p + r @ BOTTOM
        links = np.vstack([tips, palm_p])
        values["reach"] = 1.0 / np.mean([1, 1, 1, 1.5, 2] * np.linalg.norm(bottom - links, axis=1))
        start = env.initial_p.numpy()[w, 0]
        carried = holding or (on.any() and p[2] > start[2] + 0.01)  # grasped, or touched and lifted 1 cm
        if carried and np.linalg.norm(palm_p - bottom) < cfg.grasp_gate:
            values["to_handover"] = max(np.linalg.norm(goal_p - start) - np.linalg.norm(goal_p - p), 0.0)
        if carried and p[2] > cfg.raised_height:
            values["bottle_axis"] = axis
        values["at_handover"] = float(1 <= at_h <= AT_H_STEPS)
        receiver_rows = slice((w * 2 + 1 - agent) * 4, (w * 2 + 1 - agent) * 4 + 4)
        receiver_on = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[receiver_rows, 0], axis=-1) > \
            cfg.contact_threshold
        if passed > LET_GO_STEPS and receiver_on[3] and receiver_on[:3].any():
            if not on.any():
                values["let_go"] = 20.0
                side = 1.0 if env.arm_sides()[agent] < 0 else -1.0
                retreat = np.array(cfg.retreat_point) * [1.0, side, 1.0]
                values["retreat"] = max(0.5 - np.linalg.norm(palm_p - retreat), 0.0)
            else:
                values["let_go"] = -np.abs(force).mean()
    else:
        if passed == 0:
            k_p, k_r = space @ PREGRASP_POINT, space @ np.asarray(PREGRASP_ROTATION) @ space.T
            values["pre_align"] = -(angle(palm_r, k_r) + 2 * np.linalg.norm(palm_p - k_p))
            # The receiver's own start hand: the right arm's receiver_q, mirrored on the left arm.
            start = np.asarray(cfg.receiver_q[6:], np.float64)
            if env.arm_sides()[agent] > 0:
                start = env.agent_joint_rep.apply(1, np.asarray(cfg.receiver_q, np.float64))[6:]
            hand = sim._robot_coords[w, agent * 22 + 6:agent * 22 + 22]
            values["fingers_at_rest"] = -np.linalg.norm(sim.state_0.joint_q.numpy()[hand] - start)
        else:
            top = p + r @ TOP
            values["reach_top"] = max(1.0 - np.sum([1.5, 1, 1, 2] * np.linalg.norm(top - tips, axis=1)), 0.0)
            if holding:
                values["hold_at_handover"] = max(0.33 - np.linalg.norm(goal_p - p), 0.0)
                values["axis_at_handover"] = axis
        values["grasp_at_handover"] = float(holding and at_h >= 1)
    values["success"] = float(env.success.numpy()[w])
    hand = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
    qv, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (sim.control.joint_target_q.numpy()[qi] - qv) - \
        sim.model.joint_target_kd.numpy()[vi] * qd
    values["energy"] = np.abs(torque * qd).sum()
    values["collision"] = float((touching & ~on).any())
    return env._task_weights(env.curriculum_stage)[k] * np.array([values[t] for t in env.term_names])


def in_hand(env, q, bottle, element, actions, rng):
    """Each world's bottle moved (orientation kept) to where a hand's gated terms pay: its bottom
    near the giver's palm or its top amid the receiver's fingertips."""
    set_state(env, q, bottle, element, actions)
    body_q = env.sim.body_poses().astype(np.float64)
    for w in range(env.num_envs):
        r = quat_to_matrix(bottle[w, 3:])
        giver, receiver = (0, 1) if element[w] == 0 else (1, 0)
        if w % 2:
            palm = body_q[w, env.sim.robots[giver].palm_body, :3]
            bottle[w, :3] = palm + rng.uniform(-0.06, 0.06, 3) - r @ BOTTOM
        else:
            tips = body_q[w, env.tips.numpy()[4 * receiver:4 * receiver + 4], :3]
            bottle[w, :3] = tips.mean(axis=0) + rng.uniform(-0.02, 0.02, 3) - r @ TOP
    set_state(env, q, bottle, element, actions)


@pytest.mark.parametrize("where", ["anywhere", "near_h", "in_hand"])
def test_rewards_match_the_numpy_reference(env, where):
    """Random states, the bottle anywhere, near H or in a hand's reach, counters before and after
    every gate (H held, passed on, let-go time), fingertip forces injected (grasping, touching the
    table, nothing), plain and mirrored worlds."""
    rng = np.random.default_rng(9)
    n = env.num_envs
    for seed in range(2):
        q, bottle, element, actions = random_state(env, 30 + seed, where == "near_h")
        if where == "in_hand":
            in_hand(env, q, bottle, element, actions, rng)
        else:
            set_state(env, q, bottle, element, actions)
        env.initial_p.assign(bottle[:, None, :3].astype(np.float32) - rng.uniform(0.0, 0.2, (n, 1, 3)))
        env.sim.step(torch.as_tensor(actions, dtype=torch.float32))  # PD torques and velocities for the energy
        matrix = rng.choice([0.0, 2.0], size=(4 * n * 2, 1, 1)) * rng.normal(size=(4 * n * 2, 1, 3))
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign((matrix[:, 0] + rng.choice([0.0, 2.0], size=(4 * n * 2, 1))
                                           * [1.0, 0.0, 0.0]).astype(np.float32))
        env.at_handover_steps.assign(rng.choice([0, 4, 15, 16], n).astype(np.int32))
        env.reach_middle.assign(rng.choice([0, 5, 10, 11], n).astype(np.int32))
        env.success_steps.zero_()
        env._task_evaluate()
        terms = env._terms_t.numpy()
        for w in range(n):
            for k in range(env.num_subtasks):
                np.testing.assert_allclose(terms[w, k], reference_rewards(env, w, k), rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def started() -> HandoverEnv:
    """Plain and mirrored worlds just reset at the last stage."""
    env = HandoverEnv(HandoverConfig(env=EnvConfig(num_envs=8, seed=5, curriculum_stage=10)))
    assert 0 < env._element_t.sum() < 8
    return env


def test_the_receivers_fingers_are_at_rest_at_the_start_in_every_world(started):
    """The release's receiver target is the giver's hand in mirrored worlds; here each world's
    receiver starts where its target is, so the term is nought at every start (and the hands
    start apart, so the giver's hand as target would not be)."""
    env = started
    assert np.abs(np.subtract(env.task.giver_q[6:], env.task.receiver_q[6:])).max() > 0.1
    env.tip_sensor.force_matrix.zero_()
    env._task_evaluate()
    column = env.term_names.index("fingers_at_rest")
    np.testing.assert_allclose(env._terms_t.numpy()[:, 1, column], 0.0, atol=1e-5)


def place_at_handover(env, offset, giver_force, receiver_force, receiver_hand=None):
    """The bottle at H (+ offset) in its orientation, the arms at their starts (the receiver's hand
    at ``receiver_hand``, if given), and the fingertip forces on the bottle:
    ``giver_force``/``receiver_force`` newtons on each of the arm's tips."""
    n = env.num_envs
    q = np.tile(env.start_pose.numpy(), (n, 1))
    if receiver_hand is not None:
        q[:, 28:44] = receiver_hand  # the left arm's hand (the receiver unmirrored): level 1 is 0, no sign flips
    p, r = handover_frame(0)
    set_state(env, q, np.tile([*(p + offset), *matrix_to_quat(r)], (n, 1)), np.zeros(n, int), np.zeros((n, 44)))
    forces = np.zeros((n, 2, 4, 1, 3))
    forces[:, 0, :, 0, 2] = giver_force
    forces[:, 1, :, 0, 2] = receiver_force
    env.tip_sensor.force_matrix.assign(forces.reshape(-1, 1, 3).astype(np.float32))
    for array in (env.episode_length, env.success_steps, env.at_handover_steps, env.reach_middle):
        array.zero_()


def test_success_needs_the_receiver_holding_the_bottle_near_h_let_go_by_the_giver_for_twenty_steps(env):
    """The paper's 20 steps (the release's 10), then the episode ends; a giver still touching, a
    receiver not grasping or the bottle 9 cm off H count nothing. Success and H's own counter count
    within 8 cm of H, and the counter passes the bottle on (reach_middle) from its 5th step."""
    tolerance = env.task.goal_tolerance
    for offset, giver, receiver, succeeds in (((0.0, 0.03, 0.0), 0.0, 2.0, True), ((0.0, 0.06, 0.0), 0.0, 2.0, True),
                                              ((0.0, 0.0, 0.0), 2.0, 2.0, False), ((0.0, 0.0, 0.0), 0.0, 0.0, False),
                                              ((0.0, 0.0, 0.09), 0.0, 2.0, False)):
        place_at_handover(env, offset, giver, receiver)
        for step in range(1, env.task.hold_steps + 1):
            env._task_evaluate()
            assert bool(env.success.numpy().all()) == (succeeds and step == env.task.hold_steps)
            at_h = step if np.linalg.norm(offset) < tolerance else 0
            np.testing.assert_array_equal(env.at_handover_steps.numpy(), at_h)
            np.testing.assert_array_equal(env.reach_middle.numpy(), max(at_h - 4, 0))
        assert bool(env.terminated.numpy().all()) == succeeds
        assert not env.time_out.numpy().any()
    success = env.term_names.index("success")
    np.testing.assert_allclose(env._terms_t.numpy()[:, :, success], 0.0)  # the last case: nothing paid


def receiver_terms(env):
    """The receiver's weighted terms in world 0 (unmirrored: the left arm), by name."""
    return dict(zip(env.term_names, env._terms_t.numpy()[0, 1]))


def test_h_counts_the_bottle_where_success_does_and_the_receiver_takes_it_unpenalised(env):
    """H's counter, which passes the bottle on to the receiver, counts it within success's 8 cm of
    H. The release's 5 cm never counted the scripted handover's bottle (held 5-6.5 cm off H while
    the receiver takes it), so the receiver's taking terms were never paid and its waiting terms
    (hand at its start shape, palm at K) charged it for closing on the bottle. Here, with the bottle
    6 cm off H and the receiver's hand closed on it, from the 5th step the receiver is paid for
    holding it at H and charged nothing for having left its start hand."""
    place_at_handover(env, (0.0, 0.0, -0.06), 0.0, 2.0, receiver_hand=CLOSED)
    for _ in range(4):
        env._task_evaluate()
        assert receiver_terms(env)["fingers_at_rest"] < -1.0  # the bottle not yet passed on: waiting
    env._task_evaluate()
    np.testing.assert_array_equal(env.reach_middle.numpy(), 1)
    terms = receiver_terms(env)
    assert terms["fingers_at_rest"] == 0.0 and terms["pre_align"] == 0.0
    np.testing.assert_allclose(terms["grasp_at_handover"], env.task.rewards.grasp_at_handover)
    np.testing.assert_allclose(terms["hold_at_handover"], env.task.rewards.hold_at_handover * (0.33 - 0.06), rtol=1e-4)


def test_the_giver_is_paid_for_letting_go_only_once_the_receiver_holds_the_bottle(env):
    """After 15 steps at H the release paid the giver 20 (x4) for open fingers and its retreat
    whether or not anyone held the bottle: for dropping it. Here letting go pays, and holding on is
    charged, only while the receiver grasps the bottle; before that either costs nothing."""
    weight = env.task.rewards.let_go
    for giver, receiver, let_go in ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 2.0, 20.0 * weight),
                                    (2.0, 2.0, -weight * 2.0 / 3.0)):
        place_at_handover(env, (0.0, 0.0, 0.0), giver, receiver)
        env.at_handover_steps.fill_(20)
        env.reach_middle.fill_(15)
        env._task_evaluate()
        terms = dict(zip(env.term_names, env._terms_t.numpy()[0, 0]))
        np.testing.assert_allclose(terms["let_go"], let_go, rtol=1e-5)
        if let_go <= 0.0:
            assert terms["retreat"] == 0.0


def test_the_receiver_waiting_over_k_is_paid_for_reaching_the_top_once_the_bottle_is_passed_on(env):
    """The receiver waits at its start, 5 cm over K, its fingertips 11-13 cm from the top of a
    bottle at H. The release's reach term (0.6 less the weighted sum of those distances) paid
    nothing there and had no gradient; now it pays, and more as the top comes nearer the tips."""
    paid = []
    for rise in (0.0, 0.01):
        place_at_handover(env, (0.0, 0.0, rise), 0.0, 0.0)
        env.at_handover_steps.fill_(5)
        env.reach_middle.fill_(1)
        env._task_evaluate()
        paid.append(receiver_terms(env)["reach_top"])
    assert 0.0 < paid[0] < paid[1]


def test_the_receiver_starts_with_its_hand_shaped_for_the_pinch(env):
    """Its "fingers at rest" term holds the receiver's hand at its start shape until the bottle is
    passed on, and from there it has to close on the bottle within the episode: every hand joint
    starts within 7 steps of the hand's action rate from where the pinch first presses (an open
    hand took 24 steps, and the scripted handover with it succeeded at step 108 of 100)."""
    scale = env.sim.action_scale.numpy()[6:22]
    assert np.max(np.abs(CONTACT - np.asarray(RECEIVER_Q[6:])) / scale) < 7.0


def test_the_bottle_rests_upright_where_it_starts():
    env = HandoverEnv(HandoverConfig(env=EnvConfig(num_envs=4, seed=6, curriculum_stage=10)))
    b = env.layout.bottle_body
    start = env.sim.body_poses()[:, b].copy()
    for _ in range(20):
        env.step(torch.zeros(4, env.num_actions))
    now = env.sim.body_poses()[:, b]
    assert np.abs(now[:, :3] - start[:, :3]).max() < 5e-3  # pushes of 0.5 N at most
    axis = np.array([quat_to_matrix(x[3:])[:, 2] for x in now])
    assert axis[:, 2].min() > 0.999


def test_the_arms_start_where_their_subtasks_begin_in_every_world(started):
    """The giver's palm over the nominal bottle, its grasping face (palm x) 1.5 cm out from the
    bottle's side and towards the mirror plane, fingers (palm z) along +x, thumb's side up; the
    receiver's palm 5 cm over K in K's orientation. Each world's giver is its subtask's arm, both
    hands clear of a bottle anywhere in its range."""
    env = started
    element = env._element_t.numpy()
    body_q = env.sim.body_poses().astype(np.float64)
    giver_r = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    face = 0.0111  # the palm's grasping face along palm x (PALM_SURFACE_POINT)
    for w in range(env.num_envs):
        q = ELEMENT_SPACE[element[w]]
        giver, receiver = (int(a) for a in env.subtask_agent[w])
        palm = body_q[w, env.sim.robots[giver].palm_body]
        over = [BOTTLE_START[0], BOTTLE_START[1] - BOTTLE_RADIUS - 0.015 - face, 0.33]  # 1.5 cm out from its side
        np.testing.assert_allclose(palm[:3], q @ over, atol=2e-3)
        assert angle(quat_to_matrix(palm[3:]), q @ giver_r @ q.T) < 0.01
        palm = body_q[w, env.sim.robots[receiver].palm_body]
        np.testing.assert_allclose(palm[:3], q @ (np.asarray(PREGRASP_POINT) + [0.0, 0.0, 0.05]), atol=2e-3)
        assert angle(quat_to_matrix(palm[3:]), q @ np.asarray(PREGRASP_ROTATION) @ q.T) < 0.01
        hands = [b for r in env.sim.robots for b in (r.palm_body, *r.fingertip_bodies)]
        assert body_q[w, hands, 2].min() > BOTTLE_HEIGHT + 0.03  # over the bottle's top, wherever it stands


# On the fast physics the GPU configs train on (tests/physics.py) the plain start's handover succeeds
# (step 95, as on the task's), the mirrored one does not: its giver's grasp fails. With GJK's own 35
# iterations and the solver at 8 / 4 both succeed; with GJK capped at 10 the mirrored run falls out
# of step with the plain one (issue #30). Strict, so that a fixed script shows here.
ON_EACH_PHYSICS = ["default", pytest.param("fast", marks=pytest.mark.slow)]
MIRRORED_FAILS_ON_FAST = pytest.mark.xfail(strict=True, reason="the mirrored giver's grasp fails on the fast physics")


def hand_over(seed, stage, element, physics="default"):
    """The scripted handover in one world of group element ``element``, through the action
    interface, on ``physics`` (a PHYSICS key). Returns the step of success (None if none) and per
    step the phases, the bottle's position and axis in this world, the env's success counter and the
    weighted reward terms; after a success, finishing pays more than holding the bottle at H
    unfinished would (tests/holding.py)."""
    env = HandoverEnv(HandoverConfig(env=EnvConfig(num_envs=1, seed=seed, mirror_probability=float(element),
                                                   curriculum_stage=stage, sim=PHYSICS[physics])))
    assert int(env.element.numpy()[0]) == element
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))

    def on_step(e):
        pose = e.sim.body_poses()[0, e.layout.bottle_body].astype(np.float64)
        return pose[:3], quat_to_matrix(pose[3:])[:, 2], int(e.success_steps.numpy()[0]), e._terms_t.numpy()[0].copy()

    step, trace = follow_plans(scripted_solution(env, 0, planner), on_step)
    if step is not None:
        assert_finishing_outweighs_holding(env, [paid for _, (*_, paid) in trace])
    return step, trace


@pytest.fixture(scope="module")
def plain_handovers():
    """The plain start's scripted handover on a physics, run once for all of the module's tests."""
    runs = {}

    def run(physics):
        if physics not in runs:
            runs[physics] = hand_over(0, 0, 0, physics)
        return runs[physics]

    return run


@pytest.fixture(scope="module")
def plain_handover(plain_handovers):
    return plain_handovers("default")


@pytest.mark.parametrize("physics", ON_EACH_PHYSICS)
def test_a_scripted_handover_succeeds_within_an_episode(plain_handovers, physics):
    """The task is solvable through the policy's action interface: the giver grasps the bottle,
    turns it and brings it near H (about 6 cm off it, its axis within 10 degrees of H's: inside
    success's and H's counter's 8 cm, outside the release's 5 cm for the counter); the receiver
    pinches it there, the giver opens, and the receiver holds it for the 20 steps success needs:
    success at step 95 of the 100-step episode (stage 0, default physics). The margin is small: the
    receiver's pinch on the bottle's top half (the giver's hand takes the lower half) leaves the
    bottle's centre outside it, and within about 20 steps of the giver letting go the bottle tilts or
    slips out of the thumb; a pinch 5 mm nearer the bottle's centre, or waiting 1 cm lower, fails."""
    step, trace = plain_handovers(physics)
    assert step is not None, [(phases, position.round(3), axis.round(2), counted)
                              for phases, (position, axis, counted, _) in trace[-25:]]


@pytest.mark.slow  # a second 100-step scripted episode
@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=MIRRORED_FAILS_ON_FAST)])
def test_the_scripted_handover_from_the_mirrored_start_is_the_mirror_image(plain_handovers, physics):
    """From the mirrored start (the left arm the giver) the same script succeeds at the same step;
    each subtask passes through the same phases at the same steps, and the bottle's path is the
    mirror image of the plain run's until the giver lets go (within 3 mm, its axis within 0.06: the
    solver's floating-point differences, amplified where the bottle slides onto the giver's palm in
    the carry and at the receiver's pinch; they follow any change elsewhere in the world, the
    receiver's hand shape included, and were 2 mm and 0.018 with an open receiver's hand)."""
    step, trace = plain_handovers(physics)
    mirrored_step, mirrored = hand_over(0, 0, 1, physics)
    assert step is not None and mirrored_step == step, (step, mirrored_step)
    assert [phases for phases, _ in trace] == [phases[::-1] for phases, _ in mirrored]
    let_go = [phases[0] for phases, _ in trace].index("release")
    for (_, (position, axis, *_)), (_, (image, image_axis, *_)) in zip(trace[:let_go], mirrored[:let_go]):
        np.testing.assert_allclose(image, H @ position, atol=3e-3)
        np.testing.assert_allclose(image_axis, H @ axis, atol=0.06)


def test_the_scripted_handover_is_paid_through_each_phase(plain_handover):
    """Along the scripted handover each subtask's reward follows its phases, with no stretch that
    charges it for doing its part: the giver is paid for holding the bottle at H from its arrival
    and, once the receiver holds it and the giver has opened, for having let go; the receiver is
    charged next to nothing while it waits and comes over (its hand keeps its start shape) and is
    paid for grasping and holding the bottle at H on every step from its first press to success."""
    step, trace = plain_handover
    names = HandoverEnv.reward_table.names
    terms = np.array([t for _, (*_, t) in trace])  # (steps, subtasks, terms), weighted
    giver, receiver = terms[:, 0], terms[:, 1]
    waiting = receiver[:, names.index("fingers_at_rest")] + receiver[:, names.index("pre_align")]
    assert waiting.min() > -0.3
    grasping = np.flatnonzero(receiver[:, names.index("grasp_at_handover")] > 0)
    assert len(grasping) > 0 and np.array_equal(grasping, np.arange(grasping[0], step))
    assert np.all(receiver[grasping, names.index("hold_at_handover")] > 0)
    assert giver[:, names.index("at_handover")].max() > 0
    # The carry to H is paid: the thumb leaves the bottle 5 steps into it (the bottle rests on the
    # palm's face, the fingers on it), which with the grasp test alone paid 3 of its 31 steps.
    carry = [s for s, (phases, _) in enumerate(trace) if phases[0] == "carry"]
    to_h = giver[carry[0]:carry[0] + np.argmax(giver[carry, names.index("at_handover")] > 0), names.index("to_handover")]
    assert np.mean(to_h > 0) > 0.75 and to_h[-1] > 2.0, to_h.round(2)
    let_go = giver[:, names.index("let_go")]
    assert np.all(let_go[-10:] > 0) and let_go.min() > -20.0
