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
from symdex.dashboard.app import CAMERA_DIRECTIONS, CAMERAS, Dashboard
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
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks import TASKS
from symdex.experiment import load_train_config
from refusals import assert_each_refused
from tests.dashboard_client import ViserClient, chromium_page, evaluate, press_key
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
        # As runs logged the stage before the runner left out the env's copy of it.
        for tag in ("curriculum/stage", "env/curriculum/stage"):
            writer.add_scalar(tag, float(step // 10), step, walltime=wall_start + step)
    writer.close()


def test_a_finished_run_is_served_from_its_tensorboard_logs(tmp_path):
    import viser

    from symdex.dashboard.training import RunWatcher, ScalarBoard, board_page, smooth

    write_events(tmp_path / "lift" / "tensorboard", kl_spike_at=7, wall_start=1e9)
    write_events(tmp_path / "lift_b", kl_spike_at=12, wall_start=2e9)  # events directly in the run folder
    server = viser.ViserServer(port=0, verbose=False)
    board = ScalarBoard(server.gui, page=board_page(server, "SYMDEX · training runs: lift, lift_b"))
    watcher = RunWatcher(board, [tmp_path / "lift", tmp_path / "lift_b"])
    viewer = ViserClient(server.get_port())
    try:
        watcher.read()
        kl = viewer.wait_for(lambda: chart(viewer, "loss/side_a/kl"), what="the KL chart")
        # Each chart in the page's grid, the env's copy of the stage not charted a second time.
        charts = {m["uuid"]: m["props"]["title"] for m in viewer.gui.values() if m["type"] == "GuiUplotMessage"}
        assert sorted(charts.values()) == ["curriculum/stage", "loss/side_a/kl", "reward/side_a"]
        assert viewer.wait_for(lambda: (state := viewer.page_state()) and set(state["grid"]) == set(charts),
                               what="the grid")
        # The status line is updated after the charts it counts: waited for, not read at once.
        viewer.wait_for(lambda: any("`env/curriculum/stage` (the env's copy of `curriculum/stage`) not charted" in t
                                    for t in viewer.markdowns()), what="the status naming the copy left out")
        assert any("SYMDEX · training runs: lift, lift_b" in script for script in viewer.scripts)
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
        assert rows[0] == "run,tag,step,wall_time,value" and len(rows) == 1 + 2 * 4 * 20
        spike = next(r for r in rows if r.startswith("lift_b,loss/side_a/kl,12,"))
        assert spike.split(",")[3] == "2000000012.000" and float(spike.split(",")[4]) == pytest.approx(1.04)
    finally:
        viewer.close()
        server.stop()


def test_training_runs_sit_in_a_panel_of_their_own_beside_a_rollout(dashboard, client, tmp_path):
    write_events(tmp_path / "lift", kl_spike_at=3, wall_start=1e9)
    dashboard.watch_runs([str(tmp_path / "lift")])
    kl = client.wait_for(lambda: chart(client, "loss/side_a/kl"), what="the run's charts")
    assert "GuiPanelMessage" in client.message_types
    state = client.wait_for(lambda: (s := client.page_state()) and kl["uuid"] in s["grid"] and s, what="the grid")
    assert kl["uuid"] not in state["cursor"]  # iterations on its x axis, not the rollout's steps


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
    assert ended.ended == "s0: success at step 3 · g·s0: success at step 3" and not frames[1].ended
    assert ended.holders.tolist() == [[0, 1], [1, 0]]
    assert "| s0 | right_robot | left_robot |" in ended.assignment
    assert all(f.mirror.joints < SYMMETRIC_TOL and f.mirror.bodies < SYMMETRIC_TOL for f in frames)
    np.testing.assert_allclose(
        MirrorMeter(tabletop, tabletop_symmetry)(tabletop.robot_q(), tabletop.body_poses()).joints,
        frames[-1].mirror.joints)


class StaggeredReachEnv(OrbitReachEnv):
    """OrbitReachEnv whose world s0 succeeds at its third step and g·s0 times out at its fifth; a
    world that ends is reset alone, at random, as the vec_env contract resets finished worlds."""

    def step(self, actions: torch.Tensor):
        self.sim.step(actions)
        self.episode_length_buf += 1
        rewards = -(self._arms() ** 2).sum(dim=2).float()
        dones = self.episode_length_buf >= torch.tensor([3, 5])
        extras = {"time_outs": dones & torch.tensor([False, True]), "success": dones & torch.tensor([True, False]),
                  "element": torch.tensor([0, 1]), "log": {"reward/reach/still": float(rewards[:, 0].mean())}}
        for n in torch.nonzero(dones).flatten().tolist():
            q = self.sim.robot_q()
            q[n] = np.clip(self.sim.default_q + np.random.default_rng(n).normal(0, 0.3, 44), *self.sim.joint_limits())
            self.sim.reset(np.arange(2) == n, q)
            self.episode_length_buf[n] = 0
        return self.get_observations(), rewards, dones, extras


def test_a_world_that_ends_first_is_held_and_both_outcomes_are_kept(tabletop, tabletop_symmetry):
    rollout = TaskRollout(StaggeredReachEnv(tabletop, tabletop_symmetry), task="reach")
    rollout.set_action_mode("random, mirrored")
    rollout.reset(4)
    frames = [rollout.step() for _ in range(6)]
    assert [f.ended for f in frames] == ["", "", "s0: success at step 3 · g·s0: plays on", "",
                                         "s0: success at step 3 · g·s0: time out at step 5", ""]
    assert [f.episode for f in frames] == [0, 0, 0, 0, 1, 1]
    assert frames[4].curves["successful episodes"] == {"s0": 1.0, "g·s0": 0.0}
    # s0 is held where it ended while g·s0 plays on (its actions still mirrored: the error grows as
    # the held world stands and the other moves), and both start the next episode on one orbit.
    np.testing.assert_array_equal(frames[2].body_q[0], frames[3].body_q[0])
    np.testing.assert_array_equal(frames[3].body_q[0], frames[4].body_q[0])
    assert np.abs(frames[3].body_q[1] - frames[2].body_q[1]).max() > 1e-4
    assert set(frames[3].curves["reward"]) == {"reach, g·s0", "rest, g·s0"}  # the held world's reward is not its
    assert "reward/still" not in frames[3].curves  # the env's averages mix in s0's next episode
    assert frames[5].mirror.joints < SYMMETRIC_TOL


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
                    "symdex.sim.simulation.build_model", "symdex.dashboard.app.serve_forever"):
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
        (["--task", "handover", "--checkpoint", str(tmp_path / "small.pt")],
         f"{tmp_path / 'small.pt'} is a box_lift policy; use --task box_lift"),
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


def test_a_misspelt_command_line_is_refused_before_the_simulator_loads(tmp_path):
    """Names and files are checked first: a misspelt task, a missing run or recording is refused
    without importing torch, Warp or Newton (seconds each), and the names checked are the registry's."""
    from symdex.preflight import task_names

    assert task_names() == sorted(TASKS)
    probe = ("import sys\nfrom symdex.dashboard.__main__ import main\ntry:\n    main(sys.argv[1:])\n"
             "except SystemExit:\n    print(sorted(m for m in ('torch', 'warp', 'newton') if m in sys.modules))")
    for argv in (["--task", "box_lfit"], ["--run", str(tmp_path / "no_run")], ["--replay", str(tmp_path / "x.npz")],
                 ["--task", "box_lift", "--checkpoint", str(tmp_path / "missing.pt")]):
        done = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, timeout=120)
        assert done.stdout.strip() == "[]" and done.stderr.count("\n") == 1, (argv, done.stdout, done.stderr)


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


def test_keys_step_seek_and_play_and_every_chart_marks_the_step_on_show(client, dashboard):
    choose(client, "GuiNumberMessage", "Seed", 22)
    wait_step(client, 0)
    # The keys are commands of viser's palette with hotkeys: what the browser sends on a key press.
    assert {"Play or pause", "Step back", "Step forward", "First step", "Last step"} <= set(client.commands)
    for step in (1, 2, 3):
        client.trigger("Step forward")  # at the newest step: simulated
        wait_step(client, step)
    client.trigger("Step back")
    wait_step(client, 2)
    client.trigger("First step")
    wait_step(client, 0)
    client.trigger("Last step")
    wait_step(client, 3)
    assert len(dashboard.timeline) == 4
    # The page's script draws a cursor at the step on show on the error plot and every subtask chart,
    # and seeks with "Go to step" when one is clicked.
    state = client.wait_for(lambda: (s := client.page_state()) and s["step"] == 3 and s, what="the page state")
    charts = {m["uuid"]: m["props"]["title"] for m in client.gui.values() if m["type"] == "GuiUplotMessage"}
    assert {charts.get(uuid) for uuid in state["cursor"]} == {"mirror error, log10", "joint tracking error [rad]"}
    assert state["seek"] == client.element("GuiNumberMessage", "Go to step")["uuid"] and state["episodes"] == []
    assert any("SYMDEX · tabletop" in script for script in client.scripts)  # the tab's title
    client.trigger("Play or pause")
    client.wait_for(lambda: not dashboard.viewer.is_paused(), what="playing")
    client.trigger("Play or pause")
    client.wait_for(lambda: dashboard.viewer.is_paused(), what="paused again")


def test_a_threshold_is_typed_in_scientific_notation_and_a_mistyped_one_is_refused_in_a_line(client, dashboard):
    threshold = client.element("GuiTextMessage", "Threshold")["uuid"]
    for text, value in (("1e-4", 1e-4), ("1e-5", 1e-5), ("0.002", 2e-3)):
        client.set_value(threshold, text)
        client.wait_for(lambda: dashboard.threshold_value == value, what=f"threshold {text}")
        # Mirrored random actions stay within round-off: no step is above any of these.
        client.wait_for(lambda: any(f"no stored step is above {value:.2e}" in t for t in client.markdowns()),
                        what=f"the forensics at {text}")
    client.set_value(threshold, "1e-")
    said = client.wait_for(lambda: next((t for t in client.markdowns() if t.startswith("threshold ")), None),
                           what="the refusal")
    assert said == "threshold '1e-' is not a number: write one as 1e-4 or 0.0001; still 2e-03"
    assert dashboard.threshold_value == 2e-3
    client.set_value(threshold, "1e-3")
    client.wait_for(lambda: dashboard.threshold_value == 1e-3, what="the threshold back")


def test_a_long_seek_shows_on_the_page_and_is_cancelled(client, dashboard):
    choose(client, "GuiNumberMessage", "Seed", 23)
    wait_step(client, 0)
    choose(client, "GuiNumberMessage", "Go to step", 100_000)
    line = client.wait_for(lambda: next((t for t in client.markdowns()
                                         if t.startswith("**Simulating to step 100000**")), None), what="the seek's status")
    assert "at step" in line
    cancel = client.wait_for(lambda: (e := client.element("GuiButtonMessage", "Cancel")) and e["props"]["visible"]
                             and e, what="the Cancel button")
    client.set_value(cancel["uuid"], True)
    stopped = client.wait_for(lambda: next((t for t in client.markdowns() if "cancelled" in t), None),
                              what="the seek cancelled")
    assert stopped.startswith("stopped simulating to step 100000 at step ")
    client.wait_for(lambda: not client.element("GuiButtonMessage", "Cancel")["props"]["visible"], what="Cancel hidden")
    assert 1 < dashboard.frame.step < 100_000


def test_slow_calls_say_so_on_the_page_and_when_warp_compiles(tmp_path, capsys):
    from symdex.dashboard.page import PageStatus, SlowCalls
    from symdex.dashboard.training import quiet_server

    server = quiet_server("127.0.0.1", 0, "slow calls")
    viewer = ViserClient(server.get_port())
    status = PageStatus(server)
    cache = tmp_path / "kernels"
    cache.mkdir()
    slow = SlowCalls(status, str(cache), poll_s=0.05)
    try:
        with slow.watching("simulating step 1"):
            time.sleep(0.3)
        assert not status.busy  # quick: nothing shown
        with slow.watching("simulating step 1"):
            said = viewer.wait_for(lambda: next((t for t in viewer.markdowns()
                                                 if t.startswith("**Simulating step 1**")), None), what="the slow call")
            assert said.endswith(" s so far")
            (cache / "wp_symdex_new_module").mkdir()  # what Warp adds as it compiles a module
            compiling = viewer.wait_for(lambda: next((t for t in viewer.markdowns() if "compiling" in t), None),
                                        what="the compile named")
            assert "Warp is compiling kernels, once for this machine (1 new in its cache)" in compiling
        viewer.wait_for(lambda: not status.busy and not any(t.startswith("**Simulating") for t in viewer.markdowns()
                                                            if t), what="the status cleared")
        said = capsys.readouterr().out
        assert said == "symdex: simulating step 1: Warp is compiling kernels (cached for next time)\n"
    finally:
        slow.close()
        viewer.close()
        server.stop()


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


def drawn_instances(client: ViserClient) -> tuple[np.ndarray, np.ndarray]:
    """Every drawn shape instance's position and colour (0-255), all batches together."""
    with client.lock:
        batches = [(np.asarray(n["props"]["batched_positions"], dtype=np.float64).reshape(-1, 3),
                    np.asarray(n["props"]["batched_colors"], dtype=np.float64).reshape(-1, 3))
                   for n in client.scene.values() if n["type"] == "BatchedMeshesMessage"]
    batches = [(p, c) for p, c in batches if len(p) == len(c)]
    return (np.concatenate([p for p, _ in batches] or [np.zeros((0, 3))]),
            np.concatenate([c for _, c in batches] or [np.zeros((0, 3))]))


def on_error_scale(colours: np.ndarray) -> np.ndarray:
    """Where along the mirror-error colour map (0: at the threshold, 3: 1000 times it) each colour
    lies, NaN for a colour off it (a subtask's tint, an untinted body)."""
    from symdex.dashboard.app import ERROR_STOPS

    stops = ERROR_STOPS * 255.0
    where = np.full(len(colours), np.nan)
    for k in range(len(stops) - 1):
        a, b = stops[k], stops[k + 1]
        share = np.clip((colours - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        near = np.linalg.norm(colours - (a + share[:, None] * (b - a)), axis=1) < 3.0
        where[near & np.isnan(where)] = (k + share)[near & np.isnan(where)]
    return where


def diverging_instances(client: ViserClient) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the shape instances drawn in a mirror-error colour, and where on its scale."""
    positions, colours = drawn_instances(client)
    where = on_error_scale(colours)
    return positions[~np.isnan(where)], where[~np.isnan(where)]


def test_error_colours_grade_by_decades_over_the_threshold_and_the_threshold_reads_scientific_notation():
    from symdex.dashboard.app import ERROR_STOPS, error_colours, error_legend, parse_threshold

    colours = error_colours(np.array([1e-3, 1e-2, 3e-2, 1e-1, 1.0, 10.0]), 1e-3)
    np.testing.assert_allclose(colours[[0, 1, 3, 4]], ERROR_STOPS)
    np.testing.assert_allclose(colours[5], ERROR_STOPS[-1])  # past 1000x: the last colour
    assert on_error_scale(colours[2:3] * 255.0)[0] == pytest.approx(1.0 + np.log10(3.0), abs=0.02)
    assert [parse_threshold(text) for text in ("1e-4", "1e-5", " 2.5E-3 ", "0.0001")] == [1e-4, 1e-5, 2.5e-3, 1e-4]
    for text, message in (("-14", "a threshold is a positive number"), ("1e", "'1e' is not a number"),
                          ("0", "a threshold is a positive number")):
        with pytest.raises(ValueError, match=message):
            parse_threshold(text)
    assert "1e-04</span>" in error_legend(1e-4) and "1e-01+</span>" in error_legend(1e-4)


def test_mirror_error_forensics_find_a_planted_asymmetry(tabletop_symmetry):
    sim = Simulation(SimConfig(scene="tabletop", num_worlds=2))
    joint = sim.robots[0].joint_names.index("joint4") + len(sim.robots[0].joint_names)  # left_robot/joint4
    board = Dashboard(PlantedAsymmetry(sim, tabletop_symmetry, at=6, joint=joint), port=0)
    board.start()
    viewer = ViserClient(board.server.get_port())
    try:
        viewer.wait_for(lambda: viewer.element("GuiButtonMessage", "First step above threshold"), what="the GUI")
        choose(viewer, "GuiDropdownMessage", "Measure", "joints [rad]")
        choose(viewer, "GuiTextMessage", "Threshold", "1e-3")
        viewer.wait_for(lambda: board.threshold_value == 1e-3 and board.measure.value == "joints [rad]",
                        what="the threshold")
        # Nothing stored is above it: the live rollout is simulated until a step is.
        press(viewer, "First step above threshold")
        step, joints, bodies = wait_step(viewer, 6)
        assert joints > 1e-2 and bodies > 1e-4
        assert board.frame.mirror.worst_joint == "left_robot/joint4 in g·s0"
        assert board.frame.mirror.worst_body.startswith("left_") and board.frame.mirror.worst_body.endswith(" in g·s0")
        viewer.wait_for(lambda: any("**6**, at left_robot/joint4 in g·s0" in t for t in viewer.markdowns()),
                        what="the first crossing named")
        # The diverging bodies are coloured by how far over the threshold: world g·s0's left arm (drawn
        # at +y) and its partner in s0, graded (not one colour), the worst of them the furthest along.
        highlighted, graded = viewer.wait_for(lambda: (r := diverging_instances(viewer)) and len(r[0]) and r,
                                              what="highlighted bodies")
        assert (highlighted[:, 1] > 0).any() and (highlighted[:, 1] < 0).any()
        assert len(np.unique(np.round(graded, 1))) >= 3, graded
        errors = board.frame.mirror.body_errors
        assert graded.max() == pytest.approx(np.log10(errors.max() / 1e-3), abs=0.05)
        assert graded.min() >= 0.0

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
        viewer.wait_for(lambda: len(diverging_instances(viewer)[0]) == 0, what="no highlighted bodies at step 0")
        press(viewer, "First step above threshold")
        wait_step(viewer, 6)
        assert len(board.timeline) == 7
    finally:
        viewer.close()
        board.close()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed (Debian: apt-get "
                                                               "install -y --no-install-recommends chromium); .ci/run "
                                                               "installs it")
# Ready when the readout and both canvases (the 3-D view and a uPlot chart) are on the page.
PAGE_READY = "document.body.innerText.includes('mirror error') && document.querySelectorAll('canvas').length > 1"


def browser_of(dashboard: Dashboard):
    """The newest client of the dashboard: the browser the test opened last."""
    return max(dashboard.server.get_clients().values(), key=lambda c: c.client_id)


def project(camera, points: np.ndarray) -> np.ndarray:
    """Where ``points`` (n, 3) fall in a browser's 3-D view (pixels from its top left), from the
    camera it reported: OpenCV's convention (x right, y down, z forward), a vertical field of view."""
    rotation = quat_to_matrix(np.roll(np.asarray(camera.wxyz, dtype=np.float64), -1))  # wxyz -> xyzw
    local = (points - np.asarray(camera.position)) @ rotation
    focal = camera.image_height / 2.0 / np.tan(camera.fov / 2.0)
    return np.stack([camera.image_width / 2.0 + focal * local[:, 0] / local[:, 2],
                     camera.image_height / 2.0 + focal * local[:, 1] / local[:, 2]], axis=1)


def click(call, label: str) -> None:
    """A click on the page's button (or button group segment) labelled ``label``."""
    call("Runtime.evaluate", expression=f"[...document.querySelectorAll('button')].find(b => b.innerText.trim() === "
                                        f"{json.dumps(label)}).click()")


def chart_point(call, uuid: str, step: float) -> tuple[float, float]:
    """Where on the page a chart (by element id) plots ``step``, halfway up its plot area."""
    return tuple(evaluate(call, f"""(() => {{ const u = window.__viserTestpoints.uplots[{json.dumps(uuid)}].chart;
        u.root.scrollIntoView(); const r = u.over.getBoundingClientRect();
        return [r.left + u.valToPos({step}, 'x'), r.top + r.height / 2]; }})()"""))


def boundary_share(call, uuid: str, step: int) -> float:
    """The share of a chart's plot-area column at ``step`` (the two pixels a 1 px line at a whole
    pixel's edge covers) drawn in the episode boundary's grey."""
    return evaluate(call, f"""(() => {{ const u = window.__viserTestpoints.uplots[{json.dumps(uuid)}].chart;
        const x = Math.round(u.valToPos({step}, 'x', true));
        const d = u.ctx.getImageData(x - 1, Math.round(u.bbox.top), 2, Math.round(u.bbox.height)).data;
        let grey = 0;
        for (let i = 0; i < d.length; i += 4)
            if (d[i + 3] > 40 && [0, 1, 2].every(c => Math.abs(d[i + c] - 110) <= 12)) grey++;
        return grey / (d.length / 4); }})()""")


def type_into(call, label: str, text: str) -> str:
    """Replace what the text input labelled ``label`` holds with ``text``, keystroke by keystroke as
    typed; returns what the input then shows."""
    find = f"""(() => {{ let row = [...document.querySelectorAll('*')].find(e => e.childElementCount === 0
        && e.textContent.trim() === {json.dumps(label)});
        for (let i = 0; i < 6 && row && !row.querySelector('input'); i++) row = row.parentElement;
        return row.querySelector('input'); }})()"""
    evaluate(call, f"(() => {{ const input = {find}; input.focus(); input.select(); }})()")
    for character in text:
        call("Input.insertText", text=character)
    return evaluate(call, f"{find}.value")


def wait_camera(client, browser, preset: str) -> None:
    """Until the browser reports its camera looking from ``preset``'s direction: the preset's position
    and target are set together, and reach the browser and come back after a click's round trip (a
    fixed second was not always enough on a loaded machine)."""
    want = np.asarray(CAMERA_DIRECTIONS[preset], dtype=np.float64)
    want /= np.linalg.norm(want)

    def facing() -> bool:
        seen = np.asarray(browser.camera.position, dtype=np.float64) - np.asarray(browser.camera.look_at)
        return bool(np.allclose(seen / np.linalg.norm(seen), want, atol=1e-3))

    client.wait_for(facing, what=f"the browser's camera at the {preset} preset")


@pytest.mark.slow  # 29 s on 2 cores; the default run keeps Chromium's playback and chart-grid tests
@needs_chromium
def test_in_headless_chromium_the_panel_covers_no_world_the_keys_step_and_charts_mark_and_seek(dashboard, client,
                                                                                            tmp_path):
    choose(client, "GuiNumberMessage", "Seed", 31)
    wait_step(client, 0)
    drawn = dashboard.frame.body_q[1, :, :3].astype(np.float64) + dashboard.layout.offsets[1]  # g·s0's bodies
    with chromium_page(dashboard.url, str(tmp_path / "profile"), chromium=CHROMIUM, ready_js=PAGE_READY,
                       size=(1280, 800), timeout=300) as call:
        browser = browser_of(dashboard)
        # The panel is docked beside the 3-D view, and every preset frames g·s0 inside what is left:
        # at each of its bodies the page's top element is the 3-D view, not the panel.
        for width, height in ((1280, 800), (1600, 1000)):
            call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
            client.wait_for(lambda: 0 < browser.camera.image_width < width - 300 and browser.camera.image_height
                            == height, what=f"the 3-D view at {width}x{height}")
            for preset in CAMERAS:
                click(call, preset)
                wait_camera(client, browser, preset)
                at = project(browser.camera, drawn)
                assert np.all((at > 10) & (at < [browser.camera.image_width - 10, browser.camera.image_height - 10])), \
                    (width, preset, at)
                tops = evaluate(call, "JSON.stringify(" + json.dumps(at.tolist()) + ".map(([x, y]) => { const e = "
                                "document.elementFromPoint(x, y); return e.tagName + (e.closest('.uplot') ? ' chart' "
                                ": ''); }))")
                assert set(json.loads(tops)) == {"CANVAS"}, (width, preset, tops)
        call("Emulation.setDeviceMetricsOverride", width=1280, height=800, deviceScaleFactor=1, mobile=False)
        click(call, "front")
        wait_camera(client, browser, "front")

        # The arrows step (and no longer turn the camera), Home and End jump, space plays and pauses.
        camera = np.asarray(browser.camera.position).copy()
        for step in (1, 2, 3):
            press_key(call, "ArrowRight")
            wait_step(client, step)
        press_key(call, "ArrowLeft")
        wait_step(client, 2)
        press_key(call, "Home")
        wait_step(client, 0)
        press_key(call, "End")
        wait_step(client, 3)
        np.testing.assert_allclose(browser.camera.position, camera, atol=1e-6)
        press_key(call, " ")
        client.wait_for(lambda: not dashboard.viewer.is_paused(), what="playing")
        press_key(call, " ")
        client.wait_for(lambda: dashboard.viewer.is_paused(), what="paused")
        press_key(call, "Home")
        press_key(call, "ArrowRight")
        shown = wait_step(client, 1)[0]

        # Every chart draws the cursor at the step on show (once the browser has it: a busy page applies
        # the GUI's updates late); a click on a chart seeks to its step there.
        state = client.wait_for(lambda: (s := client.page_state()) and s["step"] == shown and s, what="the cursor")
        drawn = ("(() => { const text = document.getElementById('symdex-page').dataset.state; return "
                 "JSON.parse(text).step === %d && JSON.parse(text).cursor.every(uuid => "
                 "window.__viserTestpoints.uplots[uuid]?.chart.symdexDrawn === text); })()" % shown)
        deadline = time.monotonic() + 30.0
        while not evaluate(call, drawn):
            assert time.monotonic() < deadline, "the browser never drew the cursor"
            time.sleep(0.2)
        for uuid in state["cursor"]:
            x, y = chart_point(call, uuid, shown)
            colour = evaluate(call, f"""(() => {{ const u = window.__viserTestpoints.uplots[{json.dumps(uuid)}].chart;
                const x = Math.round(u.valToPos({shown}, 'x', true));
                return [...u.ctx.getImageData(x - 2, Math.round(u.bbox.top + u.bbox.height / 3), 5, 1).data]; }})()""")
            assert [240, 140, 0, 255] in [colour[i:i + 4] for i in range(0, 20, 4)], (uuid, colour)
        x, y = chart_point(call, state["cursor"][0], 2)
        for kind in ("mousePressed", "mouseReleased"):
            call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)
        wait_step(client, 2)

        # A threshold typed in scientific notation is taken as written (Mantine's number input made
        # 1e-4 into -14 and 1e-5 into 0).
        for text, value in (("1e-4", 1e-4), ("1e-5", 1e-5)):
            assert type_into(call, "Threshold", text) == text
            client.wait_for(lambda: dashboard.threshold_value == value, what=f"the threshold {text}")
            client.wait_for(lambda: any(f"no stored step is above {value:.2e}" in t for t in client.markdowns()),
                            what="no step above it")
        type_into(call, "Threshold", "1e-3")
        client.wait_for(lambda: dashboard.threshold_value == 1e-3, what="the threshold back")


@pytest.mark.slow  # 17 s on 2 cores; the default run keeps Chromium's playback and chart-grid tests
@needs_chromium
def test_in_headless_chromium_frames_export_stamped_while_the_page_stays_live_and_an_export_cancels(
        dashboard, client, tmp_path):
    from PIL import Image

    choose(client, "GuiNumberMessage", "Seed", 4)
    wait_step(client, 0)
    choose(client, "GuiNumberMessage", "Go to step", 2)
    wait_step(client, 2)
    folder = dashboard.output_dir / "frames"
    choose(client, "GuiTextMessage", "Export folder", "frames")
    client.wait_for(lambda: dashboard.export_folder.value == "frames", what="the folder name to arrive")
    # A small page: software WebGL renders a frame in seconds.
    with chromium_page(dashboard.url, str(tmp_path / "profile"), chromium=CHROMIUM, ready_js=PAGE_READY,
                       size=(900, 600), timeout=300) as call:
        # The browser that asks renders the frames: the button is pressed in Chromium, not by the test client.
        time.sleep(3.0)  # the 3-D view settles
        shot = np.asarray(Image.open(io.BytesIO(base64.b64decode(
            call("Page.captureScreenshot", format="png")["data"]))).convert("RGB"))
        # The 3-D view (left of the panel) shows the scene, not a blank canvas: many distinct colours.
        view = shot[:, : shot.shape[1] // 3]
        assert view.std() > 10 and len(np.unique(view.reshape(-1, 3), axis=0)) > 100
        click(call, "Export frames (PNG)")
        # The page stays live: its status counts the frames, and what it is asked meanwhile happens.
        # The status follows the first frame, which software WebGL took over 30 s to render on a
        # machine running three other test sessions.
        client.wait_for(lambda: any(t.startswith("**Exporting frames**: ") for t in client.markdowns()),
                        timeout=120, what="the export's status")
        choose(client, "GuiCheckboxMessage", "World labels", False)
        client.wait_for(lambda: client.scene["/symmetry/label_s0"].get("visible") is False, what="labels hidden")
        choose(client, "GuiCheckboxMessage", "World labels", True)
        client.wait_for(lambda: any(t.startswith("exported 3 frames") for t in client.markdowns()), timeout=120,
                        what="the export")
        assert dashboard.frame.step == 2  # back where it was
        images = [Image.open(folder / f"frame_{step:05d}.png") for step in range(3)]
        assert [image.text["step"] for image in images] == ["0", "1", "2"]
        pixels = [np.asarray(image.convert("RGB")).astype(int) for image in images]
        assert all(p.shape[0] > 300 and p.std() > 10 for p in pixels)
        assert np.abs(pixels[2] - pixels[0]).max() > 0  # the arms moved
        # The stamp: light text on a dark box in the top-left corner.
        corner = pixels[0][8:24, 8:60]
        assert corner.min() < 40 and corner.max() > 200

        # Cancelled after its first frame, an export stops there.
        for step in range(3, 8):
            press(client, "Step")
            wait_step(client, step)
        for image in folder.glob("*.png"):
            image.unlink()
        click(call, "Export frames (PNG)")
        client.wait_for(lambda: (e := client.element("GuiButtonMessage", "Cancel")) and e["props"]["visible"],
                        what="the Cancel button")
        client.wait_for(lambda: any(folder.glob("*.png")), timeout=60, what="a first frame")
        press(client, "Cancel")
        said = client.wait_for(lambda: next((t for t in client.markdowns() if t.startswith("export cancelled")), None),
                               timeout=60, what="the cancel")
        done = int(said.split(" after ")[1].split(" of ")[0])
        assert said.endswith(f"of 8 frames, in `{folder}`") and done < 8
        assert dashboard.frame.step == 7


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
    viewer.wait_for(lambda: viewer.element("GuiButtonMessage", "Save recording"), what="the GUI")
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


def test_the_scripted_solution_plays_in_both_worlds_and_the_reward_chart_clips_its_bonus(box_lift_board):
    from symdex.dashboard.plots import VIEWS

    env, board, viewer = box_lift_board
    actions = viewer.element("GuiDropdownMessage", "Actions")
    assert "scripted" in actions["props"]["options"]
    viewer.set_value(actions["uuid"], "scripted")
    viewer.wait_for(lambda: any(t.startswith("**actions** scripted") for t in viewer.markdowns()), what="scripted")
    wait_step(viewer, 0)
    choose(viewer, "GuiDropdownMessage", "Speed", "as fast as possible")
    choose(viewer, "GuiCheckboxMessage", "Pause", False)
    # Each world plans its own squeeze and lift from its start: the mirror image of the other's.
    end = viewer.wait_for(lambda: next((t for t in viewer.markdowns() if t.startswith("**last episode end**")), None),
                          timeout=240, what="the episode's end")
    choose(viewer, "GuiCheckboxMessage", "Pause", True)
    assert end == "**last episode end** step 54: s0: success at step 54 · g·s0: success at step 54"
    frames = [f for f in board.timeline.frames if f.episode == 0]
    assert max(f.mirror.bodies for f in frames) < 1e-3, max(f.mirror.bodies for f in frames)
    held = frames[-1].body_q[:, env.box.body, :3]  # where each world's box was held at the end
    assert np.all(np.linalg.norm(held - env.task.goal, axis=1) < env.task.goal_tolerance), held
    viewer.wait_for(lambda: viewer.page_state()["episodes"][:1] == [54], what="the episode's end on the charts")

    # The success bonus dwarfs the shaping terms; the clipped view caps it, the log view compresses it.
    def reward_values():
        data = chart(viewer, "reward")["props"]["data"]
        return np.asarray(data[0]), np.stack([np.asarray(column) for column in data[1:]], axis=1)

    viewer.wait_for(lambda: board.viewer.is_paused(), what="the pause")
    choose(viewer, "GuiDropdownMessage", "Chart values", VIEWS[0])  # sent in full once chosen
    steps, raw = viewer.wait_for(lambda: (r := reward_values()) and r[0][-1] == board.timeline.last_step and r,
                                 what="the reward chart")
    for view, expected in ((VIEWS[1], np.clip(raw, *np.percentile(raw, (2, 98)))),
                           (VIEWS[2], np.sign(raw) * np.log10(1 + np.abs(raw) / 0.01))):
        choose(viewer, "GuiDropdownMessage", "Chart values", view)
        viewer.wait_for(lambda: np.allclose(reward_values()[1], expected), what=view)
    assert raw.max() > 3 * np.percentile(raw, 98)
    choose(viewer, "GuiDropdownMessage", "Chart values", VIEWS[0])
    viewer.wait_for(lambda: np.allclose(reward_values()[1], raw), what="the values as logged")


def select(call, label: str, option: str) -> None:
    """Pick ``option`` in the page's dropdown labelled ``label``, as a mouse does."""
    evaluate(call, f"""(() => {{ let row = [...document.querySelectorAll('*')].find(e => e.childElementCount === 0
        && e.textContent.trim() === {json.dumps(label)});
        for (let i = 0; i < 6 && row && !row.querySelector('input'); i++) row = row.parentElement;
        row.querySelector('input').click(); }})()""")
    time.sleep(0.5)
    click_option = (f"(o => o ? (o.click(), 'clicked') : 'none')([...document.querySelectorAll('[role=option]')]"
                    f".find(o => o.innerText.trim() === {json.dumps(option)}))")
    assert evaluate(call, click_option) == "clicked", f"no option {option!r} in {label!r}"


def page_shot(call, step: int):
    """A screenshot once the browser shows ``step`` (a busy page applies what it is sent late)."""
    from PIL import Image

    deadline = time.monotonic() + 60.0
    while evaluate(call, "JSON.parse(document.getElementById('symdex-page').dataset.state).step") != step:
        assert time.monotonic() < deadline, f"the browser never showed step {step}"
        time.sleep(0.2)
    time.sleep(2.0)  # the 3-D view's poses come after the page's state
    return Image.open(io.BytesIO(base64.b64decode(call("Page.captureScreenshot", format="png")["data"])))


@needs_chromium
def test_in_headless_chromium_box_lift_plays_its_scripted_solution_to_success_in_both_worlds(box_lift_board, tmp_path):
    env, board, viewer = box_lift_board
    choose(viewer, "GuiDropdownMessage", "Speed", "as fast as possible")
    # A small page: software WebGL draws the two worlds' every step.
    with chromium_page(board.url, str(tmp_path / "profile"), chromium=CHROMIUM, ready_js=PAGE_READY,
                       size=(960, 600), timeout=300) as call:
        select(call, "Actions", "scripted")
        viewer.wait_for(lambda: board.source.action_mode == "scripted", what="scripted")
        choose(viewer, "GuiNumberMessage", "Seed", 3)  # a fresh episode, whichever mode the board was in
        wait_step(viewer, 0)
        start = page_shot(call, 0)
        press_key(call, " ")
        end = viewer.wait_for(lambda: next((t for t in viewer.markdowns() if t.startswith("**last episode end**")),
                                           None), timeout=240, what="the episode's end")
        press_key(call, " ")
        assert end == "**last episode end** step 54: s0: success at step 54 · g·s0: success at step 54"
        viewer.wait_for(lambda: board.viewer.is_paused(), what="paused")
        choose(viewer, "GuiNumberMessage", "Go to step", 54)  # the worlds as they ended, boxes held at the goal
        wait_step(viewer, 54)
        lifted = page_shot(call, 54)
        # Every rollout chart spans the timeline (some charts' data start at step 54, where all their
        # series first have a value) and marks the episode's end with a dashed grey line.
        choose(viewer, "GuiNumberMessage", "Go to step", 30)
        wait_step(viewer, 30)
        state = viewer.wait_for(lambda: (s := viewer.page_state()) and s["step"] == 30 and s, what="the cursor at 30")
        assert state["episodes"][:1] == [54] and state["cursor"]
        deadline = time.monotonic() + 30.0
        # The line's dashes (4 on, 3 off) cover 4/7 of one of the sampled column's two pixels, 0.29 of
        # it, less where a series crosses (0.21-0.29 seen); no line at a step without a boundary.
        for uuid in state["cursor"]:
            while (share := (boundary_share(call, uuid, 54), boundary_share(call, uuid, 45)))[0] < 0.15:
                assert time.monotonic() < deadline, (uuid, share)  # a busy page draws late
                time.sleep(0.2)
            assert share[1] < 0.05, (uuid, share)
    # The page drew the run: in the 3-D view (left of the panel) the arms and boxes moved.
    view = slice(0, 960 - 430)
    before, after = (np.asarray(image.convert("RGB"))[:, view].astype(int) for image in (start, lifted))
    changed = (np.abs(after - before).max(axis=2) > 30).mean()
    assert after.std() > 10 and changed > 0.005, changed


@needs_chromium
def test_in_headless_chromium_a_runs_charts_are_a_grid(tmp_path):
    from symdex.dashboard.training import RunWatcher, ScalarBoard, board_page, quiet_server

    server = quiet_server("127.0.0.1", 0, "runs")
    board = ScalarBoard(server.gui, title="Training runs", page=board_page(server, "SYMDEX · training runs: box_lift"))
    RunWatcher(board, ["policies/box_lift"]).read()  # the shipped policy's run: 63 tags
    try:
        with chromium_page(f"http://127.0.0.1:{server.get_port()}", str(tmp_path / "profile"), chromium=CHROMIUM,
                           ready_js="document.querySelectorAll('.uplot').length >= 62", size=(1600, 1000),
                           timeout=240) as call:
            measure = ("JSON.stringify([...document.querySelectorAll('.uplot')].map(e => { "
                       "const r = e.getBoundingClientRect(); return [r.left, r.top, r.bottom]; }))")
            deadline = time.monotonic() + 60.0
            while True:  # the charts were made a column wide: the grid narrows them, and they resize
                rects = json.loads(evaluate(call, measure))
                if max(bottom - top for _, top, bottom in rects) < 400 or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert evaluate(call, "document.title") == "SYMDEX · training runs: box_lift"
        lefts = {round(left) for left, _, _ in rects}
        height = max(bottom for _, _, bottom in rects) - min(top for _, top, _ in rects)
        # 62 charts (the env's copy of the stage left out), four abreast: about a fifth of the 18,900 px
        # one column of 60 took.
        assert len(rects) == 62 and len(lefts) >= 4, (len(rects), lefts)
        assert height < 6000, height
    finally:
        server.stop()
