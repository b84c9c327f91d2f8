"""Actor, critic and Q-networks, with observation normalization and action scaling inside the modules.

Both live in registered buffers, so `state_dict` checkpoints carry them and an ONNX export of
`Actor` is the whole controller-side computation: raw observation in, joint velocity in rad/s out.
"""

from __future__ import annotations

import torch
from torch import nn

from hotstick.core.observation import SLICES
from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS

CLIP_STD = 5.0
SLOWED_FROM_CAPSULE = 2
"""The clearance slowdown watches obstacles from this capsule on (the elbow): the shoulder and upper
arm sit by the ground by construction."""


class ObservationNormalizer(nn.Module):
    """(obs - mean) / std, clipped to +-5 std; statistics updated by the trainer, not by gradients."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, batch: torch.Tensor) -> None:
        """Merge a batch of raw observations into the running mean and variance (Chan et al.)."""
        b_mean, b_var, n = batch.mean(0), batch.var(0, unbiased=False), batch.shape[0]
        total = self.count + n
        delta = b_mean - self.mean
        self.mean += delta * (n / total).float()
        m2 = self.var * self.count.float() + b_var * n + delta**2 * (self.count * n / total).float()
        self.var.copy_(m2 / total.float())
        self.count.copy_(total)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp((obs - self.mean) / torch.sqrt(self.var + 1e-8), -CLIP_STD, CLIP_STD)


def mlp(sizes: list[int], out_act: nn.Module | None = None, layer_norm: bool = False) -> nn.Sequential:
    """Linear layers with ReLU between them; with `layer_norm`, a LayerNorm before each ReLU."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy. `forward` gives rad/s (the export contract); `normalized` the task's normalized action."""

    def __init__(
        self,
        obs_size: int,
        hidden: tuple[int, ...],
        n_joints: int = N_JOINTS,
        speed_fraction: float = 1.0,
        approach_slowdown_m: float = 0.0,
        approach_floor: float = 0.2,
        clearance_slowdown_m: float = 0.0,
        clearance_floor: float = 0.3,
    ) -> None:
        super().__init__()
        self.norm = ObservationNormalizer(obs_size)
        self.net = mlp([obs_size, *hidden, n_joints], nn.Tanh())
        self.speed_fraction = float(speed_fraction)
        """The largest command, as a fraction of every joint's speed limit (`TrainConfig.max_speed_fraction`)."""
        self.approach_slowdown_m = float(approach_slowdown_m)
        """Within this distance of the target the largest command shrinks (`TrainConfig.approach_slowdown_m`)."""
        self.approach_floor = float(approach_floor)
        self.clearance_slowdown_m = float(clearance_slowdown_m)
        """Within this clearance of a hazard the largest command shrinks (`TrainConfig.clearance_slowdown_m`)."""
        self.clearance_floor = float(clearance_floor)
        tt = SLICES["tip_to_target_m"]
        self._tip_to_target = (tt.start, tt.stop)
        od, cm = SLICES["obstacle_distance_m"], SLICES["conductor_margin_m"]
        # The elbow onward and the tool against obstacles, the conductive arm against the MAD.
        self._clearances = (od.start + SLOWED_FROM_CAPSULE, od.stop, cm.start, cm.stop)
        self.register_buffer("action_scale", torch.as_tensor(DQ_MAX_RAD_S, dtype=torch.float32))

    def cap(self, obs: torch.Tensor) -> torch.Tensor:
        """The largest |normalized action| in each observation's state, shape (..., 1): the speed
        fraction, less near the target with the approach slowdown and near a hazard with the
        clearance slowdown. Computed from the raw observation, so the export carries it and noise
        added outside can be held to it."""
        cap = torch.full((*obs.shape[:-1], 1), self.speed_fraction, dtype=obs.dtype)
        if self.approach_slowdown_m > 0:
            a, b = self._tip_to_target
            d = torch.sqrt(torch.sum(obs[..., a:b] ** 2, dim=-1, keepdim=True))
            ramp = torch.clamp(d / self.approach_slowdown_m, max=1.0)
            cap = cap * (self.approach_floor + (1.0 - self.approach_floor) * ramp)
        if self.clearance_slowdown_m > 0:
            o0, o1, c0, c1 = self._clearances
            nearest = torch.minimum(
                torch.amin(obs[..., o0:o1], dim=-1, keepdim=True), torch.amin(obs[..., c0:c1], dim=-1, keepdim=True)
            )
            ramp = torch.clamp(nearest / self.clearance_slowdown_m, min=0.0, max=1.0)
            cap = cap * (self.clearance_floor + (1.0 - self.clearance_floor) * ramp)
        return cap

    def fraction_of_cap(self, obs: torch.Tensor) -> torch.Tensor:
        """The action as a fraction of the cap in each state, in [-1, 1] (what the actor's loss terms weigh)."""
        return self.net(self.norm(obs))

    def normalized(self, obs: torch.Tensor) -> torch.Tensor:
        """The task's normalized action (a fraction of each joint's speed limit), |a| <= cap(obs)."""
        return self.fraction_of_cap(obs) * self.cap(obs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # Clipping after scaling is a no-op for tanh, but states the contract in the graph itself.
        scaled = self.normalized(obs) * self.action_scale
        return torch.maximum(torch.minimum(scaled, self.action_scale), -self.action_scale)


class Critic(nn.Module):
    """Q(s, a) for normalized actions; shares the actor's observation statistics (copied in)."""

    def __init__(
        self, obs_size: int, hidden: tuple[int, ...], n_joints: int = N_JOINTS, layer_norm: bool = False
    ) -> None:
        super().__init__()
        self.norm = ObservationNormalizer(obs_size)
        self.net = mlp([obs_size + n_joints, *hidden, 1], layer_norm=layer_norm)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.from_normalized(self.norm(obs), action)

    def from_normalized(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q of already normalized observations (`self.norm(obs)`), for callers that share one
        normalized batch between networks with the same statistics."""
        return self.net(torch.cat([z, action], dim=-1)).squeeze(-1)


def discrete_actions(n_joints: int = 6, speed: float = 0.6) -> torch.Tensor:
    """DQN's action set: stand still, or move one joint at +-`speed` of its limit (2n + 1 actions)."""
    rows = [torch.zeros(n_joints)]
    for j in range(n_joints):
        for s in (speed, -speed):
            a = torch.zeros(n_joints)
            a[j] = s
            rows.append(a)
    return torch.stack(rows)


class QNetwork(nn.Module):
    """Q-values of the discrete action set; `forward` gives the greedy action in rad/s (export)."""

    def __init__(self, obs_size: int, hidden: tuple[int, ...], actions: torch.Tensor) -> None:
        super().__init__()
        self.norm = ObservationNormalizer(obs_size)
        self.net = mlp([obs_size, *hidden, actions.shape[0]])
        self.register_buffer("actions", actions.float())
        self.register_buffer("action_scale", torch.as_tensor(DQ_MAX_RAD_S, dtype=torch.float32))

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(obs))

    def normalized(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actions[self.q_values(obs).argmax(dim=-1)]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.normalized(obs) * self.action_scale
