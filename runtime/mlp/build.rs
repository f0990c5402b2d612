//! Finds the libtorch library directory torch-sys linked against (the same search as
//! `runtime/policy/build.rs`) and
//! * puts it into the RUNPATH of this crate's own tests, benches and examples;
//! * re-exports it to direct dependents as `DEP_LUMOS_MLP_LIBTORCH_LIB`, so a binary that
//!   depends on this crate can emit the rpath from its own `build.rs`.
use std::path::PathBuf;
use std::process::Command;

fn from_python() -> Option<PathBuf> {
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(py)
        .args(["-c", "import torch, os; print(os.path.dirname(torch.__file__))"])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = String::from_utf8(out.stdout).ok()?;
    Some(PathBuf::from(dir.trim()).join("lib"))
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let dir = std::env::var_os("DEP_TCH_LIBTORCH_LIB")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("LIBTORCH_LIB").map(PathBuf::from))
        .or_else(|| std::env::var_os("LIBTORCH").map(|d| PathBuf::from(d).join("lib")))
        .or_else(from_python);
    let dir = match dir {
        Some(d) => d.canonicalize().unwrap_or(d),
        None => panic!(
            "lumos-mlp: cannot find the libtorch lib dir (no DEP_TCH_LIBTORCH_LIB from torch-sys, \
             no LIBTORCH_LIB/LIBTORCH, and `python3 -c 'import torch'` failed): build with \
             LIBTORCH_USE_PYTORCH=1 and the venv's python first on PATH"
        ),
    };
    let dir = dir.display().to_string();
    println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    println!("cargo:libtorch_lib={dir}");
    println!("cargo:rustc-env=LUMOS_MLP_LIBTORCH_LIB={dir}");
}
