//! `cash-terminations`: does an episodic TD-MPC model know a fall when it sees one? Its
//! termination head is set against the flags of the run's own replay log, read without changing
//! it (the run may be going on):
//! - σ(T(h(s'))) on each transition's real next state, and σ(T(d(h(s), a))) on the model's
//!   prediction of it (what the first unrolled step of an update and the planner's first step
//!   see);
//! - transitions the checkpoint had taken in (it was trained on them) apart from the ones that
//!   came later (it never saw them): a head that knows the falls it was trained on and not the
//!   later ones has memorised them rather than learnt what a fall is.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use cash_model::checkpoint;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{Device, Tensor};
use cash_proto::{RunConfig, TransitionLayout};

/// Which run and checkpoint (the command line of `cash-terminations`).
#[derive(Debug, Clone, clap::Parser)]
#[command(version)]
pub struct TerminationArgs {
    /// The run directory (runs/<run-id>: its config.toml, checkpoints/ and replay/).
    pub run_dir: PathBuf,
    /// A checkpoint file of the run; its newest valid one by default.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Of the transitions that did not end their episode, every this many-th is scored.
    #[arg(long, default_value_t = 10)]
    pub stride: usize,
}

/// The head's probabilities on one group of transitions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scores {
    /// σ(T(h(s'))) on the real next states.
    pub seen: Vec<f64>,
    /// σ(T(d(h(s), a))) on the predicted next latents.
    pub predicted: Vec<f64>,
}

/// What the head gives each group.
#[derive(Debug, Clone)]
pub struct Report {
    /// The checkpoint the model came from.
    pub checkpoint: PathBuf,
    /// Env steps the checkpoint had taken in, over its actors.
    pub trained_env_steps: u64,
    /// Transitions in the replay log, and how many ended in a termination.
    pub transitions: u64,
    /// Terminal transitions.
    pub terminal: u64,
    /// Terminal transitions the checkpoint was trained on.
    pub terminal_before: Scores,
    /// Terminal transitions that came after it.
    pub terminal_after: Scores,
    /// Sampled other transitions it was trained on.
    pub other_before: Scores,
    /// Sampled other transitions that came after it.
    pub other_after: Scores,
    /// Damage where the log's reading stopped (a tail being written reads as torn).
    pub damage: Option<String>,
}

/// Transitions kept for scoring: `[n, obs]`, `[n, act]`, `[n, obs]` row-major.
#[derive(Default)]
struct Rows {
    obs: Vec<f32>,
    action: Vec<f32>,
    next_obs: Vec<f32>,
}

/// Scores the termination head of `args`' checkpoint on the run's replay.
pub fn measure(args: &TerminationArgs) -> anyhow::Result<Report> {
    anyhow::ensure!(args.stride >= 1, "--stride: must be ≥ 1");
    let config_path = args.run_dir.join("config.toml");
    let config = RunConfig::load(&config_path).map_err(|e| anyhow::anyhow!("{e}"))?;
    let env =
        cash_sim::make(config.env.id, config.env.action_repeat).map_err(anyhow::Error::msg)?;
    let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim);
    let (path, ckpt, _) = checkpoint::of_run(&args.run_dir, args.checkpoint.as_deref())?;
    let shape = TdmpcShape {
        obs_dim,
        act_dim,
        config: config.tdmpc.clone(),
    };
    let model = WorldModel::new(&shape, 0, &Device::Cpu)?;
    anyhow::ensure!(
        model.episodic(),
        "{}: the run's model has no termination head (tdmpc.episodic is off, or the run is not \
         TD-MPC's)",
        config_path.display()
    );
    model
        .load_published(&ckpt)
        .with_context(|| format!("{}: loading the world model", path.display()))?;
    let trained = ckpt.actor_env_steps();

    let layout = TransitionLayout { obs_dim, act_dim };
    let stride = layout.stride();
    // [terminal before, terminal after, other before, other after]
    let mut groups: [Rows; 4] = Default::default();
    let (mut transitions, mut terminal, mut others) = (0u64, 0u64, 0u64);
    let replay = args.run_dir.join("replay");
    let recovery = crate::replay_log::read(&replay, layout, |entry| {
        let actor = entry.head.actor as usize;
        let before = trained
            .get(actor)
            .is_some_and(|&n| entry.head.actor_env_steps <= n);
        for r in entry.records.chunks_exact(stride) {
            transitions += 1;
            let ended = r[layout.terminated()] != 0.0;
            terminal += u64::from(ended);
            if !ended {
                others += 1;
                if !(others - 1).is_multiple_of(args.stride as u64) {
                    continue;
                }
            }
            let rows = &mut groups[usize::from(!ended) * 2 + usize::from(!before)];
            rows.obs.extend_from_slice(&r[..obs_dim]);
            let action = &r[layout.action()..layout.action() + act_dim];
            // The learner clamps a record's action to [-1, 1] as it takes it in.
            rows.action
                .extend(action.iter().map(|u| u.clamp(-1.0, 1.0)));
            rows.next_obs
                .extend_from_slice(&r[layout.next_obs()..layout.next_obs() + obs_dim]);
        }
    })?;
    let [tb, ta, ob, oa] = groups.map(|rows| score(&model, &rows, obs_dim, act_dim));
    Ok(Report {
        checkpoint: path,
        trained_env_steps: trained.iter().sum(),
        transitions,
        terminal,
        terminal_before: tb?,
        terminal_after: ta?,
        other_before: ob?,
        other_after: oa?,
        damage: recovery.damage,
    })
}

/// The head's probabilities on `rows`, in batches.
fn score(
    model: &WorldModel,
    rows: &Rows,
    obs_dim: usize,
    act_dim: usize,
) -> anyhow::Result<Scores> {
    const BATCH: usize = 1024;
    let n = rows.obs.len() / obs_dim;
    let mut out = Scores::default();
    let sigmoid = |logit: Tensor| -> anyhow::Result<Vec<f64>> {
        let v = logit.flatten_all()?.to_vec1::<f32>()?;
        Ok(v.into_iter()
            .map(|x| 1.0 / (1.0 + (-f64::from(x)).exp()))
            .collect())
    };
    for start in (0..n).step_by(BATCH) {
        let m = BATCH.min(n - start);
        let rows_of = |v: &[f32], d: usize| {
            Tensor::from_slice(&v[start * d..(start + m) * d], (m, d), &Device::Cpu)
        };
        let z = model.encode(&rows_of(&rows.obs, obs_dim)?)?;
        let next = model.encode(&rows_of(&rows.next_obs, obs_dim)?)?;
        let predicted = model.next(&z, &rows_of(&rows.action, act_dim)?)?;
        let logit = |z: &Tensor| model.termination_logit(z)?.context("no termination head");
        out.seen.extend(sigmoid(logit(&next)?)?);
        out.predicted.extend(sigmoid(logit(&predicted)?)?);
    }
    Ok(out)
}

/// The probability that a random `positive` scores above a random `negative` (ties count
/// half): the head's ranking of terminal above other transitions, 0.5 for none.
pub fn auc(positive: &[f64], negative: &[f64]) -> f64 {
    if positive.is_empty() || negative.is_empty() {
        return f64::NAN;
    }
    let mut sorted = negative.to_vec();
    sorted.sort_by(f64::total_cmp);
    let wins: f64 = positive
        .iter()
        .map(|p| {
            let below = sorted.partition_point(|n| n < p);
            let ties = sorted[below..].partition_point(|n| n <= p);
            below as f64 + 0.5 * ties as f64
        })
        .sum();
    wins / (positive.len() as f64 * negative.len() as f64)
}

fn summary(v: &[f64]) -> String {
    if v.is_empty() {
        return "– | – | –".into();
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let mean = s.iter().sum::<f64>() / s.len() as f64;
    format!(
        "{mean:.4} | {:.4} | {:.0} %",
        s[s.len() / 2],
        100.0 * called(&s, 0.5)
    )
}

/// The fraction of `v` above `threshold`: the transitions a planner that stops at a predicted
/// termination above it would call falls (NaN for none).
pub fn called(v: &[f64], threshold: f64) -> f64 {
    v.iter().filter(|&&p| p > threshold).count() as f64 / v.len() as f64
}

/// Thresholds of the table of calls: TD-MPC2's 0.5, and lower ones, since a head whose order
/// generalises (its AUC) but whose probabilities on new falls stay low would call them there.
const THRESHOLDS: [f64; 4] = [0.5, 0.1, 0.01, 0.001];

impl Report {
    /// The table (markdown).
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "checkpoint {}, trained on the replay's first {} env steps; replay: {} transitions, \
             {} terminal ({:.3} %){}\n",
            self.checkpoint.display(),
            self.trained_env_steps,
            self.transitions,
            self.terminal,
            100.0 * self.terminal as f64 / self.transitions.max(1) as f64,
            self.damage
                .as_ref()
                .map_or(String::new(), |d| format!("; read up to {d}")),
        );
        let _ = writeln!(
            out,
            "| transitions | scored | mean σ(T(h(s'))) | median | > 0.5 | mean σ(T(d(h(s), a))) \
             | median | > 0.5 |\n|---|---|---|---|---|---|---|---|"
        );
        for (name, s) in [
            ("terminal, trained on", &self.terminal_before),
            ("terminal, after the checkpoint", &self.terminal_after),
            ("not terminal, trained on", &self.other_before),
            ("not terminal, after the checkpoint", &self.other_after),
        ] {
            let _ = writeln!(
                out,
                "| {name} | {} | {} | {} |",
                s.seen.len(),
                summary(&s.seen),
                summary(&s.predicted)
            );
        }
        let _ =
            writeln!(
            out,
            "\nAUC of terminal against other transitions by σ(T(h(s'))): {:.3} on those trained \
             on, {:.3} on the later ones; by σ(T(d(h(s), a))): {:.3} and {:.3}",
            auc(&self.terminal_before.seen, &self.other_before.seen),
            auc(&self.terminal_after.seen, &self.other_after.seen),
            auc(&self.terminal_before.predicted, &self.other_before.predicted),
            auc(&self.terminal_after.predicted, &self.other_after.predicted),
        );
        let _ = writeln!(
            out,
            "\nCalls on the one-step prediction σ(T(d(h(s), a))), which MPPI reads, at each \
             threshold:\n\n| threshold | falls trained on | later falls | others trained on | \
             later others |\n|---|---|---|---|---|"
        );
        for t in THRESHOLDS {
            let _ = write!(out, "| {t} |");
            for s in [
                &self.terminal_before,
                &self.terminal_after,
                &self.other_before,
                &self.other_after,
            ] {
                let _ = write!(out, " {:.1} % |", 100.0 * called(&s.predicted, t));
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay_log::{ReplayLog, SampleHead};
    use cash_proto::config::{Algorithm, EnvId};
    use cash_proto::RecordTags;
    use clap::Parser;

    /// An episodic TD-MPC run on Walker2d-v5 of small networks, its checkpoint trained (by its
    /// counters) on the first 30 env steps, and a replay log of 60 steps in samples of 10 whose
    /// every 20th transition ends its episode.
    fn run_dir(dir: &std::path::Path) {
        let mut config = RunConfig::default();
        config.env.id = EnvId::Walker2dV5;
        config.learner.algorithm = Algorithm::Tdmpc;
        config.tdmpc = config.tdmpc.with_tiny_networks();
        config.tdmpc.episodic = Some(true);
        std::fs::write(dir.join("config.toml"), toml::to_string(&config).unwrap()).unwrap();
        let (o, a) = (17, 6);
        let shape = TdmpcShape {
            obs_dim: o,
            act_dim: a,
            config: config.tdmpc.clone(),
        };
        let model = WorldModel::new(&shape, 3, &Device::Cpu).unwrap();
        let tensors: Vec<(String, Tensor)> = model
            .named_published_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        let counters = serde_json::json!({"updates": 5, "actor_env_steps": [30]});
        let path = dir.join("checkpoints/learner-0000000005.safetensors");
        checkpoint::save(&path, &tensors, &counters).unwrap();
        let layout = TransitionLayout {
            obs_dim: o,
            act_dim: a,
        };
        let (mut log, _) = ReplayLog::open(&dir.join("replay"), layout, |_| {}).unwrap();
        for sample in 0..6u64 {
            let mut records = Vec::new();
            for i in 0..10 {
                let t = sample * 10 + i;
                let obs = vec![t as f32 / 100.0; o];
                let next = vec![(t + 1) as f32 / 100.0; o];
                let end = t % 20 == 19;
                let tags = RecordTags {
                    terminated: end,
                    ..Default::default()
                };
                layout.push(&mut records, &obs, &[0.5; 6], 1.0, &next, tags);
            }
            let head = SampleHead {
                actor: 0,
                skipped: 0,
                actor_env_steps: (sample + 1) * 10,
            };
            log.append(head, &records).unwrap();
        }
        log.sync().unwrap();
    }

    #[test]
    fn transitions_are_told_apart_by_their_flag_and_by_the_checkpoints_env_steps() {
        let dir = tempfile::tempdir().unwrap();
        run_dir(dir.path());
        let args = [
            "cash-terminations",
            dir.path().to_str().unwrap(),
            "--stride",
            "4",
        ];
        let report = measure(&TerminationArgs::try_parse_from(args).unwrap()).unwrap();
        assert_eq!((report.transitions, report.terminal), (60, 3));
        assert_eq!(report.trained_env_steps, 30);
        // Terminal steps 19 (in the first 30 env steps) and 39, 59 (after).
        assert_eq!(report.terminal_before.seen.len(), 1);
        assert_eq!(report.terminal_after.seen.len(), 2);
        // 57 others, every 4th scored: 15, of which the first 8 lie in the first 30 steps
        // (others 0, 4, … 28 are steps 0–29 less step 19).
        let scored = report.other_before.seen.len() + report.other_after.seen.len();
        assert_eq!((scored, report.other_before.seen.len()), (15, 8));
        for s in [&report.terminal_before, &report.other_after] {
            assert_eq!(s.seen.len(), s.predicted.len());
            assert!(s
                .seen
                .iter()
                .chain(&s.predicted)
                .all(|p| (0.0..=1.0).contains(p)));
        }
        let table = report.markdown();
        assert!(table.contains("| terminal, after the checkpoint | 2 |"));
        // One row of calls per threshold; a row's fractions are those of its scores.
        let row = |t: f64| {
            format!(
                "| {t} | {:.1} % | {:.1} % |",
                100.0 * called(&report.terminal_before.predicted, t),
                100.0 * called(&report.terminal_after.predicted, t)
            )
        };
        for t in THRESHOLDS {
            assert!(table.contains(&row(t)), "{t}: {table}");
        }
        assert_eq!(report.damage, None);
    }

    #[test]
    fn auc_counts_the_pairs_ranked_right_and_ties_as_half() {
        assert_eq!(auc(&[0.9, 0.8], &[0.1, 0.2, 0.3]), 1.0);
        assert_eq!(auc(&[0.1], &[0.5, 0.9]), 0.0);
        assert_eq!(auc(&[0.5], &[0.5, 0.1]), 0.75);
        assert!(auc(&[], &[0.1]).is_nan());
        assert_eq!(called(&[0.6, 0.2, 0.02, 0.5], 0.5), 0.25, "strictly above");
        assert_eq!(called(&[0.6, 0.2, 0.02, 0.5], 0.01), 1.0);
        assert!(called(&[], 0.5).is_nan());
    }
}
