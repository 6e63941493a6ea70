//! Embeds libtorch's and MuJoCo's folders as rpaths (torch-sys exports it as
//! DEP_TCH_LIBTORCH_LIB), so the trainer runs with no LD_LIBRARY_PATH.
//! The same folder is compiled in as PROMPTLAM_LIBTORCH_LIB, where the CUDA
//! backend is looked for at start-up (see `src/device.rs`).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        println!("cargo:rustc-env=PROMPTLAM_LIBTORCH_LIB={dir}");
    }
    // MuJoCo, through the env crate (its `links` metadata), for evaluation.
    println!("cargo:rerun-if-env-changed=DEP_PROMPTLAM_MUJOCO_LIB_DIR");
    if let Ok(dir) = std::env::var("DEP_PROMPTLAM_MUJOCO_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
