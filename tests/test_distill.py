"""Distillation: the global view, the students' equivariance, the streaming dataset, exact resume,
a toy teacher distilled into a student that succeeds like it, and box-lift's shipped teacher
through the CLI."""

import json
from pathlib import Path

import pytest
import torch

from symdex.distill import dataset_folder
from symdex.distill import main as distill_main
from symdex.eval import main as eval_main
from symdex.groups import C4, Representation, SignedPerm, direct_sum, quarter_turn_z, trivial
from symdex.learning.adapters import STUDENT_STREAM, StudentStream
from symdex.learning.checkpoint import CheckpointError, read_checkpoint, write_checksummed
from symdex.learning.distillation import (
    DistillConfig, RolloutDataset, Teacher, check_distillation_checkpoint, distillation_runner_config, student_learners,
)
from symdex.learning.runner import Runner
from symdex.learning.students import DiffusionConfig, build_student
from symdex.policy import build_for_policy, load_policy
from symdex.preflight import UsageError
from symdex.student import adopt_teacher_shards, build_distillation, build_for_student, save_student
from symdex.tasks import TASKS
from symdex.tasks.global_view import GlobalView, action_representation, global_view
from refusals import assert_each_refused
from toy_distill import learner, run_schedule, toy_runner, toy_view

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "box_lift" / "policy.pt"


def evaluate(runner: Runner, policy: str = "student"):
    acting = {STUDENT_STREAM: learner(runner).teacher_acting()} if policy == "teacher" else None
    return runner.evaluate(runner.env.max_episode_length, acting)


@pytest.mark.parametrize("task", [pytest.param(name, marks=pytest.mark.skip(
    reason="its pickers observe their own cube only: a global view needs both cubes as world terms"))
    if name == "four_arm_box" else name for name in sorted(TASKS)])
def test_every_tasks_global_view_moves_with_the_mirrored_world(task):
    """Orbit mode: world 1 is world 0's mirror image, driven by the mirrored actions; its global
    observation must be the derived representation applied to world 0's, step after step, and read
    no privileged term."""
    env_class, config_class = TASKS[task]
    config = config_class()
    # Stage 10: objects off the mirror plane (at stage 0 a box-lift world is its own mirror image).
    config.env.num_envs, config.env.orbit, config.env.seed, config.env.curriculum_stage = 2, True, 3, 10
    env = env_class(config)
    view = global_view(env)
    assert view.action_rep.images == env.symmetry.joints.images  # the arm-swap formula is the model's
    policy_terms = {t.name for s in env.subtasks for t in env.layouts(s.name)[0].terms}
    assert {name.split("/")[-1] for name in view.names} <= policy_terms
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        g_obs = view(env.get_observations(), env.subtask_agent)
        assert (g_obs[0] - g_obs[1]).abs().max() > 1e-3  # the two worlds differ: the check is not trivial
        assert (g_obs[1] - view.obs_rep.apply(1, g_obs[0])).abs().max() < 1e-4
        action = torch.rand(env.num_actions, generator=generator) * 2 - 1
        env.step(torch.stack([action, env.symmetry.joints.apply(1, action)]))


def c4_view() -> GlobalView:
    """Four arms a quarter turn apart (positions turn, a trivial scalar, 3 joints with signs), and a
    scene point: the C4 path of the same code."""
    arm = direct_sum([quarter_turn_z(), trivial(C4, 1)])
    joints = Representation(C4, SignedPerm((0, 1, 2), (1.0, 1.0, 1.0)), "joints")
    return GlobalView(["a", "b", "c", "d"], [[0, 1, 2, 3]] * 4, arm, [(0, 4), (0, 5), (0, 6)], quarter_turn_z(),
                      (1, 2, 3, 0), action_representation(joints, (1, 2, 3, 0)))


@pytest.mark.parametrize("make_view", [toy_view, c4_view], ids=["C2", "C4"])
@pytest.mark.parametrize("kind", ["equi-gaussian", "equi-diffusion", "gaussian"])
def test_students_are_equivariant_under_the_global_group_action(kind, make_view):
    """pi(g.o) = g.pi(o); for the diffusion student its DDIM sample from g.noise is g times the
    sample from the noise. In float64, where DDIM's division by sqrt(alpha_bar) (~1e-3 at the first
    step) does not magnify rounding to 1e-4 as in float32. The plain Gaussian student is not (the
    check can fail)."""
    torch.manual_seed(0)
    view = make_view()
    student = build_student(kind, view.obs_rep, view.action_rep, (16, 16), "elu", DiffusionConfig(horizon=3), 1.0)
    student = student.to(torch.float64)
    # Statistics that are not the identity's.
    student.normalizer.update(torch.randn(64, view.dim, dtype=torch.float64) * 3 + 1)
    with torch.no_grad():  # a trained-looking network: random weights everywhere, biases included
        for p in student.parameters():
            p.copy_(torch.randn_like(p) * 0.5)
    obs = torch.randn(8, view.dim, dtype=torch.float64)
    chunk = direct_sum([view.action_rep] * student.horizon)
    noise = torch.randn(8, chunk.dim, dtype=torch.float64)
    errors = []
    with torch.no_grad():
        for g in view.obs_rep.group.elements:
            moved = student.act(view.obs_rep.apply(g, obs), chunk.apply(g, noise)).flatten(1)
            errors.append(float((moved - chunk.apply(g, student.act(obs, noise).flatten(1))).abs().max()))
    if kind == "gaussian":
        assert max(errors) > 1e-3
    else:
        assert max(errors) < 1e-10, errors
    if kind == "equi-gaussian":
        std = student.actor.std  # a std the group permutes: equal on coordinates it swaps
        assert all(torch.equal(std[list(view.action_rep(g).perm)], std) for g in view.obs_rep.group.elements)


def test_the_diffusion_sampler_is_deterministic_in_its_noise_and_exports_to_the_same_chunks():
    torch.manual_seed(1)
    view = toy_view()
    cfg = DiffusionConfig(horizon=4, sample_steps=5, train_steps=50)
    student = build_student("equi-diffusion", view.obs_rep, view.action_rep, (16,), "elu", cfg, 0.5)
    obs, noise = torch.randn(5, view.dim), torch.randn(5, 4 * view.action_dim)
    first = student.act(obs, noise)
    assert first.shape == (5, 4, view.action_dim)
    assert torch.equal(first, student.act(obs, noise))
    assert not torch.allclose(first, student.act(obs, torch.randn_like(noise)))
    assert first.abs().max() <= 0.5 + 1e-6  # the clean chunk is clipped, then scaled to the action clip
    assert student.sample_timesteps.tolist() == [49, 37, 24, 12, 0]
    assert torch.allclose(student.export_module()(obs, noise), first, atol=1e-6)
    # The training loss reaches the denoiser: one step of gradient lowers it on a fixed draw.
    labels = torch.rand(5, 4, view.action_dim) - 0.5
    optimizer = torch.optim.SGD(student.parameters(), lr=1e-2)
    losses = []
    for _ in range(2):
        torch.manual_seed(2)
        loss = student.loss(obs, labels, None)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[1] < losses[0]


def test_the_dataset_round_trips_chunks_within_episodes_and_streams_a_few_shards_at_a_time(tmp_path):
    dataset = RolloutDataset(tmp_path / "data")
    steps, worlds = 5, 2
    shards = []
    for s in range(3):
        obs = torch.arange(steps * worlds * 3, dtype=torch.float32).view(steps, worlds, 3) + 1000 * s
        mean = obs[..., :2] / 100
        done = torch.zeros(steps, worlds, dtype=torch.bool)
        done[1, 0] = True  # world 0's episode ends at step 1
        dataset.append(obs, mean, mean + 1, done, {"source": "teacher"})
        shards.append((obs, mean))
    reread = RolloutDataset(tmp_path / "data")
    assert [s["file"] for s in reread.shards] == ["shard_00000.pt", "shard_00001.pt", "shard_00002.pt"]
    assert reread.num_samples == 30
    assert torch.equal(reread.load(1)["obs"], shards[1][0])
    obs, mean_chunks, std_chunks = reread.samples(0, horizon=3)
    assert torch.equal(obs, shards[0][0].reshape(-1, 3))
    world0 = mean_chunks.view(steps, worlds, 3, 2)[:, 0]
    source = shards[0][1][:, 0]
    # From step 0: steps 0, 1, then 1 again (its episode ended); from step 3: 3, 4, 4 (the shard ends).
    assert torch.equal(world0[0], source[[0, 1, 1]]) and torch.equal(world0[2], source[[2, 3, 4]])
    assert torch.equal(world0[3], source[[3, 4, 4]])
    assert torch.equal(std_chunks, mean_chunks + 1)

    loaded = []
    original_load = reread.load
    reread.load = lambda index: loaded.append(index) or original_load(index)
    stream = reread.batches(batch_size=4, horizon=1, generator=torch.Generator().manual_seed(0), shuffle_shards=1)
    first = next(stream)
    assert len(loaded) == 1 and first[0].shape == (4, 3)  # one shard in memory for the first batch
    seen = torch.cat([first[0]] + [batch[0] for batch in stream])
    everything = torch.cat([o.reshape(-1, 3) for o, _ in shards])
    assert seen.shape == everything.shape and torch.equal(seen[seen[:, 0].argsort()], everything)
    assert sorted(loaded) == [0, 1, 2]
    (tmp_path / "data" / "shard_00001.pt").write_bytes(b"junk")
    with pytest.raises(Exception, match="not a SYMDEX checkpoint"):
        reread.samples(1, 1)


def test_a_manifest_lists_only_the_names_the_dataset_writes(tmp_path):
    """A dataset deletes (on resume), links and reads the files its manifest names: a name that
    leads out of its folder (``..``, an absolute path) is refused before any of that, and so is a
    manifest that is not one."""
    dataset = RolloutDataset(tmp_path / "data")
    dataset.append(torch.zeros(2, 1, 3), torch.zeros(2, 1, 2), torch.ones(2, 1, 2), torch.zeros(2, 1, dtype=torch.bool),
                   {"source": "teacher"})
    outside = tmp_path / "outside.pt"
    outside.write_bytes(b"someone else's")
    manifest = tmp_path / "data" / "manifest.json"
    entry = dict(dataset.shards[0])
    for listed, message in ((["../outside.pt"], r"shard 1 is '../outside.pt', where the dataset names it "
                                                r"'shard_00001.pt': not a manifest a dataset wrote"),
                            ([str(outside)], "shard 1 is '/"),
                            (["shard_00005.pt"], "shard 1 is 'shard_00005.pt'")):
        manifest.write_text(json.dumps({"shards": [entry] + [{**entry, "file": name} for name in listed]}))
        with pytest.raises(CheckpointError, match=message):
            RolloutDataset(tmp_path / "data").truncate(1)  # what a resume from a 1-shard checkpoint does
        assert outside.read_bytes() == b"someone else's"
    for text, message in (("{not json", "is not a dataset manifest"), ('{"shards": {}}', "not a list"),
                          (json.dumps({"shards": [{**entry, "steps": "2"}]}), "its steps and worlds as counts")):
        manifest.write_text(text)
        with pytest.raises(CheckpointError, match=message):
            RolloutDataset(tmp_path / "data")


def test_dataset_names_a_dataset_a_run_or_the_newest_run_of_an_experiment_with_one(tmp_path):
    experiment = tmp_path / "box_lift_equi-gaussian"
    older, newer = experiment / "2025-01-01_10-00-00", experiment / "2025-01-02_10-00-00"
    (older / "dataset").mkdir(parents=True)
    (older / "dataset" / "manifest.json").write_text('{"shards": []}')
    (newer / "dataset").mkdir(parents=True)  # stopped before its first shard
    assert [dataset_folder(path) for path in (older / "dataset", older, experiment)] == [older / "dataset"] * 3
    with pytest.raises(UsageError, match="holds no dataset"):
        dataset_folder(newer)


def test_a_resumed_run_equals_an_unbroken_one(tmp_path):
    """Collect, train, a DAgger round (the diffusion student acting, so its action plans are
    state too); stopped between the DAgger shards, with the run going on past the checkpoint (the
    shard it writes is dropped on resume), resumed in a fresh env and runner."""
    settings = {"student": "equi-diffusion", "dagger_rounds": 1, "dagger_shards": 2, "dagger_epochs": 1,
                "diffusion": DiffusionConfig(horizon=3, action_steps=2, sample_steps=3, train_steps=20)}
    unbroken = toy_runner(tmp_path / "a", num_envs=8, **settings)
    run_schedule(unbroken)
    assert learner(unbroken).schedule == ["collect", "collect", "train", "train", "dagger", "dagger", "train"]

    broken = toy_runner(tmp_path / "b", num_envs=8, **settings)
    run_schedule(broken, until=5)
    broken.save(str(tmp_path / "model_5.pt"))
    run_schedule(broken)  # past the checkpoint: a later crash loses this
    resumed = toy_runner(tmp_path / "b", num_envs=8, **settings)
    resumed.load(str(tmp_path / "model_5.pt"))
    assert resumed.iteration == 5 and len(learner(resumed).dataset.shards) == 3
    run_schedule(resumed)
    for name, value in learner(unbroken).student.state_dict().items():
        assert torch.equal(value, learner(resumed).student.state_dict()[name]), name
    shards = learner(resumed).dataset.shards
    assert learner(unbroken).dataset.shards == shards and len(shards) == 4
    for index in range(4):
        a, b = learner(unbroken).dataset.load(index), learner(resumed).dataset.load(index)
        assert all(torch.equal(a[key], b[key]) for key in a), index

    other = toy_runner(tmp_path / "c", num_envs=8, **{**settings, "epochs": 3})
    with pytest.raises(CheckpointError, match=r"subtask 'student' does not load: the distillation settings "
                                              r"\['epochs'\] differ from this run's"):
        other.load(str(tmp_path / "model_5.pt"))
    another_teacher = toy_runner(tmp_path / "d", num_envs=8, teacher_digest="another", **settings)
    with pytest.raises(CheckpointError, match="distilled from teacher toy, this run's is another"):
        another_teacher.load(str(tmp_path / "model_5.pt"))
    stale = toy_runner(tmp_path / "a", num_envs=8, **settings)
    with pytest.raises(CheckpointError, match="holds 4 shards, iteration 0 of this run expects 0"):
        run_schedule(stale)
    with pytest.raises(ValueError, match="the distillation's 7 iterations are done"):
        resumed.learn(1)
    # What a distillation checkpoint is: no policy file; one from before the runner is refused by why.
    with pytest.raises(CheckpointError, match="is a distillation run's checkpoint: its student is the run's "
                                              "export/student.pt"):
        load_policy(str(tmp_path / "model_5.pt"))
    check_distillation_checkpoint(read_checkpoint(str(tmp_path / "model_5.pt")), "model_5.pt")
    with pytest.raises(CheckpointError, match="model_1.pt was written before distillation ran on the training "
                                              r"runner \(symdex-distill-v1\) and does not resume"):
        check_distillation_checkpoint({"format": "symdex-distill-v1", "iteration": 1}, "model_1.pt")


def test_the_toy_teacher_distils_into_an_equivariant_student_that_succeeds_like_it(tmp_path):
    runner = toy_runner(tmp_path / "toy", num_envs=32, collect_shards=4, epochs=8, learning_rate=3e-3,
                        hidden_dims=(64, 64))
    losses = []
    runner.callbacks.append(lambda i, m: losses.append(m["loss/student/train"]) if "loss/student/train" in m else None)
    run_schedule(runner)
    shards = learner(runner).dataset.shards
    assert all(sum(s["episodes"][name] for s in shards) > 10 for name in ("original", "mirrored"))
    assert losses[-1] < 0.5 * losses[0]
    teacher = evaluate(runner, "teacher")
    student = evaluate(runner)
    assert teacher.success == {"original": 1.0, "mirrored": 1.0}
    assert student.episodes["original"] >= 8 and student.episodes["mirrored"] >= 8
    assert student.success["original"] >= 0.9 and student.success["mirrored"] >= 0.9, student


def test_box_lift_teacher_data_from_mirrored_worlds_is_the_mirror_of_the_original(tmp_path):
    """A real collection: the shipped teacher on an orbit pair of worlds (world 1 the mirror of
    world 0, deterministic teacher actions); the stored global observations and labels of world 1
    are the group images of world 0's."""
    env, ppo = build_for_policy(load_policy(str(SHIPPED)), num_envs=2, device="cpu", seed=0, orbit=True)
    teacher = Teacher({name: alg.actor for name, alg in ppo.algorithms.items()}, env.num_agents)
    view = global_view(env)
    cfg = DistillConfig(hidden_dims=(16,), steps_per_shard=12, collect_shards=1, epochs=1, executed="mean",
                        eval_interval=0, save_interval=0)
    runner = Runner(StudentStream(env, view), student_learners(cfg, teacher, tmp_path / "data",
                                                               env.sim.config.actions.clip),
                    distillation_runner_config(cfg, env.max_episode_length))
    run_schedule(runner, until=1)
    shard = learner(runner).dataset.load(0)
    assert shard["obs"].shape == (12, 2, view.dim) and shard["mean"].shape == (12, 2, 44)
    assert (shard["obs"][:, 1] - view.obs_rep.apply(1, shard["obs"][:, 0])).abs().max() < 1e-3
    assert (shard["mean"][:, 1] - view.action_rep.apply(1, shard["mean"][:, 0])).abs().max() < 1e-3
    assert torch.equal(shard["std"][:, 1], view.action_rep.apply(1, shard["std"][:, 0]).abs())


@pytest.mark.parametrize("kind", ["equi-gaussian", "equi-diffusion"])
def test_a_student_file_rebuilds_its_teachers_env_and_acts_as_the_student_it_saved(kind, tmp_path):
    """symdex.eval's way to a student: the teacher's env at the student's stage, the student's
    weights, its action plans (a diffusion student's chunks) as in the run; a file that does not
    fit the rebuilt env is refused by name."""
    policy = load_policy(str(SHIPPED))
    cfg = DistillConfig(student=kind, hidden_dims=(16,), eval_interval=0, save_interval=0)
    env, trained = build_distillation(policy, "shipped", 2, "cpu", cfg, tmp_path / "data", stage=3)
    with torch.no_grad():  # weights no fresh student of the same seed starts from
        for parameter in learner(trained).student.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    path = tmp_path / "student.pt"
    save_student(path, trained, policy, {"samples": 0})
    loaded_env, loaded, what = build_for_student(str(path), num_envs=2, device="cpu", seed=0)
    assert what == f"{kind} student of a box_lift teacher" and loaded_env.curriculum_stage == 3
    obs = trained.env.view(env.reset(), env.subtask_agent)
    loaded_obs = loaded.env.view(loaded_env.reset(), loaded_env.subtask_agent)
    torch.testing.assert_close(loaded_obs, obs, rtol=0, atol=0)
    torch.manual_seed(4)
    expected = [learner(trained).student_actions(obs) for _ in range(3)]
    torch.manual_seed(4)
    torch.testing.assert_close(torch.stack([learner(loaded).student_actions(loaded_obs) for _ in range(3)]),
                               torch.stack(expected), rtol=0, atol=0)
    with pytest.raises(ValueError, match="evaluates its student only"):
        loaded.learn(1)

    state = read_checkpoint(str(path))
    last = len(state["observation"]) - 1
    write_checksummed(str(tmp_path / "other.pt"), {**state, "observation": state["observation"][:-1]})
    with pytest.raises(CheckpointError, match=rf"other global observation terms than this code's box_lift gives "
                                              rf"\(term {last}: \[\] against \['{state['observation'][-1]}'\]\)"):
        build_for_student(str(tmp_path / "other.pt"), num_envs=2, device="cpu")
    with pytest.raises(CheckpointError, match="not a student file"):
        build_for_student(str(SHIPPED), num_envs=2, device="cpu")


def test_bad_input_stops_the_distill_cli_before_the_build_in_one_line(tmp_path, capsys, monkeypatch):
    import warp

    def built(*args, **kwargs):
        raise AssertionError("the teacher's env was built")

    monkeypatch.setattr("symdex.student.build_for_policy", built)
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    checkpoint = {"algorithms": {STUDENT_STREAM: {}}}  # what check_distillation_checkpoint takes for one
    write_checksummed(str(tmp_path / "ran" / "checkpoints" / "model_4.pt"), checkpoint)
    collected = RolloutDataset(tmp_path / "collected" / "dataset")
    collected.append(torch.zeros(2, 1, 3), torch.zeros(2, 1, 2), torch.ones(2, 1, 2),
                     torch.zeros(2, 1, dtype=torch.bool), {"source": "teacher"})
    shard = collected.shards[0]
    (tmp_path / "damaged" / "checkpoints").mkdir(parents=True)
    (tmp_path / "damaged" / "checkpoints" / "model_2.pt").write_bytes(b"cut short")
    write_checksummed(str(tmp_path / "hostile" / "checkpoints" / "model_2.pt"), checkpoint)
    for folder, manifest in (("hostile", {"shards": [{**shard, "file": "../../outside.pt"}]}),
                             ("foreign", {"shards": [{**shard, "file": str(tmp_path / "outside.pt")}]}),
                             ("broken", "{not json")):
        (tmp_path / folder / "dataset").mkdir(parents=True)
        (tmp_path / folder / "dataset" / "manifest.json").write_text(
            manifest if isinstance(manifest, str) else json.dumps(manifest))
    (tmp_path / "outside.pt").write_bytes(b"someone else's")
    (tmp_path / "latin1.toml").write_bytes("epochs = 3 # ½\n".encode("latin-1"))
    teacher, new = ["--teacher", str(SHIPPED)], ["--log-dir", str(tmp_path / "new")]
    assert_each_refused(distill_main, (
        (teacher + ["--log-dir", str(tmp_path / "ran")], "ran already holds a run (model_4.pt): --resume auto"),
        (teacher + ["--log-dir", str(tmp_path / "collected")],
         "collected already holds a distillation run (its dataset): --resume auto continues it"),
        (teacher + ["--log-dir", str(tmp_path / "collected"), "--resume", "auto"],
         "it has no checkpoint to resume from"),
        (teacher + ["--log-dir", str(tmp_path / "damaged"), "--resume", "auto"], "checkpoints is intact ("),
        (teacher + ["--log-dir", str(tmp_path / "hostile"), "--resume", "auto"],
         f"cannot resume: {tmp_path / 'hostile' / 'dataset' / 'manifest.json'}: shard 0 is '../../outside.pt'"),
        (teacher + new + ["--dataset", str(tmp_path / "foreign")], f"--dataset: {tmp_path / 'foreign'}"),
        (teacher + new + ["--dataset", str(tmp_path / "broken")], "is not a dataset manifest (JSON listing its"),
        (teacher + new + ["--dataset", str(tmp_path / "ran")], f"--dataset: {tmp_path / 'ran'} holds no dataset"),
        (teacher + new + ["--resume", str(SHIPPED)], "is not a distillation checkpoint"),
        (teacher + new + ["--resume", str(tmp_path / "outside.pt")], "cannot resume: "),
        (["--teacher", str(tmp_path / "missing.pt")], "error: teacher: cannot read checkpoint"),
        (teacher + ["--set", "epoch=3"], "unknown key(s) ['epoch']"),
        (teacher + ["--set", "epochs=0"], "epochs must be >= 1, got 0"),
        (teacher + ["--num-envs", "0"], "argument --num-envs: must be positive, got 0"),
        (teacher + ["--stage", "-1"], "argument --stage: must be 0 or more, got -1"),
        (teacher + ["--student", "diffusion"], "argument --student: invalid choice: 'diffusion'"),
        (teacher + ["--config", str(tmp_path / "latin1.toml")], "latin1.toml: not UTF-8 text"),
        (teacher + ["--device", "cuda"], "Warp finds no CUDA device on this machine; use --device cpu"),
    ), capsys, kept=tmp_path)


@pytest.mark.slow  # two 100-step box-lift episodes (the teacher's and the student's evaluations)
def test_distill_cli_on_box_lift_reports_both_starts_exports_and_refuses_bad_input(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["--teacher", str(SHIPPED), "--num-envs", "2", "--log-dir", str(run), "--seed", "1",
            "--set", "steps_per_shard=8", "--set", "collect_shards=2", "--set", "epochs=2", "--set", "eval_interval=0",
            "--set", "hidden_dims=[16, 16]"]
    distill_main(args)
    out = capsys.readouterr().out
    assert "global observation 193 (no privileged terms), action 44" in out
    assert "teacher: success" in out and "student: success" in out and "original" in out and "mirrored" in out
    assert (run / "export" / "student.onnx").is_file()
    card = read_checkpoint(str(run / "export" / "student.pt"))
    assert card["format"] == "symdex-student-v1" and card["card"]["samples"] == 32
    assert [p.name for p in sorted((run / "checkpoints").glob("model_*.pt"))] == ["model_4.pt"]
    eval_main(["--checkpoint", str(run / "export" / "student.pt"), "--num-envs", "2", "--stage", "2"])
    out = capsys.readouterr().out
    assert "(equi-gaussian student of a box_lift teacher); 2 worlds on cpu, stage 2" in out
    assert "success" in out and "original" in out and "mirrored" in out
    with pytest.raises(SystemExit) as exit_info:
        eval_main(["--checkpoint", str(run / "export" / "student.pt"), "--config", "box_lift"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "a student file rebuilds its teacher's env" in err
    assert len(err.splitlines()) == 1

    assert_each_refused(distill_main, (
        (args, f"{run} already holds a run (model_4.pt): --resume auto continues it"),
        (args[:6] + ["--resume", str(run / "export" / "student.onnx")], "is not a SYMDEX checkpoint"),
    ), capsys, kept=run)


def test_a_new_run_trains_on_another_runs_teacher_shards_of_the_same_teacher(tmp_path):
    first = toy_runner(tmp_path / "a")
    run_schedule(first, until=2)
    second = toy_runner(tmp_path / "b", student="gaussian")
    adopt_teacher_shards(second, tmp_path / "a")
    shards = learner(second).dataset.shards
    assert second.iteration == 2 and [s["file"] for s in shards] == ["shard_00000.pt", "shard_00001.pt"]
    assert torch.equal(learner(second).dataset.load(1)["obs"], learner(first).dataset.load(1)["obs"])
    run_schedule(second)
    assert learner(second).epochs_trained == 2
    other = toy_runner(tmp_path / "c", teacher_digest="another")
    with pytest.raises(CheckpointError, match="holds 0 shards of this teacher's rollouts, this run collects 2"):
        adopt_teacher_shards(other, tmp_path / "a")
