"""PyTorch reference of cash-rl's ARC planner (LOOP), for `deploy/cash bench arc`.

Usage:
  bench_arc_reference.py plan <cpu|paper> <batch> <seconds>    -> env plans/s

The same computation as planner/src/arc.rs, written the way one would in PyTorch (every
environment, elite member and particle in one batched tensor; the members' layers as batched
matrix products): SAC's actor proposes sequences stepped through a random elite member; each
iteration samples the population from a normal truncated at 2 std and narrowed to the bounds,
repeats every sequence for the particles, propagates it H - 1 sampled steps through every elite
member (Swish MLPs predicting mean and softly bounded log-variance of [reward, change of the
observation], standardised inputs and targets), adds gamma^(H-1) Q1(s, a) at the last step,
weights by exp(kappa (R - max)) and moves the mean and the smoothed variance. The shapes are the
`cpu` and `paper` presets of proto/src/config/loop_sac.rs on dm_control walker's dimensions
(obs 24, act 6), SAC's networks 2 x 256. One thread (torch.set_num_threads(1)), eager mode, no
gradients. Prints one number.
"""
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(1)
torch.manual_seed(0)

PRESETS = {
    "cpu": dict(members=5, elites=3, hidden=[128] * 3, population=64, actor=4, particles=2, iterations=4),
    "paper": dict(members=7, elites=5, hidden=[200] * 4, population=100, actor=5, particles=4, iterations=5),
}
OBS, ACT, SAC_HIDDEN = 24, 6, 256
HORIZON, KAPPA, ALPHA, INIT_STD, TRUNCATION, DISCOUNT = 3, 1.0, 0.1, 0.5, 2.0, 0.99


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Ensemble(nn.Module):
    def __init__(self, members, hidden):
        super().__init__()
        sizes = [OBS + ACT] + hidden + [2 * (1 + OBS)]
        self.w = nn.ParameterList(
            [nn.Parameter(torch.randn(members, a, b) * 0.02) for a, b in zip(sizes[:-1], sizes[1:])]
        )
        self.b = nn.ParameterList([nn.Parameter(torch.zeros(members, 1, b)) for b in sizes[1:]])
        out = 1 + OBS
        self.max_logvar = torch.full((out,), 0.5)
        self.min_logvar = torch.full((out,), -10.0)
        self.in_mean, self.in_std = torch.zeros(OBS + ACT), torch.ones(OBS + ACT)
        self.t_mean, self.t_std = torch.zeros(out), torch.ones(out)

    def predict(self, members, obs, act):
        """obs, act [M, rows, .] for the given members -> mean [r, s'] and std, raw units."""
        x = (torch.cat([obs, act], -1) - self.in_mean) / self.in_std
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            x = torch.baddbmm(b[members], x, w[members])
            if i + 1 < len(self.w):
                x = F.silu(x)
        out = 1 + OBS
        mean, raw = x[..., :out], x[..., out:]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        mean = mean * self.t_std + self.t_mean
        mean = mean + torch.cat([torch.zeros_like(obs[..., :1]), obs], -1)
        return mean, torch.exp(0.5 * logvar) * self.t_std


def sample(mean, std):
    return mean + std * torch.randn_like(mean)


def truncated_normal(shape, bound):
    x = torch.randn(shape)
    bad = x.abs() > bound
    while bad.any():
        x[bad] = torch.randn(int(bad.sum()))
        bad = x.abs() > bound
    return x


class Nets:
    def __init__(self, p):
        self.p = p
        self.policy = mlp([OBS, SAC_HIDDEN, SAC_HIDDEN, 2 * ACT])
        self.q1 = mlp([OBS + ACT, SAC_HIDDEN, SAC_HIDDEN, 1])
        self.ensemble = Ensemble(p["members"], p["hidden"])
        self.elites = torch.arange(p["elites"])


def plan(nets, obs, warm_mean, explore=True):
    p = nets.p
    b, h = obs.shape[0], HORIZON
    n, pa, k = p["population"], p["actor"], p["particles"]
    elites, ne = nets.elites, len(nets.elites)
    # Actor sequences through a random elite per row.
    s = obs.repeat_interleave(pa, 0)
    actor = torch.zeros(b * pa, h, ACT)
    rows = torch.arange(b * pa)
    for t in range(h):
        a = torch.tanh(nets.policy(s)[:, :ACT])
        actor[:, t] = a
        if t + 1 < h:
            mean, std = nets.ensemble.predict(elites, s.expand(ne, -1, -1), a.expand(ne, -1, -1))
            pick = torch.randint(ne, (b * pa,))
            s = sample(mean[pick, rows], std[pick, rows])[:, 1:]
    actor = actor.view(b, pa, h, ACT)
    mean = warm_mean.view(b, h, ACT).clone()
    var = torch.full((b, h, ACT), INIT_STD**2)
    per_env = n + pa
    for _ in range(p["iterations"]):
        room = torch.minimum((mean + 1) / 2, (1 - mean) / 2).clamp(min=0)
        v = torch.minimum(var, room**2)
        eps = truncated_normal((b, n, h, ACT), TRUNCATION)
        seqs = torch.cat([(mean[:, None] + v.sqrt()[:, None] * eps).clamp(-1, 1), actor], 1)
        flat = seqs.repeat_interleave(k, 1).reshape(b * per_env * k, h, ACT)
        r = flat.shape[0]
        s = obs.repeat_interleave(per_env * k, 0).expand(ne, -1, -1)
        total = torch.zeros(ne, r)
        weight = 1.0
        for t in range(h - 1):
            m, sd = nets.ensemble.predict(elites, s, flat[:, t].expand(ne, -1, -1))
            x = sample(m, sd)
            total += weight * x[..., 0]
            s = x[..., 1:]
            weight *= DISCOUNT
        last = flat[:, h - 1].expand(ne, -1, -1)
        q = nets.q1(torch.cat([s, last], -1)).squeeze(-1)
        total += weight * q
        ret = total.mean(0).view(b, per_env, k).mean(-1)
        w = torch.softmax(KAPPA * ret, 1)
        mean = (w[..., None, None] * seqs).sum(1)
        new_var = (w[..., None, None] * (seqs - mean[:, None]) ** 2).sum(1)
        var = ALPHA * var + (1 - ALPHA) * new_var
    if explore:
        i = torch.multinomial(w, 1).squeeze(1)
        chosen = seqs[torch.arange(b), i]
    else:
        chosen = mean
    shifted = torch.cat([chosen[:, 1:], chosen[:, -1:]], 1)
    return chosen[:, 0], shifted.reshape(b, h * ACT)


@torch.no_grad()
def bench_plan(preset, batch, seconds):
    nets = Nets(PRESETS[preset])
    obs = torch.rand(batch, OBS) * 2 - 1
    warm = torch.zeros(batch, HORIZON * ACT)
    for _ in range(2):
        _, warm = plan(nets, obs, warm)
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        _, warm = plan(nets, obs, warm)
        count += 1
    return count * batch / (time.perf_counter() - start)


if __name__ == "__main__":
    what = sys.argv[1]
    if what == "plan":
        print(f"{bench_plan(sys.argv[2], int(sys.argv[3]), float(sys.argv[4])):.4f}")
    else:
        sys.exit(f"unknown benchmark {what!r}: name plan")
