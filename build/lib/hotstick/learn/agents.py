"""PER-DDPG, DDPG and DQN on the same task and observation.

DDPG (Lillicrap et al. 2016) with the paper's TD target (its equations 12-13):
    y = r + gamma^m (1 - done) Q'(s', mu'(s')),   L_critic = mean_i w_i (Q(s_i, a_i) - y_i)^2
where m = 1 is the paper's target and m > 1 an n-step transition (`learn.nstep`: r is then the
discounted sum of m rewards and s' the state m steps on).
Plain DDPG overestimates here: its critic ran away (mean Q ~ +180 against true returns ~ -10 after
80k steps). Three well-known corrections (Fujimoto et al. 2018, TD3) are options, on in the default
preset and off in the paper preset: twin critics with y from the smaller target (`twin_critics`),
clipped noise on the target action (`target_noise`), and one actor update per `policy_delay`
critic updates.
with w_i the importance-sampling weights of prioritized replay (all 1 for uniform replay), and the
TD errors y - Q returned so the buffer can update priorities. PER-DDPG is DDPG with a
`PrioritizedReplay`; the agent does not know which buffer it has. DQN (Mnih et al. 2015) on
`networks.discrete_actions`, Huber loss, epsilon-greedy, target network.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hotstick.core.observation import LAYOUT
from hotstick.learn.checkpoint import CheckpointError, load_checkpoint
from hotstick.learn.config import TrainConfig, from_jsonable, with_family_defaults
from hotstick.learn.networks import Actor, Critic, QNetwork, discrete_actions
from hotstick.learn.replay import Batch


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float32)


@torch.no_grad()
def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, in one fused call per module; buffers copied."""
    Polyak([(target, source)], tau)()


class Polyak:
    """target <- (1 - tau) target + tau source over fixed pairs of modules, buffers copied.

    The parameter and buffer lists are gathered once: walking the modules for them cost about as much
    as the fused arithmetic (~0.1 ms a pair, three pairs every update). `load_state_dict` copies into
    the same tensors, so the lists stay valid across a resume."""

    def __init__(self, pairs: list[tuple[torch.nn.Module, torch.nn.Module]], tau: float) -> None:
        self.tau = tau
        self._targets = [p for t, _ in pairs for p in t.parameters()]
        self._sources = [p for _, s in pairs for p in s.parameters()]
        self._target_buffers = [b for t, _ in pairs for b in t.buffers()]
        self._source_buffers = [b for _, s in pairs for b in s.buffers()]

    @torch.no_grad()
    def __call__(self) -> None:
        torch._foreach_mul_(self._targets, 1.0 - self.tau)
        torch._foreach_add_(self._targets, self._sources, alpha=self.tau)
        for tb, sb in zip(self._target_buffers, self._source_buffers):
            tb.copy_(sb)


def _adam(params, lr: float) -> torch.optim.Optimizer:
    # The fused CPU kernel is several times faster than the per-parameter loop for these small nets.
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


class DDPGAgent:
    """Actor-critic with target networks and Gaussian exploration in normalized action space."""

    TARGET_NOISE_CLIP = 0.5
    """Target policy smoothing's noise is clipped to this many units of the actor's cap (TD3's c)."""

    def __init__(self, obs_size: int, cfg: TrainConfig) -> None:
        """The networks, targets and optimizers of `cfg` (resolved: `learn.config.with_family_defaults`)
        for observations of `obs_size` floats."""
        if cfg.deployed_actor not in ("online", "target"):
            raise ValueError(f"deployed_actor = {cfg.deployed_actor!r}: must be 'online' or 'target'")
        if cfg.clearance_floor is None:
            raise ValueError("clearance_floor = None: resolve the family's defaults first (with_family_defaults)")
        self.actor = Actor(
            obs_size,
            cfg.hidden,
            speed_fraction=cfg.max_speed_fraction,
            approach_slowdown_m=cfg.approach_slowdown_m,
            approach_floor=cfg.approach_floor,
            clearance_slowdown_m=cfg.clearance_slowdown_m,
            clearance_floor=cfg.clearance_floor,
        )
        self.critic = Critic(obs_size, cfg.hidden, layer_norm=cfg.critic_layer_norm)
        self.critic.norm = self.actor.norm  # one set of observation statistics, shared
        self.critic2 = Critic(obs_size, cfg.hidden, layer_norm=cfg.critic_layer_norm) if cfg.twin_critics else None
        if self.critic2 is not None:
            self.critic2.norm = self.actor.norm
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic2_target = copy.deepcopy(self.critic2) if self.critic2 is not None else None
        if self.critic2_target is not None:  # both copy the one online normalizer in the same soft update,
            self.critic2_target.norm = self.critic_target.norm  # so one module holds it, as online
        self.actor_opt = _adam(self.actor.parameters(), cfg.actor_lr)
        critic_params = list(self.critic.parameters())
        if self.critic2 is not None:
            critic_params += list(self.critic2.parameters())
        self.critic_opt = _adam(critic_params, cfg.critic_lr)
        self._critic_params = list(self.critic.parameters())  # frozen for the actor step
        self._polyak_actor = Polyak([(self.actor_target, self.actor)], cfg.tau)
        critic_pairs = [(self.critic_target, self.critic)]
        if self.critic2 is not None:
            critic_pairs.append((self.critic2_target, self.critic2))
        self._polyak_critics = Polyak(critic_pairs, cfg.tau)
        # Actions live in the task's normalized units, |a| <= the actor's cap in that state; the noise
        # is given per unit of cap and scales with it (near the target, with the approach slowdown).
        self.gamma, self.tau, self.noise_std = cfg.gamma, cfg.tau, cfg.exploration_noise
        self.target_noise, self.target_noise_clip = cfg.target_noise, self.TARGET_NOISE_CLIP
        self.policy_delay = max(1, int(cfg.policy_delay))
        self.bc_weight = cfg.demo_bc_weight
        self.action_l2, self.action_smoothness = cfg.action_l2, cfg.action_smoothness
        self.n_updates = 0
        """Critic updates so far: the phase of the actor's delayed updates (set on resume)."""
        self.deployed_actor = cfg.deployed_actor
        """Which actor acts when not exploring and is exported: the online one, or its Polyak average."""

    def observe(self, obs: np.ndarray) -> None:
        """Update the observation statistics from a batch of raw observations (targets follow in
        the soft updates, which copy buffers)."""
        self.actor.norm.update(_t(np.atleast_2d(obs)))

    @torch.inference_mode()
    def act(self, obs: np.ndarray, rng: np.random.Generator, explore: bool) -> np.ndarray:
        """The online actor's action with exploration noise, or the deployed policy's without."""
        if explore:
            x = _t(obs)[None]
            cap = self.actor.cap(x)  # once, for the action and its noise
            action = (self.actor.fraction_of_cap(x) * cap)[0].numpy()
            return self._noisy(action, float(cap[0, 0]), rng)
        return self.policy.normalized(_t(obs)[None])[0].numpy()

    @torch.inference_mode()
    def explore(self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """`action` with Gaussian exploration noise, held to the actor's cap in the state of `obs`."""
        return self._noisy(action, float(self.actor.cap(_t(obs)[None])[0, 0]), rng)

    def _noisy(self, action: np.ndarray, cap: float, rng: np.random.Generator) -> np.ndarray:
        return np.clip(action + rng.normal(scale=self.noise_std * cap, size=action.shape), -cap, cap)

    def update(self, batch: Batch, demos: Batch | None = None) -> tuple[dict[str, float], np.ndarray]:
        """One critic step (and an actor step every `policy_delay`); the TD errors of `batch`.

        With `demos` (transitions of the scripted reach) and `bc_weight` > 0, the actor step also pulls
        the policy toward the demonstrated action where the critic rates that action higher than the
        policy's own (the Q-filter of Nair et al. 2018), scaled by mean |Q| as in TD3+BC (Fujimoto and
        Gu 2021) so the weight does not depend on the reward scale. Once the policy beats the
        demonstrations the filter turns the term off by itself."""
        obs, act, rew = _t(batch.obs), _t(batch.action), _t(batch.reward)
        nxt, done, w = _t(batch.next_obs), _t(batch.done), _t(batch.weights)
        discount = self.gamma ** _t(batch.steps)  # gamma^m for an m-step transition (learn.nstep)
        with torch.no_grad():
            cap = self.actor_target.cap(nxt)  # once, for the action and its noise (= `normalized`)
            a_next = self.actor_target.fraction_of_cap(nxt) * cap
            if self.target_noise > 0:
                eps = torch.randn_like(a_next) * self.target_noise
                eps = eps.clamp(-self.target_noise_clip, self.target_noise_clip)
                a_next = torch.maximum(torch.minimum(a_next + eps * cap, cap), -cap)
            z_next = self.critic_target.norm(nxt)  # the twin targets share one normalizer
            q_next = self.critic_target.from_normalized(z_next, a_next)
            if self.critic2_target is not None:
                q_next = torch.minimum(q_next, self.critic2_target.from_normalized(z_next, a_next))
            y = rew + discount * (1.0 - done) * q_next
        z = self.critic.norm(obs)  # the actor's normalizer, shared by both critics: normalized once
        q = self.critic.from_normalized(z, act)
        td = y - q
        critic_loss = (w * td.pow(2)).mean()
        if self.critic2 is not None:
            critic_loss = critic_loss + (w * (y - self.critic2.from_normalized(z, act)).pow(2)).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.n_updates += 1
        stats = {"critic_loss": critic_loss.item(), "q_mean": q.detach().mean().item()}

        if self.n_updates % self.policy_delay == 0:
            for p in self._critic_params:  # the actor step needs dQ/da, not the critic's own gradients
                p.requires_grad_(False)
            # The regularizers weigh the action in units of the cap, alike near the target and far from it.
            u = self.actor.net(z)  # = fraction_of_cap(obs), on the shared normalized batch
            q_pi = self.critic.from_normalized(z, u * self.actor.cap(obs))
            actor_loss = -q_pi.mean()
            if self.action_l2 > 0:
                l2 = u.pow(2).mean()
                actor_loss = actor_loss + self.action_l2 * l2
                stats["action_l2"] = l2.item()
            if self.action_smoothness > 0:
                smooth = (u - self.actor.fraction_of_cap(nxt)).pow(2).mean()
                actor_loss = actor_loss + self.action_smoothness * smooth
                stats["action_smoothness"] = smooth.item()
            if demos is not None and self.bc_weight > 0:
                d_obs, d_act = _t(demos.obs), _t(demos.action)
                d_pi = self.actor.normalized(d_obs)
                with torch.no_grad():
                    better = (self.critic(d_obs, d_act) > self.critic(d_obs, d_pi)).float()
                bc = (better * (d_pi - d_act).pow(2).sum(-1)).mean()
                actor_loss = actor_loss + self.bc_weight * q_pi.abs().mean().detach() * bc
                stats["bc_loss"], stats["bc_kept"] = bc.item(), better.mean().item()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            for p in self._critic_params:
                p.requires_grad_(True)
            stats["actor_loss"] = actor_loss.item()
            self._polyak_actor()
        self._polyak_critics()
        return stats, td.detach().numpy()

    def modules(self) -> dict[str, torch.nn.Module]:
        mods = {
            "actor": self.actor,
            "critic": self.critic,
            "actor_target": self.actor_target,
            "critic_target": self.critic_target,
        }
        if self.critic2 is not None:
            mods |= {"critic2": self.critic2, "critic2_target": self.critic2_target}
        return mods

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_opt": self.actor_opt, "critic_opt": self.critic_opt}

    @property
    def policy(self) -> torch.nn.Module:
        """The module evaluation runs and an export takes: raw observation -> rad/s."""
        return self.actor_target if self.deployed_actor == "target" else self.actor


class DQNAgent:
    """Q-learning on a discrete action set with a target network and epsilon-greedy exploration."""

    def __init__(self, obs_size: int, cfg: TrainConfig) -> None:
        """The Q network, its target and optimizer of `cfg` (its `critic_lr`) for `obs_size` floats."""
        self.q = QNetwork(obs_size, cfg.hidden, discrete_actions())
        self.q_target = copy.deepcopy(self.q)
        self.opt = _adam(self.q.parameters(), cfg.critic_lr)
        self._polyak = Polyak([(self.q_target, self.q)], cfg.tau)
        self.gamma, self.tau, self.epsilon = cfg.gamma, cfg.tau, cfg.dqn_epsilon
        self.n_updates = 0
        """Updates so far (as DDPGAgent's; restored on resume)."""
        self.n_actions = self.q.actions.shape[0]

    def observe(self, obs: np.ndarray) -> None:
        self.q.norm.update(_t(np.atleast_2d(obs)))

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator, explore: bool) -> np.ndarray:
        if explore and rng.random() < self.epsilon:
            k = int(rng.integers(self.n_actions))
        else:
            k = int(self.q.q_values(_t(obs)[None]).argmax())
        return self.q.actions[k].numpy().copy()

    def _action_index(self, act: torch.Tensor) -> torch.Tensor:
        # Stored actions are rows of the action table; find which (exact match, nearest for safety).
        return torch.cdist(act, self.q.actions).argmin(dim=1)

    def update(self, batch: Batch) -> tuple[dict[str, float], np.ndarray]:
        obs, act, rew = _t(batch.obs), _t(batch.action), _t(batch.reward)
        nxt, done, w = _t(batch.next_obs), _t(batch.done), _t(batch.weights)
        discount = self.gamma ** _t(batch.steps)  # gamma^m for an m-step transition (learn.nstep)
        idx = self._action_index(act)
        with torch.no_grad():
            # Double DQN target: the online net picks, the target net evaluates.
            best = self.q.q_values(nxt).argmax(dim=1, keepdim=True)
            y = rew + discount * (1.0 - done) * self.q_target.q_values(nxt).gather(1, best).squeeze(1)
        q = self.q.q_values(obs).gather(1, idx[:, None]).squeeze(1)
        td = y - q
        loss = (w * F.smooth_l1_loss(q, y, reduction="none")).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q.parameters(), 10.0)
        self.opt.step()
        self.n_updates += 1
        self._polyak()
        return {"q_loss": loss.item(), "q_mean": q.detach().mean().item()}, td.detach().numpy()

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"q": self.q, "q_target": self.q_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    @property
    def policy(self) -> torch.nn.Module:
        return self.q


def make_agent(cfg: TrainConfig, n: int = LAYOUT.size) -> DDPGAgent | DQNAgent:
    """The agent of `cfg` for observations of `n` floats (options left None take the family's)."""
    cfg = with_family_defaults(cfg)
    return DQNAgent(n, cfg) if cfg.algo == "dqn" else DDPGAgent(n, cfg)


def load_agent(checkpoint: Path, older_layout_ok: bool = False, actor: str | None = None):
    """The agent of a checkpoint with its weights (and the config it was trained with). With
    `older_layout_ok`, an agent of an older observation layout (its `obs_size` floats lead this one's).
    `actor` ("online" or "target") overrides the deployed actor the run recorded, in the returned config
    too; CheckpointError for a DQN checkpoint, which has no actor."""
    ck = load_checkpoint(checkpoint, older_layout_ok=older_layout_ok)
    cfg = from_jsonable(ck["config"])
    if actor is not None:
        if cfg.algo == "dqn":
            raise CheckpointError(f"{checkpoint}: a dqn checkpoint has no actor to choose (--actor {actor})")
        cfg = dataclasses.replace(cfg, deployed_actor=actor)
        ck["config"] = {**ck["config"], "deployed_actor": actor}
    agent = make_agent(cfg, ck["layout"].size)
    for k, m in agent.modules().items():
        if k in ck["modules"]:
            m.load_state_dict(ck["modules"][k])
    return agent, cfg, ck
