"""The viser dashboard, driven through viser's websocket protocol as a browser would (CPU; the tabletop
scene with 2 worlds, and the C4 scene with 4)."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from symdex.dashboard.__main__ import main
from symdex.dashboard.app import Dashboard
from symdex.dashboard.layout import layout_worlds
from symdex.dashboard.recording import ReplaySource, load_recording
from symdex.dashboard.rollout import MirrorMeter, SceneRollout
from symdex.dashboard.task import TaskRollout, checkpoint_policy
from symdex.dashboard.training import DashboardLogWriter
from symdex.groups import C2, C4, quarter_turn_z, trivial
from symdex.learning.curriculum import CurriculumConfig
from symdex.learning.checkpoint import write_checksummed
from symdex.learning.models import mlp_actor_critic
from symdex.learning.ppo import PPOConfig, ppo_learners
from symdex.learning.runner import Runner, RunnerConfig, scatter_subtask_actions
from symdex.learning.vec_env import SubtaskSpec
from symdex.policy import POLICY_FORMAT
from symdex.sim.simulation import SimConfig, Simulation, SolverConfig
from symdex.sim.assets import scene_names
from symdex.sim.symmetry import derive_symmetry
from symdex.tasks import TASKS
from symdex.experiment import load_train_config
from refusals import assert_each_refused
from tests.dashboard_client import ViserClient, chromium_page
from tests.toy_envs import ToyReachEnv

SYMMETRIC_TOL = 1e-4  # float32 FK and MuJoCo round-off stay near 1e-6; the tolerance leaves 100x
READOUT = re.compile(r"\*\*step\*\* (\d+).*\| joints \[rad\] \| (\S+) \| (\S+) at step \d+ \|\n"
                     r"\| bodies \[m\] \| (\S+) \| (\S+) at step \d+ \|", re.S)
H = np.diag([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def dashboard(tabletop, tabletop_symmetry, tmp_path_factory):
    board = Dashboard(SceneRollout(tabletop, tabletop_symmetry), port=0, output_dir=tmp_path_factory.mktemp("output"))
    board.start()
    yield board
    board.close()


@pytest.fixture(scope="module")
def client(dashboard):
    viewer = ViserClient(dashboard.server.get_port())
    viewer.wait_for(lambda: viewer.element("GuiButtonMessage", "Save recording"), what="the GUI")
    yield viewer
    viewer.close()


def readout(client: ViserClient) -> tuple[int, float, float] | None:
    """(step, joint error, body error) from the mirror-error markdown, as the browser shows it."""
    for text in client.markdowns():
        found = READOUT.search(text)
        if found:
            return int(found[1]), float(found[2]), float(found[4])
    return None


def wait_step(client: ViserClient, step: int) -> tuple[int, float, float]:
    return client.wait_for(lambda: (r := readout(client)) and r[0] == step and r, what=f"step {step}")


def press(client: ViserClient, label: str) -> None:
    client.set_value(client.element("GuiButtonMessage", label)["uuid"], True)


def choose(client: ViserClient, kind: str, label: str, value) -> None:
    client.set_value(client.element(kind, label)["uuid"], value)


def chart(client: ViserClient, title: str) -> dict | None:
    return next((m for m in client.gui.values() if m["type"] == "GuiUplotMessage" and m["props"]["title"] == title),
                None)


def instance_positions(client: ViserClient) -> np.ndarray:
    """Every drawn shape instance's position, all batches together."""
    with client.lock:
        batches = [n["props"]["batched_positions"] for n in client.scene.values()
                   if n["type"] == "BatchedMeshesMessage"]
    return np.concatenate([np.asarray(b, dtype=np.float64).reshape(-1, 3) for b in batches] or [np.zeros((0, 3))])


def test_scene_controls_and_plots_arrive(client, tabletop):
    # Every shape of both worlds is drawn (as instances of batched meshes), with the world labels
    # and the mirror plane.
    client.wait_for(lambda: len(instance_positions(client)) == tabletop.model.shape_count, what="all shapes")
    labels = {n["props"]["text"] for n in client.scene.values() if n["type"] == "LabelMessage"}
    assert labels == {"s0", "g·s0"} and "/symmetry/mirror_plane" in client.scene
    for kind, label in [("GuiCheckboxMessage", "Pause"), ("GuiButtonMessage", "Step"), ("GuiButtonMessage", "Reset"),
                        ("GuiNumberMessage", "Seed"), ("GuiDropdownMessage", "Actions"),
                        ("GuiTextMessage", "Recording file"), ("GuiButtonMessage", "Save recording")]:
        assert client.element(kind, label) is not None, f"{label} is missing"
    plot = client.wait_for(lambda: chart(client, "joint tracking error [rad]"), what="the tracking plot")
    assert [s["label"] for s in plot["props"]["series"]] == ["step", "s0", "g·s0"]
    assert any("No task is wired" in text for text in client.markdowns())


def test_step_advances_both_worlds_and_the_picture_is_mirrored(client, dashboard, tabletop):
    step = readout(client)[0]
    before, q_before = instance_positions(client), tabletop.robot_q()
    press(client, "Step")
    wait_step(client, step + 1)
    after = client.wait_for(lambda: [p] if (p := instance_positions(client)).shape == before.shape
                            and np.abs(p - before).max() > 1e-4 else None, what="the shapes to move")[0]
    moved = np.abs(after - before).max(axis=1)
    assert moved[before[:, 1] < 0].max() > 1e-4 and moved[before[:, 1] > 0].max() > 1e-4  # world 0 is drawn at -y
    assert np.all(np.abs(tabletop.robot_q() - q_before).max(axis=1) > 1e-4)
    # The worlds are drawn mirrored about y = 0: every drawn shape has a drawn mirror image.
    gaps = np.linalg.norm(after[:, None, :] @ H - after[None, :, :], axis=2).min(axis=1)
    assert gaps.max() < SYMMETRIC_TOL


def test_mirrored_random_actions_have_no_mirror_error(client):
    choose(client, "GuiDropdownMessage", "Actions", "random, mirrored")
    choose(client, "GuiNumberMessage", "Seed", 5)
    wait_step(client, 0)
    for step in range(1, 4):
        press(client, "Step")
        _, joints, bodies = wait_step(client, step)
        assert joints < SYMMETRIC_TOL and bodies < SYMMETRIC_TOL


def test_unmirrored_actions_show_a_mirror_error(client, dashboard):
    choose(client, "GuiDropdownMessage", "Actions", "random, un-mirrored")
    wait_step(client, 0)
    for step in (1, 2):  # ViewerViser folds presses that arrive between two frames into one step
        press(client, "Step")
        _, joints, bodies = wait_step(client, step)
    assert joints > 1e-2 and bodies > 1e-3
    frame = dashboard.frame
    assert frame.mirror.joints == pytest.approx(joints, rel=1e-2)
    choose(client, "GuiDropdownMessage", "Actions", "random, mirrored")
    wait_step(client, 0)


def test_seed_starts_an_orbit(client, tabletop, tabletop_symmetry):
    choose(client, "GuiNumberMessage", "Seed", 11)
    client.wait_for(lambda: tabletop.robot_q()[0, 0] != pytest.approx(tabletop.default_q[0], abs=1e-6) and
                    (r := readout(client)) and r[0] == 0, what="the reset to seed 11")
    q = tabletop.robot_q()
    assert np.abs(q[1] - tabletop_symmetry.joints.apply(1, q[0])).max() < 1e-6


def test_recording_round_trips_and_replays(client, dashboard, tmp_path):
    start = readout(client)[0]
    for step in range(start + 1, start + 3):
        press(client, "Step")
        wait_step(client, step)
    path = dashboard.output_dir / "recordings" / "rollout.npz"
    choose(client, "GuiTextMessage", "Recording file", "recordings/rollout.npz")
    client.wait_for(lambda: dashboard.recording_file.value == "recordings/rollout.npz", what="the file name to arrive")
    press(client, "Save recording")
    client.wait_for(lambda: any(t.startswith("saved") for t in client.markdowns()), what="the save")
    recorded = list(dashboard.timeline.frames)
    info, frames, mode = load_recording(path)
    assert mode == "random, mirrored"
    assert info.scene == "tabletop" and info.r3.name == dashboard.source.info.r3.name and len(frames) == len(recorded)
    for mine, theirs in zip(recorded, frames):
        np.testing.assert_array_equal(mine.body_q, theirs.body_q)
        np.testing.assert_array_equal(mine.mirror.body_errors, theirs.mirror.body_errors)
        assert (mine.step, mine.mirror.joints, mine.mirror.worst_body, mine.curves, mine.assignment) == \
               (theirs.step, theirs.mirror.joints, theirs.mirror.worst_body, theirs.curves, theirs.assignment)
    replay = ReplaySource(path)
    assert replay.reset(0).step == frames[0].step
    np.testing.assert_array_equal(replay.step().body_q, frames[1].body_q)

    # The CLI serves the replay: it prints the URL (its first line: not viser's own box of URLs too),
    # the page loads, the recorded readout arrives.
    process = subprocess.Popen([sys.executable, "-m", "symdex.dashboard", "--replay", str(path), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = process.stdout.readline()
        assert line.startswith("SYMDEX dashboard:"), line
        url = line.split()[-1]
        with urllib.request.urlopen(url) as response:
            assert response.status == 200
        viewer = ViserClient(int(url.rsplit(":", 1)[1]))
        assert wait_step(viewer, frames[0].step)[1] == pytest.approx(frames[0].mirror.joints, rel=1e-2, abs=1e-12)
        press(viewer, "Step")
        wait_step(viewer, frames[1].step)
        # Every recorded frame is on the timeline at once: seek to the last.
        assert viewer.element("GuiSliderMessage", "Timeline")["props"]["max"] == frames[-1].step
        choose(viewer, "GuiSliderMessage", "Timeline", frames[-1].step)
        wait_step(viewer, frames[-1].step)
        viewer.close()
    finally:
        process.terminate()
        process.wait(timeout=30)


def test_a_page_writes_in_the_output_folder_only(client, dashboard, tmp_path):
    """Any browser that reaches the server types the recording's file and the export's folder: one
    that leads out of --output-dir (by .., an absolute path or a link) is refused on the page."""
    (dashboard.output_dir / "elsewhere").symlink_to(tmp_path, target_is_directory=True)
    for field, value, button, refusal in (
            ("Recording file", "../rollout.npz", "Save recording", "not saved: ../rollout.npz is outside"),
            ("Recording file", str(tmp_path / "rollout.npz"), "Save recording",
             f"not saved: {tmp_path / 'rollout.npz'} is outside"),
            ("Recording file", "elsewhere/rollout.npz", "Save recording",
             "not saved: elsewhere/rollout.npz is outside"),
            ("Export folder", "../../frames", "Export frames (PNG)", "export stopped: ../../frames is outside"),
            ("Export folder", str(tmp_path / "frames"), "Export frames (PNG)",
             f"export stopped: {tmp_path / 'frames'} is outside")):
        choose(client, "GuiTextMessage", field, value)
        client.wait_for(lambda: (dashboard.recording_file if field == "Recording file" else
                                 dashboard.export_folder).value == value, what=f"{value} to arrive")
        press(client, button)
        status = client.wait_for(lambda: next((t for t in client.markdowns() if t.startswith(refusal)), None),
                                 what=refusal)
        assert f"is outside {dashboard.output_dir.resolve()}; the dashboard writes there only (--output-dir)" in status
    assert list(tmp_path.iterdir()) == [] and list(dashboard.output_dir.parent.glob("rollout*")) == []
    (dashboard.output_dir / "elsewhere").unlink()


def test_training_view_gets_every_scalar_live_and_cheaply(dashboard, client):
    writer = DashboardLogWriter(dashboard.server, refresh_s=0.05)
    logged: set[str] = set()
    cfg = RunnerConfig(num_steps_per_env=8, ppo=PPOConfig(num_learning_epochs=1, num_mini_batches=2),
                       curriculum=CurriculumConfig(enabled=False), eval_interval=0, save_interval=0)
    runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(mlp_actor_critic((16,))), cfg,
                                callbacks=[writer, lambda iteration, metrics: logged.update(metrics)])
    runner.learn(3)

    def full(title: str):
        found = chart(client, title)
        return found if found is not None and len(found["props"]["data"][0]) == 3 else None

    # Every logged scalar is a chart (losses, KL, entropy, learning rates, ...), not a chosen few.
    assert {"loss/fetch/kl", "loss/fetch/entropy", "lr/fetch/actor", "reward/fetch"} <= logged
    for tag in logged:
        client.wait_for(lambda: full(tag), what=f"the chart of {tag}")
    rewards = full("reward/fetch")
    assert [s["label"] for s in rewards["props"]["series"]] == ["step", "this run (raw)", "this run"]
    assert list(rewards["props"]["data"][0]) == [1.0, 2.0, 3.0]
    assert {m["props"]["label"] for m in client.gui.values() if m["type"] == "GuiFolderMessage"} >= {"loss", "lr"}

    # Cheap for the training loop: a call never pushes to the browser itself; the publishing thread
    # does, at most once per refresh, however many iterations arrived meanwhile.
    pushes, push = [], writer.board.push
    writer.board.push = lambda: (pushes.append(threading.current_thread()), push())
    metrics = {f"reward/{name}": 1.0 for name in ("fetch", "home")} | {"perf/steps_per_s": 1e5}
    started = time.perf_counter()
    for iteration in range(10_000):
        writer(iteration, metrics)
    elapsed = time.perf_counter() - started
    writer.close()  # publishes the rest from this thread, once
    in_loop = pushes[:-1]
    assert all(thread is writer._thread for thread in in_loop)
    assert len(in_loop) <= elapsed / writer.refresh_s + 2, (len(in_loop), elapsed)


def write_events(directory, kl_spike_at: int, wall_start: float) -> None:
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(directory))
    for step in range(1, 21):
        writer.add_scalar("loss/side_a/kl", 1.04 if step == kl_spike_at else 0.01, step, walltime=wall_start + step)
        writer.add_scalar("reward/side_a", float(step), step, walltime=wall_start + step)
    writer.close()


def test_a_finished_run_is_served_from_its_tensorboard_logs(tmp_path):
    import viser

    from symdex.dashboard.training import RunWatcher, ScalarBoard, smooth

    write_events(tmp_path / "lift" / "tensorboard", kl_spike_at=7, wall_start=1e9)
    write_events(tmp_path / "lift_b", kl_spike_at=12, wall_start=2e9)  # events directly in the run folder
    server = viser.ViserServer(port=0, verbose=False)
    board = ScalarBoard(server.gui)
    watcher = RunWatcher(board, [tmp_path / "lift", tmp_path / "lift_b"])
    viewer = ViserClient(server.get_port())
    try:
        watcher.read()
        kl = viewer.wait_for(lambda: chart(viewer, "loss/side_a/kl"), what="the KL chart")
        assert [s["label"] for s in kl["props"]["series"]] == \
               ["step", "lift (raw)", "lift", "lift_b (raw)", "lift_b"]
        raw = np.asarray(kl["props"]["data"][1])
        assert raw.max() == pytest.approx(1.04) and int(np.asarray(kl["props"]["data"][0])[raw.argmax()]) == 7
        np.testing.assert_allclose(kl["props"]["data"][2], smooth(raw, 0.6), rtol=1e-6)
        # The reward folder's messages may follow the KL chart's on a busy machine: waited for, not assumed there.
        viewer.wait_for(lambda: {"loss", "reward"} <= {m["props"]["label"] for m in viewer.gui.values()
                                                      if m["type"] == "GuiFolderMessage"},
                        what="the loss and reward folders")

        choose(viewer, "GuiSliderMessage", "Smoothing", 0.0)
        viewer.wait_for(lambda: len(chart(viewer, "loss/side_a/kl")["props"]["series"]) == 3, what="no smoothing")
        choose(viewer, "GuiCheckboxMessage", "Log scale", True)
        viewer.wait_for(lambda: chart(viewer, "reward/side_a")["props"]["scales"]["y"].get("distr") == 3,
                        what="a log scale")
        choose(viewer, "GuiDropdownMessage", "X axis", "wall clock")
        wall = viewer.wait_for(lambda: (c := chart(viewer, "reward/side_a")) and c["props"]["scales"]["x"]["time"]
                               and c, what="a wall-clock axis")
        assert np.asarray(wall["props"]["data"][0]).min() == pytest.approx(1e9 + 1)

        press(viewer, "Download CSV")
        rows = viewer.wait_for(lambda: viewer.download("scalars.csv"), what="the CSV").decode().splitlines()
        assert rows[0] == "run,tag,step,wall_time,value" and len(rows) == 1 + 2 * 2 * 20
        spike = next(r for r in rows if r.startswith("lift_b,loss/side_a/kl,12,"))
        assert spike.split(",")[3] == "2000000012.000" and float(spike.split(",")[4]) == pytest.approx(1.04)
    finally:
        viewer.close()
        server.stop()


class OrbitReachEnv:
    """A stand-in task on the tabletop scene: "reach" (the arm on the start's side) keeps still, so
    does "rest"; world 1 is the mirror of world 0, so its arms' roles are swapped."""

    def __init__(self, sim, symmetry, max_episode_length: int = 3) -> None:
        self.sim, self.symmetry, self.group = sim, symmetry, C2
        self.num_envs, self.num_agents, self.agent_action_dim, self.num_actions = 2, 2, 22, 44
        self.max_episode_length, self.device = max_episode_length, "cpu"
        rep = trivial(C2, 22)
        self.subtasks = tuple(SubtaskSpec(name, 22, 22, 22, rep, rep, rep) for name in ("reach", "rest"))
        self.episode_length_buf = torch.zeros(2, dtype=torch.long)
        self.curriculum_stage = 0
        self.reset_orbit(0)

    def reset_orbit(self, seed: int) -> TensorDict:
        q0 = np.clip(self.sim.default_q + np.random.default_rng(seed).normal(0, 0.1, 44), *self.sim.joint_limits())
        self.sim.reset(np.ones(2, bool), np.stack([q0, self.symmetry.joints.apply(1, q0)]))
        self.subtask_agent = torch.tensor([[0, 1], [1, 0]])  # s0 puts "reach" on the right arm
        self.episode_length_buf.zero_()
        return self.get_observations()

    def _arms(self) -> torch.Tensor:
        q = torch.as_tensor(self.sim.robot_q() - self.sim.default_q).view(2, 2, 22)
        return q[torch.arange(2)[:, None], self.subtask_agent]  # (worlds, subtasks, 22)

    def get_observations(self) -> TensorDict:
        arms = self._arms().float()
        return TensorDict({s.name: TensorDict({"policy": arms[:, k], "critic": arms[:, k]}, batch_size=[2])
                           for k, s in enumerate(self.subtasks)}, batch_size=[2])

    def step(self, actions: torch.Tensor):
        self.sim.step(actions)
        self.episode_length_buf += 1
        rewards = -(self._arms() ** 2).sum(dim=2).float()
        dones = self.episode_length_buf >= self.max_episode_length
        extras = {"time_outs": dones, "success": dones.clone(), "element": torch.tensor([0, 1]),
                  "log": {"reward/reach/still": float(rewards[:, 0].mean()), "steps": 1.0, "idle": 0.0}}
        if bool(dones.any()):  # the contract's auto-reset: random starts, here both worlds mirrored
            self.reset_orbit(int(torch.randint(1000, (1,))))
            self.subtask_agent = self.subtask_agent.flip(0)
        return self.get_observations(), rewards, dones, extras

    def reset(self) -> TensorDict:
        return self.reset_orbit(0)

    def set_curriculum_stage(self, stage: int) -> None:
        self.curriculum_stage = stage


def test_task_rollout_follows_the_env_contract(tabletop, tabletop_symmetry):
    env = OrbitReachEnv(tabletop, tabletop_symmetry)
    rollout = TaskRollout(env, task="reach")
    rollout.set_action_mode("random, mirrored")
    frame = rollout.reset(3)
    assert "| s0 | right_robot | left_robot |" in frame.assignment
    assert "| g·s0 | left_robot | right_robot |" in frame.assignment
    frames = [rollout.step() for _ in range(4)]
    first = frames[0].curves
    # A term that is zero throughout ("idle") stays out of the charts; each other term is a chart.
    assert set(first) == {"reward", "reward/still", "steps", "successful episodes"}
    assert first["reward"]["reach, s0"] == pytest.approx(first["reward"]["reach, g·s0"], rel=1e-4)
    assert first["steps"] == {"all worlds": 1.0} and set(first["reward/still"]) == {"reach"}
    ended = frames[2]  # the episode ended at its third step: a new orbit starts
    assert ended.episode == 1 and ended.curves["successful episodes"] == {"s0": 1.0, "g·s0": 1.0}
    assert ended.ended == "s0: success · g·s0: success" and not frames[1].ended
    assert ended.holders.tolist() == [[0, 1], [1, 0]]
    assert "| s0 | right_robot | left_robot |" in ended.assignment
    assert all(f.mirror.joints < SYMMETRIC_TOL and f.mirror.bodies < SYMMETRIC_TOL for f in frames)
    np.testing.assert_allclose(
        MirrorMeter(tabletop, tabletop_symmetry)(tabletop.robot_q(), tabletop.body_poses()).joints,
        frames[-1].mirror.joints)


def test_c4_scene_shows_four_turned_copies():
    # Elliptic friction cones: MuJoCo's pyramidal ones (the project default) are not invariant under a
    # quarter turn, and this dashboard shows it (about 1e-3 rad after two random steps).
    sim = Simulation(SimConfig(scene="four_arm_table", num_worlds=4, solver=SolverConfig(cone="elliptic")))
    symmetry = derive_symmetry(sim, C4, quarter_turn_z())
    rollout = SceneRollout(sim, symmetry)
    frame = rollout.reset(2)
    frames = [rollout.step() for _ in range(2)]
    assert all(f.mirror.joints < SYMMETRIC_TOL and f.mirror.bodies < SYMMETRIC_TOL for f in [frame, *frames])
    assert np.abs(frames[-1].body_q[1:, :, :3] - frames[-1].body_q[:1, :, :3]).max() > 0.1  # turned, not copies
    layout = layout_worlds(symmetry.r3, frame.body_q[0, :, :3].astype(np.float64))
    turn = symmetry.r3(1).matrix()
    np.testing.assert_allclose(layout.offsets[1:], layout.offsets[:-1] @ turn.T, atol=1e-9)
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(layout.centres) for b in layout.centres[i + 1:]]
    assert min(gaps) > 2 * layout.radius  # the four tables do not overlap


def test_checkpoint_policy_acts_like_the_trained_runner(tmp_path):
    cfg = RunnerConfig(num_steps_per_env=8, ppo=PPOConfig(num_learning_epochs=1, num_mini_batches=2),
                       curriculum=CurriculumConfig(enabled=False), eval_interval=0, save_interval=0)
    factory = mlp_actor_critic((16,))
    runner = Runner(ToyReachEnv(num_envs=16), ppo_learners(factory), cfg)
    runner.learn(1, checkpoint_dir=str(tmp_path))
    env = ToyReachEnv(num_envs=2, seed=1)  # any number of worlds loads
    policy = checkpoint_policy(str(tmp_path / "model_1.pt"), env, {s.name: factory(s).actor for s in env.subtasks})
    obs = env.get_observations()
    with torch.inference_mode():
        expected = scatter_subtask_actions([runner.algorithms[s.name].act_inference(obs[s.name]) for s in env.subtasks],
                                           env.subtask_agent, env.num_agents)
    torch.testing.assert_close(policy(obs), expected)


def test_clear_errors_for_what_cannot_be_shown():
    with pytest.raises(TypeError, match=r"ToyReachEnv lacks \['reset_orbit', 'sim'\]"):
        TaskRollout(ToyReachEnv(num_envs=2))


def test_bad_input_stops_the_dashboard_before_the_build_in_one_line(tmp_path, capsys, monkeypatch):
    import warp

    def built(*args, **kwargs):
        raise AssertionError("a simulation was built")

    for builder in ("symdex.experiment.build", "symdex.policy.build_for_policy", "symdex.sim.simulation.Simulation",
                    "symdex.dashboard.recording.build_model", "symdex.dashboard.app.serve_forever"):
        monkeypatch.setattr(builder, built)
    monkeypatch.setattr(warp, "is_cuda_available", lambda: False)  # as on a machine without a GPU
    small = dataclasses.asdict(load_train_config("cpu_default", ["model.hidden_dims=[16, 16]"]))
    write_checksummed(str(tmp_path / "small.pt"), {"format": POLICY_FORMAT, "train_config": small, "stage": 0,
                                                   "subtasks": [], "actors": {}, "card": {}})
    (tmp_path / "side_a.onnx").write_bytes(b"\x08\x08")
    write_checksummed(str(tmp_path / "model_1.pt"), {"format_version": 1})
    write_events(tmp_path / "clean", kl_spike_at=1, wall_start=1e9)
    (tmp_path / "clean" / "run.json").write_text(json.dumps({"train_config": dataclasses.asdict(
        load_train_config("cpu_default", ["task='table_clean'"]))}))
    with (tmp_path / "cut.npz").open("wb") as out:  # a recording whose copy stopped halfway
        np.savez_compressed(out, meta=np.array(json.dumps({"format": "symdex-rollout", "version": 3})),
                            body_q=np.random.default_rng(0).random((50, 2, 40, 7)))
    (tmp_path / "cut.npz").write_bytes((tmp_path / "cut.npz").read_bytes()[:20000])
    (tmp_path / "latin1.toml").write_bytes('name = "Größe"\n'.encode("latin-1"))
    (tmp_path / "a_file").write_text("")
    assert_each_refused(main, [([*argv, "--port", "0"], message) for argv, message in (
        (["--task", "box_lift", "--checkpoint", str(tmp_path / "missing.pt")], "cannot read checkpoint"),
        (["--task", "box_lift", "--checkpoint", str(tmp_path / "side_a.onnx")], "is an ONNX export"),
        (["--task", "box_lift", "--checkpoint", str(tmp_path / "small.pt"), "--config", "cpu_default"],
         "was trained with model.hidden_dims [16, 16], --config cpu_default has [128, 128]"),
        (["--task", "box_lift", "--config", str(tmp_path / "latin1.toml")], "latin1.toml: not UTF-8 text"),
        (["--replay", str(tmp_path / "missing.npz")], "missing.npz: no such file"),
        (["--replay", str(tmp_path / "cut.npz")], "cut.npz: a damaged recording"),
        (["--replay", str(tmp_path / "model_1.pt")], "model_1.pt is not a rollout recording"),
        (["--run", str(tmp_path / "no_run")], "no_run: no such directory"),
        (["--run", str(tmp_path)], "holds no TensorBoard event files"),
        (["--task", "box_lift", "--run", str(tmp_path / "clean")],
         f"--task box_lift, but {tmp_path / 'clean'} trains table_clean: its checkpoints cannot play box_lift"),
        (["--task", "box_lfit"], f"'box_lfit' is neither a task {sorted(TASKS)} nor a scene "
                                 f"{[name for name in scene_names() if name not in TASKS]}"),
        (["--task", "tabletop", "--device", "cuda"], "Warp finds no CUDA device on this machine; use --device cpu"),
        (["--task", "tabletop", "--checkpoint", "model.pt"], f"--checkpoint needs a task ({', '.join(sorted(TASKS))})"),
        (["--task", "tabletop", "--host", "192.0.2.1"], "--host '192.0.2.1': this machine cannot serve there"),
        (["--task", "tabletop", "--output-dir", str(tmp_path / "a_file" / "out")], "a_file is a file, not a folder"),
        (["--task", "tabletop", "--replay", str(tmp_path / "cut.npz")], "argument --replay: not allowed with"),
        (["--task", "tabletop", "--seed", "x"], "argument --seed: expected a whole number, got 'x'"),
        ([], "one of the arguments --task --replay --run is required"),
    )] + [(["--task", "tabletop", "--port", port], f"argument --port: a port is 0 (any free one) to 65535, got {port}")
          for port in ("70000", "-1")], capsys, kept=tmp_path)


def test_served_beyond_this_machine_the_dashboard_says_who_can_drive_it(tmp_path, capsys, monkeypatch):
    served = []
    monkeypatch.setattr("symdex.dashboard.training.serve_runs", lambda runs, host, port: served.append(host))
    write_events(tmp_path / "run", kl_spike_at=1, wall_start=1e9)
    main(["--run", str(tmp_path / "run"), "--port", "0"])
    assert capsys.readouterr().out == ""
    main(["--run", str(tmp_path / "run"), "--port", "0", "--host", "0.0.0.0"])
    assert capsys.readouterr().out == ("warning: serving on 0.0.0.0: every machine that reaches this port can open "
                                       "the page, and every page drives its controls\n")
    assert served == ["127.0.0.1", "0.0.0.0"]

    class Built(Exception):
        pass

    def build(*args, **kwargs):
        raise Built

    monkeypatch.setattr("symdex.sim.simulation.Simulation", build)
    with pytest.raises(Built):  # the warning comes before the build
        main(["--task", "tabletop", "--port", "0", "--host", "0.0.0.0", "--output-dir", str(tmp_path / "out")])
    assert capsys.readouterr().out.startswith(
        "warning: serving on 0.0.0.0: every machine that reaches this port can open the page, and every page drives "
        f"the simulation, and what it writes into {tmp_path / 'out'}\n")


def test_timeline_steps_back_seeks_and_plays_at_a_speed(client, dashboard):
    choose(client, "GuiNumberMessage", "Seed", 21)
    wait_step(client, 0)
    drawn = {0: instance_positions(client)}
    for step in range(1, 5):
        press(client, "Step")
        wait_step(client, step)
        drawn[step] = client.wait_for(
            lambda: [p] if not np.array_equal(p := instance_positions(client), drawn[step - 1]) else None,
            what=f"the shapes of step {step}")[0]
    go = client.element("GuiButtonGroupMessage", "Go")["uuid"]
    for step in (3, 2):  # back through the history: the very poses shown then
        client.set_value(go, "◀")
        wait_step(client, step)
        client.wait_for(lambda: np.array_equal(instance_positions(client), drawn[step]), what=f"step {step}'s poses")
    choose(client, "GuiSliderMessage", "Timeline", 1)
    wait_step(client, 1)
    client.wait_for(lambda: np.array_equal(instance_positions(client), drawn[1]), what="step 1's poses")
    assert len(dashboard.timeline) == 5  # seeking simulated nothing
    client.set_value(go, "▶")  # forward through the history, no simulation either
    wait_step(client, 2)
    client.set_value(go, "▶|")
    wait_step(client, 4)
    choose(client, "GuiNumberMessage", "Go to step", 9)  # past the newest step: simulated to it
    wait_step(client, 9)
    assert len(dashboard.timeline) == 10 and client.element("GuiSliderMessage", "Timeline")["props"]["max"] == 9

    # Playing at a quarter of real time advances at most a quarter of the simulated seconds.
    choose(client, "GuiDropdownMessage", "Speed", "0.25×")
    pause = client.element("GuiCheckboxMessage", "Pause")["uuid"]
    started = time.perf_counter()
    client.set_value(pause, False)
    time.sleep(1.0)
    client.set_value(pause, True)
    elapsed = time.perf_counter() - started
    step = client.wait_for(lambda: dashboard.viewer.is_paused() and readout(client), what="the pause")[0]
    assert 9 < step <= 9 + elapsed * 0.25 / dashboard.source.info.dt + 2
    assert any("real-time factor" in text for text in client.markdowns())
    choose(client, "GuiDropdownMessage", "Speed", "1×")


def test_camera_presets_and_marker_toggles(client, dashboard):
    def view(preset: str, looks_right, group: str = "Camera") -> None:
        client.set_value(client.element("GuiButtonGroupMessage", group)["uuid"], preset)
        # The server sets a camera twice (the initial one for new browsers, then each browser's):
        # wait for the preset's, not for any.
        client.wait_for(lambda: len(client.camera) == 2 and looks_right(client.camera["position"],
                                                                         client.camera["look_at"]),
                        what=f"the {preset} view")

    # From +x, where the hands reach: the palms face the camera.
    view("front", lambda p, at: p[0] - at[0] > abs(p[1] - at[1]) and p[2] > at[2])
    view("top", lambda p, at: p[2] - at[2] > 5 * np.linalg.norm((p - at)[:2]))
    # World g·s0 is drawn at +y.
    view("g·s0", lambda p, at: np.linalg.norm(at[:2] - dashboard.layout.centres[1][:2]) < dashboard.layout.radius,
         group="Follow")
    view("front", lambda p, at: p[0] - at[0] > abs(p[1] - at[1]))
    for label, node in (("Mirror plane", "/symmetry/mirror_plane"), ("World labels", "/symmetry/label_s0")):
        choose(client, "GuiCheckboxMessage", label, False)
        client.wait_for(lambda: client.scene[node].get("visible") is False, what=f"{label} hidden")
        choose(client, "GuiCheckboxMessage", label, True)
        client.wait_for(lambda: client.scene[node].get("visible") is True, what=f"{label} shown")


class PlantedAsymmetry(SceneRollout):
    """Mirrored random actions, but at step ``at`` one joint of world g·s0 is turned by ``angle`` more."""

    def __init__(self, sim, symmetry, at: int, joint: int, angle: float = 0.05) -> None:
        super().__init__(sim, symmetry)
        self.at, self.joint, self.angle = at, joint, angle

    def step(self):
        if self._step + 1 == self.at:
            q = self.sim.robot_q().copy()
            q[1, self.joint] += self.angle
            self.sim.reset(np.array([False, True]), q, self.sim.robot_qd())
        return super().step()


def diverging_instances(client: ViserClient) -> np.ndarray:
    """Positions of the shape instances drawn in the diverging-body colour (yellow)."""
    with client.lock:
        batches = [(np.asarray(n["props"]["batched_positions"], dtype=np.float64).reshape(-1, 3),
                    np.asarray(n["props"]["batched_colors"]).reshape(-1, 3))
                   for n in client.scene.values() if n["type"] == "BatchedMeshesMessage"]
    red = [p[(c[:, 0] > 230) & (c[:, 1] > 200) & (c[:, 2] < 40)] for p, c in batches if len(c) == len(p)]
    return np.concatenate(red or [np.zeros((0, 3))])


def test_mirror_error_forensics_find_a_planted_asymmetry(tabletop_symmetry):
    sim = Simulation(SimConfig(scene="tabletop", num_worlds=2))
    joint = sim.robots[0].joint_names.index("joint4") + len(sim.robots[0].joint_names)  # left_robot/joint4
    board = Dashboard(PlantedAsymmetry(sim, tabletop_symmetry, at=6, joint=joint), port=0)
    board.start()
    viewer = ViserClient(board.server.get_port())
    try:
        viewer.wait_for(lambda: viewer.element("GuiButtonMessage", "First step above threshold"), what="the GUI")
        choose(viewer, "GuiDropdownMessage", "Measure", "joints [rad]")
        choose(viewer, "GuiNumberMessage", "Threshold", 1e-3)
        viewer.wait_for(lambda: board.threshold.value == 1e-3 and board.measure.value == "joints [rad]",
                        what="the threshold")
        # Nothing stored is above it: the live rollout is simulated until a step is.
        press(viewer, "First step above threshold")
        step, joints, bodies = wait_step(viewer, 6)
        assert joints > 1e-2 and bodies > 1e-4
        assert board.frame.mirror.worst_joint == "left_robot/joint4 in g·s0"
        assert board.frame.mirror.worst_body.startswith("left_") and board.frame.mirror.worst_body.endswith(" in g·s0")
        viewer.wait_for(lambda: any("**6**, at left_robot/joint4 in g·s0" in t for t in viewer.markdowns()),
                        what="the first crossing named")
        # The diverging bodies are drawn yellow: world g·s0's left arm (drawn at +y) and its partner in s0.
        highlighted = viewer.wait_for(lambda: [r] if len(r := diverging_instances(viewer)) else None,
                                      what="highlighted bodies")[0]
        assert (highlighted[:, 1] > 0).any() and (highlighted[:, 1] < 0).any()

        # The error plot: log10 of the errors at every stored step, the jump at step 6.
        plot = viewer.wait_for(lambda: (p := chart(viewer, "mirror error, log10")) and len(p["props"]["data"][0]) == 7
                               and p, what="the error plot")
        joint_errors = np.asarray(plot["props"]["data"][1])
        assert joint_errors[:6].max() < -4 < -2 < joint_errors[6]
        assert np.asarray(plot["props"]["data"][3]) == pytest.approx(-3)  # the threshold

        # From another step, the stored history answers at once; before step 6 nothing is highlighted.
        go = viewer.element("GuiButtonGroupMessage", "Go")["uuid"]
        viewer.set_value(go, "|◀")
        wait_step(viewer, 0)
        viewer.wait_for(lambda: len(diverging_instances(viewer)) == 0, what="no highlighted bodies at step 0")
        press(viewer, "First step above threshold")
        wait_step(viewer, 6)
        assert len(board.timeline) == 7
    finally:
        viewer.close()
        board.close()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed (Debian: apt-get install -y "
                                              "--no-install-recommends chromium); .ci/run installs it")
@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed (Debian: apt-get install -y "
                                              "--no-install-recommends chromium); .ci/run installs it")
def test_in_headless_chromium_the_page_draws_and_exports_every_step(dashboard, client, tmp_path):
    choose(client, "GuiNumberMessage", "Seed", 4)
    wait_step(client, 0)
    choose(client, "GuiNumberMessage", "Go to step", 2)
    wait_step(client, 2)
    folder = dashboard.output_dir / "frames"
    choose(client, "GuiTextMessage", "Export folder", "frames")
    client.wait_for(lambda: dashboard.export_folder.value == "frames", what="the folder name to arrive")
    from PIL import Image  # installed with tensorboard

    # Ready when the readout and both canvases (the 3-D view and a uPlot chart) are on the page.
    ready = "document.body.innerText.includes('mirror error') && document.querySelectorAll('canvas').length > 1"
    with chromium_page(dashboard.url, str(tmp_path / "profile"), chromium=CHROMIUM, ready_js=ready) as call:
        # The browser that asks renders the frames: the button is pressed in Chromium, not by the test client.
        time.sleep(5.0)  # the 3-D view settles
        shot = np.asarray(Image.open(io.BytesIO(base64.b64decode(
            call("Page.captureScreenshot", format="png")["data"]))).convert("RGB"))
        assert shot.shape[0] > 500 and shot.shape[1] > 800
        # The 3-D view (left half) shows the scene, not a blank canvas: many distinct colours.
        view = shot[:, : shot.shape[1] // 2]
        assert view.std() > 10 and len(np.unique(view.reshape(-1, 3), axis=0)) > 100
        call("Runtime.evaluate", expression="[...document.querySelectorAll('button')]"
                                            ".find(b => b.innerText.includes('Export frames')).click()")
        client.wait_for(lambda: any(t.startswith("exported 3 frames") for t in client.markdowns()), timeout=90,
                        what="the export")
    images = [np.asarray(Image.open(folder / f"frame_{step:05d}.png").convert("RGB")) for step in range(3)]
    assert all(image.shape[0] > 300 and image.std() > 10 for image in images)
    assert np.abs(images[2].astype(int) - images[0].astype(int)).max() > 0  # the arms moved


def write_policy_file(path, subtasks, actors, scale: float) -> dict[str, torch.Tensor]:
    """A policy file (symdex.policy's format) of ``actors`` with every weight set to ``scale``; returns
    the first subtask's weights."""
    state = {name: {k: torch.full_like(v, scale) for k, v in actor.state_dict().items()} for name, actor in actors.items()}
    write_checksummed(str(path), {"format": POLICY_FORMAT, "train_config": None, "stage": 0, "card": {},
                                  "subtasks": [[s.name, s.obs_dim, s.critic_obs_dim, s.action_dim] for s in subtasks],
                                  "actors": state})
    return state[subtasks[0].name]


def test_the_newest_checkpoint_of_a_run_plays_from_an_episode_boundary(tabletop, tabletop_symmetry, tmp_path):
    from symdex.dashboard.follow import CheckpointFollower
    from symdex.dashboard.task import subtask_actor_policy

    env = OrbitReachEnv(tabletop, tabletop_symmetry)
    factory = mlp_actor_critic((16,))
    actors = {s.name: factory(s).actor for s in env.subtasks}
    folder = tmp_path / "run" / "checkpoints"
    follower = CheckpointFollower(folder, env.subtasks, actors, poll_s=0.0)
    rollout = TaskRollout(env, subtask_actor_policy(env, actors), task="reach", follower=follower)
    board = Dashboard(rollout, port=0, output_dir=tmp_path)
    board.start()
    viewer = ViserClient(board.server.get_port())

    def says(text: str) -> str:
        return viewer.wait_for(lambda: next((t for t in viewer.markdowns() if text in t), None), what=repr(text))

    def step_to(step: int) -> None:
        press(viewer, "Step")
        wait_step(viewer, step)

    try:
        # No checkpoint yet: the policy mode plays mirrored random actions, and says so.
        wait_step(viewer, 0)
        says("waiting for the first checkpoint")
        says("none yet: random, mirrored actions")
        step_to(1)
        first = write_policy_file(folder / "model_1.pt", env.subtasks, actors, 0.01)
        step_to(2)  # found mid-episode, played from the next one (episodes end every third step)
        says("`model_1.pt` read; it plays from the next episode")
        assert board.frame.policy == "none yet: random, mirrored actions"
        step_to(3)
        step_to(4)
        says("(iteration 1)")
        says("playing the newest checkpoint, iteration 1")
        torch.testing.assert_close(actors["reach"].state_dict(), first)

        # A newer file that is half written is skipped in one line; the newest that reads plays next.
        write_policy_file(folder / "model_2.pt", env.subtasks, actors, 0.02)
        write_policy_file(folder / "model_3.pt", env.subtasks, actors, 0.03)
        (folder / "model_3.pt").write_bytes((folder / "model_3.pt").read_bytes()[:-100])
        step_to(5)
        status = says("skipped `model_3.pt`")
        assert "corrupt: checksum mismatch" in status and "`model_2.pt` read" in status and "\n" not in status
        step_to(6)
        step_to(7)
        says("(iteration 2)")
        assert float(next(iter(actors["reach"].state_dict().values())).flatten()[0]) == pytest.approx(0.02)

        # Every change of policy falls on an episode's end: the step before it is the last of an episode.
        frames = board.timeline.frames
        changes = [(a, b) for a, b in zip(frames, frames[1:]) if a.policy != b.policy]
        assert [b.policy for _, b in changes] == [f"{folder / 'model_1.pt'} (iteration 1)",
                                                  f"{folder / 'model_2.pt'} (iteration 2)"]
        assert all(a.ended for a, _ in changes)
        # Recordings keep which checkpoint acted at each step.
        press(viewer, "Save recording")
        viewer.wait_for(lambda: any(t.startswith("saved") for t in viewer.markdowns()), what="the save")
        assert [f.policy for f in load_recording(tmp_path / "rollout.npz")[1]] == [f.policy for f in frames]
    finally:
        viewer.close()
        board.close()


@pytest.fixture(scope="module")
def box_lift_board():
    from symdex.tasks.base import EnvConfig
    from symdex.tasks.box_lift import BoxLiftConfig, BoxLiftEnv

    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=2, orbit=True)))
    rollout = TaskRollout(env, task="box_lift")
    rollout.set_action_mode("random, mirrored")
    board = Dashboard(rollout, port=0, seed=2)
    board.start()
    viewer = ViserClient(board.server.get_port())
    yield env, board, viewer
    viewer.close()
    board.close()


def test_box_lift_targets_are_drawn_where_the_env_puts_them_mirrored_in_g_s0(box_lift_board):
    from symdex.dashboard.plots import PALETTE

    env, board, viewer = box_lift_board
    wait_step(viewer, 0)
    press(viewer, "Step")
    wait_step(viewer, 1)
    targets = env.targets()
    assert targets.names == ("side_a/grasp point", "side_b/grasp point", "box goal")
    np.testing.assert_allclose(targets.points[0, 2], env.task.goal)
    # The env's g·s0 is the mirror image of s0 (subtask k held by the mirrored arm): so are its targets.
    np.testing.assert_allclose(targets.points[1], targets.points[0] @ H, atol=1e-5)
    box = env.sim.body_poses()[:, env.box.body, :3]
    assert np.all(np.linalg.norm(targets.points[:, :2] - box[:, None], axis=2) < 0.2)  # on the box's sides
    for world, label in enumerate(("s0", "g·s0")):
        for point, name in enumerate(targets.names):
            node = f"/targets/{label}/{name}"
            viewer.wait_for(lambda: node in viewer.scene and "position" in viewer.scene[node] and np.allclose(
                viewer.scene[node]["position"], targets.points[world, point] + board.layout.offsets[world],
                atol=1e-5), what=f"{node} at its target")
    colour = lambda k: [int(PALETTE[k][i:i + 2], 16) for i in (1, 3, 5)]  # noqa: E731
    assert list(viewer.scene["/targets/g·s0/side_a/grasp point"]["props"]["color"]) == colour(0)
    assert list(viewer.scene["/targets/s0/side_b/grasp point"]["props"]["color"]) == colour(1)
    choose(viewer, "GuiCheckboxMessage", "Task targets", False)
    viewer.wait_for(lambda: viewer.scene["/targets/s0/box goal"].get("visible") is False, what="the targets hidden")
    choose(viewer, "GuiCheckboxMessage", "Task targets", True)
    viewer.wait_for(lambda: viewer.scene["/targets/s0/box goal"].get("visible") is True, what="the targets shown")
