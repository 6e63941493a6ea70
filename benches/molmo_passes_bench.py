"""What several outputs per request and batched generation save, on the tiny Molmo.

Two measurements, each against its baseline in the same run, in
alternating rounds on one server process:

1. Sweep encoding: the four layer x reduce representations of one prompt
   (`--layer -1,-2 --reduce mean,last`) stored by one `trainer encode`
   (one pass), against four single-representation encodes (one pass each,
   what `trainer sweep` did before). Reports wall time and the model's
   forward item passes from `/metrics`.
2. Generation: a request of N items with `source: generated`, the items
   decoded together (`--max-batch-size N`) against one at a time
   (`--max-batch-size 1`). Reports images/s.

Usage: .venv/bin/python benches/molmo_passes_bench.py BIN_DIR [ROUNDS]
(BIN_DIR holds embed-server, trainer and promptlam-env, e.g. target/release;
fixtures from $PROMPTLAM_MOLMO_FIXTURES, default .deps/fixtures/molmo, unpacked by `make setup`).
Prints one JSON object.
"""

import base64
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps/fixtures/molmo"))
PROMPT = "Do not describe background features. Focus on the robot arm and the drawer."
ENV = {**os.environ, "NO_COLOR": "1", "RUST_LOG": "warn"}


def start_server(bins, *args):
    proc = subprocess.Popen(
        [str(bins / "embed-server"), "--model", str(FIXTURES / "tiny-d"), "--port", "0", *args],
        stderr=subprocess.PIPE, text=True, env={**ENV, "RUST_LOG": "info"})
    for line in proc.stderr:
        m = re.search(r"listening on (http://\S+)", line)
        if m:
            return proc, m.group(1)
    raise SystemExit("embed-server did not start")


def stop(proc):
    proc.terminate()
    proc.wait(timeout=60)


def forward_passes(url):
    text = urllib.request.urlopen(f"{url}/metrics").read().decode()
    m = re.search(r'^embed_server_item_passes_total\{pass="forward"\} (\d+)$', text, re.M)
    return int(m.group(1)) if m else 0


def encode(bins, url, data, layers, reduces):
    cmd = [str(bins / "trainer"), "encode", "--data", str(data), "--server", url,
           "--prompt", "best", "--layer", layers, "--reduce", reduces,
           "--batch-size", "16", "--concurrency", "2"]
    started = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=ENV)
    return time.perf_counter() - started


def sweep_encoding(bins, url, dataset, rounds):
    shared, separate, passes = [], [], {}
    work = Path(tempfile.mkdtemp(prefix="molmo-passes-"))
    try:
        for r in range(rounds):
            order = ["one pass", "four passes"] if r % 2 == 0 else ["four passes", "one pass"]
            for variant in order:
                data = work / f"{r}-{variant.replace(' ', '-')}.h5"
                shutil.copy(dataset, data)
                before = forward_passes(url)
                if variant == "one pass":
                    shared.append(encode(bins, url, data, "-1,-2", "mean,last"))
                else:
                    separate.append(sum(
                        encode(bins, url, data, layer, reduce)
                        for layer in ("-1", "-2") for reduce in ("mean", "last")))
                passes[variant] = forward_passes(url) - before
    finally:
        shutil.rmtree(work)
    one, four = statistics.median(shared), statistics.median(separate)
    return {
        "one_pass_s": round(one, 2), "four_passes_s": round(four, 2),
        "speedup": round(four / one, 2),
        "forward_item_passes": passes,
    }


def generation(bins, items, tokens, rounds):
    image = base64.b64encode((FIXTURES / "images/frame_128x128.png").read_bytes()).decode()
    body = json.dumps({
        "items": [{"image": image, "prompt": PROMPT}] * items,
        "source": "generated", "max_new_tokens": tokens, "layer": -2,
    }).encode()
    rates = {"one by one": [], "batched": []}
    for r in range(rounds):
        for name in (["one by one", "batched"] if r % 2 == 0 else ["batched", "one by one"]):
            batch = 1 if name == "one by one" else items
            proc, url = start_server(bins, "--max-batch-size", str(batch))
            try:
                request = urllib.request.Request(
                    f"{url}/v1/embed", data=body, headers={"content-type": "application/json"})
                urllib.request.urlopen(request).read()  # warm
                started = time.perf_counter()
                urllib.request.urlopen(request).read()
                rates[name].append(items / (time.perf_counter() - started))
            finally:
                stop(proc)
    single, batched = (statistics.median(rates[k]) for k in ("one by one", "batched"))
    return {
        "items": items, "max_new_tokens": tokens,
        "one_by_one_images_per_s": round(single, 2), "batched_images_per_s": round(batched, 2),
        "speedup": round(batched / single, 2),
    }


def main():
    bins = Path(sys.argv[1]).resolve()
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    with tempfile.TemporaryDirectory() as tmp:
        dataset = Path(tmp) / "reach.h5"
        subprocess.run([str(bins / "promptlam-env"), "collect", "--task", "reach",
                        "--episodes", "4", "--labeled", "1", "--img-size", "64",
                        "--episode-steps", "15", "--distractors", "procedural",
                        "--out", str(dataset)], check=True, capture_output=True, env=ENV)
        proc, url = start_server(bins, "--max-batch-size", "16")
        try:
            sweep = sweep_encoding(bins, url, dataset, rounds)
        finally:
            stop(proc)
    print(json.dumps({
        "binaries": str(bins),
        "sweep_encoding": sweep,
        "generation": generation(bins, 8, 16, rounds),
    }, indent=2))


if __name__ == "__main__":
    main()
