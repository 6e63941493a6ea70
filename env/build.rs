//! Embeds the MuJoCo library folder as an rpath so binaries and tests run with
//! no LD_LIBRARY_PATH. `.cargo/config.toml` sets MUJOCO_DYNAMIC_LINK_DIR.

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    println!("cargo:rerun-if-env-changed=PROMPTLAM_METAWORLD_ASSETS");
    match std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        Ok(dir) => {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
            println!("cargo:lib_dir={dir}");
        }
        Err(_) => println!(
            "cargo:warning=MUJOCO_DYNAMIC_LINK_DIR is not set: run `make setup` in the repository root"
        ),
    }
}
