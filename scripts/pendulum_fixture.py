"""Writes sim/fixtures/pendulum-v1.json: Gymnasium Pendulum-v1 trajectories under random actions.

Each episode records the initial state, the actions (drawn in ±2.5 so that clipping is exercised),
every observation, float64 state, reward and flag. tests/pendulum_conformance.rs replays them.
Run through deploy/cash fixtures (it creates the reference venv first).
"""
import json
import sys

import gymnasium as gym
import numpy as np


def main(path: str) -> None:
    episodes = []
    for seed in range(5):
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=seed)
        state = [float(x) for x in env.unwrapped.state]
        rng = np.random.default_rng(100 + seed)
        actions, observations, rewards, terminated, truncated = [], [obs.tolist()], [], [], []
        states = [state]
        while True:
            action = rng.uniform(-2.5, 2.5, size=(1,)).astype(np.float32)
            obs, reward, term, trunc, _ = env.step(action)
            actions.append(action.tolist())
            observations.append(obs.tolist())
            states.append([float(x) for x in env.unwrapped.state])
            rewards.append(float(reward))
            terminated.append(bool(term))
            truncated.append(bool(trunc))
            if term or trunc:
                break
        episodes.append(dict(seed=seed, initial_state=state, actions=actions,
                             observations=observations, states=states, rewards=rewards,
                             terminated=terminated, truncated=truncated))
    out = dict(env="Pendulum-v1", gymnasium=gym.__version__, numpy=np.__version__,
               episodes=episodes)
    with open(path, "w") as f:
        json.dump(out, f)
        f.write("\n")


if __name__ == "__main__":
    main(sys.argv[1])
