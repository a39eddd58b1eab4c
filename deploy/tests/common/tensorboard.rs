//! Reads a run's TensorBoard event files with TensorBoard's own reader (the reference venv's
//! `tensorboard` package, through scripts/read_tensorboard.py) and checks them against the
//! run's metrics.csv, row by row.

use std::collections::BTreeMap;
use std::path::Path;

/// The columns of a metrics.csv row that are no scalar of their own: the event's time, the
/// row's kind (the tag's prefix), the actor, the event's step, and a restart's text.
const NOT_SCALARS: [&str; 5] = ["wall_s", "kind", "source", "env_steps", "cause"];

/// Fails unless TensorBoard reads, for every numeric field of every episode, eval and train
/// row of `run`'s metrics.csv, a scalar `<kind>/<column>` at the row's env steps with the same
/// value, in the same order, and nothing else.
pub(crate) fn assert_tensorboard_matches_metrics(run: &Path) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(
        python.is_file(),
        "{} missing: run scripts/reference-venv.sh tensorboard first (deploy/cash test does)",
        python.display()
    );
    let out = std::process::Command::new(&python)
        .arg(root.join("scripts/read_tensorboard.py"))
        .arg(run.join("tb"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "TensorBoard's reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let read: BTreeMap<String, Vec<(u64, f32)>> = serde_json::from_slice(&out.stdout).unwrap();

    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let mut lines = csv.lines();
    let columns: Vec<&str> = lines.next().unwrap().split(',').collect();
    let mut expected: BTreeMap<String, Vec<(u64, f32)>> = BTreeMap::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        if fields[1] == "restart" {
            continue;
        }
        let step: u64 = fields[3].parse().unwrap();
        for (column, field) in columns.iter().zip(&fields) {
            if NOT_SCALARS.contains(column) || field.is_empty() {
                continue;
            }
            let value: f32 = field.parse().unwrap_or_else(|e| panic!("{column}: {e}"));
            expected
                .entry(format!("{}/{column}", fields[1]))
                .or_default()
                .push((step, value));
        }
    }
    assert!(
        expected.contains_key("episode/episode_return") && expected.contains_key("train/updates"),
        "the run has episodes and learner reports: {:?}",
        expected.keys()
    );
    assert_eq!(
        read.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>(),
        "the same tags"
    );
    for (tag, rows) in &expected {
        assert_eq!(
            &read[tag], rows,
            "{tag}: TensorBoard's values against metrics.csv's"
        );
    }
}
