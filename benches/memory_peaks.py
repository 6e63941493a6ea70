"""Peak RSS and latency of the largest request each family accepts.

Usage: memory_peaks.py OUT_JSON SERVER_BIN[=LABEL] [SERVER_BIN[=LABEL] ...]
         --case NAME=MODEL_DIR[:SIDE[:EXTRA_ARGS]] [--case ...]

For every case and every server binary (say, a build of main and this
branch) it starts `SERVER_BIN --model MODEL_DIR EXTRA_ARGS`, notes VmRSS
once it listens, sends one item: a SIDE×SIDE PNG (default 6000, the largest
square under the 40 MP image limit; flat bands, so it is small to send) with
a prompt for promptable models, and records the status, the latency and the
process's VmHWM; a process that dies (an abort allocating scores) is
recorded as such. Prints a table and writes OUT_JSON.
"""

import argparse
import base64
import io
import json
import shlex
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

PROMPT = "Focus on the robot arm and the drawer handle."


def png_b64(side: int) -> str:
    y, x = np.mgrid[0:side, 0:side]
    band = ((x // 500 + y // 700) % 4).astype(np.uint8)
    img = np.stack([40 + 50 * band, np.full_like(band, 90), 160 - 30 * band], -1)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=9)
    return base64.b64encode(buf.getvalue()).decode()


def status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def start(binary: str, model: str, extra: list) -> tuple:
    proc = subprocess.Popen(
        [binary, "--port", "0", "--model", model, *extra],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={"RUST_LOG": "info", "NO_COLOR": "1", "PATH": "/usr/bin:/bin"},
    )
    lines = []
    port = None
    deadline = time.time() + 900
    while time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "listening on http://" in line:
            port = int(line.split("listening on http://")[1].split()[0].rsplit(":", 1)[1].strip("/"))
            break
    # Keep draining stderr so the server never blocks on a full pipe.
    threading.Thread(target=lambda: [lines.append(l) for l in proc.stderr], daemon=True).start()
    return proc, port, lines


def info(port: int) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/info", timeout=30) as r:
        return json.loads(r.read())


def run_case(binary: str, label: str, name: str, model: str, side: int, extra: list, image: str) -> dict:
    started = time.time()
    proc, port, lines = start(binary, model, extra)
    out = {"binary": label, "case": name, "side": side}
    if port is None:
        proc.wait(timeout=60)
        out.update(status="did not start", exit=proc.returncode, log=lines[-3:])
        return out
    out["start_s"] = round(time.time() - started, 1)
    out["rss_after_load_mib"] = status_kib(proc.pid, "VmRSS") // 1024
    model_info = info(port)["model"]
    item = {"image": image}
    if model_info.get("promptable"):
        item["prompt"] = PROMPT
    body = json.dumps({"items": [item], "layer": -2}).encode()
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/v1/embed", data=body, headers={"Content-Type": "application/json"}
    )
    t = time.time()
    try:
        with urllib.request.urlopen(req, timeout=900) as r:
            r.read()
            out["status"] = r.status
    except urllib.error.HTTPError as e:
        out["status"] = e.code
        out["message"] = json.loads(e.read()).get("error", {}).get("message", "")[:200]
    except Exception as e:  # the process died mid-request
        out["status"] = f"no reply ({type(e).__name__})"
    out["latency_s"] = round(time.time() - t, 2)
    try:
        out["vm_hwm_mib"] = status_kib(proc.pid, "VmHWM") // 1024
    except (FileNotFoundError, KeyError):
        pass
    if proc.poll() is not None:
        out["exit"] = proc.returncode
        out["log"] = [l.strip()[:200] for l in lines[-2:]]
    proc.kill()
    proc.wait()
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("binaries", nargs="+")
    p.add_argument("--case", action="append", required=True)
    a = p.parse_args()
    images = {}
    rows = []
    for case in a.case:
        name, rest = case.split("=", 1)
        parts = rest.split(":", 2)
        model = parts[0]
        side = int(parts[1]) if len(parts) > 1 and parts[1] else 6000
        extra = shlex.split(parts[2]) if len(parts) > 2 else []
        if side not in images:
            images[side] = png_b64(side)
        for b in a.binaries:
            binary, _, label = b.partition("=")
            row = run_case(binary, label or binary, name, model, side, extra, images[side])
            print(json.dumps(row), flush=True)
            rows.append(row)
    Path(a.out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
