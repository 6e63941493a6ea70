"""Peak RSS and images/s of the release embed-server serving the tiny Molmo.

Starts `target/release/embed-server --model FIXTURES/tiny-d` under
`/usr/bin/time -v`, sends a burst of `/v1/embed` requests (one image + the
paper's best prompt each, several in flight) per fixture image, stops the
server with SIGTERM and reads its peak RSS. Prints one JSON object.

Usage: .venv/bin/python benches/molmo_tiny_bench.py [REQUESTS] [CONCURRENCY]
(fixtures from $PROMPTLAM_MOLMO_FIXTURES, default .deps/fixtures/molmo, unpacked by `make setup`)
"""

import base64
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps/fixtures/molmo"))
PROMPT = "Do not describe background features. Focus on the robot arm and the drawer."
IMAGES = ["frame_128x128.png", "synth_640x480.png"]


def start_server(max_batch):
    cmd = [
        "/usr/bin/time", "-v", str(ROOT / "target/release/embed-server"),
        "--model", str(FIXTURES / "tiny-d"), "--port", "0",
        "--max-batch-size", str(max_batch),
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NO_COLOR": "1", "RUST_LOG": "info"})
    lines = []
    for line in proc.stderr:
        lines.append(line)
        m = re.search(r"listening on (http://\S+)", line)
        if m:
            # Keep draining stderr so the server never blocks on it.
            threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
            return proc, m.group(1), lines
    raise RuntimeError("server exited:\n" + "".join(lines))


def embed(url, image_b64):
    body = json.dumps({"items": [{"image": image_b64, "prompt": PROMPT}], "layer": -2}).encode()
    req = urllib.request.Request(url + "/v1/embed", body, {"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=600) as r:
        assert r.status == 200
        json.load(r)


def main():
    requests = int(sys.argv[1]) if len(sys.argv) > 1 else 64
    concurrency = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    started = time.monotonic()
    proc, url, lines = start_server(concurrency)
    startup_s = time.monotonic() - started
    result = {"requests": requests, "concurrency": concurrency, "startup_s": round(startup_s, 2),
              "cpus": os.cpu_count(), "images": {}}
    for name in IMAGES:
        b64 = base64.b64encode((FIXTURES / "images" / name).read_bytes()).decode()
        embed(url, b64)  # first request of this size
        t0 = time.monotonic()
        with ThreadPoolExecutor(concurrency) as pool:
            list(pool.map(lambda _: embed(url, b64), range(requests)))
        seconds = time.monotonic() - t0
        result["images"][name] = {"seconds": round(seconds, 2),
                                  "images_per_s": round(requests / seconds, 2)}
    # SIGTERM to the server itself (time would die on it without a report).
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    for child in children:
        os.kill(int(child), signal.SIGTERM)
    proc.wait(timeout=60)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", "".join(lines))
    result["peak_rss_mib"] = round(int(rss.group(1)) / 1024, 1) if rss else None
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
