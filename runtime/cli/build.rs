//! Puts libtorch's directory (re-exported by lumos-mlp and lumos-policy, which link tch)
//! into the RUNPATH of the `lumos` binary, so it runs without LD_LIBRARY_PATH.
fn main() {
    for var in ["DEP_LUMOS_MLP_LIBTORCH_LIB", "DEP_LUMOS_POLICY_LIBTORCH_LIB"] {
        println!("cargo:rerun-if-env-changed={var}");
        if let Ok(dir) = std::env::var(var) {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
            return;
        }
    }
}
