import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import hotstick.sim.gym_env  # noqa: F401  (registers the id)
from hotstick.sim.gym_env import ENV_ID, LiveLineReachEnv


def test_env_checker_passes():
    env = LiveLineReachEnv("paper", "random")
    check_env(env, skip_render_check=True)


def test_registered_id_and_an_episode():
    env = gym.make(ENV_ID, scenarios="liveline", mode="episodes")
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    done = False
    steps = 0
    while not done:
        obs, _reward, terminated, truncated, info = env.step(env.action_space.sample() * 0.2)
        done = terminated or truncated
        steps += 1
    assert info["outcome"] in ("success", "collision", "clearance", "incomplete")
    assert info["region"] in (1, 2, 3)
    assert truncated == (info["outcome"] == "incomplete")
    assert steps <= 200


def test_render_rgb_array():
    env = LiveLineReachEnv("paper", "single", render_mode="rgb_array", render_size=(60, 80))
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (60, 80, 3) and frame.std() > 1
    assert np.isfinite(frame).all()
