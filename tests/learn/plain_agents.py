"""Agents of plain DDPG and DQN for the tests: a `TrainConfig` with every addition of the recipe off
(one critic, no target noise, no delay, no penalties, full speed, no slowdowns), the rest given."""

from hotstick.learn.agents import DDPGAgent, DQNAgent
from hotstick.learn.config import TrainConfig

PLAIN_DDPG = {
    "twin_critics": False,
    "target_noise": 0.0,
    "policy_delay": 1,
    "action_l2": 0.0,
    "max_speed_fraction": 1.0,
    "approach_slowdown_m": 0.0,
    "clearance_slowdown_m": 0.0,
    "clearance_floor": 0.3,
    "deployed_actor": "online",
}


def plain_ddpg(obs_size, hidden, actor_lr, critic_lr, gamma, tau, exploration_noise=0.1, **options) -> DDPGAgent:
    cfg = TrainConfig(
        hidden=hidden,
        actor_lr=actor_lr,
        critic_lr=critic_lr,
        gamma=gamma,
        tau=tau,
        exploration_noise=exploration_noise,
        **{**PLAIN_DDPG, **options},
    )
    return DDPGAgent(obs_size, cfg)


def plain_dqn(obs_size, hidden, lr, gamma, tau, epsilon) -> DQNAgent:
    return DQNAgent(
        obs_size, TrainConfig(algo="dqn", hidden=hidden, critic_lr=lr, gamma=gamma, tau=tau, dqn_epsilon=epsilon)
    )
