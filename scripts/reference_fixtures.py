"""Writes sim/fixtures/<env>.json: reference trajectories from Gymnasium and dm_control.

Every fixture has one format, which is also what `cash-replay` reads: the state right after the
reference's reset (qpos, qvel), the float32 actions, and what the reference returned: every
observation (float64; Pendulum's float32 widened), qpos ++ qvel after each step, reward and flags.
Actions are drawn beyond the control range in some episodes (the references clip or MuJoCo
clamps) and gently in others (longer episodes). sim/tests/conformance.rs replays them.
Run through deploy/cash fixtures (it creates the reference venv first).
"""
import json
import os
import sys

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")


def record(episodes, seed, initial, obs, step, act_dim, scale, rng):
    actions, observations, states, rewards, terminated, truncated = [], [obs], [], [], [], []
    while True:
        action = rng.uniform(-scale, scale, size=(act_dim,)).astype(np.float32)
        obs, state, reward, term, trunc = step(action)
        actions.append(action.tolist())
        observations.append(obs)
        states.append(state)
        rewards.append(float(reward))
        terminated.append(bool(term))
        truncated.append(bool(trunc))
        if term or trunc:
            break
    episodes.append(dict(seed=seed, initial=initial, actions=actions, observations=observations,
                         states=states, rewards=rewards, terminated=terminated,
                         truncated=truncated))


def gymnasium_fixture(gym_id, runs):
    import gymnasium as gym
    episodes = []
    for seed, scale in runs:
        env = gym.make(gym_id)
        obs, _ = env.reset(seed=seed)
        u = env.unwrapped
        if gym_id == "Pendulum-v1":
            joint = lambda: [float(x) for x in u.state]
            initial = dict(qpos=[float(u.state[0])], qvel=[float(u.state[1])])
        else:
            joint = lambda: u.data.qpos.tolist() + u.data.qvel.tolist()
            initial = dict(qpos=u.data.qpos.tolist(), qvel=u.data.qvel.tolist())

        def step(action):
            obs, reward, term, trunc, _ = env.step(action)
            return obs.astype(np.float64).tolist(), joint(), reward, term, trunc

        record(episodes, seed, initial, obs.astype(np.float64).tolist(), step,
               env.action_space.shape[0], scale, np.random.default_rng(200 + seed))
    return dict(reference="gymnasium " + gym.__version__, episodes=episodes)


def dm_control_fixture(task, runs):
    from importlib.metadata import version
    from dm_control import suite
    episodes = []
    flat = lambda o: np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in o.values()])
    for seed, scale in runs:
        env = suite.load("walker", task, task_kwargs={"random": seed})
        ts = env.reset()
        p = env.physics
        initial = dict(qpos=p.data.qpos.tolist(), qvel=p.data.qvel.tolist())

        def step(action):
            ts = env.step(action.astype(np.float64))
            state = p.data.qpos.tolist() + p.data.qvel.tolist()
            return flat(ts.observation).tolist(), state, ts.reward, ts.discount == 0.0, ts.last()

        record(episodes, seed, initial, flat(ts.observation).tolist(), step, 6, scale,
               np.random.default_rng(300 + seed))
    return dict(reference="dm_control " + version("dm-control"), episodes=episodes)


FIXTURES = {
    "pendulum-v1": lambda: gymnasium_fixture("Pendulum-v1", [(s, 2.5) for s in range(5)]),
    "walker2d-v5": lambda: gymnasium_fixture(
        "Walker2d-v5", [(0, 1.2), (1, 1.2), (2, 1.2), (3, 0.05), (4, 0.05)]),
    "humanoid-v5": lambda: gymnasium_fixture(
        "Humanoid-v5", [(0, 0.5), (1, 0.5), (2, 0.5), (3, 0.05), (4, 0.05)]),
    "dmc-walker-stand": lambda: dm_control_fixture("stand", [(0, 1.2), (1, 0.3)]),
    "dmc-walker-walk": lambda: dm_control_fixture("walk", [(2, 1.2)]),
    "dmc-walker-run": lambda: dm_control_fixture("run", [(3, 0.5)]),
}


def main(folder, names):
    import mujoco
    for name in names or FIXTURES:
        out = dict(env=name, mujoco=mujoco.__version__, numpy=np.__version__, **FIXTURES[name]())
        with open(os.path.join(folder, name + ".json"), "w") as f:
            json.dump(out, f)
            f.write("\n")
        steps = sum(len(e["actions"]) for e in out["episodes"])
        print(f"{name}: {len(out['episodes'])} episodes, {steps} steps ({out['reference']})")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
