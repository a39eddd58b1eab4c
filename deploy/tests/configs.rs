//! Every shipped run config loads, passes validation and names an environment that builds.

#[path = "common/files.rs"]
mod files;

use std::path::Path;

use cash_proto::config::RunConfig;

/// The config at `path`, resolved, or a panic that names the file.
fn load(path: &Path) -> RunConfig {
    RunConfig::load(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn every_shipped_config_loads_and_its_environment_builds() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs");
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let config = load(&path);
        let env = cash_sim::make(config.env.id, config.env.action_repeat)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(env.spec().obs_dim > 0);
        names.push(config.run.name);
    }
    names.sort();
    assert_eq!(
        names,
        [
            "cash-dmc-walker-run",
            "cash-dmc-walker-run-known",
            "cash-dmc-walker-run-known-bc",
            "cash-dmc-walker-run-known-bc-cached",
            "cash-dmc-walker-run-transfer",
            "cash-dmc-walker-run-transfer-planned",
            "cash-dmc-walker-walk-transfer",
            "cash-dmc-walker-walk-transfer-planned",
            "cash-pendulum",
            "crossq-humanoid",
            "crossq-walker2d",
            "loop-crossq-walker2d",
            "loop-dmc-walker-walk",
            "loop-pendulum",
            "loop-walker2d",
            "sac-dmc-walker-walk",
            "sac-pendulum",
            "sac-walker2d",
            "tdmpc-dmc-walker-run",
            "tdmpc-dmc-walker-stand",
            "tdmpc-dmc-walker-walk",
            "tdmpc-humanoid",
            "tdmpc-humanoid-prior-nstep",
            "tdmpc-pendulum",
            "tdmpc-walker2d",
            "tdmpc-walker2d-prior-nstep"
        ]
    );
}

/// Every reported run's resolved config, kept under docs/ so that its tables can be recomputed,
/// still loads: `deploy/cash curves` reads it for the title and the scale, and a run resumes
/// only under a config equal to it.
#[test]
fn every_committed_run_config_still_loads() {
    let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    let found = files::files_under(Path::new(docs), &|p| {
        p.file_name().is_some_and(|n| n == "config.toml")
    });
    assert!(found.len() >= 10, "{found:?}");
    for path in found {
        load(&path);
    }
}

/// The shipped configs of TD-MPC's best setting on the bipeds are the ones their reported runs
/// resolved (their config.toml under docs/runs/, written by the supervisor with every default
/// filled in): a default changed since, or an edit of a file, would make its command run
/// something else.
#[test]
fn the_best_tdmpc_biped_configs_are_the_ones_their_runs_used() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let reported: [(&str, &[&str]); 2] = [
        (
            "tdmpc-walker2d-prior-nstep.toml",
            &[
                "tdmpc-w2d-piwin-n3-s1",
                "tdmpc-w2d-piwin-n3-s2",
                "tdmpc-w2d-piwin-n3-s3",
                "tdmpc-w2d-piwin-n3-s4",
            ],
        ),
        (
            "tdmpc-humanoid-prior-nstep.toml",
            &["tdmpc-hum-prior-nstep-s1", "tdmpc-hum-prior-nstep-s2"],
        ),
    ];
    for (config, runs) in reported {
        let shipped = load(&root.join("configs").join(config));
        for run in runs {
            let mut ran = load(&root.join("../docs/runs").join(run).join("config.toml"));
            ran.run.name.clone_from(&shipped.run.name);
            ran.run.seed = shipped.run.seed;
            assert_eq!(ran, shipped, "{run} against {config}");
        }
    }
}
