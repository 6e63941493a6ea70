//! The CUDA build of embed-server (`make build-cuda`, in target/cuda; `make
//! test` builds it) on this machine, which has no GPU and no NVIDIA driver:
//! it names the missing driver and exits non-zero, and the CPU binaries
//! never need a CUDA library.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use promptlam_tests::{bin_path, workspace_root};

/// Libraries only a CUDA build may need.
const CUDA_LIBS: [&str; 6] = [
    "libcuda.so",
    "libcudart.so",
    "libcublas",
    "libcurand",
    "libnvrtc",
    "libtorch_cuda",
];

fn cuda_binary() -> PathBuf {
    let path = workspace_root().join("target/cuda/debug/embed-server");
    assert!(
        path.is_file(),
        "{} is missing: run `make build-cuda` first (`make test` does)",
        path.display()
    );
    path
}

/// The NEEDED entries of an ELF file.
fn needed(path: &Path) -> Vec<String> {
    let out = Command::new("readelf")
        .arg("-d")
        .arg(path)
        .output()
        .unwrap();
    assert!(out.status.success(), "readelf -d {}", path.display());
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains("(NEEDED)"))
        .filter_map(|l| l.split('[').nth(1)?.split(']').next().map(str::to_string))
        .collect()
}

/// The CUDA 13 libraries of the .venv's torch (cuBLAS, cuRAND, NVRTC,
/// runtime), where the CUDA build finds them as on a GPU machine.
fn torch_cuda_libs() -> String {
    let out = Command::new(workspace_root().join(".venv/bin/python"))
        .args([
            "-c",
            "import sysconfig; print(sysconfig.get_paths()['purelib'])",
        ])
        .output()
        .expect("run the venv's python (make setup)");
    let site = String::from_utf8_lossy(&out.stdout).trim().to_string();
    format!("{site}/nvidia/cu13/lib")
}

fn run_cuda_build(library_path: &str) -> Output {
    Command::new(cuda_binary())
        .args(["--device", "cuda", "--port", "0"])
        .env("LD_LIBRARY_PATH", library_path)
        .env("NO_COLOR", "1")
        .output()
        .unwrap()
}

fn has_nvidia_driver() -> bool {
    Command::new("ldconfig")
        .arg("-p")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("libcuda.so.1"))
        .unwrap_or(false)
}

#[test]
fn cpu_binaries_need_no_cuda_library() {
    for name in ["embed-server", "trainer", "promptlam-env"] {
        let libs = needed(&bin_path(name));
        assert!(!libs.is_empty(), "{name}: no NEEDED entries read");
        for lib in &libs {
            assert!(
                !CUDA_LIBS.iter().any(|c| lib.starts_with(c)),
                "{name} needs {lib}: the CPU build must start without CUDA"
            );
        }
    }
}

#[test]
fn cuda_build_links_cuda_and_says_plainly_when_there_is_no_driver() {
    let libs = needed(&cuda_binary());
    for lib in [
        "libcuda.so.1",
        "libcublas.so.13",
        "libcurand.so.10",
        "libcudart.so.13",
    ] {
        assert!(libs.iter().any(|l| l == lib), "{lib} not in {libs:?}");
    }
    if has_nvidia_driver() {
        eprintln!("an NVIDIA driver is installed here: skipping the no-driver checks");
        return;
    }
    let torch = torch_cuda_libs();

    // No driver at all: the loader refuses to start it, naming the driver's
    // library.
    let out = run_cuda_build(&torch);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(127), "{stderr}");
    assert!(stderr.contains("libcuda.so.1"), "{stderr}");

    // A driver library but no GPU behind it (the link stub made by setup,
    // whose every call answers CUDA_ERROR_STUB_LIBRARY): the server says so
    // and exits non-zero before it serves anything.
    let stubs = workspace_root().join(".deps/cuda/lib/stubs");
    let out = run_cuda_build(&format!("{torch}:{}", stubs.display()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("no usable NVIDIA GPU or driver") && stderr.contains("--device cpu"),
        "{stderr}"
    );
    assert!(!stderr.contains("listening on"), "{stderr}");
}
