//! `cash-video` end to end: a run directory with a checkpoint of each algorithm (fresh networks
//! of small shapes) is rolled out, drawn and encoded, and the file is read back by an
//! independent decoder (ffprobe): as many frames as the tool wrote, of the size asked for.

use std::path::Path;
use std::process::Command;

use cash_proto::config::{Algorithm, EnvId};

mod common;
use common::{run_dir, run_tool};

/// Frames, width and height of the video at `path`, as ffprobe decodes it.
fn probe(path: &Path) -> (u64, u64, u64) {
    let out = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            "stream=nb_read_frames,width,height",
            "-of",
            "json",
        ])
        .arg(path)
        .output()
        .expect("ffprobe (Debian's ffmpeg; deploy/cash setup installs it)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &v["streams"][0];
    let n = |k: &str| {
        s[k].as_u64()
            .or_else(|| s[k].as_str()?.parse().ok())
            .unwrap()
    };
    (n("nb_read_frames"), n("width"), n("height"))
}

fn record(env: EnvId, algorithm: Algorithm, file: &str) {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), env, algorithm);
    let out = tmp.path().join(file);
    let result = Command::new(env!("CARGO_BIN_EXE_cash-video"))
        .arg(tmp.path())
        .args([
            "--episodes",
            "2",
            "--max-steps",
            "12",
            "--width",
            "160",
            "--height",
            "120",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(
        result.status.success(),
        "{env:?} {algorithm:?}: {stdout}{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let frames: u64 = stdout
        .split(": ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no frame count in {stdout}"));
    assert!(
        frames >= 4,
        "two episodes, each with its first and last frame: {stdout}"
    );
    assert_eq!(
        probe(&out),
        (frames, 160, 120),
        "{env:?} {algorithm:?}: {stdout}"
    );
}

#[test]
fn a_sac_policy_on_humanoid_is_recorded_as_mp4() {
    record(EnvId::HumanoidV5, Algorithm::Sac, "humanoid.mp4");
}

#[test]
fn a_tdmpc_plan_on_the_dm_control_walker_is_recorded_as_mp4() {
    record(EnvId::DmcWalkerWalk, Algorithm::Tdmpc, "walker.mp4");
}

#[test]
fn a_loop_plan_on_walker2d_is_recorded_as_gif() {
    record(EnvId::Walker2dV5, Algorithm::Loop, "walker2d.gif");
}

#[test]
fn a_policy_prior_asked_of_a_run_without_one_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), EnvId::Walker2dV5, Algorithm::Loop);
    let (ok, stderr) = run_tool(env!("CARGO_BIN_EXE_cash-video"), tmp.path(), &["--prior"]);
    assert!(
        !ok && stderr.contains("--prior: only a TD-MPC run"),
        "{stderr}"
    );
}

#[test]
fn a_run_without_a_checkpoint_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), EnvId::Walker2dV5, Algorithm::Sac);
    std::fs::remove_dir_all(tmp.path().join("checkpoints")).unwrap();
    std::fs::create_dir(tmp.path().join("checkpoints")).unwrap();
    let (ok, stderr) = run_tool(env!("CARGO_BIN_EXE_cash-video"), tmp.path(), &[]);
    assert!(
        !ok && stderr.contains("no valid learner checkpoint"),
        "{stderr}"
    );
}
