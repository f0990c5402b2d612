//! Puts libtorch's directory (re-exported by lumos-mlp, which links tch) into the RUNPATH of
//! this crate's test binaries, so they run without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_LUMOS_MLP_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_LUMOS_MLP_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
