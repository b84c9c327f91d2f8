"""Gymnasium adapter: the same task for Stable-Baselines3, CleanRL and friends.

    import gymnasium as gym
    env = gym.make("hotstick/LiveLineReach-v0", scenarios="liveline", mode="random")

`terminated` is success, collision or a clearance violation; `truncated` is the time limit.
`info` carries the outcome (name), the target's region and the smallest clearance margin so far.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from hotstick.core.observation import LAYOUT
from hotstick.core.robot import N_JOINTS
from hotstick.core.scenario import Scenario
from hotstick.sim.episodes import episode_source
from hotstick.sim.task import Outcome, TaskConfig, make_env

ENV_ID = "hotstick/LiveLineReach-v0"


class LiveLineReachEnv(gym.Env):
    """`sim.task.LiveLineReach` behind the Gymnasium API."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        scenarios: str | Path | Scenario = "liveline",
        mode: str = "random",
        episode_index: int = 0,
        config: TaskConfig | None = None,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (480, 640),
    ) -> None:
        self._source_args = (scenarios, mode, episode_index)
        self._config = config or TaskConfig()
        self._env = make_env(episode_source(scenarios, mode, episode_index), self._config, seed=0)
        self.render_mode = render_mode
        self._render_size = render_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(LAYOUT.size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(N_JOINTS,), dtype=np.float32)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self._config.control_timestep_s)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            # A new source too, so that a seed fixes the sequence of scenes and episodes.
            self._env = make_env(episode_source(*self._source_args), self._config, seed=seed)
        ts = self._env.reset()
        return ts.observation["observation"], self._info(ts)

    def step(self, action):
        ts = self._env.step(np.asarray(action, dtype=np.float64))
        outcome = Outcome(int(ts.observation["outcome"]))
        terminated = outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.CLEARANCE)
        truncated = bool(ts.last()) and not terminated
        return ts.observation["observation"], float(ts.reward), terminated, truncated, self._info(ts)

    def _info(self, ts) -> dict[str, Any]:
        o = ts.observation
        return {
            "outcome": Outcome(int(o["outcome"])).name.lower(),
            "region": int(o["region"]),
            "min_conductor_margin_m": float(o["min_conductor_margin_m"]),
            "tip_distance_m": float(o["tip_distance_m"]),
        }

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        h, w = self._render_size
        return self._env.physics.render(height=h, width=w, camera_id="overview")

    @property
    def dm_env(self):
        """The underlying dm_control Environment."""
        return self._env


def register_envs() -> None:
    """Register the environment id (also called by Gymnasium's plugin entry point)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="hotstick.sim.gym_env:LiveLineReachEnv", max_episode_steps=None)


register_envs()
