//! Finds the libtorch library directory (the one torch-sys linked against) and
//! * puts it into the RUNPATH of this crate's own tests, benches and examples;
//! * re-exports it to direct dependents as `DEP_LUMOS_POLICY_LIBTORCH_LIB`;
//! * compiles it in as `LUMOS_POLICY_LIBTORCH_LIB` (`lumos_policy::LIBTORCH_LIB_DIR`).
include!("../build_support/libtorch.rs");

fn main() {
    export_libtorch_lib_dir("lumos-policy", "LUMOS_POLICY_LIBTORCH_LIB");
}
