"""Run folders: a new one per run, resuming in a run's own folder, damaged checkpoints passed over."""

import os
import time

import pytest

from symdex.learning.checkpoint import CheckpointError, write_checksummed
from symdex.preflight import UsageError
from symdex.runs import STARTED, Run, choose_run, newest_checkpoint, runs_newest_first


def checkpoint(path, iteration):
    write_checksummed(str(path), {"iteration": iteration})


def run_with_checkpoints(folder, *iterations):
    (folder / "checkpoints").mkdir(parents=True)
    for iteration in iterations:
        checkpoint(folder / "checkpoints" / f"model_{iteration}.pt", iteration)
    return folder


def test_each_new_run_gets_its_own_time_stamped_folder(tmp_path, monkeypatch):
    experiment = tmp_path / "runs" / "tiny"
    planned = choose_run(experiment, None, None)
    assert planned.new_folder and planned.checkpoint is None and planned.folder.parent == experiment
    assert time.strptime(planned.folder.name, STARTED) and not experiment.exists()  # made when the run starts
    monkeypatch.setattr(time, "strftime", lambda format: "2025-01-01_10-00-00")  # three runs in one second
    made = [choose_run(experiment, None, None).create() for _ in range(3)]
    assert [folder.name for folder in made] == ["2025-01-01_10-00-00", "2025-01-01_10-00-00-2",
                                                "2025-01-01_10-00-00-3"]
    (experiment / "notes").mkdir()  # a folder not named by a start time is no run
    assert runs_newest_first(experiment) == made[::-1]
    late, early = choose_run(experiment, None, None), choose_run(experiment, None, None)
    assert late.create() == experiment / "2025-01-01_10-00-00-4"
    with pytest.raises(UsageError, match="was taken by a run started at the same time"):
        early.create()  # chosen before the other made it: never the other's folder


def test_resume_auto_takes_the_newest_runs_newest_intact_checkpoint(tmp_path):
    experiment = tmp_path / "tiny"
    run_with_checkpoints(experiment / "2025-01-01_10-00-00", 1, 2, 30)
    newest = run_with_checkpoints(experiment / "2025-01-02_09-00-00", 1, 2, 10)
    chosen = choose_run(experiment, None, "auto")
    assert (chosen.folder, chosen.checkpoint.name, chosen.state["iteration"], chosen.notes) == (
        newest, "model_10.pt", 10, ())
    (newest / "checkpoints" / "model_10.pt").write_bytes(b"half written")
    cut = (newest / "checkpoints" / "model_2.pt").read_bytes()[:-5]
    (newest / "checkpoints" / "model_2.pt").write_bytes(cut)
    chosen = choose_run(experiment, None, "auto")
    assert (chosen.folder, chosen.checkpoint.name, len(chosen.notes)) == (newest, "model_1.pt", 2)
    assert chosen.notes[0].startswith("passing over a damaged checkpoint: ") and "model_10.pt" in chosen.notes[0]
    assert "bad header" in chosen.notes[0] and "model_2.pt is corrupt: checksum mismatch" in chosen.notes[1]
    # The same in the folder --log-dir names.
    assert choose_run(experiment, str(newest), "auto").checkpoint.name == "model_1.pt"
    (newest / "checkpoints" / "model_1.pt").write_bytes(b"")
    with pytest.raises(UsageError, match=r"no checkpoint in .*2025-01-02_09-00-00/checkpoints is intact \(.*"
                                         r"model_10.pt is not a SYMDEX checkpoint \(bad header\), and 2 older ones\)"):
        choose_run(experiment, None, "auto")


def test_resume_auto_starts_a_new_run_where_there_is_none(tmp_path):
    started = choose_run(tmp_path / "tiny", None, "auto")
    assert started.new_folder and started.checkpoint is None and "no run in" in started.notes[0]
    crashed = tmp_path / "tiny" / "2025-01-01_10-00-00"
    crashed.mkdir(parents=True)  # stopped before its first checkpoint
    assert choose_run(tmp_path / "tiny", None, "auto").folder != crashed
    given = choose_run(tmp_path / "tiny", str(tmp_path / "mine"), "auto")
    assert (given.folder, given.new_folder, given.checkpoint) == (tmp_path / "mine", False, None)


def test_a_checkpoint_continues_in_its_own_runs_folder_from_its_newest_only(tmp_path):
    run = run_with_checkpoints(tmp_path / "tiny" / "2025-01-01_10-00-00", 5, 10)
    chosen = choose_run(tmp_path / "tiny", None, str(run / "checkpoints" / "model_10.pt"))
    assert (chosen.folder, chosen.new_folder, chosen.state["iteration"]) == (run, False, 10)
    with pytest.raises(UsageError, match=r"model_5.pt is not its run's newest checkpoint \(model_10.pt is\)"):
        choose_run(tmp_path / "tiny", None, str(run / "checkpoints" / "model_5.pt"))
    elsewhere = choose_run(tmp_path / "tiny", str(tmp_path / "branch"), str(run / "checkpoints" / "model_5.pt"))
    assert (elsewhere.folder, elsewhere.state["iteration"]) == (tmp_path / "branch", 5)
    loose = tmp_path / "loose.pt"
    checkpoint(loose, 3)
    assert choose_run(tmp_path / "tiny", None, str(loose)).new_folder  # a checkpoint of no run: a new folder
    with pytest.raises(UsageError, match=r"holds another run \(model_10.pt\): continuing .*loose.pt there would mix"):
        choose_run(tmp_path / "tiny", str(run), str(loose))
    with pytest.raises(UsageError, match=r"already holds a run \(model_10.pt\): --resume auto continues it"):
        choose_run(tmp_path / "tiny", str(run), None)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        choose_run(tmp_path / "tiny", None, str(tmp_path / "missing.pt"))


def test_newest_checkpoint_goes_by_iteration_not_by_name_or_time(tmp_path):
    run = run_with_checkpoints(tmp_path / "run", 9, 10, 100)
    os.utime(run / "checkpoints" / "model_9.pt", (2e9, 2e9))
    (run / "checkpoints" / "model_final.pt").write_bytes(b"")
    assert newest_checkpoint(run / "checkpoints").name == "model_100.pt"
    assert newest_checkpoint(tmp_path / "nowhere") is None
    assert Run(tmp_path / "exact", new_folder=False).create() == tmp_path / "exact"
