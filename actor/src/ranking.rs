//! `cash-ranking`: does CASH's ranking carry the task's signal? From states the run's policy
//! visits, each decision's candidates get their true value under the online policy,
//! Q^π(s, a_k) — the discounted return of a_k and then π's mean to the episode's end, or for
//! `--truth-steps` agent steps — and beside it
//! - Q̂, the actor's rollout estimate ([`crate::estimates`]) at every setting asked for: K, the
//!   samples' σ, where the candidates come from, n, and whether the rollout bootstraps;
//! - Q_c(s, a_k) of every policy the cache ranks: the online one (the run's checkpoint) and each
//!   comparable policy of a store.
//!
//! Each order is compared with the truth's by Kendall distance as a fraction of the K(K−1)/2
//! pairs (0: the same order, 0.5: chance, 1: reversed; a tie counts `cache.tie_penalty`, as in
//! the query). The cache would choose the policy whose Q is closest to Q̂ ([`query::rank`]); the
//! report says how often that is the policy closest to the truth. States come from π's mean, as
//! CASH's rollouts continue after the candidate, so Q̂ with n = `--truth-steps` and no bootstrap
//! is the truth itself.
//!
//! With `--q-pessimism β` (a list) every policy's Q is its ensemble's mean less β standard
//! deviations of its members (`cache.q_pessimism`), so that actions where the members disagree
//! rank lower; the truth and Q̂ do not depend on β.
//!
//! With `--own-truth` each stored policy's Q is also compared with its own truth, Q^{π_c}: the
//! candidate, then that policy's mean, which is the continuation its Q values. A stored policy
//! may order the candidates as its own behaviour would reward them and still disagree with the
//! online policy's truth; this tells the two apart.
//!
//! With `--truth-jitter ε` the truth is computed a second time with every candidate moved by ε
//! in each action coordinate: how far the truth's own order moves under a change no estimate
//! could see. Where that distance is near chance, the candidates' true values differ by less
//! than the chaos of the continuation, and no ranking can be informative at that σ.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use cash::kendall::{self, MergeScratch};
use cash::policy::{CachedPolicy, NetworkKind};
use cash::query::{self, Checked, ONLINE_ID};
use cash::store::Store;
use cash_model::checkpoint;
use cash_proto::RunConfig;
use cash_sim::Env;
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::estimates::{CandidateSource, Continuation, Estimator, Settings};
use crate::policy::ActorPolicy;

mod follow;
pub use follow::FollowRecord;

/// Most candidates of a measured decision (and K of [`CandidateSource::Cached`], which the store
/// bounds).
pub const MAX_CANDIDATES: usize = 64;

/// What to measure (the command line of `cash-ranking`).
#[derive(Debug, Clone, clap::Parser)]
#[command(version)]
pub struct RankingArgs {
    /// The run directory (runs/<run-id>: its config.toml and checkpoints/) of a TD-MPC run.
    pub run_dir: PathBuf,
    /// A checkpoint file of the run; its newest valid one by default.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// A policy store whose comparable policies are ranked beside the online one.
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// States to decide at.
    #[arg(long, default_value_t = 32)]
    pub states: usize,
    /// Agent steps of π's mean between two of them.
    #[arg(long, default_value_t = 20)]
    pub every: usize,
    /// Agent steps of the true returns (the task's episode length by default).
    #[arg(long)]
    pub truth_steps: Option<usize>,
    /// K: candidates per decision (a list: every value is measured).
    #[arg(long, value_delimiter = ',', default_value = "8")]
    pub candidates: Vec<usize>,
    /// σ of the samples around π's mean, in action units (a list).
    #[arg(long, value_delimiter = ',', default_value = "0.3")]
    pub sample_std: Vec<f64>,
    /// Where the candidates come from after π's mean (a list).
    #[arg(long, value_delimiter = ',', default_value = "both")]
    pub source: Vec<CandidateSource>,
    /// n: rollout length in agent steps (a list).
    #[arg(long, value_delimiter = ',', default_value = "20")]
    pub rollout_steps: Vec<usize>,
    /// Whether the rollouts bootstrap with V₀ (a list of true/false).
    #[arg(long, value_delimiter = ',', default_value = "true", action = clap::ArgAction::Set)]
    pub bootstrap: Vec<bool>,
    /// Seed of the first episode's initial state (the next ones count up) and of the samples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// β of the ranked policies' Q (a list; `cache.q_pessimism` of the run by default): each
    /// ensemble's mean less β standard deviations of its members.
    #[arg(long, value_delimiter = ',')]
    pub q_pessimism: Vec<f64>,
    /// Also measure each stored policy's Q against its own truth (the candidate, then that
    /// policy's mean).
    #[arg(long)]
    pub own_truth: bool,
    /// Also measure the truth's own stability: its order again with every candidate moved by ε
    /// (action units) in each coordinate, and the mean change of Q^π (0: the truth repeated).
    #[arg(long)]
    pub truth_jitter: Option<f64>,
    /// Also measure `cash.selection = "return"`: every ranked policy followed by its mean for m
    /// agent steps, then π's mean, at each n and bootstrap, against the same followed truly; and
    /// the return each Kendall choice loses against the best policy to follow.
    #[arg(long)]
    pub follow_steps: Option<usize>,
    /// Also write every (setting, state) record to this CSV file.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// With `--follow-steps`: write the return rule's records to this CSV file.
    #[arg(long)]
    pub follow_csv: Option<PathBuf>,
}

impl RankingArgs {
    /// Refuses a value no measurement can take, naming its flag.
    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = |flag: &str, v: usize| {
            anyhow::ensure!(v >= 1, "--{flag}: must be ≥ 1, got {v}");
            Ok(())
        };
        positive("states", self.states)?;
        positive("every", self.every)?;
        if let Some(t) = self.truth_steps {
            positive("truth-steps", t)?;
        }
        if let Some(m) = self.follow_steps {
            positive("follow-steps", m)?;
        }
        anyhow::ensure!(
            self.follow_csv.is_none() || self.follow_steps.is_some(),
            "--follow-csv: needs --follow-steps"
        );
        for &k in &self.candidates {
            anyhow::ensure!(
                (2..=MAX_CANDIDATES).contains(&k),
                "--candidates: K = {k}; must be 2 to {}",
                MAX_CANDIDATES
            );
        }
        for &s in &self.sample_std {
            anyhow::ensure!(
                s.is_finite() && s > 0.0,
                "--sample-std: must be a positive number, got {s}"
            );
        }
        for &n in &self.rollout_steps {
            positive("rollout-steps", n)?;
        }
        for &beta in &self.q_pessimism {
            anyhow::ensure!(
                beta.is_finite() && (0.0..=100.0).contains(&beta),
                "--q-pessimism: must be a number from 0 to 100, got {beta}"
            );
        }
        if let Some(eps) = self.truth_jitter {
            anyhow::ensure!(
                eps.is_finite() && (0.0..=1.0).contains(&eps),
                "--truth-jitter: must be a number from 0 to 1 (action units), got {eps}"
            );
        }
        Ok(())
    }

    /// Every setting asked for, grouped by the candidates they share (K, σ, source): one draw of
    /// candidates and one truth serve each group's settings of n and the bootstrap.
    fn setting_groups(&self) -> Vec<Vec<Settings>> {
        let mut groups = Vec::new();
        for &source in &self.source {
            // The cached policies alone set K; the samples' σ does not matter.
            let (ks, stds): (&[usize], &[f64]) = match source {
                CandidateSource::Cached => (&[MAX_CANDIDATES], &self.sample_std[..1]),
                _ => (&self.candidates, &self.sample_std),
            };
            for &candidates in ks {
                for &sample_std in stds {
                    let group = self.rollout_steps.iter().flat_map(|&rollout_steps| {
                        self.bootstrap.iter().map(move |&bootstrap| Settings {
                            candidates,
                            sample_std,
                            source,
                            rollout_steps,
                            bootstrap,
                        })
                    });
                    groups.push(group.collect());
                }
            }
        }
        groups
    }
}

/// One decision at one setting, against the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The setting.
    pub settings: Settings,
    /// β of the ranked policies' Q.
    pub q_pessimism: f64,
    /// Which state (in the order they were visited).
    pub state: usize,
    /// Candidates of this decision.
    pub k: usize,
    /// Kendall distance of Q̂'s order to the truth's, as a fraction of the pairs.
    pub estimate_distance: f64,
    /// The same for each ranked policy's Q (in [`Report::policies`] order).
    pub policy_distances: Vec<f64>,
    /// With `--own-truth`: each ranked policy's Q against its own truth, Q^{π_c} (the online
    /// policy's is its distance to the truth).
    pub own_distances: Option<Vec<f64>>,
    /// Index of the policy the cache chooses against Q̂.
    pub chosen: usize,
    /// Index of the policy closest to the truth (ties broken as the query breaks them).
    pub closest: usize,
    /// Mean |Q̂ − Q^π| over the candidates.
    pub abs_error: f64,
    /// Standard deviation of Q^π over the candidates: how far apart their true values lie.
    pub truth_spread: f64,
    /// Env steps simulated for Q̂.
    pub sim_env_steps: u64,
    /// With `--truth-jitter`: how the truth moves when the candidates move by ε.
    pub truth_jitter: Option<TruthJitter>,
    /// With `--follow-steps`: the true return lost by following the chosen policy for m steps
    /// rather than the best one.
    pub follow_regret: Option<f64>,
}

/// The truth against itself with every candidate moved by ε.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthJitter {
    /// Kendall distance of the moved truth's order to the truth's, as a fraction of the pairs.
    pub distance: f64,
    /// Mean |Q^π(s, a_k + ε) − Q^π(s, a_k)| over the candidates.
    pub abs_change: f64,
}

/// What the measurement found.
#[derive(Debug, Clone)]
pub struct Report {
    /// The checkpoint the online policy came from.
    pub checkpoint: PathBuf,
    /// The ranked policies' names, the online one first.
    pub policies: Vec<String>,
    /// States decided at.
    pub states: usize,
    /// Agent steps of the true returns.
    pub truth_steps: usize,
    /// Lemma 1's n* under the run's `[cash]` settings.
    pub lemma_1_n: usize,
    /// Every record, setting by setting.
    pub records: Vec<Record>,
    /// With `--follow-steps`: m, and the return rule's records, state by state.
    pub follow: Option<(usize, Vec<FollowRecord>)>,
}

/// The online policy, in the actor's form (to act and bootstrap) and the cache's (to rank).
struct Online {
    actor: ActorPolicy,
    cached: CachedPolicy,
    kind: NetworkKind,
}

/// Runs the measurement of `args`.
pub fn measure(args: &RankingArgs) -> anyhow::Result<Report> {
    args.validate()?;
    let config_path = args.run_dir.join("config.toml");
    let config = RunConfig::load(&config_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut env =
        cash_sim::make(config.env.id, config.env.action_repeat).map_err(anyhow::Error::msg)?;
    let spec = env.spec().clone();
    let (path, online) = load_online(args, &config, &spec)?;
    let store = match &args.store {
        Some(dir) => {
            let (store, skipped) =
                Store::open(dir).with_context(|| format!("store {}", dir.display()))?;
            anyhow::ensure!(
                skipped.is_empty(),
                "store {}: {}",
                dir.display(),
                skipped[0]
            );
            Some(store)
        }
        None => None,
    };
    let stored: Vec<(u64, &str, &CachedPolicy)> = store
        .iter()
        .flat_map(|s| s.policies())
        .filter(|(entry, _)| online.kind.comparable(&entry.kind))
        .map(|(entry, p)| (entry.id, entry.name.as_str(), p))
        .collect();
    let truth_steps = args.truth_steps.unwrap_or(spec.max_episode_steps as usize);
    let states = visit_states(env.as_mut(), &online.actor, args)?;
    let k = args.candidates.iter().copied().max().unwrap_or(2);
    let mut estimator = Estimator::new(&config, &spec, k)?;
    let mut ranked: Vec<(u64, &str, &CachedPolicy)> = vec![(ONLINE_ID, "online", &online.cached)];
    ranked.extend(stored.iter().copied());
    let cached: Vec<&CachedPolicy> = stored.iter().map(|(_, _, p)| *p).collect();
    let mut measurer = Measurer {
        estimator: &mut estimator,
        online: &online,
        ranked: &ranked,
        cached: &cached,
        tie_penalty: config.cache.tie_penalty,
        pessimisms: match args.q_pessimism.as_slice() {
            [] => vec![config.cache.q_pessimism],
            given => given.to_vec(),
        },
        truth_steps,
        truth_jitter: args.truth_jitter,
        own_truth: args.own_truth,
        scratch: MergeScratch::default(),
    };
    let mut records = Vec::new();
    let mut rng = StdRng::seed_from_u64(args.seed);
    for group in args.setting_groups() {
        for (i, (snapshot, obs)) in states.iter().enumerate() {
            records.extend(measurer.decide(&group, i, snapshot, obs, &mut rng)?);
        }
    }
    let follow = match args.follow_steps {
        Some(m) => {
            let mut leaders: Vec<&dyn Continuation> = vec![&online.actor];
            leaders.extend(cached.iter().map(|p| *p as &dyn Continuation));
            let mut follower = follow::Follower {
                estimator: &mut estimator,
                leaders,
                online: &online.actor,
                follow_steps: m,
                truth_steps,
            };
            let settings: Vec<(usize, bool)> = args
                .rollout_steps
                .iter()
                .flat_map(|&n| args.bootstrap.iter().map(move |&b| (n, b)))
                .collect();
            let mut out = Vec::new();
            for (i, (snapshot, _)) in states.iter().enumerate() {
                out.extend(follower.decide(&settings, i, snapshot)?);
            }
            // What each Kendall choice loses, by the same measure: state i's records are
            // `settings` long from i · settings, each with the state's one truth.
            for r in &mut records {
                let truth = &out[r.state * settings.len()].truth;
                r.follow_regret = Some(follow::regret(truth, r.chosen));
            }
            Some((m, out))
        }
        None => None,
    };
    let lemma_1_n = cash::horizons::run_rollout_horizon(&config);
    Ok(Report {
        checkpoint: path,
        policies: ranked.iter().map(|(_, n, _)| (*n).to_owned()).collect(),
        states: states.len(),
        truth_steps,
        lemma_1_n,
        records,
        follow,
    })
}

/// The run's online policy from `args.checkpoint` or its newest valid learner checkpoint.
fn load_online(
    args: &RankingArgs,
    config: &RunConfig,
    spec: &cash_sim::EnvSpec,
) -> anyhow::Result<(PathBuf, Online)> {
    let kind = cash::policy::online_kind_for(config, spec)?;
    let (path, ckpt, _) = checkpoint::of_run(&args.run_dir, args.checkpoint.as_deref())?;
    let mut actor = ActorPolicy::new(config, spec)?;
    actor
        .load_checkpoint(&ckpt)
        .with_context(|| format!("{}: loading the networks", path.display()))?;
    let hash = CachedPolicy::layout_hash(&kind).map_err(anyhow::Error::msg)?;
    let cached = CachedPolicy::build(&kind, hash, &ckpt.tensors)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok((
        path,
        Online {
            actor,
            cached,
            kind,
        },
    ))
}

/// `args.states` states of episodes of π's mean, one every `args.every` agent steps: each as
/// the simulator's snapshot and the observation.
fn visit_states(
    env: &mut dyn Env,
    policy: &ActorPolicy,
    args: &RankingArgs,
) -> anyhow::Result<Vec<(Vec<f64>, Vec<f32>)>> {
    let spec = env.spec().clone();
    let mut rng = StdRng::seed_from_u64(args.seed);
    let mut obs = vec![0.0f32; spec.obs_dim];
    let mut action = vec![0.0f32; spec.act_dim];
    let mut out = Vec::with_capacity(args.states);
    // Every episode gives at least its first state, so this ends.
    let mut episode = 0;
    loop {
        env.reset(args.seed + episode, &mut obs);
        episode += 1;
        for t in 0.. {
            if t % args.every == 0 {
                out.push((env.snapshot(), obs.clone()));
                if out.len() == args.states {
                    return Ok(out);
                }
            }
            policy.act(&obs, 1, true, &mut rng, &mut action)?;
            let step = env.step(&action, &mut obs)?;
            if step.terminated || step.truncated {
                break;
            }
        }
    }
}

/// What one decision needs.
struct Measurer<'a> {
    estimator: &'a mut Estimator,
    online: &'a Online,
    ranked: &'a [(u64, &'a str, &'a CachedPolicy)],
    cached: &'a [&'a CachedPolicy],
    tie_penalty: f64,
    pessimisms: Vec<f64>,
    truth_steps: usize,
    truth_jitter: Option<f64>,
    own_truth: bool,
    scratch: MergeScratch,
}

impl Measurer<'_> {
    /// One decision at state `index` (`snapshot`, `obs`) for each setting of `group` (which
    /// share their candidates) and each β: its candidates, their truth, and every setting's
    /// estimates, each ranked at every β.
    fn decide(
        &mut self,
        group: &[Settings],
        index: usize,
        snapshot: &[f64],
        obs: &[f32],
        rng: &mut StdRng,
    ) -> anyhow::Result<Vec<Record>> {
        let online: &Online = self.online;
        let policy = &online.actor;
        let candidates = self
            .estimator
            .candidates(&group[0], obs, policy, self.cached, rng)?;
        let truth = self.truth(snapshot, &candidates, policy)?;
        let truth_jitter = match self.truth_jitter {
            Some(eps) => Some(self.jitter(eps, snapshot, &candidates, &truth)?),
            None => None,
        };
        // Each stored policy's own truth (the online one's is the truth).
        let mut own_truths = Vec::new();
        if self.own_truth {
            let ranked = self.ranked;
            for (_, _, stored) in &ranked[1..] {
                own_truths.push(self.truth(snapshot, &candidates, *stored)?);
            }
        }
        let k = truth.len();
        let mut estimated = Vec::with_capacity(group.len());
        for s in group {
            let (estimates, sim_env_steps) = self.estimator.estimate(
                s.rollout_steps,
                s.bootstrap,
                snapshot,
                &candidates,
                policy,
            )?;
            estimated.push((s, estimates, sim_env_steps));
        }
        let mut out = Vec::with_capacity(group.len() * self.pessimisms.len());
        for b in 0..self.pessimisms.len() {
            let beta = self.pessimisms[b];
            let to_truth = self.rank(obs, &candidates, &truth, beta)?;
            let own_distances = if self.own_truth {
                let mut d = vec![to_truth.distances[0]];
                for (i, own) in own_truths.iter().enumerate() {
                    d.push(self.rank(obs, &candidates, own, beta)?.distances[i + 1]);
                }
                Some(d)
            } else {
                None
            };
            for (s, estimates, sim_env_steps) in &estimated {
                let to_estimates = self.rank(obs, &candidates, estimates, beta)?;
                out.push(Record {
                    settings: **s,
                    q_pessimism: beta,
                    state: index,
                    k,
                    estimate_distance: self.distance(estimates, &truth),
                    policy_distances: to_truth.distances.clone(),
                    own_distances: own_distances.clone(),
                    chosen: to_estimates.closest,
                    closest: to_truth.closest,
                    abs_error: mean_abs_difference(estimates, &truth),
                    truth_spread: std_dev(&truth),
                    sim_env_steps: *sim_env_steps,
                    truth_jitter,
                    follow_regret: None,
                });
            }
        }
        Ok(out)
    }

    /// The truth again with every coordinate of every candidate moved by `eps` (inward at the
    /// bound), against `truth`. π's mean acts after the candidate, deterministically, so with
    /// `eps` = 0 this repeats the truth exactly.
    fn jitter(
        &mut self,
        eps: f64,
        snapshot: &[f64],
        candidates: &[f32],
        truth: &[f64],
    ) -> anyhow::Result<TruthJitter> {
        let eps = eps as f32;
        let moved: Vec<f32> = candidates
            .iter()
            .map(|&c| if c + eps <= 1.0 { c + eps } else { c - eps })
            .collect();
        let online: &Online = self.online;
        let again = self.truth(snapshot, &moved, &online.actor)?;
        Ok(TruthJitter {
            distance: self.distance(&again, truth),
            abs_change: mean_abs_difference(&again, truth),
        })
    }

    /// Q^π of each candidate from `snapshot`: the candidate, then `policy`'s mean (the online
    /// one's for the truth) for the truth's horizon, without a bootstrap.
    fn truth(
        &mut self,
        snapshot: &[f64],
        candidates: &[f32],
        policy: &dyn Continuation,
    ) -> anyhow::Result<Vec<f64>> {
        let (truth, _) =
            self.estimator
                .estimate(self.truth_steps, false, snapshot, candidates, policy)?;
        Ok(truth)
    }

    /// Kendall distance of `values`' order to `truth`'s, as a fraction of the pairs.
    fn distance(&mut self, values: &[f64], truth: &[f64]) -> f64 {
        let pairs = kendall::pairs(values, truth, &mut self.scratch);
        pairs.distance(self.tie_penalty) / pairs.total as f64
    }

    /// Every ranked policy's distance to `values` (fractions of the pairs, in `ranked` order)
    /// and the closest, as the cache ranks them with `cache.q_pessimism` = `beta`.
    fn rank(
        &mut self,
        obs: &[f32],
        candidates: &[f32],
        values: &[f64],
        beta: f64,
    ) -> anyhow::Result<Ranked> {
        let checked = Checked::new(
            &self.online.kind,
            MAX_CANDIDATES,
            obs,
            candidates.to_vec(),
            values,
        )?;
        let answer = query::rank(
            self.ranked.iter().copied(),
            &checked,
            query::RankSettings {
                tie_penalty: self.tie_penalty,
                q_pessimism: beta,
            },
            &mut self.scratch,
        )?;
        let k = values.len() as f64;
        let pairs = k * (k - 1.0) / 2.0;
        let index_of = |id: u64| self.ranked.iter().position(|(i, ..)| *i == id);
        let mut distances = vec![f64::NAN; self.ranked.len()];
        for r in &answer.ranking {
            if let Some(i) = index_of(r.id) {
                distances[i] = r.distance / pairs;
            }
        }
        Ok(Ranked {
            distances,
            closest: index_of(answer.chosen).unwrap_or(0),
        })
    }
}

/// Policies' distances to one order of the candidates.
struct Ranked {
    distances: Vec<f64>,
    closest: usize,
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    sum / n.max(1) as f64
}

fn mean_abs_difference(a: &[f64], b: &[f64]) -> f64 {
    mean(a.iter().zip(b).map(|(x, y)| (x - y).abs()))
}

fn std_dev(values: &[f64]) -> f64 {
    let m = mean(values.iter().copied());
    mean(values.iter().map(|v| (v - m).powi(2))).sqrt()
}

impl Report {
    /// The records of each setting and β, in the order measured.
    fn by_setting(&self) -> Vec<((Settings, f64), Vec<&Record>)> {
        let mut out: Vec<((Settings, f64), Vec<&Record>)> = Vec::new();
        for r in &self.records {
            let key = (r.settings, r.q_pessimism);
            match out.iter_mut().find(|(s, _)| *s == key) {
                Some((_, v)) => v.push(r),
                None => out.push((key, vec![r])),
            }
        }
        out
    }

    /// The summary table (markdown), one row per setting.
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "CASH's ranking against Q^π, the true returns under the online policy: checkpoint \
             {}, {} states, truth over {} agent steps; Lemma 1's n* under the run's [cash] \
             settings: {}. Distances are fractions of the K(K−1)/2 pairs (0.5: chance).\n",
            self.checkpoint.display(),
            self.states,
            self.truth_steps,
            self.lemma_1_n
        );
        let names = &self.policies;
        let mut header =
            "| K | σ | source | n | bootstrap | β | d(Q̂, Q^π) | |Q̂ − Q^π| | spread of Q^π |"
                .to_owned();
        let mut rule = "|---|---|---|---|---|---|---|---|---|".to_owned();
        for n in names {
            let _ = write!(header, " d(Q {n}, Q^π) |");
            rule.push_str("---|");
        }
        let owned = self.records.iter().any(|r| r.own_distances.is_some());
        if owned {
            for n in &names[1..] {
                let _ = write!(header, " d(Q {n}, Q^π {n}) |");
                rule.push_str("---|");
            }
        }
        for n in names {
            let _ = write!(header, " chose {n} |");
            rule.push_str("---|");
        }
        header.push_str(" chose the closest to Q^π | sim. env steps / decision |");
        rule.push_str("---|---|");
        let jittered = self.records.iter().any(|r| r.truth_jitter.is_some());
        if jittered {
            header.push_str(" d(Q^π at a + ε, Q^π) | abs. change of Q^π at a + ε |");
            rule.push_str("---|---|");
        }
        if let Some((m, _)) = &self.follow {
            let _ = write!(header, " regret of the choice (m = {m}) |");
            rule.push_str("---|");
        }
        let _ = writeln!(out, "{header}\n{rule}");
        for ((s, beta), records) in self.by_setting() {
            let avg = |f: &dyn Fn(&Record) -> f64| mean(records.iter().map(|r| f(r)));
            let share = |f: &dyn Fn(&Record) -> bool| {
                100.0 * records.iter().filter(|r| f(r)).count() as f64 / records.len() as f64
            };
            let k = avg(&|r| r.k as f64);
            let _ = write!(
                out,
                "| {k:.0} | {} | {} | {} | {} | {beta} | {:.3} | {:.3} | {:.3} |",
                s.sample_std,
                s.source.name(),
                s.rollout_steps,
                s.bootstrap,
                avg(&|r| r.estimate_distance),
                avg(&|r| r.abs_error),
                avg(&|r| r.truth_spread),
            );
            for i in 0..names.len() {
                let _ = write!(out, " {:.3} |", avg(&|r| r.policy_distances[i]));
            }
            if owned {
                for i in 1..names.len() {
                    let own = |r: &Record| r.own_distances.as_ref().map_or(f64::NAN, |d| d[i]);
                    let _ = write!(out, " {:.3} |", avg(&own));
                }
            }
            for i in 0..names.len() {
                let _ = write!(out, " {:.0} % |", share(&|r| r.chosen == i));
            }
            let _ = write!(
                out,
                " {:.0} % | {:.0} |",
                share(&|r| r.chosen == r.closest),
                avg(&|r| r.sim_env_steps as f64)
            );
            if jittered {
                let of = |f: fn(&TruthJitter) -> f64| {
                    avg(&|r| r.truth_jitter.as_ref().map_or(f64::NAN, f))
                };
                let _ = write!(
                    out,
                    " {:.3} | {:.3} |",
                    of(|j| j.distance),
                    of(|j| j.abs_change)
                );
            }
            if self.follow.is_some() {
                let _ = write!(
                    out,
                    " {:.2} |",
                    avg(&|r| r.follow_regret.unwrap_or(f64::NAN))
                );
            }
            out.push('\n');
        }
        if let Some((m, records)) = &self.follow {
            out.push_str(&follow::markdown(records, &self.policies, *m));
        }
        out
    }

    /// With `--follow-steps`: the return rule's records as CSV.
    pub fn follow_csv(&self) -> Option<String> {
        let (_, records) = self.follow.as_ref()?;
        Some(follow::csv(records, &self.policies))
    }

    /// Every record as CSV, with a header.
    pub fn csv(&self) -> String {
        let mut out = "candidates,sample_std,source,rollout_steps,bootstrap,q_pessimism,state,k,\
                       estimate_distance,abs_error,truth_spread,chosen,closest,sim_env_steps,\
                       truth_jitter_distance,truth_jitter_abs_change"
            .to_owned();
        for n in &self.policies {
            let _ = write!(out, ",distance_{n}");
        }
        for n in &self.policies {
            let _ = write!(out, ",own_distance_{n}");
        }
        out.push_str(",follow_regret\n");
        for r in &self.records {
            let s = r.settings;
            let _ = write!(
                out,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                s.candidates,
                s.sample_std,
                s.source.name(),
                s.rollout_steps,
                s.bootstrap,
                r.q_pessimism,
                r.state,
                r.k,
                r.estimate_distance,
                r.abs_error,
                r.truth_spread,
                self.policies[r.chosen],
                self.policies[r.closest],
                r.sim_env_steps
            );
            // Empty cells without --truth-jitter.
            let (d, c) = r.truth_jitter.map_or((String::new(), String::new()), |j| {
                (j.distance.to_string(), j.abs_change.to_string())
            });
            let _ = write!(out, ",{d},{c}");
            for d in &r.policy_distances {
                let _ = write!(out, ",{d}");
            }
            // Empty cells without --own-truth.
            for i in 0..self.policies.len() {
                let own = r.own_distances.as_ref().map(|d| d[i].to_string());
                let _ = write!(out, ",{}", own.unwrap_or_default());
            }
            // An empty cell without --follow-steps.
            let regret = r.follow_regret.map(|v| v.to_string());
            let _ = writeln!(out, ",{}", regret.unwrap_or_default());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cash::store::Entry;
    use cash_model::Tensor;
    use cash_proto::config::{Algorithm, EnvId};
    use clap::Parser;
    use std::collections::HashMap;

    /// A TD-MPC run on Walker2d-v5 of small random networks (not TD-MPC2's zero Q heads, whose
    /// values tie everywhere), saved as its learner's checkpoint; its online policy.
    fn run_dir(dir: &std::path::Path) -> CachedPolicy {
        let mut config = RunConfig::default();
        config.env.id = EnvId::Walker2dV5;
        config.env.action_repeat = 2;
        config.learner.algorithm = Algorithm::Tdmpc;
        config.tdmpc = config.tdmpc.with_tiny_networks();
        config.tdmpc.episodic = Some(true);
        config.validate().unwrap();
        std::fs::write(dir.join("config.toml"), toml::to_string(&config).unwrap()).unwrap();
        let spec = cash_sim::make(config.env.id, 2).unwrap().spec().clone();
        let mut policy = ActorPolicy::new(&config, &spec).unwrap();
        policy.randomise(5);
        let tensors = policy.named_tensors();
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        let counters = serde_json::json!({"updates": 0, "actor_env_steps": [0]});
        let path = dir.join("checkpoints/learner-0.safetensors");
        checkpoint::save(&path, &tensors, &counters).unwrap();
        let kind = cash::policy::online_kind_for(&config, &spec).unwrap();
        let hash = CachedPolicy::layout_hash(&kind).unwrap();
        CachedPolicy::build(&kind, hash, &tensors.into_iter().collect()).unwrap()
    }

    fn args(dir: &std::path::Path, extra: &[&str]) -> RankingArgs {
        let base = [
            "cash-ranking",
            dir.to_str().unwrap(),
            "--states",
            "6",
            "--every",
            "4",
        ];
        RankingArgs::try_parse_from(base.iter().chain(extra)).unwrap()
    }

    #[test]
    fn without_a_bootstrap_and_with_n_at_the_truths_horizon_the_estimate_is_the_truth() {
        let dir = tempfile::tempdir().unwrap();
        run_dir(dir.path());
        let extra = ["--truth-steps", "30", "--rollout-steps", "3,30"];
        let report = measure(&args(
            dir.path(),
            &[&extra[..], &["--bootstrap", "false"]].concat(),
        ))
        .unwrap();
        assert_eq!(report.states, 6);
        assert_eq!(report.records.len(), 2 * 6);
        for r in &report.records {
            assert_eq!(r.k, 8);
            assert!(r.truth_spread > 0.0, "candidates of different worth");
            if r.settings.rollout_steps == 30 {
                assert_eq!((r.estimate_distance, r.abs_error), (0.0, 0.0), "{r:?}");
                assert_eq!(r.chosen, r.closest);
            }
        }
        let short = report
            .records
            .iter()
            .filter(|r| r.settings.rollout_steps == 3);
        assert!(
            short.clone().any(|r| r.estimate_distance > 0.0),
            "3 steps of 30 rank otherwise somewhere"
        );
        assert!(short.clone().all(|r| r.sim_env_steps <= 8 * 3 * 2));
        let table = report.markdown();
        assert_eq!(table.lines().filter(|l| l.starts_with("| 8 |")).count(), 2);
        let csv = report.csv();
        assert_eq!(csv.lines().count(), 1 + 12);
        assert!(csv
            .starts_with("candidates,sample_std,source,rollout_steps,bootstrap,q_pessimism,state"));
    }

    #[test]
    fn a_stored_copy_ranks_as_the_online_policy_and_its_adversary_in_reverse() {
        let dir = tempfile::tempdir().unwrap();
        let online = run_dir(dir.path());
        let copy = online.named_tensors().into_iter().collect();
        let negated = online.q_negated_tensors().unwrap();
        let store_dir = store_of(
            dir.path(),
            &online,
            vec![("copy", copy), ("adversary", negated)],
        );
        let store_arg = store_dir.to_str().unwrap();
        let extra = [
            "--store",
            store_arg,
            "--truth-steps",
            "20",
            "--rollout-steps",
            "20",
        ];
        let extra = [
            &extra[..],
            &["--bootstrap", "false", "--source", "samples,cached"],
        ]
        .concat();
        let report = measure(&args(dir.path(), &extra)).unwrap();
        assert_eq!(report.policies, ["online", "copy", "adversary"]);
        for r in &report.records {
            let d = &r.policy_distances;
            assert_eq!(d[1], d[0], "the copy's Q is the online one's");
            assert_ne!(r.chosen, 1, "a tie with the online policy goes to it");
            assert_eq!(r.chosen, r.closest, "Q̂ is the truth here");
            if r.settings.source == CandidateSource::Cached {
                // π's mean and the two cached policies' actions, which are π's mean too: one
                // action thrice, nothing to rank.
                assert_eq!(r.k, 3);
                assert!(r.truth_spread < 1e-9, "{}", r.truth_spread);
                assert_eq!(d, &[0.0; 3]);
            } else {
                // Distinct candidates: each pair the online Q orders as the truth does, the
                // negated one orders the other way (a tie of Q stays one, 0.5 either way).
                assert_eq!(r.k, 8);
                assert!((d[0] + d[2] - 1.0).abs() < 1e-12, "{d:?}");
            }
        }
    }

    /// A store under `dir/store` holding each named tensor set as a policy of the run's kind.
    fn store_of(
        dir: &std::path::Path,
        online: &CachedPolicy,
        policies: Vec<(&str, HashMap<String, Tensor>)>,
    ) -> std::path::PathBuf {
        let store_dir = dir.join("store");
        let (mut store, _) = Store::open(&store_dir).unwrap();
        let config = RunConfig::load(&dir.join("config.toml")).unwrap();
        let kind = cash::policy::online_kind(&config).unwrap();
        let hash = online.layout().hash();
        for (name, tensors) in policies {
            store
                .insert(Entry::new(name, "t", "test", kind.clone(), hash), tensors)
                .unwrap();
        }
        store_dir
    }

    /// A store holding a copy of the online policy ("copy") and `other` ("other").
    fn store_of_copy_and(
        dir: &std::path::Path,
        online: &CachedPolicy,
        other: &CachedPolicy,
    ) -> std::path::PathBuf {
        let policies = vec![
            ("copy", online.named_tensors().into_iter().collect()),
            ("other", other.named_tensors().into_iter().collect()),
        ];
        store_of(dir, online, policies)
    }

    /// A policy of the run's shapes with random networks (seed `seed`), in the cache's form.
    fn other_policy(dir: &std::path::Path, seed: u64) -> (CachedPolicy, ActorPolicy) {
        let config = RunConfig::load(&dir.join("config.toml")).unwrap();
        let spec = cash_sim::make(config.env.id, 2).unwrap().spec().clone();
        let mut policy = ActorPolicy::new(&config, &spec).unwrap();
        policy.randomise(seed);
        let kind = cash::policy::online_kind_for(&config, &spec).unwrap();
        let hash = CachedPolicy::layout_hash(&kind).unwrap();
        let tensors = policy.named_tensors().into_iter().collect();
        (CachedPolicy::build(&kind, hash, &tensors).unwrap(), policy)
    }

    #[test]
    fn a_stored_policy_continues_its_own_truth_as_the_actor_would_act() {
        let dir = tempfile::tempdir().unwrap();
        let online = run_dir(dir.path());
        let (other, as_actor) = other_policy(dir.path(), 9);
        // The cache's form and the actor's of one network continue a rollout alike.
        let obs: Vec<f32> = (0..3 * 17).map(|i| (i as f32 * 0.37).sin()).collect();
        assert_eq!(
            Continuation::mean_actions(&other, &obs, 3).unwrap(),
            Continuation::mean_actions(&as_actor, &obs, 3).unwrap()
        );
        assert_eq!(
            Continuation::values(&other, &obs, 3).unwrap(),
            Continuation::values(&as_actor, &obs, 3).unwrap()
        );
        let store_dir = store_of_copy_and(dir.path(), &online, &other);
        let extra = [
            "--store",
            store_dir.to_str().unwrap(),
            "--truth-steps",
            "20",
            "--rollout-steps",
            "5",
        ];
        let plain = measure(&args(dir.path(), &extra)).unwrap();
        let owned = measure(&args(dir.path(), &[&extra[..], &["--own-truth"]].concat())).unwrap();
        assert_eq!(owned.policies, ["online", "copy", "other"]);
        let mut differs = false;
        for (r, p) in owned.records.iter().zip(&plain.records) {
            let own = r.own_distances.as_ref().unwrap();
            assert_eq!(
                own[0], r.policy_distances[0],
                "the online policy's own truth is the truth"
            );
            assert_eq!(own[1], r.policy_distances[1], "so is its copy's");
            differs |= own[2] != r.policy_distances[2];
            let r = Record {
                own_distances: None,
                ..r.clone()
            };
            assert_eq!(&r, p, "the own truths leave the rest as it was");
        }
        assert!(differs, "another policy's continuation is another truth");
        let table = owned.markdown();
        assert!(table.contains("| d(Q other, Q^π other) |"), "{table}");
        assert!(!plain.markdown().contains("Q^π other"));
        let csv = owned.csv();
        assert!(csv
            .lines()
            .next()
            .unwrap()
            .ends_with("own_distance_other,follow_regret"));
        let cells = |line: &str| line.split(',').count();
        assert!(csv
            .lines()
            .all(|l| cells(l) == cells(csv.lines().next().unwrap())));
    }

    #[test]
    fn the_truth_repeats_exactly_and_its_jitter_changes_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        run_dir(dir.path());
        let base = ["--truth-steps", "25", "--rollout-steps", "3,10"];
        let measured = |jitter: Option<&str>| {
            let extra: Vec<&str> = match jitter {
                Some(eps) => [&base[..], &["--truth-jitter", eps]].concat(),
                None => base.to_vec(),
            };
            measure(&args(dir.path(), &extra)).unwrap()
        };
        let plain = measured(None);
        let repeated = measured(Some("0"));
        let moved = measured(Some("0.05"));
        for r in &repeated.records {
            let j = r.truth_jitter.unwrap();
            assert_eq!(
                (j.distance, j.abs_change),
                (0.0, 0.0),
                "deterministic truth: {r:?}"
            );
        }
        assert!(moved
            .records
            .iter()
            .any(|r| r.truth_jitter.unwrap().abs_change > 0.0));
        for (with, without) in [&repeated, &moved]
            .iter()
            .flat_map(|m| m.records.iter().zip(&plain.records))
        {
            let with = Record {
                truth_jitter: None,
                ..with.clone()
            };
            assert_eq!(
                &with, without,
                "the jitter's rollouts leave the rest as it was"
            );
        }
        let table = moved.markdown();
        assert!(table.contains("| d(Q^π at a + ε, Q^π) |"), "{table}");
        assert!(!plain.markdown().contains("a + ε"));
        let csv = moved.csv();
        let row = csv.lines().nth(1).unwrap();
        assert_eq!(
            row.split(',').count(),
            csv.lines().next().unwrap().split(',').count()
        );
    }

    #[test]
    fn following_a_copy_is_following_online_and_every_regret_is_against_the_best() {
        let dir = tempfile::tempdir().unwrap();
        let online = run_dir(dir.path());
        let (other, _) = other_policy(dir.path(), 9);
        let store_dir = store_of_copy_and(dir.path(), &online, &other);
        let extra = [
            "--store",
            store_dir.to_str().unwrap(),
            "--truth-steps",
            "20",
            "--rollout-steps",
            "4,20",
            "--bootstrap",
            "true,false",
        ];
        let plain = measure(&args(dir.path(), &extra)).unwrap();
        let followed = measure(&args(
            dir.path(),
            &[&extra[..], &["--follow-steps", "3"]].concat(),
        ))
        .unwrap();
        let (m, records) = followed.follow.as_ref().unwrap();
        assert_eq!(
            (*m, records.len()),
            (3, 6 * 4),
            "6 states × 2 n × 2 bootstraps"
        );
        let mut differs = false;
        for f in records {
            assert_eq!(f.truth[0], f.truth[1], "a copy is followed as online is");
            assert_eq!(f.estimates[0], f.estimates[1]);
            differs |= f.truth[2] != f.truth[0];
            assert_eq!(f.chosen, crate::cash_mode::first_max(&f.estimates));
            assert!(f.regret() >= 0.0 && f.truth[f.best] >= f.truth[f.chosen]);
            if (f.rollout_steps, f.bootstrap) == (20, false) {
                assert_eq!(
                    f.estimates, f.truth,
                    "n at the truth's horizon, no bootstrap"
                );
                assert_eq!(f.regret(), 0.0);
            }
        }
        assert!(differs, "another policy followed is another return");
        for (r, p) in followed.records.iter().zip(&plain.records) {
            let truth = &records.iter().find(|f| f.state == r.state).unwrap().truth;
            let best = truth.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(r.follow_regret, Some(best - truth[r.chosen]));
            let r = Record {
                follow_regret: None,
                ..r.clone()
            };
            assert_eq!(&r, p, "following leaves the Kendall measurement as it was");
        }
        assert!(plain.follow.is_none() && plain.follow_csv().is_none());
        let table = followed.markdown();
        assert!(
            table.contains("Selection by return") && table.contains("regret of the choice (m = 3)"),
            "{table}"
        );
        let csv = followed.follow_csv().unwrap();
        assert_eq!(csv.lines().count(), 1 + records.len());
        let header = csv.lines().next().unwrap();
        assert!(
            header.ends_with("truth_online,truth_copy,truth_other"),
            "{header}"
        );
    }

    #[test]
    fn pessimism_moves_only_the_policies_orders_and_zero_is_the_mean() {
        let dir = tempfile::tempdir().unwrap();
        run_dir(dir.path());
        let base = ["--truth-steps", "20", "--rollout-steps", "3,10"];
        let plain = measure(&args(dir.path(), &base)).unwrap();
        let with = [&base[..], &["--q-pessimism", "0,50"]].concat();
        let both = measure(&args(dir.path(), &with)).unwrap();
        let (zero, high): (Vec<&Record>, Vec<&Record>) =
            both.records.iter().partition(|r| r.q_pessimism == 0.0);
        assert_eq!(zero.len(), plain.records.len());
        assert_eq!(high.len(), plain.records.len());
        for (z, p) in zero.iter().zip(&plain.records) {
            assert_eq!(*z, p, "β = 0 ranks by the ensemble's mean, as before");
        }
        let unmoved = |r: &Record| {
            (
                r.settings,
                r.state,
                r.estimate_distance,
                r.abs_error,
                r.truth_spread,
                r.sim_env_steps,
            )
        };
        for (h, z) in high.iter().zip(&zero) {
            assert_eq!(unmoved(h), unmoved(z), "the truth and Q̂ do not depend on β");
        }
        assert!(
            high.iter()
                .zip(&zero)
                .any(|(h, z)| h.policy_distances != z.policy_distances),
            "the random members disagree, which reorders some candidates"
        );
        let table = both.markdown();
        assert!(table.contains("| bootstrap | β |"), "{table}");
        assert_eq!(
            table
                .lines()
                .filter(|l| l.contains("| true | 50 |"))
                .count(),
            2
        );
    }

    #[test]
    fn values_no_measurement_can_take_are_refused_by_flag() {
        let dir = tempfile::tempdir().unwrap();
        let refused = |extra: &[&str]| args(dir.path(), extra).validate().unwrap_err().to_string();
        assert!(refused(&["--candidates", "8,1"]).starts_with("--candidates: K = 1"));
        assert!(refused(&["--sample-std", "0"]).starts_with("--sample-std: must be a positive"));
        assert!(refused(&["--rollout-steps", "0"]).starts_with("--rollout-steps: must be ≥ 1"));
        assert!(refused(&["--truth-steps", "0"]).starts_with("--truth-steps: must be ≥ 1"));
        assert!(refused(&["--follow-steps", "0"]).starts_with("--follow-steps: must be ≥ 1"));
        assert!(refused(&["--follow-csv", "f.csv"]).starts_with("--follow-csv: needs"));
        for (flag, message) in [
            (
                "--truth-jitter=-0.1",
                "--truth-jitter: must be a number from 0 to 1",
            ),
            (
                "--truth-jitter=2",
                "--truth-jitter: must be a number from 0 to 1",
            ),
            (
                "--truth-jitter=NaN",
                "--truth-jitter: must be a number from 0 to 1",
            ),
            (
                "--q-pessimism=-1",
                "--q-pessimism: must be a number from 0 to 100",
            ),
            (
                "--q-pessimism=0,200",
                "--q-pessimism: must be a number from 0 to 100",
            ),
            (
                "--q-pessimism=NaN",
                "--q-pessimism: must be a number from 0 to 100",
            ),
        ] {
            let err = refused(&[flag]);
            assert!(err.starts_with(message), "{flag}: {err}");
        }
        let bad = ["cash-ranking", "x", "--source", "elsewhere"];
        assert!(RankingArgs::try_parse_from(bad).is_err());
        // A run without TD-MPC's Q has nothing to rank.
        let mut config = RunConfig::default();
        config.learner.algorithm = Algorithm::Sac;
        std::fs::write(
            dir.path().join("config.toml"),
            toml::to_string(&config).unwrap(),
        )
        .unwrap();
        let err = measure(&args(dir.path(), &[])).unwrap_err().to_string();
        assert!(
            err.starts_with("learner.algorithm: the cache stores TD-MPC"),
            "{err}"
        );
    }
}
