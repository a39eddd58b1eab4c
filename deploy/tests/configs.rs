//! Every shipped run config loads, passes validation and names an environment that builds.

#[path = "common/files.rs"]
mod files;

#[test]
fn every_shipped_config_loads_and_its_environment_builds() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs");
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let config = cash_proto::config::RunConfig::load(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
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
            "tdmpc-pendulum",
            "tdmpc-walker2d"
        ]
    );
}

/// Every reported run's resolved config, kept under docs/ so that its tables can be recomputed,
/// still loads: `deploy/cash curves` reads it for the title and the scale, and a run resumes
/// only under a config equal to it.
#[test]
fn every_committed_run_config_still_loads() {
    let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    let found = files::files_under(std::path::Path::new(docs), &|p| {
        p.file_name().is_some_and(|n| n == "config.toml")
    });
    assert!(found.len() >= 10, "{found:?}");
    for path in found {
        cash_proto::config::RunConfig::load(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}
