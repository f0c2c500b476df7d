"""Teacher-student distillation: subtask teachers' rollouts on disk, one global student fitted to them.

The teachers act as they were trained (subtask ``k``'s actor on its observation, written into the
slice of the arm that holds ``k``), in worlds that start original or mirrored, so the dataset holds
both assignments. What is stored per step is what the student needs: its global observation (no
privileged terms, see ``symdex.tasks.global_view``), the teachers' Gaussian (mean clipped to the
env's action clip, std) over all arms, and the done flag that ends action chunks.

The run is a schedule of iterations, each one unit of work: collect one shard (``steps_per_shard``
steps of every world), or train one epoch over all shards so far. DAgger rounds (off by default)
append shards of the student's own rollouts, labelled by the teachers, then train more. A
checkpoint after any iteration holds the student, optimiser, env state, RNG states and the number
of shards, so a resumed run repeats an unbroken one exactly (shards written after the checkpoint
are dropped and collected again, identically).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from rsl_rl.utils.log_writer import LogWriter
from tensordict import TensorDict

from .runner import (CheckpointError, EvalResult, _ratio, _rng_state, _set_rng_state, read_checkpoint,
                     scatter_subtask_actions, seed_everything, write_checksummed)
from .students import STUDENTS, DiffusionConfig, build_student
from .vec_env import StatefulEnv

CHECKPOINT_FORMAT = "symdex-distill-v1"


@dataclass(frozen=True)
class DistillConfig:
    """A distillation run. Defaults distil box-lift's teacher on 16 CPU worlds in minutes; the paper
    gives no dataset size, network or loss (tasks.md section 8)."""

    student: Literal["gaussian", "equi-gaussian", "equi-diffusion"] = "equi-gaussian"
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    activation: str = "elu"
    steps_per_shard: int = 100  # one episode of every world per shard
    collect_shards: int = 8
    # What the teacher executes while collecting: "sample" draws from its Gaussian (the states around
    # its path that a student's errors lead to, DART's remedy for covariate shift, at no extra cost),
    # "mean" its deterministic action. The label is always its mean and std.
    executed: Literal["sample", "mean"] = "sample"
    epochs: int = 30
    batch_size: int = 512
    learning_rate: float = 1e-3
    max_grad_norm: float = 1.0
    shuffle_shards: int = 8  # shards mixed in memory when shuffling (the rest stays on disk)
    # DAgger: rounds of student rollouts relabelled by the teacher. Off by default: the paper's
    # students learn from a fixed teacher dataset, and the teacher's sampled actions already cover
    # the states next to its path; a round costs a rollout and retraining.
    dagger_rounds: int = 0
    dagger_shards: int = 2
    dagger_epochs: int = 10
    eval_interval: int = 10  # epochs; 0: only at the end
    save_interval: int = 10  # iterations; 0: only at the end
    seed: int = 0
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        for name in ("steps_per_shard", "collect_shards", "epochs", "batch_size", "shuffle_shards", "dagger_shards"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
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


MetricsCallback = Callable[[int, Mapping[str, float]], None]


class DistillationRunner:
    """Collects, trains and evaluates one student (see the module docstring).

    ``view`` maps ``env.get_observations()`` and ``env.subtask_agent`` to the global observation
    and carries its representations (``obs_rep``, ``action_rep``); ``action_clip`` is the env's
    action clip (labels are clipped to it, the diffusion student's chunks scaled by it). Without a
    teacher and a dataset it only evaluates its student (a student file's, see symdex.distill).
    """

    def __init__(self, env, teacher: Teacher | None, view, cfg: DistillConfig, dataset_dir: str | Path | None,
                 action_clip: float = 1.0, log_writers: list[LogWriter] | None = None,
                 callbacks: list[MetricsCallback] | None = None) -> None:
        self.env, self.teacher, self.view, self.cfg = env, teacher, view, cfg
        self.device = str(env.device)
        self.action_clip = float(action_clip)
        self.log_writers = list(log_writers or [])
        self.callbacks = list(callbacks or [])
        self.metadata: dict[str, Any] = {}
        seed_everything(cfg.seed)
        self.student = build_student(cfg.student, view.obs_rep, view.action_rep, cfg.hidden_dims, cfg.activation,
                                     cfg.diffusion, self.action_clip).to(self.device)
        self.horizon = self.student.horizon
        self.action_steps = cfg.diffusion.action_steps if cfg.student == "equi-diffusion" else 1
        self.optimizer = torch.optim.Adam(self.student.parameters(), lr=cfg.learning_rate)
        self.dataset = RolloutDataset(dataset_dir) if dataset_dir is not None else None
        self.schedule = cfg.schedule()
        self.iteration = 0
        self.epochs_trained = 0
        n = env.num_envs
        self._plan = torch.zeros(n, self.horizon, env.num_actions, device=self.device)
        self._plan_age = torch.zeros(n, dtype=torch.long, device=self.device)
        self._fresh = torch.ones(n, dtype=torch.bool, device=self.device)
        self._obs = env.get_observations()

    # ------------------------------------------------------------------ acting

    def _teacher_actions(self, obs: TensorDict, sample: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, std = self.teacher(obs, self.env.subtask_agent)
        executed = mean + std * torch.randn_like(mean) if sample else mean
        return executed, mean.clamp(-self.action_clip, self.action_clip), std

    @torch.no_grad()
    def student_actions(self, global_obs: torch.Tensor) -> torch.Tensor:
        """The student's action in every world: a fresh chunk where the last is used up or the world
        was just reset, else its next action."""
        need = self._fresh | (self._plan_age >= self.action_steps)
        if bool(need.any()):
            noise = torch.randn(global_obs.shape[0], self.horizon * self.env.num_actions, device=self.device)
            plan = self.student.act(global_obs, noise)
            self._plan = torch.where(need[:, None, None], plan, self._plan)
            self._plan_age = torch.where(need, 0, self._plan_age)
        action = self._plan[torch.arange(global_obs.shape[0], device=self.device), self._plan_age]
        self._plan_age = self._plan_age + 1
        return action

    def _step(self, action: torch.Tensor):
        obs, rewards, dones, extras = self.env.step(action)
        self._fresh = dones.clone()
        return obs, dones, extras

    # ------------------------------------------------------------------ units of work

    def _collect(self, source: str) -> dict[str, float]:
        """One shard: ``steps_per_shard`` steps of the teacher (or the student, for DAgger), labelled by
        the teacher."""
        self.student.eval()
        rows: dict[str, list[torch.Tensor]] = {"obs": [], "mean": [], "std": [], "done": []}
        counts = torch.zeros(2, 2, dtype=torch.long, device=self.device)  # [original, transformed] x [ended, won]
        obs = self._obs
        with torch.inference_mode():
            for _ in range(self.cfg.steps_per_shard):
                global_obs = self.view(obs, self.env.subtask_agent)
                executed, mean, std = self._teacher_actions(obs, self.cfg.executed == "sample")
                if source == "dagger":
                    executed = self.student_actions(global_obs)
                obs, dones, extras = self._step(executed)
                for key, value in (("obs", global_obs), ("mean", mean), ("std", std), ("done", dones)):
                    rows[key].append(value)
                transformed = (extras["element"] != 0).long()
                counts.index_put_((transformed, torch.zeros_like(transformed)), dones.long(), accumulate=True)
                counts.index_put_((transformed, torch.ones_like(transformed)), (dones & extras["success"]).long(),
                                  accumulate=True)
        self._obs = obs
        (ended_o, won_o), (ended_m, won_m) = counts.tolist()
        self.dataset.append(*(torch.stack(rows[k]) for k in ("obs", "mean", "std", "done")),
                            {"source": "teacher" if source == "collect" else "student",
                             "teacher": self.metadata.get("teacher", {}).get("sha256"),
                             "episodes_original": ended_o, "episodes_mirrored": ended_m,
                             "successes_original": won_o, "successes_mirrored": won_m})
        return {"collect/success_original": _ratio(won_o, ended_o), "collect/success_mirrored": _ratio(won_m, ended_m),
                "collect/episodes": float(ended_o + ended_m), "dataset/samples": float(self.dataset.num_samples)}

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

    def _train_epoch(self) -> dict[str, float]:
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
        return {"loss/train": total / count}

    @torch.no_grad()
    def evaluate(self, policy: Literal["student", "teacher"] = "student") -> EvalResult:
        """Deterministic actions from fresh resets of every world for one episode; success of each
        world's first episode on original and mirrored starts (as ``MultiTaskPPORunner.evaluate``)."""
        self.student.eval()
        env, n = self.env, self.env.num_envs
        finished, success, mirrored = (torch.zeros(n, dtype=torch.bool, device=self.device) for _ in range(3))
        with torch.inference_mode():
            obs = env.reset()
            self._fresh = torch.ones(n, dtype=torch.bool, device=self.device)
            for _ in range(env.max_episode_length):
                if policy == "teacher":
                    action = self._teacher_actions(obs, sample=False)[0]
                else:
                    action = self.student_actions(self.view(obs, env.subtask_agent))
                obs, dones, extras = self._step(action)
                first = dones & ~finished
                success |= first & extras["success"]
                mirrored |= first & (extras["element"] != 0)
                finished |= dones
        self._obs = obs
        counts = torch.stack([(finished & ~mirrored).sum(), (success & ~mirrored).sum(), mirrored.sum(),
                              (success & mirrored).sum()]).tolist()
        done_o, won_o, done_m, won_m = counts
        return EvalResult(_ratio(won_o + won_m, done_o + done_m), _ratio(won_o, done_o), _ratio(won_m, done_m),
                          done_o, done_m, n - done_o - done_m)

    def adopt_teacher_shards(self, source: str | Path) -> None:
        """Start a new run from another run's first ``collect_shards`` teacher shards (hard links where
        the file system allows): students compared on the same data, collected once."""
        if self.iteration or self.dataset.shards:
            raise CheckpointError("only a new run can start from another run's dataset")
        other = RolloutDataset(source)
        teacher = self.metadata.get("teacher", {}).get("sha256")
        shards = [s for s in other.shards if s.get("source") == "teacher" and s.get("teacher") == teacher]
        if len(shards) < self.cfg.collect_shards:
            raise CheckpointError(f"{source} holds {len(shards)} shards of this teacher's rollouts, this run collects "
                                  f"{self.cfg.collect_shards}")
        width = other.load(other.shards.index(shards[0]))["obs"].shape[-1]
        if width != self.view.dim:
            raise CheckpointError(f"{source}: its observations have {width} entries, this run's {self.view.dim}")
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

    # ------------------------------------------------------------------ the run

    def run(self, checkpoint_dir: str | Path | None = None, until: int | None = None) -> None:
        """Run the schedule's remaining iterations (up to ``until``), checkpointing every
        ``save_interval`` iterations and at the end."""
        if self.teacher is None or self.dataset is None:
            raise ValueError("this runner has no teacher or dataset: it evaluates its student only")
        last = len(self.schedule) if until is None else min(until, len(self.schedule))
        expected = sum(unit != "train" for unit in self.schedule[:self.iteration])
        if len(self.dataset.shards) != expected:
            raise CheckpointError(f"{self.dataset.folder} holds {len(self.dataset.shards)} shards, iteration "
                                  f"{self.iteration} of this run expects {expected}: resume the run that wrote them "
                                  "(its checkpoint), or collect into another folder")
        while self.iteration < last:
            unit = self.schedule[self.iteration]
            metrics = self._train_epoch() if unit == "train" else self._collect(unit)
            self.iteration += 1
            metrics["progress/epochs"] = float(self.epochs_trained)
            interval = self.cfg.eval_interval
            if unit == "train" and interval and self.epochs_trained % interval == 0:
                result = self.evaluate()
                metrics.update({"eval/success": result.success_rate, "eval/success_original": result.success_original,
                                "eval/success_mirrored": result.success_mirrored})
            self._publish(unit, metrics)
            save_due = self.cfg.save_interval and self.iteration % self.cfg.save_interval == 0
            if checkpoint_dir is not None and (save_due or self.iteration == last):
                self.save(str(Path(checkpoint_dir) / f"model_{self.iteration}.pt"))

    def _publish(self, unit: str, metrics: dict[str, float]) -> None:
        for writer in self.log_writers:
            for tag, value in metrics.items():
                if not math.isnan(value):
                    writer.add_scalar(tag, value, self.iteration)
        for callback in self.callbacks:
            callback(self.iteration, {"unit/" + unit: 1.0, **metrics})

    # ------------------------------------------------------------------ checkpoints

    def save(self, path: str) -> None:
        write_checksummed(path, {
            "format": CHECKPOINT_FORMAT,
            "config": dataclasses.asdict(self.cfg),
            "iteration": self.iteration,
            "epochs_trained": self.epochs_trained,
            "student": self.student.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "env": self.env.state_dict() if isinstance(self.env, StatefulEnv) else None,
            "acting": {"plan": self._plan.cpu(), "plan_age": self._plan_age.cpu(), "fresh": self._fresh.cpu()},
            "shards": len(self.dataset.shards),
            "rng": _rng_state(),
            "metadata": self.metadata,
        })

    def load(self, path: str) -> None:
        """Restore a checkpoint of this run (same config and, in ``metadata["teacher"]``, teacher)."""
        state = read_checkpoint(path)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path} is not a distillation checkpoint (format {state.get('format')!r})")
        try:
            saved = state["config"]
            own = json.loads(json.dumps(dataclasses.asdict(self.cfg)))
            differences = sorted(k for k in set(saved) | set(own) if json.loads(json.dumps(saved.get(k))) != own.get(k))
            if differences:
                raise CheckpointError(f"{path}: the distillation settings {differences} differ from this run's")
            teacher = (state.get("metadata") or {}).get("teacher")
            if teacher != self.metadata.get("teacher"):
                raise CheckpointError(f"{path}: distilled from teacher {teacher}, this run's is "
                                      f"{self.metadata.get('teacher')}")
            self.dataset = RolloutDataset(self.dataset.folder)
            self.dataset.truncate(int(state["shards"]))
            self.student.load_state_dict(state["student"])
            self.optimizer.load_state_dict(state["optimizer"])
            if state["env"] is not None and isinstance(self.env, StatefulEnv):
                self.env.load_state_dict(state["env"])
            acting = state["acting"]
            self._plan, self._plan_age, self._fresh = (acting[k].to(self.device) for k in ("plan", "plan_age", "fresh"))
            self.iteration = int(state["iteration"])
            self.epochs_trained = int(state["epochs_trained"])
            self.metadata = dict(state.get("metadata") or {})
            _set_rng_state(state["rng"])
        except (KeyError, TypeError, RuntimeError) as error:
            raise CheckpointError(f"{path}: incomplete or inconsistent checkpoint: {error!r}") from error
        self._obs = self.env.get_observations()
