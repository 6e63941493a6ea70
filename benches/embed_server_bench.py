"""embed-server against transformers on the same weights, same machine, same run.

Usage: embed_server_bench.py SERVER_BIN OUT_DIR [--requests N] [--threads T]
                              [--baseline OTHER_SERVER_BIN]

Builds ViT-B/16-sized random-weight models with transformers (a CLIP vision
tower: 768 wide, 12 layers, 224 px, patch 16; a DINOv2: 768 wide, 12 layers,
224 px crop, patch 14, as dinov2-base), saves them with save_pretrained, and
for batch sizes 1 and 32 measures images/s of

  server:       POST /v1/embed on the release embed-server (PNG decode,
                resize/crop/normalise, forward, mean-pool of layer -2), one
                request in flight, as a client running one trajectory would;
  transformers: PIL decode + the HF image processor + the model forward with
                output_hidden_states=True + the same pooling, torch.no_grad,
                torch.set_num_threads(T).

Both sides see the same 320x240 PNG frames. Rounds alternate (server,
transformers, server, ...) so a busy machine slows both alike; the median
round is reported. Besides images/s, each side's CPU time per image is
reported (the server process's user+system time from /proc; the
transformers side's process time): a second engineer's build on the same
cores slows wall-clock time far more than it changes CPU time, so the CPU
ratio is the steadier one on a shared machine. Prints a table and writes
OUT_DIR/embed_server_bench.json.
With --baseline, a second server binary (say, a build of main) joins every
round, so a change is measured against its baseline on the same load.
"""

import argparse
import base64
import io
import json
import os
import statistics
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import torch
from PIL import Image
from transformers import (
    BitImageProcessorPil,
    CLIPImageProcessorPil,
    CLIPVisionConfig,
    CLIPVisionModel,
    Dinov2Config,
    Dinov2Model,
)


def make_models(out: Path) -> dict:
    """The two ViT-B-sized checkpoints, built once."""
    torch.manual_seed(0)
    dirs = {"clip-vit-b16": out / "clip-vit-b16", "dinov2-vit-b14": out / "dinov2-vit-b14"}
    if not (dirs["clip-vit-b16"] / "config.json").exists():
        config = CLIPVisionConfig(
            hidden_size=768,
            intermediate_size=3072,
            num_hidden_layers=12,
            num_attention_heads=12,
            image_size=224,
            patch_size=16,
            hidden_act="quick_gelu",
        )
        CLIPVisionModel(config).eval().save_pretrained(dirs["clip-vit-b16"])
        CLIPImageProcessorPil(
            size={"shortest_edge": 224}, crop_size={"height": 224, "width": 224}
        ).save_pretrained(dirs["clip-vit-b16"])
    if not (dirs["dinov2-vit-b14"] / "config.json").exists():
        config = Dinov2Config(
            hidden_size=768, num_hidden_layers=12, num_attention_heads=12, patch_size=14, image_size=518
        )
        Dinov2Model(config).eval().save_pretrained(dirs["dinov2-vit-b14"])
        BitImageProcessorPil(
            size={"shortest_edge": 256},
            crop_size={"height": 224, "width": 224},
            image_mean=[0.485, 0.456, 0.406],
            image_std=[0.229, 0.224, 0.225],
        ).save_pretrained(dirs["dinov2-vit-b14"])
    return dirs


def frames(n: int) -> list:
    """Deterministic 320x240 PNG frames."""
    gen = torch.Generator().manual_seed(1)
    out = []
    for _ in range(n):
        pixels = (torch.rand((240, 320, 3), generator=gen) * 255).to(torch.uint8).numpy()
        buf = io.BytesIO()
        Image.fromarray(pixels).save(buf, format="PNG")
        out.append(buf.getvalue())
    return out


class Server:
    def __init__(self, binary: str, model: Path, threads: int):
        self.proc = subprocess.Popen(
            [binary, "--port", "0", "--model", str(model), "--max-batch-size", "32"],
            stderr=subprocess.PIPE,
            text=True,
            env={"RUST_LOG": "info", "NO_COLOR": "1", "RAYON_NUM_THREADS": str(threads)},
        )
        for line in self.proc.stderr:
            if "listening on " in line:
                self.url = line.split("listening on ")[1].split()[0]
                break
        else:
            raise SystemExit("embed-server exited before listening")

    def embed(self, pngs: list) -> None:
        items = [{"image": base64.b64encode(p).decode()} for p in pngs]
        body = json.dumps({"items": items, "layer": -2, "reduce": "mean"}).encode()
        req = urllib.request.Request(
            self.url + "/v1/embed", data=body, headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(req) as r:
            data = json.load(r)["data"]
        assert len(data) == len(pngs)

    def cpu_seconds(self) -> float:
        """User + system CPU time of the server process so far."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def transformers_embed(model, processor, pngs: list) -> None:
    images = [Image.open(io.BytesIO(p)).convert("RGB") for p in pngs]
    pixels = processor(images=images, return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        hidden = model(pixel_values=pixels, output_hidden_states=True).hidden_states[-2]
    hidden.mean(dim=1).tolist()


def measure(fn, cpu_seconds, pngs: list, batch: int, requests: int) -> tuple:
    """(images/s, CPU seconds per image) over `requests` calls of `batch` images."""
    fn(pngs[:batch])  # warm-up
    start, cpu_start = time.perf_counter(), cpu_seconds()
    for r in range(requests):
        fn([pngs[(r * batch + i) % len(pngs)] for i in range(batch)])
    images = requests * batch
    return images / (time.perf_counter() - start), (cpu_seconds() - cpu_start) / images


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("server_bin")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--requests", type=int, default=8, help="requests per round at batch 1")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--baseline", help="a second server binary measured in the same rounds")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    dirs = make_models(args.out_dir / "models")
    pngs = frames(64)
    results = []
    for name, model_dir in dirs.items():
        server = Server(args.server_bin, model_dir, args.threads)
        baseline = Server(args.baseline, model_dir, args.threads) if args.baseline else None
        if name.startswith("clip"):
            model, processor = CLIPVisionModel.from_pretrained(model_dir), CLIPImageProcessorPil.from_pretrained(model_dir)
        else:
            model, processor = Dinov2Model.from_pretrained(model_dir), BitImageProcessorPil.from_pretrained(model_dir)
        model.eval()
        try:
            for batch, requests in [(1, args.requests), (32, max(1, args.requests // 8))]:
                sides = {"server": [], "baseline": [], "transformers": []}
                for _ in range(args.rounds):
                    sides["server"].append(measure(server.embed, server.cpu_seconds, pngs, batch, requests))
                    if baseline:
                        sides["baseline"].append(
                            measure(baseline.embed, baseline.cpu_seconds, pngs, batch, requests)
                        )
                    sides["transformers"].append(
                        measure(
                            lambda p: transformers_embed(model, processor, p),
                            time.process_time,
                            pngs,
                            batch,
                            requests,
                        )
                    )
                row = {"model": name, "batch": batch}
                for side, runs in sides.items():
                    if runs:
                        row[f"{side}_images_per_s"] = statistics.median(r[0] for r in runs)
                        row[f"{side}_cpu_ms_per_image"] = 1e3 * statistics.median(r[1] for r in runs)
                line = f"{name:16s} batch {batch:2d}:"
                for side in ("server", "baseline"):
                    if f"{side}_images_per_s" not in row:
                        continue
                    prefix = "" if side == "server" else "baseline_"
                    row[f"{prefix}ratio"] = row[f"{side}_images_per_s"] / row["transformers_images_per_s"]
                    row[f"{prefix}cpu_ratio"] = (
                        row["transformers_cpu_ms_per_image"] / row[f"{side}_cpu_ms_per_image"]
                    )
                    line += (
                        f" {side} {row[f'{side}_images_per_s']:7.2f} img/s"
                        f" ({row[f'{side}_cpu_ms_per_image']:6.1f} CPU ms/img),"
                        f" ratio {row[f'{prefix}ratio']:.2f}x wall, {row[f'{prefix}cpu_ratio']:.2f}x CPU;"
                    )
                line += (
                    f" transformers {row['transformers_images_per_s']:7.2f} img/s"
                    f" ({row['transformers_cpu_ms_per_image']:6.1f} CPU ms/img)"
                )
                results.append(row)
                print(line, flush=True)
        finally:
            server.close()
            if baseline:
                baseline.close()
    report = {"threads": args.threads, "device": "cpu", "results": results}
    tmp = args.out_dir / "embed_server_bench.json.tmp"
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(args.out_dir / "embed_server_bench.json")


if __name__ == "__main__":
    sys.exit(main())
