//! Finds the libtorch library directory torch-sys linked against (the search shared with
//! `runtime/policy/build.rs`, `runtime/build_support/libtorch.rs`) and
//! * puts it into the RUNPATH of this crate's own tests, benches and examples;
//! * re-exports it to direct dependents as `DEP_LUMOS_MLP_LIBTORCH_LIB`, so a binary that
//!   depends on this crate can emit the rpath from its own `build.rs`;
//! * compiles it in as `LUMOS_MLP_LIBTORCH_LIB`.
include!("../build_support/libtorch.rs");

fn main() {
    export_libtorch_lib_dir("lumos-mlp", "LUMOS_MLP_LIBTORCH_LIB");
}
