"""embed-server on a chat-VLM checkpoint against transformers, same weights, same run.

Usage: chat_vlm_bench.py SERVER_BIN MODEL_DIR OUT_DIR [--requests N] [--threads T]

MODEL_DIR is a checkpoint in transformers' layout (e.g. the tiny
qwen2_vl/ or qwen2_5_vl/ made by tests/parity/make_qwen_vl.py). For batch
sizes 1 and 8 of 128x128 PNG frames with the paper's best prompt it measures
images/s of

  server:       POST /v1/embed on the release embed-server (decode, the
                family's processor, vision tower + decoder, mean of layer -2);
  transformers: PIL decode + AutoProcessor + the model forward with
                output_hidden_states=True + the same pooling.

Rounds alternate so a busy machine slows both alike; the median is reported,
with the ratio server / transformers, the server's peak RSS (VmHWM) and the
prompt's token count per frame. Prints a table and writes
OUT_DIR/chat_vlm_bench.json.
"""

import argparse
import base64
import io
import json
import statistics
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoProcessor

PROMPT = "Do not describe background features. Focus on the robot arm and the drawer handle."


def frames(n: int) -> list:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)).save(buf, format="PNG")
        out.append(buf.getvalue())
    return out


def post(port: int, body: dict) -> dict:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/v1/embed",
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=600) as r:
        return json.loads(r.read())


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("server")
    ap.add_argument("model")
    ap.add_argument("out")
    ap.add_argument("--requests", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--port", type=int, default=18571)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    pngs = frames(8)
    server = subprocess.Popen(
        [args.server, "--model", args.model, "--port", str(args.port), "--max-batch-size", "8"],
        env={"RAYON_NUM_THREADS": str(args.threads), "PATH": "/usr/bin:/bin"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(600):
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{args.port}/health", timeout=1)
                break
            except Exception:
                time.sleep(0.5)
        # The PIL image processor, as the server's; the video one is unused.
        images_pil = AutoImageProcessor.from_pretrained(args.model, backend="pil")
        processor = AutoProcessor.from_pretrained(args.model, image_processor=images_pil)
        model = AutoModelForImageTextToText.from_pretrained(args.model, attn_implementation="eager").eval()
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": PROMPT}]}]
        text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        tokens = len(processor(text=[text], images=[Image.open(io.BytesIO(pngs[0]))])["input_ids"][0])
        rows = []
        for batch in (1, 8):
            items = [{"image": base64.b64encode(p).decode(), "prompt": PROMPT} for p in pngs[:batch]]
            times = {"server": [], "transformers": []}
            for _ in range(args.requests):
                t = time.perf_counter()
                post(args.port, {"items": items, "layer": -2})
                times["server"].append(time.perf_counter() - t)
                t = time.perf_counter()
                with torch.no_grad():
                    images = [Image.open(io.BytesIO(p)).convert("RGB") for p in pngs[:batch]]
                    inputs = processor(text=[text] * batch, images=images, return_tensors="pt", padding=True)
                    hs = model(**inputs, output_hidden_states=True).hidden_states[-2]
                    mask = inputs["attention_mask"].unsqueeze(-1)
                    (hs * mask).sum(1) / mask.sum(1)
                times["transformers"].append(time.perf_counter() - t)
            s = batch / statistics.median(times["server"])
            r = batch / statistics.median(times["transformers"])
            rows.append({"batch": batch, "server_img_s": s, "transformers_img_s": r, "ratio": s / r})
        result = {
            "model": args.model,
            "threads": args.threads,
            "prompt_tokens_per_128px_frame": tokens,
            "server_peak_rss_mib": peak_rss_mib(server.pid),
            "rows": rows,
        }
    finally:
        server.terminate()
        server.wait(timeout=30)
    print(f"{'batch':>5} {'server img/s':>13} {'transformers img/s':>19} {'ratio':>6}")
    for r in rows:
        print(f"{r['batch']:>5} {r['server_img_s']:>13.2f} {r['transformers_img_s']:>19.2f} {r['ratio']:>6.2f}")
    print(f"prompt tokens per 128-px frame: {tokens}; server peak RSS {result['server_peak_rss_mib']:.0f} MiB")
    (out / "chat_vlm_bench.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
