"""Writes sim/fixtures/walker2d-v5.json: Gymnasium Walker2d-v5 trajectories under random actions.

Each episode records the state after reset (qpos, qvel), the float32 actions (drawn in ±1.2, beyond
the control range, which MuJoCo clamps, or in ±0.05), every float64 observation and state, reward and flag.
tests/walker2d_conformance.rs replays them. Run through deploy/cash fixtures.
"""
import json
import sys

import gymnasium as gym
import mujoco
import numpy as np


def main(path: str) -> None:
    episodes = []
    # Three episodes of wild actions (they fall within tens of steps) and two of gentle ones.
    for seed, scale in [(0, 1.2), (1, 1.2), (2, 1.2), (3, 0.05), (4, 0.05)]:
        env = gym.make("Walker2d-v5")
        obs, _ = env.reset(seed=seed)
        data = env.unwrapped.data
        initial = dict(qpos=data.qpos.tolist(), qvel=data.qvel.tolist())
        rng = np.random.default_rng(200 + seed)
        actions, observations, states, rewards, terminated, truncated = [], [obs.tolist()], [], [], [], []
        while True:
            action = rng.uniform(-scale, scale, size=(6,)).astype(np.float32)
            obs, reward, term, trunc, _ = env.step(action)
            actions.append(action.tolist())
            observations.append(obs.tolist())
            states.append(data.qpos.tolist() + data.qvel.tolist())
            rewards.append(float(reward))
            terminated.append(bool(term))
            truncated.append(bool(trunc))
            if term or trunc:
                break
        episodes.append(dict(seed=seed, initial=initial, actions=actions, observations=observations,
                             states=states, rewards=rewards, terminated=terminated,
                             truncated=truncated))
    out = dict(env="Walker2d-v5", gymnasium=gym.__version__, mujoco=mujoco.__version__,
               numpy=np.__version__, episodes=episodes)
    with open(path, "w") as f:
        json.dump(out, f)
        f.write("\n")


if __name__ == "__main__":
    main(sys.argv[1])
