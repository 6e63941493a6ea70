"""The one GPU check: every CUDA path of the project in one run, one summary.

`scripts/gpu-check.sh` drives it (see README "GPU builds"). It runs from a
bundle made on the development machine (`prepare`): the CUDA build of
embed-server, the trainer, the libraries they load that the GPU machine may
lack (libmujoco, HDF5 and its dependencies), the tiny random-weight models of every
served family (made by tests/parity/*.py and the Molmo fixtures), MetaWorld
frames and the real Qwen2 tokenizer. libtorch and the CUDA libraries are the
GPU machine's own PyTorch install's (LD_LIBRARY_PATH, set by the shell
script), so they never travel.

`run` checks, on --device (cuda there; cpu for the dry run here):
  doctor     `trainer doctor --device D`
  lam_step   the paper-default LAM step, tch against PyTorch
             (benches/lam_step_bench.py compare --device D)
  parity     embed-server on D against the CPU, every family's tiny model, at
             f32 (relative L2 error <= F32_RTOL) and bf16 (cosine >= BF16_COS
             and relative L2 error <= BF16_RTOL), layers -1 and -2, mean and last
  molmo_7b   a random checkpoint with Molmo-7B-D-0924's exact config
             (scripts/make_molmo_random.py; --molmo-stand-in: the tiny one's),
             served in bf16: load time, memory, images/s at batch 1, 8, 32 of
             128-px frames, and the hours to encode a 5k-trajectory dataset
A step that fails is recorded and the next one runs; the exit status is 1
when any failed. Writes summary.json and summary.md to --out, anew after
every step.

Usage:
  gpu_check.py prepare --bundle DIR --embed-server BIN --trainer BIN --env BIN
    (PROMPTLAM_PARITY_OUTPUTS=make_tiny_models.py=DIR,... reuses script outputs)
  gpu_check.py run --bundle DIR --device cuda|cpu --out DIR [--quick] [--molmo-stand-in]
"""

import argparse
import base64
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

# Tolerances of the device against the CPU (f32 weights on both for F32_*;
# bf16 weights and activations on the device for BF16_*).
F32_RTOL = 1e-4
BF16_RTOL = 5e-2
BF16_COS = 0.995

# The paper's datasets: 5k trajectories a task, 500 steps (501 frames) each.
DATASET_TRAJECTORIES = 5000
FRAMES_PER_TRAJECTORY = 501
# The paper's best prompt, filled for `reach`.
BEST_PROMPT = "Do not describe background features. Focus on the robot arm and the goal position."
MOLMO_BATCHES = (1, 8, 32)
# The dry run's LAM: the paper's layout at a few channels (it checks the
# plumbing; the GPU run times the paper default).
QUICK_LAM = (
    "lam.idm_encoder_scale=1",
    "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
    "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
    "lam.latent_action_dim=16",
    "lam.fdm_hidden_dim=32",
)


def log(msg):
    print(f"[gpu-check] {msg}", file=sys.stderr, flush=True)


def sh(cmd, **kw):
    log("+ " + " ".join(str(c) for c in cmd))
    return subprocess.run([str(c) for c in cmd], check=True, **kw)


# ---------------------------------------------------------------- prepare


# Libraries the GPU machine has already: glibc and the C++ runtime, and what
# its torch install brings (libtorch, the CUDA libraries) or its driver.
PRESENT_THERE = (
    "linux-vdso", "ld-linux", "libc.so", "libm.so", "libdl.so", "libpthread.so", "librt.so",
    "libresolv.so", "libutil.so", "libgcc_s.so", "libstdc++.so", "libtorch", "libc10",
    "libgomp", "libcudart", "libcupti", "libcublas", "libcurand", "libnvrtc", "libcuda.so",
)


def travelling_libs(binary):
    """(soname, path) of the shared libraries `binary` loads here that the GPU
    machine may lack: libmujoco, and HDF5 with its dependencies."""
    out = subprocess.run(["ldd", binary], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[1] == "=>" and parts[2].startswith("/"):
            if not parts[0].startswith(PRESENT_THERE):
                yield parts[0], parts[2]


def reused_outputs():
    """Outputs of the parity scripts made already (by the test suite), as
    PROMPTLAM_PARITY_OUTPUTS=SCRIPT=DIR,...: {SCRIPT: DIR}."""
    spec = os.environ.get("PROMPTLAM_PARITY_OUTPUTS", "")
    return {k: Path(v) for k, v in (pair.split("=", 1) for pair in spec.split(",") if pair)}


def prepare(args):
    """Lays out the bundle folder (the shell script archives it)."""
    bundle = Path(args.bundle)
    if bundle.exists():
        shutil.rmtree(bundle)
    (bundle / "bin").mkdir(parents=True)
    (bundle / "lib").mkdir()
    for binary in (args.embed_server, args.trainer):
        shutil.copy2(binary, bundle / "bin" / Path(binary).name)
    for binary in (args.embed_server, args.trainer):
        for name, path in travelling_libs(binary):
            shutil.copy2(os.path.realpath(path), bundle / "lib" / name)
    models = bundle / "models"
    models.mkdir()
    with tempfile.TemporaryDirectory(prefix="gpu-check-models-") as tmp:
        tmp = Path(tmp)
        made = reused_outputs()
        for script in ("make_tiny_models.py", "make_qwen_vl.py", "make_llava.py"):
            if script not in made:
                made[script] = tmp / script.removesuffix(".py")
                sh([PYTHON, ROOT / "tests/parity" / script, made[script]], stdout=subprocess.DEVNULL)
        fixtures = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps/fixtures/molmo"))
        sources = {
            "clip": made["make_tiny_models.py"] / "clip",
            "siglip": made["make_tiny_models.py"] / "siglip",
            "dinov2": made["make_tiny_models.py"] / "dinov2",
            "molmo": fixtures / "tiny-d",
            "qwen2_vl": made["make_qwen_vl.py"] / "qwen2_vl",
            "llava_next": made["make_llava.py"] / "llava_next-mistral",
            "llava_onevision": made["make_llava.py"] / "llava_onevision",
        }
        for name, src in sources.items():
            shutil.copytree(src, models / name)
    tok = bundle / "molmo-fixtures"
    for sub, name in (("tokenizer-real", "tokenizer.json"), ("tiny-d", "tokenizer_config.json")):
        (tok / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy2(fixtures / sub / name, tok / sub / name)
    frames = bundle / "frames"
    frames.mkdir()
    for i, task in enumerate(("reach", "drawer-open")):
        sh([args.env, "render", "--task", task, "--img-size", "128", "--seed", i, "--out", frames / f"{task}.png"])
    log(f"bundle laid out in {bundle}")


# ---------------------------------------------------------------- servers


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(method, url, body=None, timeout=600):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read())


class Server:
    """embed-server on a free localhost port, ready when `start` returns."""

    def __init__(self, binary, model, device, dtype, log_path, max_batch=32):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        cmd = [binary, "--model", model, "--device", device, "--dtype", dtype, "--port", self.port]
        cmd += ["--max-batch-size", max_batch, "--request-timeout-secs", 600]
        self.started = time.perf_counter()
        self.log_file = open(log_path, "w")
        env = dict(os.environ, RUST_LOG="info", NO_COLOR="1")
        self.proc = subprocess.Popen([str(c) for c in cmd], stdout=self.log_file, stderr=subprocess.STDOUT, env=env)

    def wait_ready(self, within=900):
        deadline = time.perf_counter() + within
        while time.perf_counter() < deadline:
            if self.proc.poll() is not None:
                tail = Path(self.log_path).read_text()[-3000:]
                raise RuntimeError(f"embed-server exited with {self.proc.returncode}:\n{tail}")
            try:
                urllib.request.urlopen(self.url + "/health/ready", timeout=5).read()
                return time.perf_counter() - self.started
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                time.sleep(0.2)
        raise RuntimeError(f"embed-server not ready within {within} s")

    def embed(self, body):
        return http("POST", self.url + "/v1/embed", body)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log_file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


# ---------------------------------------------------------------- steps


def b64(path):
    return base64.b64encode(Path(path).read_bytes()).decode()


def step_doctor(ctx):
    out = subprocess.run(
        [ctx.bin("trainer"), "doctor", "--device", ctx.device], capture_output=True, text=True, timeout=300
    )
    if out.returncode != 0:
        raise RuntimeError(f"trainer doctor exited with {out.returncode}: {out.stderr[-2000:]}")
    return json.loads(out.stdout)


def step_lam(ctx):
    out = ctx.out / "lam_step.json"
    cmd = [PYTHON, ROOT / "benches/lam_step_bench.py", "compare", "--device", ctx.device]
    cmd += ["--trainer", ctx.bin("trainer"), "--out", out]
    if ctx.quick:
        cmd += ["--trials", 1, "--warmup", 1, "--steps", 1, "--img-size", 32]
        cmd += [a for kv in QUICK_LAM for a in ("--set", kv)]
    sh(cmd, stdout=subprocess.DEVNULL, timeout=600)
    r = json.loads(out.read_text())
    return {k: r[k] for k in ("device", "torch", "parameters", "tch", "pytorch", "ratio_tch_over_pytorch")}


def compare(a, b):
    """Relative L2 error and cosine of vector a against reference b."""
    dot = sum(x * y for x, y in zip(a, b))
    na, nb = math.sqrt(sum(x * x for x in a)), math.sqrt(sum(y * y for y in b))
    err = math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))
    return err / max(nb, 1e-30), dot / max(na * nb, 1e-30)


def vectors(server, info, frames):
    """{(layer, reduce): [vector per frame]} for the frames, with the best
    prompt where the model takes one."""
    items = [{"id": f.stem, "image": b64(f)} for f in frames]
    if info["model"]["promptable"]:
        for item in items:
            item["prompt"] = BEST_PROMPT
    outputs = [{"layer": layer, "reduce": reduce} for layer in (-1, -2) for reduce in ("mean", "last")]
    r = server.embed({"items": items, "outputs": outputs})
    return {
        (o["layer"], o["reduce"]): [d["embeddings"][j] for d in r["data"]] for j, o in enumerate(outputs)
    }


def step_parity(ctx):
    frames = sorted((ctx.bundle / "frames").glob("*.png"))
    results, failures = {}, []
    for family in sorted(p.name for p in (ctx.bundle / "models").iterdir()):
        model = ctx.bundle / "models" / family
        per = {}
        with Server(ctx.bin("embed-server"), model, "cpu", "f32", ctx.out / f"parity-{family}-cpu.log") as s:
            s.wait_ready()
            info = http("GET", s.url + "/info")
            reference = vectors(s, info, frames)
        for dtype in ("f32", "bf16"):
            log_path = ctx.out / f"parity-{family}-{ctx.device}-{dtype}.log"
            with Server(ctx.bin("embed-server"), model, ctx.device, dtype, log_path) as s:
                s.wait_ready()
                got = vectors(s, info, frames)
            worst_err, worst_cos = 0.0, 1.0
            for key, refs in reference.items():
                for a, b in zip(got[key], refs):
                    err, cos = compare(a, b)
                    worst_err, worst_cos = max(worst_err, err), min(worst_cos, cos)
            ok = worst_err <= F32_RTOL if dtype == "f32" else worst_err <= BF16_RTOL and worst_cos >= BF16_COS
            per[dtype] = {"max_rel_l2": worst_err, "min_cosine": worst_cos, "ok": ok}
            if not ok:
                failures.append(f"{family} {dtype}")
        results[family] = {"model_type": info["model"]["model_type"], **per}
        log(f"parity {family}: f32 {per['f32']['max_rel_l2']:.2e}, bf16 {per['bf16']['max_rel_l2']:.2e}")
    results["tolerances"] = {"f32_max_rel_l2": F32_RTOL, "bf16_max_rel_l2": BF16_RTOL, "bf16_min_cosine": BF16_COS}
    if failures:
        raise StepFailed(f"beyond tolerance: {', '.join(failures)}", results)
    return results


def memory_used_mib(ctx, pid):
    """GPU memory in use on device 0 (CUDA), or the server's resident set (CPU)."""
    if ctx.device == "cpu":
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    free, total = json.loads(
        subprocess.run(
            [PYTHON, "-c", "import torch, json; print(json.dumps(torch.cuda.mem_get_info(0)))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    return (total - free) / 2**20


def step_molmo(ctx):
    ckpt = ctx.scratch / "molmo-7b-d-random"
    cmd = [PYTHON, ROOT / "scripts/make_molmo_random.py", ckpt]
    if ctx.molmo_stand_in:
        cmd += ["--config-from", ctx.bundle / "models/molmo"]
    started = time.perf_counter()
    sh(cmd, stdout=subprocess.DEVNULL, env=dict(os.environ, PROMPTLAM_MOLMO_FIXTURES=str(ctx.bundle / "molmo-fixtures")))
    made_s = time.perf_counter() - started
    base_mib = 0.0 if ctx.device == "cpu" else memory_used_mib(ctx, None)
    frames = sorted((ctx.bundle / "frames").glob("*.png"))
    with Server(ctx.bin("embed-server"), ckpt, ctx.device, "bf16", ctx.out / "molmo_7b.log") as s:
        load_s = s.wait_ready()
        memory = memory_used_mib(ctx, s.proc.pid) - base_mib
        throughput = {}
        for batch in MOLMO_BATCHES:
            items = [{"image": b64(frames[i % len(frames)]), "prompt": BEST_PROMPT} for i in range(batch)]
            body = {"items": items, "layer": -2, "source": "prompt", "reduce": "mean"}
            if not ctx.quick:
                s.embed(body)  # warm-up at this batch
            reps = 1 if ctx.quick else 3
            t = time.perf_counter()
            for _ in range(reps):
                s.embed(body)
            throughput[str(batch)] = batch * reps / (time.perf_counter() - t)
            log(f"molmo_7b batch {batch}: {throughput[str(batch)]:.2f} images/s")
        info = http("GET", s.url + "/info")
    frames_total = DATASET_TRAJECTORIES * FRAMES_PER_TRAJECTORY
    best = max(throughput.values())
    shutil.rmtree(ckpt, ignore_errors=True)
    return {
        "config": "tiny stand-in (dry run)" if ctx.molmo_stand_in else "Molmo-7B-D-0924",
        "checkpoint_made_s": made_s,
        "load_s": load_s,
        "memory_mib": memory,
        "memory_kind": "process RSS" if ctx.device == "cpu" else "GPU memory in use",
        "hidden_size": info["model"]["hidden_size"],
        "images_per_s": throughput,
        "dataset_frames": frames_total,
        "dataset_encode_hours": frames_total / best / 3600,
    }


class StepFailed(Exception):
    """A step that ran to the end but whose results miss the mark."""

    def __init__(self, message, results):
        super().__init__(message)
        self.results = results


class Context:
    def __init__(self, args):
        self.bundle = Path(args.bundle).resolve()
        self.device = args.device
        self.out = Path(args.out).resolve()
        self.quick = args.quick
        self.molmo_stand_in = args.molmo_stand_in
        self.scratch = Path(tempfile.mkdtemp(prefix="gpu-check-"))
        # Each binary behind a wrapper that puts the bundle's libraries first,
        # for it alone: Python's processes keep the machine's own.
        (self.scratch / "bin").mkdir()
        for name in ("trainer", "embed-server"):
            wrapper = self.scratch / "bin" / name
            wrapper.write_text(
                "#!/bin/sh\n"
                f'LD_LIBRARY_PATH="{self.bundle}/lib${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}}" '
                f'exec "{self.bundle}/bin/{name}" "$@"\n'
            )
            wrapper.chmod(0o755)

    def bin(self, name):
        return self.scratch / "bin" / name


STEPS = (("doctor", step_doctor), ("lam_step", step_lam), ("parity", step_parity), ("molmo_7b", step_molmo))


def markdown(summary):
    lines = [f"# GPU check ({summary['device']})", "", f"{summary['host']} · {summary['finished']}", ""]
    for name, step in summary["steps"].items():
        mark = "ok" if step["ok"] else f"FAILED: {step['error']}"
        lines.append(f"## {name} ({step['seconds']:.0f} s): {mark}")
        r = step.get("result") or {}
        if name == "doctor" and r:
            keep = ("device", "cuda_available", "cuda_device_count", "cudnn_available", "cuda_backend_error")
            lines += [f"- {k}: {r.get(k)}" for k in keep if k in r]
        elif name == "lam_step" and r:
            lines.append(
                f"- tch {r['tch']['median_ms']:.1f} ms/step, PyTorch {r['pytorch']['median_ms']:.1f} ms/step, "
                f"ratio {r['ratio_tch_over_pytorch']:.3f} (torch {r['torch']})"
            )
        elif name == "parity" and r:
            t = r["tolerances"]
            lines += [
                f"Tolerances: f32 relative L2 <= {t['f32_max_rel_l2']:g}; bf16 relative L2 <= "
                f"{t['bf16_max_rel_l2']:g} and cosine >= {t['bf16_min_cosine']:g}.",
                "",
                "| family | f32 rel. L2 | bf16 rel. L2 | bf16 cosine |",
                "|---|---|---|---|",
            ]
            for fam, v in r.items():
                if fam != "tolerances":
                    lines.append(
                        f"| {fam} | {v['f32']['max_rel_l2']:.2e} | {v['bf16']['max_rel_l2']:.2e} | "
                        f"{v['bf16']['min_cosine']:.5f} |"
                    )
        elif name == "molmo_7b" and r:
            ips = ", ".join(f"{b}: {v:.2f}" for b, v in r["images_per_s"].items())
            lines += [
                f"- {r['config']}, bf16: loaded and warm in {r['load_s']:.1f} s, {r['memory_kind']} {r['memory_mib']:.0f} MiB",
                f"- images/s of 128-px frames by batch: {ips}",
                f"- a {DATASET_TRAJECTORIES}-trajectory dataset ({r['dataset_frames']:,} frames): "
                f"{r['dataset_encode_hours']:.2f} h on this device",
            ]
        lines.append("")
    return "\n".join(lines)


def run(args):
    ctx = Context(args)
    ctx.out.mkdir(parents=True, exist_ok=True)
    summary = {"device": ctx.device, "host": socket.gethostname(), "steps": {}}
    only = set(args.only.split(",")) if args.only else None
    for name, fn in STEPS:
        if only and name not in only:
            continue
        log(f"step {name}")
        started = time.perf_counter()
        entry = {"ok": True, "error": None, "result": None}
        try:
            entry["result"] = fn(ctx)
        except StepFailed as e:
            entry.update(ok=False, error=str(e), result=e.results)
        except Exception as e:  # noqa: BLE001 - one failed step must not stop the others
            entry.update(ok=False, error=f"{type(e).__name__}: {e}")
        entry["seconds"] = time.perf_counter() - started
        summary["steps"][name] = entry
        log(f"step {name}: {'ok' if entry['ok'] else 'FAILED: ' + entry['error']} ({entry['seconds']:.0f} s)")
        # After every step, so a run cut short still leaves what it measured.
        summary["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
        (ctx.out / "summary.json").write_text(json.dumps(summary, indent=2))
        (ctx.out / "summary.md").write_text(markdown(summary))
    shutil.rmtree(ctx.scratch, ignore_errors=True)
    log(f"summary in {ctx.out}/summary.json and summary.md")
    sys.exit(0 if all(s["ok"] for s in summary["steps"].values()) else 1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("--bundle", required=True)
    p.add_argument("--embed-server", required=True)
    p.add_argument("--trainer", required=True)
    p.add_argument("--env", required=True, help="promptlam-env, to render the frames")
    r = sub.add_parser("run")
    r.add_argument("--bundle", required=True)
    r.add_argument("--device", default="cuda")
    r.add_argument("--out", required=True)
    r.add_argument("--quick", action="store_true", help="fewest repetitions (the dry run)")
    r.add_argument("--molmo-stand-in", action="store_true", help="the tiny Molmo's config instead of 7B-D's")
    r.add_argument("--only", help="comma-separated steps to run (default: all)")
    args = parser.parse_args()
    prepare(args) if args.mode == "prepare" else run(args)


if __name__ == "__main__":
    main()
