//! Stops the build with one line saying what to run when MuJoCo's library is missing (mujoco-rs
//! only says that its folder lacks `libmujoco.so`).

use std::path::Path;

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") else {
        return;
    };
    let lib = Path::new(&dir).join("libmujoco.so");
    println!("cargo::rerun-if-changed={}", lib.display());
    if !lib.is_file() {
        eprintln!(
            "cash-sim: MuJoCo 3.17.0 is missing ({} not found); run `deploy/cash setup`, which takes it from the PyPI wheel",
            lib.display()
        );
        std::process::exit(1);
    }
}
