"""PyTorch reference of cash-rl's TD-MPC computations, for `deploy/cash bench learner|planner`.

Usage:
  bench_tdmpc_reference.py update <cpu|paper> <seconds> [eager|compiled]        -> updates/s
  bench_tdmpc_reference.py plan <cpu|paper> <batch> <seconds> [eager|compiled]  -> env plans/s
  bench_tdmpc_reference.py agent <cpu|paper> <seconds> [eager|compiled]         -> agent steps/s
  bench_tdmpc_reference.py query <policies> <K> <seconds>        -> p50 p99 (µs) queries/s

It is the same computation as our Rust code, not TD-MPC2's repository: the same shapes (the
`cpu` and `paper` presets of proto/src/config/tdmpc.rs on dm_control walker's dimensions, obs 24,
act 6), the same world model (LayerNorm + Mish blocks, SimNorm latents, two-hot symlog heads over
101 bins, 5 Qs with dropout, target Qs), the same losses and ρ weighting, Adam and global-norm
clipping as learner/src/tdmpc.rs, and the same MPPI as planner/src/mppi.rs (policy-guided
samples, elites, temperature-weighted moments, std bounds). One thread (torch.set_num_threads(1)),
eager mode, or with `compiled` every network of the world model through `torch.compile` (the
inductor backend, which generates and compiles C++ for the CPU; forward and backward), the
loops and losses around them as they are. Prints one number (`query`: three).

`query` is the cache-server's query (cash/src/query.rs) done in one Python process: each
of <policies> `cpu`-preset world models encodes the state and scores K candidate actions by the
mean of its 5 decoded Qs, SciPy's kendalltau turns each into the Kendall distance (tie-free:
(1 - tau) K (K - 1) / 4) against the estimates, and the policies are sorted by it.
"""
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(1)
torch.manual_seed(0)

PRESETS = {
    "cpu": dict(latent=128, enc=256, mlp=256),
    "paper": dict(latent=512, enc=256, mlp=512),
}
NUM_Q, DROPOUT, BINS, VMIN, VMAX = 5, 0.01, 101, -10.0, 10.0
LOG_STD_MIN, LOG_STD_MAX, SIMNORM = -10.0, 2.0, 8
HORIZON, RHO, LR, ENC_LR_SCALE, CLIP, TAU, DISCOUNT = 3, 0.5, 3e-4, 0.3, 20.0, 0.01, 0.99
CONSISTENCY, REWARD, VALUE, ENTROPY = 20.0, 0.1, 0.1, 1e-4
OBS, ACT, BATCH = 24, 6, 256
# planner (proto PlannerConfig defaults)
SAMPLES, ITERATIONS, ELITES, POLICY_TRAJ, TEMPERATURE, MIN_STD, MAX_STD = 512, 6, 64, 24, 0.5, 0.05, 2.0
BIN_SIZE = (VMAX - VMIN) / (BINS - 1)
BIN_VALUES = torch.linspace(VMIN, VMAX, BINS)


class SimNorm(nn.Module):
    def forward(self, x):
        shape = x.shape
        return F.softmax(x.view(*shape[:-1], -1, SIMNORM), dim=-1).view(shape)


class Block(nn.Module):
    """Linear -> (dropout) -> LayerNorm -> activation, or a plain Linear."""

    def __init__(self, fan_in, fan_out, act=None, dropout=0.0, norm=True):
        super().__init__()
        self.linear = nn.Linear(fan_in, fan_out)
        self.norm = nn.LayerNorm(fan_out) if norm else None
        self.act = act
        self.dropout = dropout

    def forward(self, x, train=False):
        x = self.linear(x)
        if train and self.dropout > 0:
            x = F.dropout(x, self.dropout, training=True)
        if self.norm is not None:
            x = self.norm(x)
        return self.act(x) if self.act is not None else x


class Net(nn.Module):
    def __init__(self, sizes, out_act=None, dropout=0.0):
        super().__init__()
        blocks = []
        for i in range(len(sizes) - 1):
            last = i == len(sizes) - 2
            if last:
                blocks.append(Block(sizes[i], sizes[i + 1], out_act, norm=out_act is not None))
            else:
                blocks.append(Block(sizes[i], sizes[i + 1], nn.Mish(), dropout if i == 0 else 0.0))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x, train=False):
        for b in self.blocks:
            x = b(x, train)
        return x


def symlog(x):
    return torch.sign(x) * torch.log(1 + torch.abs(x))


def symexp(x):
    return torch.sign(x) * (torch.exp(torch.abs(x)) - 1)


def two_hot_loss(logits, target):
    """Cross-entropy of logits [..., BINS] against two-hot(symlog(target)) [..., 1]."""
    shape = target.shape
    x = torch.clamp(symlog(target.reshape(-1)), VMIN, VMAX)
    position = (x - VMIN) / BIN_SIZE
    low = torch.floor(position).clamp(0, BINS - 1)
    upper = (position - low).unsqueeze(1)
    low = low.long().unsqueeze(1)
    soft = torch.zeros(x.shape[0], BINS)
    soft.scatter_(1, low, 1 - upper)
    high = low + 1
    valid = high < BINS
    soft.scatter_add_(1, torch.where(valid, high, low), torch.where(valid, upper, torch.zeros_like(upper)))
    log_p = F.log_softmax(logits.reshape(-1, BINS), dim=-1)
    return -(soft * log_p).sum(-1).reshape(shape)


def decode(logits):
    return symexp((F.softmax(logits, dim=-1) * BIN_VALUES).sum(-1, keepdim=True))


class WorldModel(nn.Module):
    def __init__(self, p):
        super().__init__()
        L, M = p["latent"], p["mlp"]
        za = L + ACT
        self.encoder = Net([OBS, p["enc"], L], SimNorm())
        self.dynamics = Net([za, M, M, L], SimNorm())
        self.reward = Net([za, M, M, BINS])
        self.policy = Net([L, M, M, 2 * ACT])
        self.qs = nn.ModuleList([Net([za, M, M, BINS], dropout=DROPOUT) for _ in range(NUM_Q)])
        self.target_qs = nn.ModuleList([Net([za, M, M, BINS], dropout=DROPOUT) for _ in range(NUM_Q)])
        for head in [self.reward, *self.qs]:
            nn.init.zeros_(head.blocks[-1].linear.weight)
        self.target_qs.load_state_dict(self.qs.state_dict())
        for p_ in self.target_qs.parameters():
            p_.requires_grad_(False)

    def next(self, z, a):
        return self.dynamics(torch.cat([z, a], -1))

    def pi(self, z, noise):
        out = self.policy(z)
        mean, raw = out[..., :ACT], out[..., ACT:]
        log_std = LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1) * 0.5
        sample = mean + noise * log_std.exp()
        gaussian = -0.5 * noise.pow(2) - log_std - 0.9189385332046727
        action = torch.tanh(sample)
        squash = torch.log(F.relu(1 - action.pow(2)) + 1e-6)
        return action, (gaussian - squash).sum(-1, keepdim=True)

    def two_q(self, z, a, target, reduce_min):
        nets = self.target_qs if target else self.qs
        i, j = torch.randperm(NUM_Q)[:2].tolist()
        za = torch.cat([z, a], -1)
        q1, q2 = decode(nets[i](za)), decode(nets[j](za))
        return torch.min(q1, q2) if reduce_min else (q1 + q2) * 0.5


class Learner:
    def __init__(self, p):
        self.m = WorldModel(p)
        m = self.m
        self.model_params = [*m.encoder.parameters(), *m.dynamics.parameters(), *m.reward.parameters(), *m.qs.parameters()]
        self.enc_opt = torch.optim.Adam(m.encoder.parameters(), lr=LR * ENC_LR_SCALE)
        self.model_opt = torch.optim.Adam([*m.dynamics.parameters(), *m.reward.parameters(), *m.qs.parameters()], lr=LR)
        self.pi_opt = torch.optim.Adam(m.policy.parameters(), lr=LR)
        self.scale = 0.0
        self.rho = RHO ** torch.arange(HORIZON, dtype=torch.float32)

    def weighted(self, x):
        return (x.mean((1, 2)) * self.rho[: x.shape[0]]).mean()

    def update(self, obs, actions, rewards, terminated):
        m, H = self.m, HORIZON
        with torch.no_grad():
            next_z = m.encoder(obs[1:])
            next_a, _ = m.pi(next_z, torch.randn(H, BATCH, ACT))
            td = rewards + DISCOUNT * (1 - terminated) * m.two_q(next_z, next_a, True, True)
        z = m.encoder(obs[0])
        zs, cons = [z], []
        for t in range(H):
            z = m.next(z, actions[t])
            cons.append((z - next_z[t]).pow(2).mean(-1, keepdim=True))
            zs.append(z)
        Z = torch.stack(zs[:H])
        za = torch.cat([Z, actions], -1)
        consistency = self.weighted(torch.stack(cons))
        reward = self.weighted(two_hot_loss(m.reward(za), rewards))
        value = torch.stack([self.weighted(two_hot_loss(q(za, train=True), td)) for q in m.qs]).mean()
        total = CONSISTENCY * consistency + REWARD * reward + VALUE * value
        self.enc_opt.zero_grad(set_to_none=True)
        self.model_opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model_params, CLIP)
        self.enc_opt.step()
        self.model_opt.step()
        # policy on detached latents
        zs = torch.stack([z.detach() for z in zs])
        action, log_prob = m.pi(zs, torch.randn(H + 1, BATCH, ACT))
        # The Qs' parameters as constants, as TD-MPC2 does (track_q_grad(False)) and our
        # learner does: the gradient reaches the actions only.
        m.qs.requires_grad_(False)
        q = m.two_q(zs, action, False, False)
        m.qs.requires_grad_(True)
        first = torch.sort(q[0].flatten().detach()).values
        at = lambda p: first[round((first.numel() - 1) * p)].item()
        rng = max(at(0.95) - at(0.05), 1.0)
        self.scale = rng if self.scale == 0.0 else self.scale + 0.01 * (rng - self.scale)
        rho = RHO ** torch.arange(H + 1, dtype=torch.float32)
        loss = (((ENTROPY * log_prob - q / self.scale).mean((1, 2))) * rho).mean()
        self.pi_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.policy.parameters(), CLIP)
        self.pi_opt.step()
        with torch.no_grad():
            for t, o in zip(m.target_qs.parameters(), m.qs.parameters()):
                t.lerp_(o, TAU)


def compile_networks(m):
    """Each network of `m` through torch.compile (its parameters stay the same objects, so the
    optimisers built on them still train them)."""
    # All of them share Net.forward's code, which dynamo compiles once per network and per
    # requires-grad pattern of its inputs: more graphs than its default limit of 8, past which it
    # would silently run the rest eagerly.
    for limit in ["recompile_limit", "cache_size_limit"]:
        if hasattr(torch._dynamo.config, limit):
            setattr(torch._dynamo.config, limit, 256)
    torch._dynamo.config.accumulated_cache_size_limit = 4096
    for name in ["encoder", "dynamics", "reward", "policy"]:
        setattr(m, name, torch.compile(getattr(m, name)))
    m.qs = nn.ModuleList([torch.compile(q) for q in m.qs])
    m.target_qs = nn.ModuleList([torch.compile(q) for q in m.target_qs])


# Calls before timing: two for eager; compiled graphs are built (and rebuilt for each guard,
# e.g. the Qs' parameters toggled to constants in the policy loss) during the first few.
WARMUP = {"eager": 2, "compiled": 6}


def calls_per_second(call, mode, seconds):
    """Calls of `call` per second over `seconds`, after the mode's warm-up calls."""
    for _ in range(WARMUP[mode]):
        call()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        call()
        n += 1
    return n / (time.perf_counter() - start)


def learner_and_batch(preset, mode):
    """A learner of `preset` (its networks compiled in `compiled` mode) and a batch of random
    sub-trajectories (obs, actions, rewards, terminated) to update it on."""
    learner = Learner(PRESETS[preset])
    if mode == "compiled":
        compile_networks(learner.m)
    H = HORIZON
    batch = (
        torch.rand(H + 1, BATCH, OBS) * 2 - 1,
        torch.rand(H, BATCH, ACT) * 2 - 1,
        torch.rand(H, BATCH, 1) * 2 - 1,
        torch.zeros(H, BATCH, 1),
    )
    return learner, batch


def bench_update(preset, seconds, mode="eager"):
    learner, batch = learner_and_batch(preset, mode)
    return calls_per_second(lambda: learner.update(*batch), mode, seconds)


@torch.no_grad()
def estimate_value(m, z, actions, pair):
    total, weight = 0.0, 1.0
    for t in range(actions.shape[0]):
        za = torch.cat([z, actions[t]], -1)
        total = total + weight * decode(m.reward(za))
        z = m.dynamics(za)
        weight *= DISCOUNT
    a, _ = m.pi(z, torch.zeros(z.shape[0], ACT))
    za = torch.cat([z, a], -1)
    q = (decode(m.qs[pair[0]](za)) + decode(m.qs[pair[1]](za))) * 0.5
    return total + weight * q


@torch.no_grad()
def plan(m, obs, warm_mean, explore=True):
    B, H, N, P, E = obs.shape[0], HORIZON, SAMPLES, POLICY_TRAJ, ELITES
    z = m.encoder(obs)
    L = z.shape[1]
    z0 = z.unsqueeze(1).expand(B, N + P, L).reshape(B * (N + P), L)
    pair = torch.randperm(NUM_Q)[:2].tolist()
    pi_actions = torch.empty(H, B, P, ACT)
    zp = z.unsqueeze(1).expand(B, P, L).reshape(B * P, L)
    for t in range(H):
        a, _ = m.pi(zp, torch.randn(B * P, ACT))
        pi_actions[t] = a.view(B, P, ACT)
        if t + 1 < H:
            zp = m.dynamics(torch.cat([zp, a], -1))
    mean, std = warm_mean.clone(), torch.full((H, B, ACT), MAX_STD)
    for _ in range(ITERATIONS):
        sampled = (mean.unsqueeze(2) + std.unsqueeze(2) * torch.randn(H, B, N, ACT)).clamp(-1, 1)
        actions = torch.cat([pi_actions, sampled], 2)
        value = estimate_value(m, z0, actions.reshape(H, B * (N + P), ACT), pair).view(B, N + P)
        elite_value, elite_idx = torch.topk(value, E, dim=1)
        elite_actions = torch.gather(actions, 2, elite_idx.view(1, B, E, 1).expand(H, B, E, ACT))
        w = torch.exp(TEMPERATURE * (elite_value - elite_value[:, :1]))
        w = w / (w.sum(1, keepdim=True) + 1e-9)
        wv = w.view(1, B, E, 1)
        mean = (wv * elite_actions).sum(2)
        std = ((wv * (elite_actions - mean.unsqueeze(2)).pow(2)).sum(2)).sqrt().clamp(MIN_STD, MAX_STD)
    idx = torch.multinomial(w, 1).view(B)
    first = elite_actions[0, torch.arange(B), idx]
    if explore:
        first = first + std[0] * torch.randn(B, ACT)
    chosen = first.clamp(-1, 1)
    warm = torch.zeros_like(mean)
    warm[:-1] = mean[1:]
    return chosen, warm


def bench_plan(preset, batch, seconds, mode="eager"):
    m = WorldModel(PRESETS[preset])
    for p_ in m.parameters():
        # Non-zero heads, so that the scores differ as in a trained model.
        p_.data.normal_(0, 0.02)
    if mode == "compiled":
        compile_networks(m)
    obs = torch.rand(batch, OBS) * 2 - 1
    state = {"warm": torch.zeros(HORIZON, batch, ACT)}

    def call():
        _, state["warm"] = plan(m, obs, state["warm"])

    return batch * calls_per_second(call, mode, seconds)


def bench_agent(preset, seconds, mode="eager"):
    """A training loop's agent steps as TD-MPC2's own runs them, one after the other in one
    process: plan the action of one environment, then one update (the environment's own step,
    a fraction of a millisecond, left out)."""
    learner, batch = learner_and_batch(preset, mode)
    obs = torch.rand(1, OBS) * 2 - 1
    state = {"warm": torch.zeros(HORIZON, 1, ACT)}

    def step():
        _, state["warm"] = plan(learner.m, obs, state["warm"])
        learner.update(*batch)

    return calls_per_second(step, mode, seconds)


def bench_query(policies, k, seconds):
    from scipy.stats import kendalltau

    models = []
    for _ in range(policies):
        m = WorldModel(PRESETS["cpu"])
        for p_ in m.parameters():
            p_.data.normal_(0, 0.02)
        models.append(m)
    state = torch.rand(1, OBS) * 2 - 1
    candidates = torch.rand(k, ACT) * 2 - 1
    estimates = torch.rand(k).double().numpy()

    @torch.no_grad()
    def query():
        ranking = []
        for i, m in enumerate(models):
            za = torch.cat([m.encoder(state).expand(k, -1), candidates], -1)
            q = torch.stack([decode(net(za)) for net in m.qs]).mean(0).squeeze(-1)
            tau = kendalltau(q.double().numpy(), estimates).statistic
            ranking.append(((1 - tau) * k * (k - 1) / 4, i))
        ranking.sort()
        return ranking

    for _ in range(2):
        query()
    times, start = [], time.perf_counter()
    while time.perf_counter() - start < seconds or len(times) < 5:
        t = time.perf_counter()
        query()
        times.append(time.perf_counter() - t)
    times.sort()
    p50, p99 = times[len(times) // 2], times[min(len(times) - 1, int(len(times) * 0.99))]
    return p50 * 1e6, p99 * 1e6, len(times) / (time.perf_counter() - start)


if __name__ == "__main__":
    what = sys.argv[1]
    if what in ("update", "plan", "agent") and len(sys.argv) > {"update": 4, "plan": 5, "agent": 4}[what]:
        if sys.argv[-1] not in WARMUP:
            sys.exit(f"unknown mode {sys.argv[-1]!r}: name eager or compiled")
    if what == "update":
        print(f"{bench_update(sys.argv[2], float(sys.argv[3]), *sys.argv[4:5]):.4f}")
    elif what == "plan":
        print(f"{bench_plan(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), *sys.argv[5:6]):.4f}")
    elif what == "agent":
        print(f"{bench_agent(sys.argv[2], float(sys.argv[3]), *sys.argv[4:5]):.4f}")
    elif what == "query":
        print(" ".join(f"{v:.4f}" for v in bench_query(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))))
    else:
        sys.exit(f"unknown benchmark {what!r}: name update, plan, agent or query")
