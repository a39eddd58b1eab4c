"""Env steps/s of a reference environment on one thread, random actions, resets included.

Usage: bench_env_reference.py <walker2d-v5|humanoid-v5|dmc-walker-walk> <seconds>
Prints one number: steps per second. Actions are drawn up front in a block (as sim/benches/env.rs
does on our side) so that neither side times its random number generator. Run by
`deploy/cash bench env`, which alternates it with our measurements.
"""
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")


def gymnasium_stepper(gym_id):
    import gymnasium as gym
    env = gym.make(gym_id)
    env.reset(seed=0)
    seed = [0]

    def step(action):
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            seed[0] += 1
            env.reset(seed=seed[0])
    return step, env.action_space


def dm_control_stepper(task):
    from dm_control import suite
    env = suite.load("walker", task, task_kwargs={"random": 0})
    env.reset()

    def step(action):
        if env.step(action).last():
            env.reset()
    spec = env.action_spec()
    return step, spec


def main(name, seconds):
    if name.startswith("dmc-walker-"):
        step, _ = dm_control_stepper(name[len("dmc-walker-"):])
        low, high, dim, dtype = -1.0, 1.0, 6, np.float64
    else:
        gym_id = {"walker2d-v5": "Walker2d-v5", "humanoid-v5": "Humanoid-v5"}[name]
        step, space = gymnasium_stepper(gym_id)
        low, high, dim, dtype = space.low[0], space.high[0], space.shape[0], np.float32
    actions = np.random.default_rng(0).uniform(low, high, size=(4096, dim)).astype(dtype)
    for a in actions[:200]:  # warm-up
        step(a)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for a in actions[:512]:
            step(a)
        steps += 512
        actions = np.roll(actions, 512, axis=0)
    print(steps / (time.perf_counter() - start))


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
