//! Links OpenBLAS (from the `scipy-openblas32` wheel, put into third_party/openblas by
//! `deploy/cash setup`), which runs the networks' matrix products; stops with one line saying what
//! to run when it is missing.

use std::path::PathBuf;

fn main() {
    println!("cargo::rerun-if-env-changed=CASH_OPENBLAS_DIR");
    let dir = std::env::var_os("CASH_OPENBLAS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets it"))
                .join("../third_party/openblas")
        });
    let lib = dir.join("libscipy_openblas.so");
    println!("cargo::rerun-if-changed={}", lib.display());
    if !lib.is_file() {
        eprintln!(
            "cash-model: OpenBLAS is missing ({} not found); run `deploy/cash setup`, which takes it from the scipy-openblas32 PyPI wheel",
            lib.display()
        );
        std::process::exit(1);
    }
    println!("cargo::rustc-link-search=native={}", dir.display());
    println!("cargo::rustc-link-lib=dylib=scipy_openblas");
}
