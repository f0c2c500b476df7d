"""What every registered task must satisfy, checked over ``symdex.tasks.TASKS`` (and the tests'
own framework task, whose subtasks have different observation layouts): a new task is covered by
registering it. Task-specific references (NumPy rewards, scripted solutions) stay in
``test_<task>.py``."""

import dataclasses

import numpy as np
import pytest
import torch
import warp as wp

from framework_task import PalmGoalConfig, PalmGoalEnv
from symdex.config import ConfigError, from_dict
from symdex.kernels.randomization import MAX_STAGE
from symdex.tasks import TASKS
from symdex.tasks.observations import ObsLayout, subtask_columns
from symdex.tasks.rewards import Penalty

REGISTRY = {**TASKS, "palm_goal (tests)": (PalmGoalEnv, PalmGoalConfig)}
pytestmark = pytest.mark.parametrize("task", sorted(REGISTRY))


def task_classes(task):
    return REGISTRY[task]


def make(task, **env):
    """The task with its own episode settings (its config's default ``env``), ``env`` changed."""
    env_class, config_class = task_classes(task)
    return env_class(config_class(env=dataclasses.replace(config_class().env, **env)))


def group_actions(env, rng):
    """One random action per orbit, and its image under each group element for the orbit's worlds."""
    order = env.group.order
    first = rng.uniform(-1, 1, (env.num_envs // order, env.num_actions))
    per_world = np.empty((env.num_envs, env.num_actions))
    for g in range(order):
        per_world[g::order] = env.symmetry.joints(g).apply(first)
    return torch.as_tensor(per_world, dtype=torch.float32)


def test_an_orbit_stays_an_orbit_through_contact(task):
    """World g starts as g . world 0 under full randomisation (pose, mass, friction, pushes at the last
    stage) and, driven by g . a, stays so: observations equivariant, rewards invariant, per subtask,
    and the task's target points moved by g."""
    probe = task_classes(task)[0]
    order = probe.space.group.order
    env = make(task, num_envs=order, seed=5, orbit=True, curriculum_stage=10)
    obs = env.reset_orbit(17)
    assert env._element_t.tolist() == list(range(order))
    rng = np.random.default_rng(0)
    for step in range(8):
        tol = 1e-5 if step == 0 else 5e-3  # after physics: float32 solver round-off, not bitwise symmetric
        for spec in env.subtasks:
            for g in range(1, order):
                for kind, rep in (("policy", spec.obs_rep), ("critic", spec.critic_obs_rep)):
                    np.testing.assert_allclose(obs[spec.name][kind][g].numpy(),
                                               rep.apply(g, obs[spec.name][kind][0].numpy()), atol=tol)
        targets = env.targets()  # what the dashboard draws, where the kernels aim
        assert targets.points.shape == (order, len(targets.names), 3) and (targets.names or task not in TASKS)
        for g in range(1, order):
            np.testing.assert_allclose(targets.points[g], env.symmetry.r3.apply(g, targets.points[0]), atol=tol)
        obs, rewards, _, _ = env.step(group_actions(env, rng))
        for g in range(1, order):
            np.testing.assert_allclose(rewards[g].numpy(), rewards[0].numpy(), rtol=1e-3, atol=5e-2)


def test_orbits_need_orbit_mode(task):
    with pytest.raises(RuntimeError, match="orbit"):
        make(task, num_envs=2).reset_orbit(0)


def test_resets_are_distributed_symmetrically(task):
    """Over many resets at the last stage: the transformed starts are as frequent as configured, each
    hands the subtasks to the arms its element says, and the first observations of transformed
    starts are distributed as the transformed observations of untransformed ones (means and
    standard deviations agree within sampling error)."""
    env = make(task, num_envs=64, seed=1, curriculum_stage=10)
    order = env.group.order
    elements, first = [], {spec.name: [] for spec in env.subtasks}
    for _ in range(8):
        obs = env.reset()
        elements.append(env._element_t.numpy().copy())
        agent = env.subtask_agent.numpy()
        expected = env.group_view.agent_perm.numpy()[elements[-1]]
        np.testing.assert_array_equal(agent, expected)
        for spec in env.subtasks:
            first[spec.name].append(obs[spec.name]["policy"].numpy())
    elements = np.concatenate(elements)
    assert abs((elements != 0).mean() - env.cfg.mirror_probability) < 0.1
    for g in range(1, order):  # the transformed starts are spread evenly over the other elements
        assert abs((elements == g).mean() - env.cfg.mirror_probability / (order - 1)) < 0.08, g
    for spec in env.subtasks:
        rows = np.concatenate(first[spec.name])
        plain = rows[elements == 0]
        for g in range(1, order):
            moved, image = rows[elements == g], spec.obs_rep.apply(g, plain)
            scale = np.sqrt(image.var(axis=0) / len(image) + moved.var(axis=0) / len(moved)) + 1e-4
            assert np.all(np.abs(moved.mean(axis=0) - image.mean(axis=0)) < 5 * scale), spec.name
            np.testing.assert_allclose(moved.std(axis=0), image.std(axis=0), rtol=0.5, atol=1e-3)


def test_a_diverged_world_is_reset_and_reported(task):
    """World 1 gets a NaN position, world 2 a kick the solver integrates into a finite blow-up
    (box-lift's arm reaches 2e7 rad/s and an energy penalty of -5e6 in one step): still finite,
    so only the speed bound catches it."""
    env = make(task, num_envs=4, seed=2)
    q, qd = env.sim.state_0.joint_q.numpy(), env.sim.state_0.joint_qd.numpy()
    q[env.sim._robot_coords[1, 3]] = np.nan
    qd[env.sim._robot_dofs[2, 3]] = 1e5
    env.sim.state_0.joint_q.assign(q)
    env.sim.state_0.joint_qd.assign(qd)
    obs, rewards, dones, extras = env.step(torch.zeros(env.num_envs, env.num_actions))
    for world in (1, 2):
        assert bool(dones[world]) and not bool(extras["time_outs"][world]) and not bool(extras["success"][world])
        assert torch.all(rewards[world] == 0), world
    assert extras["log"]["sim/diverged_resets"].item() == 2
    assert torch.isfinite(rewards).all() and rewards.abs().max() < 100
    for name in env.subtask_names:
        for kind in ("policy", "critic"):
            assert torch.isfinite(obs[name][kind]).all()
            assert torch.isfinite(extras["final_observations"][name][kind]).all()


def test_transformed_observations_apply_the_representation(task):
    env = make(task, num_envs=4, seed=3, curriculum_stage=10)
    env.step(torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, (4, env.num_actions)), dtype=torch.float32))
    obs = env.get_observations()
    for g in range(env.group.order):
        image = env.transformed_observations(g)
        for spec in env.subtasks:
            np.testing.assert_array_equal(image[spec.name]["policy"].numpy(),
                                          spec.obs_rep.apply(g, obs[spec.name]["policy"].numpy()))
            np.testing.assert_array_equal(image[spec.name]["critic"].numpy(),
                                          spec.critic_obs_rep.apply(g, obs[spec.name]["critic"].numpy()))


def test_a_restored_state_steps_exactly_as_the_saved_one(task):
    """state_dict into a fresh env of another seed: the same observations, then bit-identical steps."""
    saved = make(task, num_envs=4, seed=6, curriculum_stage=3)
    rng = np.random.default_rng(4)
    actions = [torch.as_tensor(rng.uniform(-1, 1, (4, saved.num_actions)), dtype=torch.float32) for _ in range(8)]
    for a in actions[:3]:
        saved.step(a)
    restored = make(task, num_envs=4, seed=9)
    restored.load_state_dict(saved.state_dict())
    assert restored.curriculum_stage == 3
    for name in saved.subtask_names:
        torch.testing.assert_close(restored.get_observations()[name], saved.get_observations()[name], rtol=0, atol=0)
    for a in actions[3:]:
        expected, got = saved.step(a), restored.step(a)
        for x, y in zip(expected[:3], got[:3]):
            torch.testing.assert_close(y, x, rtol=0, atol=0)


def test_the_captured_step_replays_exactly_what_eager_launches_compute(task):
    """The step graph (Warp's CPU graph here, a CUDA graph on a GPU) against the same launches made one
    by one, through resets and the last stage's randomisation: bit-identical observations, rewards,
    dones and final observations."""
    eager, captured = (make(task, num_envs=2, seed=8, curriculum_stage=10, episode_length=3, cuda_graph=graph)
                       for graph in (False, True))
    rng = np.random.default_rng(6)
    for _ in range(7):
        action = torch.as_tensor(rng.uniform(-1, 1, (2, eager.num_actions)), dtype=torch.float32)
        expected, got = eager.step(action), captured.step(action)
        assert captured._graph is not None and eager._graph is None
        for x, y in zip(expected[:3], got[:3]):
            torch.testing.assert_close(y, x, rtol=0, atol=0)
        torch.testing.assert_close(got[3]["final_observations"], expected[3]["final_observations"], rtol=0, atol=0)


def reordered(policy: ObsLayout, critic: ObsLayout) -> tuple[ObsLayout, ObsLayout]:
    """The layouts with their terms in reverse order, the critic's still starting with the policy's."""
    own = tuple(reversed(policy.terms))
    return ObsLayout(own), ObsLayout(own + tuple(reversed(critic.terms[len(policy.terms):])))


def test_each_subtask_sees_its_own_layout(task):
    """A subtask's rows are exactly as wide as its layouts, whatever the others' widths: its
    observation kernel writes every column of its policy and critic layouts and none beyond them
    (the shared buffers are as wide as the widest subtask's). The kernel runs twice on one state,
    into buffers filled with two values: a column it writes holds the same value both times, one
    it misses keeps each fill (inside the clip, which turns any value, NaN included, into one).
    And it writes each term where its layout puts it, by the term's name: with every layout's
    terms reversed (the "joints" terms' columns then depend on the joint count differently) each
    term holds the same values bit for bit, so no term is written at an offset of the kernel's own."""
    env = make(task, num_envs=2)
    n, joints = env.num_envs, env.agent_action_dim

    def observed(fill: float) -> dict[str, np.ndarray]:
        buffers = {kind: wp.array(np.full(array.shape, fill, np.float32), dtype=float, device=env.wp_device)
                   for kind, array in (("policy", env.obs), ("critic", env.critic))}
        env._task_observations(buffers["policy"], buffers["critic"])
        return {kind: buffer.numpy() for kind, buffer in buffers.items()}

    first, second = observed(0.25), observed(0.75)
    reversed_layouts = [reordered(*env.layouts(name)) for name in env.subtask_names]
    kept = env.columns
    env.columns = subtask_columns(env.obs_columns, reversed_layouts, joints, env.wp_device)
    moved = observed(0.25)
    env.columns = kept
    obs = env.get_observations()
    for k, spec in enumerate(env.subtasks):
        for kind, layout, moved_layout in zip(("policy", "critic"), env.layouts(spec.name), reversed_layouts[k]):
            width = layout.dim(joints)
            assert obs[spec.name][kind].shape == (n, width) == (n, spec.obs_dim if kind == "policy" else
                                                                spec.critic_obs_dim)
            written = (first[kind] == second[kind])[k * n:(k + 1) * n]
            missed = [name for name, columns in layout.offsets(joints).items() if not written[:, columns].all()]
            assert not missed, f"{spec.name}'s {kind} terms {missed} are not written"
            beyond = np.flatnonzero(written[:, width:].any(axis=0)) + width
            assert not beyond.size, f"{spec.name}'s {kind} rows are written past its {width} columns, at {beyond}"
            there = moved_layout.offsets(joints)
            rows = slice(k * n, (k + 1) * n)
            misplaced = [name for name, columns in layout.offsets(joints).items()
                         if first[kind][rows, columns].tobytes() != moved[kind][rows, there[name]].tobytes()]
            assert not misplaced, f"{spec.name}'s {kind} terms {misplaced} move when their layout reorders its terms"


def test_reward_terms_are_declared_once(task):
    """The table's terms are the config's keys, and each term's weight scales its column of the
    reward kernel's terms alone, which is logged under its name: doubling one term's weight in the
    config (exact in floating point) and replaying one step from the same state doubles that
    column bit for bit and leaves every other column, and the other terms' logs, as they were; the
    reward is the sum of the columns. At the last stage, a few random steps in: the columns that
    state pays are checked value for value, the gated ones it leaves at zero (a grasp's, a
    success's) only for staying zero; what each column computes is the tasks' NumPy references'."""
    env = make(task, num_envs=4, seed=7, curriculum_stage=MAX_STAGE)
    table, rewards = env.reward_table, env.config.rewards
    assert [f.name for f in dataclasses.fields(rewards)] == list(table.names)
    rng = np.random.default_rng(3)
    for _ in range(3):
        env.step(torch.as_tensor(rng.uniform(-1, 1, (env.num_envs, env.num_actions)), dtype=torch.float32))
    saved = env.state_dict()
    action = torch.as_tensor(rng.uniform(-1, 1, (env.num_envs, env.num_actions)), dtype=torch.float32)

    def replay(weights):
        env.config.rewards = weights
        env.load_state_dict(saved)  # the weights follow the config's at the stage it restores
        _, reward, _, extras = env.step(action)
        return env._terms_t.numpy().copy(), reward.numpy(), {k: float(v) for k, v in extras["log"].items()
                                                             if k.startswith("reward/")}

    terms, reward, logged = replay(rewards)
    assert set(logged) == {f"reward/{s}/{t}" for s in env.subtask_names for t in table.names}
    np.testing.assert_allclose(reward, terms.sum(axis=2), rtol=1e-5, atol=1e-4)
    assert np.any(terms != 0.0), "no term paid anything: the check below would see nothing"
    for column, name in enumerate(table.names):
        weight = getattr(rewards, name)
        double = Penalty(2 * weight.start, 2 * weight.end) if isinstance(weight, Penalty) else 2 * weight
        doubled, doubled_reward, doubled_log = replay(dataclasses.replace(rewards, **{name: double}))
        expected = terms.copy()
        expected[:, :, column] *= 2
        np.testing.assert_array_equal(doubled, expected, err_msg=f"doubling {name}'s weight")
        np.testing.assert_allclose(doubled_reward, doubled.sum(axis=2), rtol=1e-5, atol=1e-4)
        for key, value in logged.items():
            assert doubled_log[key] == pytest.approx(2 * value if key.endswith(f"/{name}") else value,
                                                     rel=1e-6, abs=1e-12), (name, key)


def test_bad_input_is_refused_with_its_name(task):
    env_class, config_class = task_classes(task)
    with pytest.raises(ConfigError, match=r"rewards: unknown key\(s\) \['no_such_term'\]"):
        from_dict(config_class, {"rewards": {"no_such_term": 1.0}})
    env = make(task, num_envs=2)
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(torch.zeros(2, env.num_actions - 1))
    with pytest.raises(ValueError, match="curriculum stage"):
        env.set_curriculum_stage(11)
    order = env_class.space.group.order
    with pytest.raises(ValueError, match=f"multiple of {order}"):
        make(task, num_envs=order + 1, orbit=True)
