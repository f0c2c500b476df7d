"""Teacher-student distillation: subtask teachers' rollouts on disk, one global student fitted to them.

The teachers act as they were trained (subtask ``k``'s actor on its observation, written into the
slice of the arm that holds ``k``), in worlds that start from every group element, so the dataset
holds every assignment. What is stored per step is what the student needs: its global observation
(no privileged terms, see ``symdex.tasks.global_view``), the teachers' Gaussian (mean clipped to
the env's action clip, std) over all arms, and the done flag that ends action chunks.

Distillation runs on the training runner (``symdex.learning.runner``) as the learner of one stream,
``StudentLearner``, over the env as the student sees it (``symdex.learning.adapters.StudentStream``).
The run is a schedule of iterations, each one unit of work: collect one shard (``steps_per_shard``
steps of every world), or train one epoch over all shards so far (no env steps). DAgger rounds (off
by default) append shards of the student's own rollouts, labelled by the teachers, then train more.
The runner evaluates the student every ``eval_interval`` epochs, logs, and checkpoints; a
checkpoint after any iteration holds the student, optimiser, action plans, env state, RNG states
and the number of shards, so a resumed run repeats an unbroken one exactly (shards written after
the checkpoint are dropped and collected again, identically).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict

from ..config import Checked, NonNegativeInt, PositiveFloat, PositiveInt
from .adapters import STUDENT_STREAM
from .checkpoint import CheckpointError, read_checkpoint, write_checksummed
from .curriculum import CurriculumConfig
from .learner import Episodes, Iteration
from .runner import LearnerFactory, RunnerConfig, scatter_subtask_actions
from .students import STUDENTS, DiffusionConfig, build_student
from .vec_env import SubtaskSpec, SymmetricVecEnv

# What a distillation checkpoint was before distillation ran on the training runner.
OLD_CHECKPOINT_FORMAT = "symdex-distill-v1"


@dataclass(frozen=True)
class DistillConfig(Checked):
    """A distillation run. Defaults distil box-lift's teacher on 16 CPU worlds in minutes; the paper
    gives no dataset size, network or loss (tasks.md section 8)."""

    student: Literal["gaussian", "equi-gaussian", "equi-diffusion"] = "equi-gaussian"
    hidden_dims: tuple[PositiveInt, ...] = (256, 256, 256)
    activation: str = "elu"
    steps_per_shard: PositiveInt = 100  # one episode of every world per shard
    collect_shards: PositiveInt = 8
    # What the teacher executes while collecting: "sample" draws from its Gaussian (the states around
    # its path that a student's errors lead to, DART's remedy for covariate shift, at no extra cost),
    # "mean" its deterministic action. The label is always its mean and std.
    executed: Literal["sample", "mean"] = "sample"
    epochs: PositiveInt = 30
    batch_size: PositiveInt = 512
    learning_rate: PositiveFloat = 1e-3
    max_grad_norm: PositiveFloat = 1.0
    shuffle_shards: PositiveInt = 8  # shards mixed in memory when shuffling (the rest stays on disk)
    # DAgger: rounds of student rollouts relabelled by the teacher. Off by default: the paper's
    # students learn from a fixed teacher dataset, and the teacher's sampled actions already cover
    # the states next to its path; a round costs a rollout and retraining.
    dagger_rounds: NonNegativeInt = 0
    dagger_shards: PositiveInt = 2
    dagger_epochs: NonNegativeInt = 10
    eval_interval: NonNegativeInt = 10  # epochs; 0: only at the end
    save_interval: NonNegativeInt = 10  # iterations; 0: only at the end
    seed: int = 0
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        if self.student not in STUDENTS:
            raise ValueError(f"unknown student {self.student!r}; choose from {list(STUDENTS)}")

    def schedule(self) -> list[str]:
        """The iterations' units: "collect" (teacher), "dagger" (student, relabelled) or "train"."""
        units = ["collect"] * self.collect_shards + ["train"] * self.epochs
        for _ in range(self.dagger_rounds):
            units += ["dagger"] * self.dagger_shards + ["train"] * self.dagger_epochs
        return units


class Teacher:
    """The subtask actors as one joint policy: (mean, std) over all arms for the env's assignment."""

    def __init__(self, actors: Mapping[str, torch.nn.Module], num_agents: int) -> None:
        self.actors = dict(actors)
        self.num_agents = num_agents

    @torch.no_grad()
    def __call__(self, obs: TensorDict, subtask_agent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dists = [actor.distribution(obs[name]["policy"]) for name, actor in self.actors.items()]
        mean = scatter_subtask_actions([d.mean for d in dists], subtask_agent, self.num_agents)
        std = scatter_subtask_actions([d.stddev for d in dists], subtask_agent, self.num_agents)
        return mean, std


class RolloutDataset:
    """Shards of teacher-labelled rollouts in ``folder``, listed in ``manifest.json``.

    A shard is one checksummed file of (T, N, ...) tensors: ``obs``, ``mean``, ``std``, ``done``.
    ``batches`` streams them: ``shuffle_shards`` shards at a time are loaded, mixed and cut into
    minibatches, so memory holds a few shards whatever the dataset's size.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        manifest = self.folder / "manifest.json"
        self.shards: list[dict[str, Any]] = read_manifest(manifest) if manifest.exists() else []

    @property
    def num_samples(self) -> int:
        return sum(s["steps"] * s["worlds"] for s in self.shards)

    def append(self, obs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, done: torch.Tensor,
               info: Mapping[str, Any]) -> None:
        name = shard_name(len(self.shards))
        write_checksummed(str(self.folder / name), {"obs": obs.cpu(), "mean": mean.cpu(), "std": std.cpu(),
                                                    "done": done.cpu()})
        self.shards.append({"file": name, "steps": obs.shape[0], "worlds": obs.shape[1], **info})
        self._write_manifest()

    def truncate(self, count: int) -> None:
        """Keep the first ``count`` shards (those a checkpoint was saved with)."""
        if count > len(self.shards):
            raise CheckpointError(f"{self.folder}: the checkpoint was saved with {count} shards, the dataset "
                                  f"has {len(self.shards)}")
        for shard in self.shards[count:]:
            (self.folder / shard["file"]).unlink(missing_ok=True)
        self.shards = self.shards[:count]
        self._write_manifest()

    def _write_manifest(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / ".manifest.json.tmp"
        tmp.write_text(json.dumps({"shards": self.shards}, indent=1))
        os.replace(tmp, self.folder / "manifest.json")

    def load(self, index: int) -> dict[str, torch.Tensor]:
        return read_checkpoint(str(self.folder / self.shards[index]["file"]))

    def samples(self, index: int, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shard ``index`` as (obs (M, D), mean and std chunks (M, horizon, A)): each sample's next
        ``horizon`` labels of its episode, the last repeated past the episode's or the shard's end."""
        shard = self.load(index)
        done = shard["done"]
        steps = done.shape[0]
        # end[t, n]: the last step of the episode running at t (within the shard).
        end = torch.empty_like(done, dtype=torch.long)
        end[-1] = steps - 1
        for t in range(steps - 2, -1, -1):
            end[t] = torch.where(done[t], torch.full_like(end[t], t), end[t + 1])
        offsets = torch.arange(horizon)
        index_t = torch.minimum(torch.arange(steps)[:, None, None] + offsets[None, :, None], end[:, None, :])
        worlds = torch.arange(done.shape[1])[None, None, :]

        def chunk(x: torch.Tensor) -> torch.Tensor:  # (T, N, A) -> (T * N, H, A)
            return x[index_t, worlds].permute(0, 2, 1, 3).reshape(-1, horizon, x.shape[-1])

        return shard["obs"].reshape(-1, shard["obs"].shape[-1]), chunk(shard["mean"]), chunk(shard["std"])

    def batches(self, batch_size: int, horizon: int, generator: torch.Generator,
                shuffle_shards: int) -> Iterator[tuple[torch.Tensor, ...]]:
        order = torch.randperm(len(self.shards), generator=generator).tolist()
        carry: tuple[torch.Tensor, ...] | None = None
        for start in range(0, len(order), shuffle_shards):
            parts = [self.samples(i, horizon) for i in order[start:start + shuffle_shards]]
            if carry is not None:
                parts.insert(0, carry)
            pool = tuple(torch.cat(column) for column in zip(*parts))
            perm = torch.randperm(pool[0].shape[0], generator=generator)
            full = perm.numel() // batch_size * batch_size
            for i in range(0, full, batch_size):
                yield tuple(x[perm[i:i + batch_size]] for x in pool)
            carry = tuple(x[perm[full:]] for x in pool)
        if carry is not None and carry[0].shape[0]:
            yield carry


def shard_name(index: int) -> str:
    """The file name of a dataset's shard ``index``: the only names a manifest may list."""
    return f"shard_{index:05d}.pt"


def read_manifest(path: Path) -> list[dict[str, Any]]:
    """The shards a manifest lists, each checked to be what ``RolloutDataset`` writes: the dataset
    deletes, links and reads the files it names, so a name from anywhere else (``../x``, an
    absolute path) would reach files outside its folder. Raises ``CheckpointError``."""
    try:
        shards = json.loads(path.read_bytes().decode("utf-8"))["shards"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise CheckpointError(f"{path} is not a dataset manifest (JSON listing its shards): {error}") from None
    if not isinstance(shards, list):
        raise CheckpointError(f"{path}: its shards are a {type(shards).__name__}, not a list")
    for index, shard in enumerate(shards):
        listed = shard.get("file") if isinstance(shard, dict) else shard
        if listed != shard_name(index):
            raise CheckpointError(f"{path}: shard {index} is {listed!r}, where the dataset names it "
                                  f"{shard_name(index)!r}: not a manifest a dataset wrote")
        if not all(isinstance(shard.get(key), int) and shard[key] >= 0 for key in ("steps", "worlds")):
            raise CheckpointError(f"{path}: shard {index} does not give its steps and worlds as counts")
    return shards


class StudentLearner:
    """Distillation as the learner of the stream "student" (see the module docstring).

    ``spec`` is the stream's (the global observation and its representation, all arms' joints);
    ``action_clip`` is the env's action clip (labels are clipped to it, the diffusion student's
    chunks scaled by it); ``teacher_digest`` names the teacher in shards and checkpoints. Without
    a teacher and a dataset it only acts, for evaluation (a student file's, see symdex.student).
    The stream's observation carries what the teacher acts on: the subtasks' own observations
    ("teacher") and which arm holds each ("subtask_agent").
    """

    def __init__(self, spec: SubtaskSpec, cfg: DistillConfig, teacher: Teacher | None,
                 dataset: RolloutDataset | None, action_clip: float, num_envs: int, device: str,
                 teacher_digest: str | None = None) -> None:
        self.cfg, self.teacher, self.dataset = cfg, teacher, dataset
        self.device = device
        self.action_clip = float(action_clip)
        self.teacher_digest = teacher_digest
        self.element_names = spec.obs_rep.group.element_names
        self.student = build_student(cfg.student, spec.obs_rep, spec.action_rep, cfg.hidden_dims, cfg.activation,
                                     cfg.diffusion, self.action_clip).to(device)
        self.actor = self.student
        self.horizon = self.student.horizon
        self.action_steps = cfg.diffusion.action_steps if cfg.student == "equi-diffusion" else 1
        self.optimizer = torch.optim.Adam(self.student.parameters(), lr=cfg.learning_rate)
        self.schedule = cfg.schedule()
        self.iteration = 0
        self.epochs_trained = 0
        self._plan = torch.zeros(num_envs, self.horizon, spec.action_dim, device=device)
        self._plan_age = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=device)
        self._shard: dict[str, list[torch.Tensor]] = {"obs": [], "mean": [], "std": [], "done": []}

    # ------------------------------------------------------------------ acting

    def _teacher_actions(self, obs: TensorDict, sample: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, std = self.teacher(obs["teacher"], obs["subtask_agent"])
        executed = mean + std * torch.randn_like(mean) if sample else mean
        return executed, mean.clamp(-self.action_clip, self.action_clip), std

    @torch.no_grad()
    def student_actions(self, global_obs: torch.Tensor) -> torch.Tensor:
        """The student's action in every world: a fresh chunk where the last is used up or the world
        was just reset, else its next action."""
        need = self._fresh | (self._plan_age >= self.action_steps)
        if bool(need.any()):
            noise = torch.randn(global_obs.shape[0], self.horizon * self._plan.shape[-1], device=self.device)
            plan = self.student.act(global_obs, noise)
            self._plan = torch.where(need[:, None, None], plan, self._plan)
            self._plan_age = torch.where(need, 0, self._plan_age)
        action = self._plan[torch.arange(global_obs.shape[0], device=self.device), self._plan_age]
        self._plan_age = self._plan_age + 1
        return action

    def act_inference(self, obs: TensorDict) -> torch.Tensor:
        return self.student_actions(obs["policy"])

    def reset(self, dones: torch.Tensor) -> None:
        self._fresh = dones.clone()

    def teacher_acting(self) -> TeacherActing:
        """The teacher's deterministic actions on this stream, for evaluating it as the student is."""
        return TeacherActing(self)

    # ------------------------------------------------------------------ the schedule as iterations

    def next_iteration(self) -> Iteration:
        if self.teacher is None or self.dataset is None:
            raise ValueError("this learner has no teacher or dataset: it evaluates its student only")
        if self.iteration >= len(self.schedule):
            raise ValueError(f"the distillation's {len(self.schedule)} iterations are done")
        expected = sum(unit != "train" for unit in self.schedule[:self.iteration])
        if len(self.dataset.shards) != expected:
            raise CheckpointError(f"{self.dataset.folder} holds {len(self.dataset.shards)} shards, iteration "
                                  f"{self.iteration} of this run expects {expected}: resume the run that wrote them "
                                  "(its checkpoint), or collect into another folder")
        unit = self.schedule[self.iteration]
        return Iteration(0 if unit == "train" else self.cfg.steps_per_shard, trains_policy=unit == "train")

    def act(self, obs: TensorDict) -> torch.Tensor:
        """The teacher's action (or, for DAgger, the student's), labelled by the teacher."""
        executed, mean, std = self._teacher_actions(obs, self.cfg.executed == "sample")
        if self.schedule[self.iteration] == "dagger":
            executed = self.student_actions(obs["policy"])
        for key, value in (("obs", obs["policy"]), ("mean", mean), ("std", std)):
            self._shard[key].append(value)
        return executed

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor,
                         final_obs: TensorDict | None) -> None:
        self._shard["done"].append(dones)
        self.reset(dones)

    def finish_rollout(self, last_obs: TensorDict, episodes: Episodes) -> None:
        """The rollout as one shard, with its episodes by start element."""
        source = "teacher" if self.schedule[self.iteration] == "collect" else "student"
        self.dataset.append(*(torch.stack(self._shard[key]) for key in ("obs", "mean", "std", "done")),
                            {"source": source, "teacher": self.teacher_digest,
                             "episodes": dict(zip(self.element_names, episodes.ended)),
                             "successes": dict(zip(self.element_names, episodes.succeeded))})
        self.discard_rollout()

    def discard_rollout(self) -> None:
        self._shard = {key: [] for key in self._shard}

    def update(self) -> dict[str, float]:
        """Train an epoch (a "train" unit); a collecting unit's shard is already written."""
        unit = self.schedule[self.iteration]
        metrics = {"train": self._train_epoch()} if unit == "train" else {}
        self.iteration += 1
        metrics.update({"dataset/samples": float(self.dataset.num_samples),
                        "progress/epochs": float(self.epochs_trained), f"unit/{unit}": 1.0})
        return metrics

    def _fit_to_teacher_shards(self) -> None:
        """Observation statistics of the teacher's shards, then frozen (the student's input scale
        stays put while DAgger adds data); a Gaussian student's std starts at the teacher's."""
        std_sum, count = 0.0, 0
        for index in range(len(self.dataset.shards)):
            shard = self.dataset.load(index)
            self.student.normalizer.update(shard["obs"].to(self.device).flatten(0, 1))
            std_sum = std_sum + shard["std"].to(self.device).flatten(0, 1).sum(0)
            count += shard["std"].shape[0] * shard["std"].shape[1]
        if hasattr(self.student, "start_std_at"):
            self.student.start_std_at(std_sum / count)

    def _train_epoch(self) -> float:
        """One epoch over every shard; the mean loss."""
        if int(self.student.normalizer.count) == 0:
            self._fit_to_teacher_shards()
        self.student.train()
        generator = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.iteration)
        total, count = 0.0, 0
        for obs, mean, std in self.dataset.batches(self.cfg.batch_size, self.horizon, generator,
                                                   self.cfg.shuffle_shards):
            obs, mean, std = obs.to(self.device), mean.to(self.device), std.to(self.device)
            loss = self.student.loss(obs, mean, std)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"the {self.cfg.student} student's loss is {float(loss)} at epoch "
                                         f"{self.epochs_trained}")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.student.parameters(), self.cfg.max_grad_norm)
            self.optimizer.step()
            total += float(loss.detach()) * obs.shape[0]
            count += obs.shape[0]
        self.epochs_trained += 1
        self.student.eval()
        return total / count

    def train_mode(self, training: bool) -> None:
        self.student.train(training)

    def adopt_teacher_shards(self, source: str | Path) -> None:
        """Start a new run from another run's first ``collect_shards`` teacher shards (hard links where
        the file system allows): students compared on the same data, collected once."""
        if self.iteration or self.dataset.shards:
            raise CheckpointError("only a new run can start from another run's dataset")
        other = RolloutDataset(source)
        shards = [s for s in other.shards if s.get("source") == "teacher" and s.get("teacher") == self.teacher_digest]
        if len(shards) < self.cfg.collect_shards:
            raise CheckpointError(f"{source} holds {len(shards)} shards of this teacher's rollouts, this run collects "
                                  f"{self.cfg.collect_shards}")
        width = other.load(other.shards.index(shards[0]))["obs"].shape[-1]
        if width != self.student.obs_rep.dim:
            raise CheckpointError(f"{source}: its observations have {width} entries, this run's "
                                  f"{self.student.obs_rep.dim}")
        self.dataset.folder.mkdir(parents=True, exist_ok=True)
        for shard in shards[:self.cfg.collect_shards]:
            target = self.dataset.folder / shard_name(len(self.dataset.shards))
            try:
                os.link(other.folder / shard["file"], target)
            except OSError:
                shutil.copyfile(other.folder / shard["file"], target)
            self.dataset.shards.append({**shard, "file": target.name})
        self.dataset._write_manifest()
        self.iteration = self.cfg.collect_shards

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        return {
            "config": dataclasses.asdict(self.cfg),
            "teacher": self.teacher_digest,
            "iteration": self.iteration,
            "epochs_trained": self.epochs_trained,
            "student": self.student.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "acting": {"plan": self._plan.cpu(), "plan_age": self._plan_age.cpu(), "fresh": self._fresh.cpu()},
            "shards": len(self.dataset.shards),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state of this run (same settings and teacher); the dataset keeps the shards it had."""
        saved = state["config"]
        own = json.loads(json.dumps(dataclasses.asdict(self.cfg)))
        differences = sorted(k for k in set(saved) | set(own) if json.loads(json.dumps(saved.get(k))) != own.get(k))
        if differences:
            raise ValueError(f"the distillation settings {differences} differ from this run's")
        if state["teacher"] != self.teacher_digest:
            raise ValueError(f"distilled from teacher {state['teacher']}, this run's is {self.teacher_digest}")
        self.dataset = RolloutDataset(self.dataset.folder)
        self.dataset.truncate(int(state["shards"]))
        self.student.load_state_dict(state["student"])
        self.optimizer.load_state_dict(state["optimizer"])
        acting = state["acting"]
        self._plan, self._plan_age, self._fresh = (acting[k].to(self.device) for k in ("plan", "plan_age", "fresh"))
        self.iteration = int(state["iteration"])
        self.epochs_trained = int(state["epochs_trained"])


class TeacherActing:
    """The teacher's deterministic (mean) actions on the student's stream; episode starts are the
    student learner's, whose action plans then start afresh as after its own evaluation."""

    def __init__(self, learner: StudentLearner) -> None:
        self.learner = learner

    def act_inference(self, obs: TensorDict) -> torch.Tensor:
        return self.learner._teacher_actions(obs, sample=False)[0]

    def reset(self, dones: torch.Tensor) -> None:
        self.learner.reset(dones)


def student_learners(cfg: DistillConfig, teacher: Teacher | None, dataset_dir: str | Path | None,
                     action_clip: float, teacher_digest: str | None = None) -> LearnerFactory:
    """The runner's learner of the stream "student" (``StudentStream``), collecting into ``dataset_dir``."""

    def build(env: SymmetricVecEnv, obs: TensorDict, runner_cfg: RunnerConfig) -> dict[str, StudentLearner]:
        (spec,) = env.subtasks
        dataset = RolloutDataset(dataset_dir) if dataset_dir is not None else None
        return {spec.name: StudentLearner(spec, cfg, teacher, dataset, action_clip, env.num_envs, str(env.device),
                                          teacher_digest)}

    return build


def distillation_runner_config(cfg: DistillConfig, max_episode_length: int,
                               matmul_precision: Literal["highest", "high"] = "highest") -> RunnerConfig:
    """The runner's part of a distillation: its seed, evaluations (every ``eval_interval`` epochs,
    an episode long) and checkpoints, at a fixed curriculum stage and with the episodes as reset."""
    return RunnerConfig(num_steps_per_env=cfg.steps_per_shard, curriculum=CurriculumConfig(enabled=False),
                        eval_interval=cfg.eval_interval, eval_steps=max_episode_length,
                        save_interval=cfg.save_interval, seed=cfg.seed, random_episode_lengths=False,
                        matmul_precision=matmul_precision)


def check_distillation_checkpoint(state: Mapping[str, Any], path: str) -> None:
    """Raise ``CheckpointError`` unless ``state`` is a distillation run's checkpoint this code resumes."""
    if state.get("format") == OLD_CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} was written before distillation ran on the training runner "
                              f"({OLD_CHECKPOINT_FORMAT}) and does not resume: start a new run (--dataset with its "
                              "run folder trains on the teacher shards it collected)")
    if STUDENT_STREAM not in (state.get("algorithms") or {}):
        raise CheckpointError(f"{path} is not a distillation checkpoint; resume from a run's checkpoints/model_N.pt")
