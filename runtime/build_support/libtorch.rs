// Shared by the build scripts of the crates that link libtorch (`runtime/policy`,
// `runtime/mlp`), through `include!`: finds the libtorch library directory torch-sys
// linked against, puts it into the RUNPATH of the crate's own tests, benches and examples,
// re-exports it to direct dependents as `DEP_<CRATE>_LIBTORCH_LIB` (Cargo does not forward
// link args), and compiles it in as `env_name`.

fn libtorch_from_python() -> Option<std::path::PathBuf> {
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = std::process::Command::new(py)
        .args(["-c", "import torch, os; print(os.path.dirname(torch.__file__))"])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = String::from_utf8(out.stdout).ok()?;
    Some(std::path::PathBuf::from(dir.trim()).join("lib"))
}

fn export_libtorch_lib_dir(crate_name: &str, env_name: &str) {
    use std::path::PathBuf;
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=../build_support/libtorch.rs");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH_LIB");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let dir = std::env::var_os("DEP_TCH_LIBTORCH_LIB")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("LIBTORCH_LIB").map(PathBuf::from))
        .or_else(|| std::env::var_os("LIBTORCH").map(|d| PathBuf::from(d).join("lib")))
        .or_else(libtorch_from_python);
    let dir = match dir {
        Some(d) => d.canonicalize().unwrap_or(d),
        None => panic!(
            "{crate_name}: cannot find the libtorch lib dir (no DEP_TCH_LIBTORCH_LIB from torch-sys, \
             no LIBTORCH_LIB/LIBTORCH, and `python3 -c 'import torch'` failed): build with \
             LIBTORCH_USE_PYTORCH=1 and the venv's python first on PATH"
        ),
    };
    let dir = dir.display().to_string();
    println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    println!("cargo:libtorch_lib={dir}");
    println!("cargo:rustc-env={env_name}={dir}");
}
