"""Memory of the release embed-server serving a real-size Molmo on the CPU.

Serves CKPT_DIR (e.g. the random Molmo-7B-D of scripts/make_molmo_random.py)
in bf16 with --max-batch-size 1 and reports, as one JSON object:

- load: seconds until the server listens, and of that the warm-up forward;
- rss_after_load: resident memory once serving, against the weights' bytes
  (goal: at most 1.1 x weights + 1 GiB);
- the peak resident memory during one request that taps layer -2 only,
  against the same request asking for every layer (`outputs` of all
  hidden states), the peak reset before each (/proc/PID/clear_refs).

Usage: .venv/bin/python benches/molmo_memory_bench.py CKPT_DIR [BIN]
(BIN default target/release/embed-server)
"""

import base64
import json
import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROMPT = "Do not describe background features. Focus on the robot arm and the drawer."
GIB = 2**30


def status(pid: int, key: str) -> int:
    """A /proc/PID/status field in bytes."""
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"^{key}:\s+(\d+) kB", text, re.M).group(1)) * 1024


def reset_peak(pid: int) -> None:
    Path(f"/proc/{pid}/clear_refs").write_text("5")


def post(url: str, body: dict) -> float:
    request = urllib.request.Request(
        f"{url}/v1/embed", data=json.dumps(body).encode(),
        headers={"content-type": "application/json"})
    started = time.perf_counter()
    with urllib.request.urlopen(request, timeout=3600) as r:
        json.load(r)
    return time.perf_counter() - started


def main() -> None:
    ckpt = Path(sys.argv[1]).resolve()
    binary = Path(sys.argv[2]) if len(sys.argv) > 2 else ROOT / "target/release/embed-server"
    weights = sum(p.stat().st_size for p in ckpt.glob("*.safetensors"))
    layers = json.loads((ckpt / "config.json").read_text())["num_hidden_layers"] + 1
    started = time.perf_counter()
    proc = subprocess.Popen(
        [str(binary), "--model", str(ckpt), "--dtype", "bf16", "--max-batch-size", "1",
         "--port", "0", "--request-timeout-secs", "3600"],
        stderr=subprocess.PIPE, text=True, env={"RUST_LOG": "info", "NO_COLOR": "1"})
    warmup = None
    for line in proc.stderr:
        m = re.search(r"warmup_s=([\d.]+)", line)
        if m:
            warmup = float(m.group(1))
        m = re.search(r"listening on (http://\S+)", line)
        if m:
            url = m.group(1)
            break
    else:
        raise SystemExit("embed-server exited before listening")
    load_s = time.perf_counter() - started
    try:
        rss = status(proc.pid, "VmRSS")
        image = base64.b64encode((Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps/fixtures/molmo")) / "images/frame_128x128.png").read_bytes()).decode()
        item = [{"image": image, "prompt": PROMPT}]
        peaks = {}
        for name, body in [
            ("layer -2", {"items": item, "layer": -2}),
            ("every layer", {"items": item, "outputs": [{"layer": i} for i in range(layers)]}),
        ]:
            reset_peak(proc.pid)
            seconds = post(url, body)
            peaks[name] = {"peak_rss_gib": round(status(proc.pid, "VmHWM") / GIB, 2),
                           "seconds": round(seconds, 1)}
    finally:
        proc.terminate()
        proc.wait(timeout=120)
    print(json.dumps({
        "checkpoint": str(ckpt),
        "weights_gib": round(weights / GIB, 2),
        "load_s": round(load_s, 1),
        "warmup_s": warmup,
        "rss_after_load_gib": round(rss / GIB, 2),
        "goal_gib": round((1.1 * weights + GIB) / GIB, 2),
        "within_goal": rss <= 1.1 * weights + GIB,
        "one_request": peaks,
    }, indent=2))


if __name__ == "__main__":
    main()
