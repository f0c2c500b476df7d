"""Distillation students: global policies (all arms' actions from the global observation).

- ``gaussian``: an MLP mean and a per-coordinate std, fitted to the teacher's Gaussian by
  KL(teacher || student), the likelihood fit of the teacher's distribution the paper describes.
- ``equi-gaussian``: the same, equivariant under the global group action (``EquivariantGaussianActor``
  on the global representations; its std tied per action orbit).
- ``equi-diffusion``: a denoising diffusion policy (Chi et al. 2023) over a chunk of ``horizon``
  actions, whose denoiser is equivariant in the observation and the noisy chunk and invariant in
  the timestep (a sinusoidal embedding on trivial features). DDPM training (epsilon prediction on
  a squared-cosine schedule), DDIM sampling with eta = 0: the sample is a deterministic function of
  the observation and the starting noise, so with a noise moved by the group the sampled chunk
  moves with it, exactly.

The plain student is the equivariant one over the trivial group C1, where every projection is the
identity: one code path, and its statistics are plain per-coordinate ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ..config import Checked, PositiveInt
from ..groups import CyclicGroup, Representation, direct_sum, trivial
from .equivariant import EquivariantGaussianActor, EquivariantMLP, SymmetricNormalizer

STUDENTS = ("gaussian", "equi-gaussian", "equi-diffusion")
C1 = CyclicGroup(1)


@dataclass(frozen=True)
class DiffusionConfig(Checked):
    """Schedule and sampling of the diffusion student (Chi et al.'s state-based defaults, shortened
    for a 20 Hz policy whose episodes are 100 steps)."""

    train_steps: PositiveInt = 100  # DDPM forward-process steps
    sample_steps: PositiveInt = 10  # DDIM steps at inference
    horizon: PositiveInt = 4  # actions predicted per sample
    action_steps: PositiveInt = 2  # of which executed before sampling again
    timestep_features: PositiveInt = 32  # sinusoidal embedding of the timestep (invariant features)

    def __post_init__(self) -> None:
        if self.sample_steps > self.train_steps:
            raise ValueError(f"sample_steps must be at most train_steps ({self.train_steps}), got {self.sample_steps}")
        if self.action_steps > self.horizon:
            raise ValueError(f"action_steps must be at most horizon ({self.horizon}), got {self.action_steps}")
        if self.timestep_features % 2:
            raise ValueError(f"timestep_features must be even, got {self.timestep_features}")


def plain(rep: Representation) -> Representation:
    """``rep``'s space with no symmetry (the trivial group C1)."""
    return trivial(C1, rep.dim)


class GaussianStudent(nn.Module):
    """A Gaussian global policy; see the module docstring. ``act`` gives the mean."""

    horizon = 1

    def __init__(self, obs_rep: Representation, action_rep: Representation, hidden_dims: Sequence[int],
                 activation: str) -> None:
        super().__init__()
        self.obs_rep, self.action_rep = obs_rep, action_rep
        self.actor = EquivariantGaussianActor(obs_rep, action_rep, hidden_dims, activation, obs_normalization=True)

    @property
    def normalizer(self) -> SymmetricNormalizer:
        return self.actor.normalizer

    @torch.no_grad()
    def start_std_at(self, teacher_std: torch.Tensor) -> None:
        """Set the std to the teacher's mean std (A,), averaged over each tied orbit: from the unit
        std of a fresh actor, the loss would spend its first epochs on the std alone."""
        orbit = self.actor._std_orbit
        total = torch.zeros_like(self.actor.log_std).index_add_(0, orbit, teacher_std)
        count = torch.zeros_like(self.actor.log_std).index_add_(0, orbit, torch.ones_like(teacher_std))
        self.actor.log_std.copy_((total / count).log())

    def loss(self, obs: torch.Tensor, teacher_mean: torch.Tensor, teacher_std: torch.Tensor) -> torch.Tensor:
        """KL(teacher || student), summed over the action, averaged over the batch; ``teacher_*``
        (B, 1, A) (the chunk of one action)."""
        dist = self.actor.distribution(obs)
        mean, std = dist.mean, dist.stddev
        t_mean, t_std = teacher_mean[:, 0], teacher_std[:, 0]
        kl = torch.log(std / t_std) + (t_std.square() + (t_mean - mean).square()) / (2 * std.square()) - 0.5
        return kl.sum(-1).mean()

    def act(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1, A): the deterministic action, as a chunk of one."""
        return self.actor(obs).unsqueeze(1)

    def export_module(self) -> nn.Module:
        return self.actor.to_plain()


def timestep_embedding(t: torch.Tensor, features: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal features of integer timesteps (B,) -> (B, features)."""
    half = features // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    angles = t.float().unsqueeze(1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=1)


def squared_cosine_alpha_bars(steps: int) -> torch.Tensor:
    """Cumulative products of (1 - beta) of the squared-cosine schedule (Nichol & Dhariwal 2021),
    betas capped at 0.999."""
    s = 0.008
    f = torch.cos((torch.arange(steps + 1, dtype=torch.float64) / steps + s) / (1 + s) * math.pi / 2).square()
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0).float()


class Denoiser(nn.Module):
    """epsilon(o, x_t, t): normalised observation, noisy chunk and timestep features into one
    equivariant MLP whose input carries the timestep on trivial features."""

    def __init__(self, obs_rep: Representation, chunk_rep: Representation, timestep_features: int,
                 hidden_dims: Sequence[int], activation: str) -> None:
        super().__init__()
        self.timestep_features = timestep_features
        self.normalizer = SymmetricNormalizer(obs_rep)
        time_rep = trivial(obs_rep.group, timestep_features)
        self.net = EquivariantMLP(direct_sum([obs_rep, chunk_rep, time_rep]), chunk_rep, hidden_dims, activation)

    def forward(self, obs: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        time = timestep_embedding(t, self.timestep_features).to(x.dtype)
        return self.net(torch.cat([self.normalizer(obs), x, time], dim=1))


class DiffusionStudent(nn.Module):
    """A diffusion global policy over chunks of ``cfg.horizon`` actions scaled to [-1, 1] by
    ``action_scale`` (the env's action clip)."""

    def __init__(self, obs_rep: Representation, action_rep: Representation, hidden_dims: Sequence[int],
                 activation: str, cfg: DiffusionConfig, action_scale: float) -> None:
        super().__init__()
        self.obs_rep, self.action_rep, self.cfg = obs_rep, action_rep, cfg
        self.horizon = cfg.horizon
        self.action_scale = float(action_scale)
        self.chunk_rep = direct_sum([action_rep] * cfg.horizon, name="action_chunk")
        self.denoiser = Denoiser(obs_rep, self.chunk_rep, cfg.timestep_features, hidden_dims, activation)
        self.register_buffer("alpha_bars", squared_cosine_alpha_bars(cfg.train_steps), persistent=False)
        # DDIM's timesteps, evenly spaced from the last to the first.
        steps = torch.linspace(cfg.train_steps - 1, 0, cfg.sample_steps).round().long()
        self.register_buffer("sample_timesteps", steps, persistent=False)

    @property
    def normalizer(self) -> SymmetricNormalizer:
        return self.denoiser.normalizer

    def loss(self, obs: torch.Tensor, teacher_mean: torch.Tensor, teacher_std: torch.Tensor) -> torch.Tensor:
        """DDPM's epsilon-prediction loss on the teacher's action chunk (B, H, A), for a uniform timestep."""
        x0 = (teacher_mean / self.action_scale).flatten(1)
        t = torch.randint(0, self.cfg.train_steps, (x0.shape[0],), device=x0.device)
        noise = torch.randn_like(x0)
        a = self.alpha_bars[t].unsqueeze(1)
        x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise
        return (self.denoiser(obs, x_t, t) - noise).square().sum(-1).mean()

    def act(self, obs: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, H, A): DDIM (eta = 0) from ``noise`` (B, H * A; default: a fresh draw)."""
        x = torch.randn(obs.shape[0], self.chunk_rep.dim, device=obs.device) if noise is None else noise
        return ddim_sample(self.denoiser, self.alpha_bars, self.sample_timesteps, obs, x).view(
            obs.shape[0], self.horizon, -1) * self.action_scale

    def export_module(self) -> nn.Module:
        return ExportedSampler(self)


def ddim_sample(denoiser, alpha_bars: torch.Tensor, timesteps: Sequence[int] | torch.Tensor, obs: torch.Tensor,
                x: torch.Tensor) -> torch.Tensor:
    """Deterministic DDIM from ``x`` over ``timesteps`` (descending); the predicted clean chunk is
    clipped to [-1, 1] at every step (a clip commutes with signed permutations)."""
    steps = [int(t) for t in timesteps]
    for i, t in enumerate(steps):
        a = alpha_bars[t]
        a_next = alpha_bars[steps[i + 1]] if i + 1 < len(steps) else torch.ones_like(a)
        eps = denoiser(obs, x, torch.full((x.shape[0],), t, dtype=torch.long, device=x.device))
        x0 = ((x - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-1.0, 1.0)
        eps = (x - a.sqrt() * x0) / (1 - a).sqrt()
        x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
    return x


class ExportedSampler(nn.Module):
    """(obs, noise) -> action chunk: the DDIM loop unrolled over the plain denoiser, for ONNX."""

    def __init__(self, student: DiffusionStudent) -> None:
        super().__init__()
        self.normalize = nn.Sequential(*student.denoiser.normalizer.to_plain())
        self.net = student.denoiser.net.to_plain()
        self.timestep_features = student.cfg.timestep_features
        self.horizon = student.horizon
        self.action_scale = student.action_scale
        self.register_buffer("alpha_bars", student.alpha_bars.clone())
        self.timesteps = [int(t) for t in student.sample_timesteps]

    def _denoise(self, obs: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        time = timestep_embedding(t, self.timestep_features).to(x.dtype)
        return self.net(torch.cat([self.normalize(obs), x, time], dim=1))

    def forward(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        x = ddim_sample(self._denoise, self.alpha_bars, self.timesteps, obs, noise)
        return x.view(obs.shape[0], self.horizon, -1) * self.action_scale


def build_student(kind: str, obs_rep: Representation, action_rep: Representation, hidden_dims: Sequence[int],
                  activation: str, diffusion: DiffusionConfig, action_scale: float) -> nn.Module:
    if kind == "gaussian":
        return GaussianStudent(plain(obs_rep), plain(action_rep), hidden_dims, activation)
    if kind == "equi-gaussian":
        return GaussianStudent(obs_rep, action_rep, hidden_dims, activation)
    if kind == "equi-diffusion":
        return DiffusionStudent(obs_rep, action_rep, hidden_dims, activation, diffusion, action_scale)
    raise ValueError(f"unknown student {kind!r}; choose from {list(STUDENTS)}")
