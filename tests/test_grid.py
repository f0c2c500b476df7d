"""The Fig. 4 grid (symdex.grid): its runs' states read from their folders, its schedule within a
wall-clock budget, the tars that carry runs between GPU calls; the closing evaluation the train CLI
logs; and symdex.compare's table of final success and env-steps to 0.8."""

import csv
import json
import os
import sys
import tarfile
import textwrap
import time

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from symdex import compare, grid
from symdex.experiment import StopRequest
from symdex.learning.runner import TensorBoardLogWriter
from symdex.train import main
from tiny_train import write_tiny_config

ENV_STEPS_PER_ITERATION = 2 * 4  # the tiny config: 2 worlds x 4 steps


def write_run(folder, task, algo, iterations, evaluations=None, checkpoints=()):
    """A run folder as symdex.train leaves it: run.json, events (env-steps at every iteration,
    evaluations {iteration: (original, mirrored)}), empty checkpoint files (their names are what the
    grid reads)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "run.json").write_text(json.dumps({"task": task, "algo": algo, "seed": 0}))
    writer = TensorBoardLogWriter(str(folder / "tensorboard"))
    for iteration in range(1, iterations + 1):
        writer.add_scalar("perf/env_steps", float(iteration * ENV_STEPS_PER_ITERATION), iteration)
    for iteration, (original, mirrored) in (evaluations or {}).items():
        writer.add_scalar("eval/success_original", original, iteration)
        writer.add_scalar("eval/success_mirrored", mirrored, iteration)
    writer.stop()
    (folder / "checkpoints").mkdir(exist_ok=True)
    for iteration in checkpoints:
        (folder / "checkpoints" / f"model_{iteration}.pt").write_bytes(b"checkpoint %d" % iteration)


@pytest.fixture
def fake_grid(tmp_path):
    """A grid of box-lift x (symdex, e-ppo) x seeds 0-1 at 30 env-steps (4 tiny iterations), one run
    in each state."""
    config = write_tiny_config(tmp_path)
    root = tmp_path / "fig4"
    args = ["--root", str(root), "--config", str(config), "--tasks", "box_lift", "--algos", "symdex", "e-ppo",
            "--seeds", "0", "1", "--env-steps", "30"]
    runs = {run.name: run for run in grid.plan(root, ["box_lift"], ["symdex", "e-ppo"], [0, 1], 30, str(config), [])}
    write_run(root / "box_lift/e-ppo/seed0", "box_lift", "e-ppo", 3, checkpoints=(1, 3))
    write_run(root / "box_lift/symdex/seed1", "box_lift", "symdex", 4, {2: (0.5, 0.25), 4: (1.0, 0.75)})
    write_run(root / "box_lift/e-ppo/seed1", "box_lift", "e-ppo", 4, checkpoints=(4,))  # no closing evaluation yet
    return root, runs, args


def test_the_grid_lists_each_run_as_missing_unfinished_or_finished(fake_grid, capsys):
    root, runs, args = fake_grid
    assert {run.target for run in runs.values()} == {4}  # ceil(30 / 8) iterations
    status = {name: grid.read_status(run) for name, run in runs.items()}
    assert {name: (s.state, s.checkpoint) for name, s in status.items()} == {
        "box_lift/symdex/seed0": ("missing", None), "box_lift/e-ppo/seed0": ("unfinished", 3),
        "box_lift/symdex/seed1": ("finished", None), "box_lift/e-ppo/seed1": ("unfinished", 4)}
    assert status["box_lift/symdex/seed1"].success == (1.0, 0.75)
    # The unfinished first (their checkpoints came with the call), then the missing, in the grid's order.
    assert [s.run.name for s in grid.order(list(status.values()))] == [
        "box_lift/e-ppo/seed0", "box_lift/e-ppo/seed1", "box_lift/symdex/seed0"]
    grid.main([*args, "--list"])
    out = capsys.readouterr().out
    assert "box_lift: 4 iterations" in out
    assert "1 finished, 2 unfinished, 1 missing; 0.0 M env-steps left" in out  # (4-3) x 8 + 4 x 8 = 40
    assert sum(s.remaining_env_steps for s in status.values()) == 40
    assert "original 1.000, mirrored 0.750" in out


def test_the_grid_refuses_bad_input_in_one_line(fake_grid, capsys):
    root, runs, args = fake_grid
    (root / "box_lift/symdex/seed0").mkdir(parents=True)
    (root / "box_lift/symdex/seed0/run.json").write_text(json.dumps({"task": "box_lift", "algo": "ippo"}))
    with pytest.raises(SystemExit, match="holds a run of box_lift with ippo, not box_lift/symdex/seed0"):
        grid.main([*args, "--list"])
    for bad, message in ((["--env-steps", "lots"], "expected a number of env-steps"),
                         (["--seeds", "0", "0"], "--seeds must be distinct"),
                         ([], "--time-budget SECONDS is needed to train")):
        with pytest.raises(SystemExit):
            grid.main([*args, *bad])
        assert message in capsys.readouterr().err
    assert grid.parse_env_steps("42M") == 42_000_000 and grid.parse_env_steps("4.2e7") == 42_000_000


FAKE_TRAIN = textwrap.dedent("""
    import signal, sys, time
    folder, behaviour = sys.argv[1], sys.argv[2]
    def on_term(signum, frame):
        open(folder + "/terminated", "w").close()
        sys.exit(0)
    signal.signal(signal.SIGTERM, signal.SIG_IGN if behaviour == "ignores" else on_term)
    print("symdex: fake run", behaviour, flush=True)
    print("overflow - please increase nconmax", flush=True)
    if behaviour == "fails":
        sys.exit(3)
    if behaviour == "quick":
        sys.exit(0)
    while True:
        time.sleep(0.05)
""")


def fake_statuses(root, behaviours):
    return [grid.Status(grid.Run("box_lift", behaviour, 0, root / behaviour, 4, 8), "missing", None, 0, None)
            for behaviour in behaviours]


def fake_command(run, device):
    return [sys.executable, "-c", FAKE_TRAIN, str(run.folder), run.algo]


def test_the_grid_trains_in_turn_and_stops_its_runs_before_the_budget_ends(tmp_path):
    """A run that ends frees the card for the next; SIGTERM goes out stop_margin before the end; no
    run starts with less than min_start to go before then."""
    start = time.monotonic()
    started, failed = grid.run_grid(fake_statuses(tmp_path, ["quick", "until_term", "later"]), [None],
                                    budget_s=10.0, min_start_s=3.0, stop_margin_s=4.0, command_for=fake_command,
                                    cwd=tmp_path)
    elapsed = time.monotonic() - start
    assert [run.algo for run in started] == ["quick", "until_term"] and failed == []
    assert (tmp_path / "until_term" / "terminated").is_file() and not (tmp_path / "later").exists()
    assert 6.0 <= elapsed < 9.0, elapsed
    log = (tmp_path / "until_term" / "train.log").read_text()
    assert "symdex: fake run until_term" in log and "overflow" not in log


def test_a_failed_run_is_reported_and_one_that_ignores_sigterm_is_killed_at_the_end(tmp_path, capsys):
    """Killed at the end is not failed: a run still saving or exporting after its SIGTERM has its checkpoint."""
    start = time.monotonic()
    started, failed = grid.run_grid(fake_statuses(tmp_path, ["fails", "ignores"]), [None], budget_s=5.0,
                                    min_start_s=0.5, stop_margin_s=2.5, command_for=fake_command, cwd=tmp_path)
    assert [run.algo for run in started] == ["fails", "ignores"] and [run.algo for run in failed] == ["fails"]
    assert 5.0 <= time.monotonic() - start < 7.0
    assert not (tmp_path / "ignores" / "terminated").exists()
    out = capsys.readouterr().out
    assert "box_lift/fails/seed0 FAILED" in out and "box_lift/ignores/seed0 killed at the budget's end" in out


def test_two_devices_train_two_runs_at_once(tmp_path):
    statuses = fake_statuses(tmp_path, ["until_term", "until_term2"])
    seen = []
    started, failed = grid.run_grid(statuses, ["cuda:0", "cuda:1"], budget_s=4.0, min_start_s=0.5,
                                    stop_margin_s=2.0, command_for=lambda run, device: seen.append(device) or
                                    fake_command(run, device)[:-1] + ["until_term"], cwd=tmp_path)
    assert seen == ["cuda:0", "cuda:1"] and len(started) == 2 and failed == []
    assert all((tmp_path / name / "terminated").is_file() for name in ("until_term", "until_term2"))


def test_the_tars_carry_what_the_next_call_needs_and_no_more(fake_grid, tmp_path):
    root, runs, args = fake_grid
    unfinished, finished = runs["box_lift/e-ppo/seed0"], runs["box_lift/symdex/seed1"]
    carried_in = next((unfinished.folder / "tensorboard").glob("events.*"))
    os.utime(carried_in, (time.time() - 3600,) * 2)  # came with the call
    since = time.time()
    writer = TensorBoardLogWriter(str(unfinished.folder / "tensorboard"))  # what this call's process wrote
    writer.add_scalar("perf/env_steps", 32.0, 4)
    writer.stop()
    (unfinished.folder / "train.log").write_text("iter 4\n")
    out = tmp_path / "out"
    grid.pack([unfinished, finished], root, out, since)
    with tarfile.open(out / "box_lift-e-ppo-seed0.tar") as tar:
        names = set(tar.getnames())
    new_events = next(p for p in (unfinished.folder / "tensorboard").glob("events.*") if p != carried_in)
    assert names == {f"box_lift/e-ppo/seed0/{name}" for name in (
        "run.json", "train.log", "checkpoints/model_3.pt", f"tensorboard/{new_events.name}")}
    with tarfile.open(out / "box_lift-symdex-seed1.tar") as tar:
        assert not [name for name in tar.getnames() if "checkpoints" in name]

    # Filed back into the grid: the unfinished run keeps its newest checkpoint alone, the finished none.
    (finished.folder / "checkpoints" / "model_2.pt").write_bytes(b"left from an earlier call")
    grid.main([*args, "--unpack", str(out)])
    assert sorted(p.name for p in (unfinished.folder / "checkpoints").iterdir()) == ["model_3.pt"]
    assert not list((finished.folder / "checkpoints").iterdir())
    assert grid.read_status(unfinished).logged == 4 and grid.read_status(finished).state == "finished"

    other = tmp_path / "foreign"
    other.mkdir()
    with tarfile.open(other / "x.tar", "w") as tar:
        tar.add(root / "box_lift/e-ppo/seed0/run.json", arcname="elsewhere/run.json")
    with pytest.raises(SystemExit, match="does not hold one run of this grid"):
        grid.main([*args, "--unpack", str(other)])


def test_published_events_keep_what_the_figure_needs_from_every_call(fake_grid, tmp_path):
    root, runs, args = fake_grid
    finished = runs["box_lift/symdex/seed1"]
    writer = TensorBoardLogWriter(str(finished.folder / "tensorboard"))  # a later call's file
    writer.add_scalar("eval/success_original", 0.5, 4)  # replaces the first call's 1.0 at iteration 4
    writer.add_scalar("loss/side_a/surrogate", 1.0, 4)
    writer.stop()
    published = tmp_path / "docs_fig4"
    grid.main([*args, "--publish", str(published)])
    grid.main([*args, "--publish", str(published)])  # again: replaces, never adds
    folder = published / "box_lift/symdex/seed1"
    assert json.loads((folder / "run.json").read_text())["algo"] == "symdex"
    assert len(list((folder / "tensorboard").iterdir())) == 1
    scalars = compare.read_scalars(folder / "tensorboard")
    assert set(scalars) == {"perf/env_steps", "eval/success_original", "eval/success_mirrored"}
    assert scalars["eval/success_original"] == {2: 0.5, 4: 0.5} and len(scalars["perf/env_steps"]) == 4
    assert not (published / "box_lift/symdex/seed0").exists()  # missing: nothing to publish


def test_compare_tables_final_success_and_env_steps_to_threshold(tmp_path, capsys):
    """Synthetic events: the final success (each seed's last evaluation, mean of original and
    mirrored) averaged over seeds, its population std, and the env-steps to the threshold per seed
    and on the mean curve, all computed by hand. Rates and threshold are exact in binary (events
    hold float32), so that a seed exactly at the threshold tells >= from >."""
    def run(name, algo, evals):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "run.json").write_text(json.dumps({"task": "box_lift", "algo": algo, "seed": 0}))
        writer = TensorBoardLogWriter(str(folder / "tensorboard"))
        for iteration, (original, mirrored) in evals.items():
            writer.add_scalar("perf/env_steps", 100.0 * iteration, iteration)
            writer.add_scalar("eval/success_original", original, iteration)
            writer.add_scalar("eval/success_mirrored", mirrored, iteration)
        writer.stop()

    run("s0", "symdex", {10: (0.5, 0.5), 20: (0.75, 1.0), 30: (1.0, 1.0)})  # 0.5, 0.875, 1.0
    run("s1", "symdex", {10: (0.25, 0.25), 20: (0.5, 0.75), 30: (0.75, 0.75)})  # 0.25, 0.625, 0.75
    run("s2", "symdex", {10: (0.0, 0.0), 20: (0.125, 0.125), 30: (0.25, 0.5)})  # 0.0, 0.125, 0.375
    run("e0", "e-ppo", {10: (0.75, 0.75), 20: (0.875, 0.875)})  # 0.75, 0.875
    run("e1", "e-ppo", {10: (0.5, 0.75), 20: (1.0, 1.0)})  # 0.625, 1.0
    compare.main([str(tmp_path), "--out", str(tmp_path / "fig" / "fig4.png"), "--threshold", "0.75"])
    table = {row["algo"]: row for row in csv.DictReader((tmp_path / "fig" / "fig4_table.csv").open())}
    symdex, eppo = table["symdex"], table["e-ppo"]
    assert list(table) == ["symdex", "e-ppo"]  # the registry's order
    assert symdex["seeds"] == "3" and symdex["final_env_steps_min"] == symdex["final_env_steps_max"] == "3000"
    finals = [1.0, 0.75, 0.375]
    mean = sum(finals) / 3
    assert float(symdex["final_success_mean"]) == pytest.approx(mean)
    assert float(symdex["final_success_std"]) == pytest.approx((sum((x - mean) ** 2 for x in finals) / 3) ** 0.5)
    assert symdex["seeds_reaching_threshold"] == "2" and float(symdex["env_steps_to_threshold_mean"]) == 2500
    assert symdex["env_steps_to_threshold_per_seed"] == "2000;3000;"
    assert symdex["mean_curve_env_steps_to_threshold"] == ""  # 0.25, 0.542, 0.708: never 0.75
    assert float(eppo["final_success_mean"]) == pytest.approx(0.9375) and float(eppo["final_success_std"]) == \
        pytest.approx(0.0625)
    assert eppo["env_steps_to_threshold_per_seed"] == "1000;2000" and float(eppo["env_steps_to_threshold_mean"]) == 1500
    assert eppo["mean_curve_env_steps_to_threshold"] == "2000"  # 0.6875, then 0.9375
    curves = list(csv.DictReader((tmp_path / "fig" / "fig4.csv").open()))
    assert [float(row["success_mean"]) for row in curves if row["algo"] == "symdex"] == pytest.approx(
        [0.25, 1.625 / 3, 2.125 / 3])
    assert (tmp_path / "fig" / "fig4.png").read_bytes()[:4] == b"\x89PNG"
    assert "2/3 seeds reached 0.75, at 2,500 (mean of 2)" in capsys.readouterr().out


def test_compare_takes_a_later_event_file_over_an_earlier_one_whatever_their_mtimes(tmp_path):
    folder = tmp_path / "tensorboard"
    for stamp, value in ((1000, 0.25), (2000, 0.75)):
        writer = TensorBoardLogWriter(str(tmp_path / f"w{stamp}"))
        writer.add_scalar("eval/success_original", value, 5)
        writer.stop()
        folder.mkdir(exist_ok=True)
        next((tmp_path / f"w{stamp}").glob("events.*")).rename(folder / f"events.out.tfevents.{stamp}.host.1.0")
    os.utime(folder / "events.out.tfevents.1000.host.1.0", (time.time() + 60,) * 2)  # copied last
    assert compare.read_scalars(folder)["eval/success_original"] == {5: 0.75}


def eval_events(run, tag="eval/success_original"):
    events = EventAccumulator(str(next((run / "tensorboard").glob("events.*"))), size_guidance={"scalars": 0})
    events.Reload()
    return [e.step for e in events.Scalars(tag)] if tag in events.Tags()["scalars"] else []


def test_a_run_that_never_evaluates_while_learning_logs_its_closing_evaluation(tmp_path, capsys):
    """As the default config (eval_interval 0): the evaluation it ends with is logged at its last
    iteration, and symdex.compare draws and tables it."""
    config = write_tiny_config(tmp_path, max_iterations=2, eval_interval=0, num_envs=8)  # both kinds of start
    run = tmp_path / "default"
    main(["--config", str(config), "--log-dir", str(run)])
    assert eval_events(run, "eval/success") == [2] and eval_events(run) == eval_events(run, "eval/success_mirrored")
    compare.main([str(run), "--out", str(tmp_path / "c.png")])
    (row,) = csv.DictReader((tmp_path / "c_table.csv").open())
    assert (row["algo"], row["seeds"], row["final_env_steps_min"]) == ("symdex", "1", str(2 * 8 * 4))


def test_the_closing_evaluation_is_logged_once_and_not_by_a_run_stopped_early(tmp_path, monkeypatch):
    evaluating = write_tiny_config(tmp_path, max_iterations=2, eval_interval=1)
    run = tmp_path / "periodic"
    main(["--config", str(evaluating), "--log-dir", str(run)])
    assert eval_events(run, "eval/success") == [1, 2]  # the periodic evaluation at 2 stands for the closing one

    def stop_after_one(self, iteration, metrics):
        if iteration == 1:
            raise StopRequest.Stop

    stopped = tmp_path / "stopped"
    with monkeypatch.context() as patch:  # as SIGTERM after iteration 1
        patch.setattr(StopRequest, "__call__", stop_after_one)
        main(["--config", str(write_tiny_config(tmp_path, max_iterations=2)), "--log-dir", str(stopped)])
    assert eval_events(stopped) == [] and (stopped / "checkpoints" / "model_1.pt").is_file()
    main(["--config", str(tmp_path / "tiny.toml"), "--log-dir", str(stopped), "--resume", "auto"])
    steps = []
    for path in (stopped / "tensorboard").glob("events.*"):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        if "eval/success" in events.Tags()["scalars"]:
            steps += [e.step for e in events.Scalars("eval/success")]
    assert steps == [2]
