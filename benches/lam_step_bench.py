"""PyTorch side of `trainer bench-lam`, and the driver that compares the two.

The model mirrors the trainer's LAPO-ResNet LAM layer for layer
(trainer/src/nets/encoder.rs, idm.rs, fdm.rs; init does not matter for
timing): a ResNet IDM on the frame stack plus the next frame, a pixel FDM
(ResNet trunk, z projected to the bottleneck, transposed-conv decoder, tanh)
on the current frame, MSE to the next frame in [-1, 1], AdamW; then a
linear probe on the stop-gradient z with its own AdamW. One step uploads the
uint8 batch and converts it on the device, as `train-lam` does. Parameter
counts must equal the tch side's.

Usage:
  lam_step_bench.py compare [--trainer TRAINER] [--trials 3]
      [--warmup 2] [--steps 5] [--device cpu] [--img-size 128]
      [--set SECTION.KEY=VALUE ...] [--out results.json]
    TRAINER defaults to the repository's target/release/trainer.
    Runs tch and PyTorch trials alternately (each a fresh process) and
    prints median ms/step of each and the ratio tch / PyTorch.
  lam_step_bench.py torch --spec TCH.json --threads N [--warmup 2]
      [--steps 5] [--device cpu] [--out FILE]
    One PyTorch trial of the model a `trainer bench-lam` result describes.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

RGB = 3


def halve(n):
    """Side after a 3x3 stride-2 conv with padding 1."""
    return (n + 1) // 2


def build_nets(spec):
    import torch
    from torch import nn

    class ResidualBlock(nn.Module):
        """x + conv2(relu6(conv1(relu6(x))))."""

        def __init__(self, channels):
            super().__init__()
            self.conv1 = nn.Conv2d(channels, channels, 3, 1, 1)
            self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1)

        def forward(self, x):
            return x + self.conv2(nn.functional.relu6(self.conv1(nn.functional.relu6(x))))

    def blocks(channels, count):
        return [ResidualBlock(channels) for _ in range(count)]

    class Trunk(nn.Module):
        """Stages of a stride-2 3x3 conv then residual blocks; records side lengths."""

        def __init__(self, in_channels, side, widths, num_res_blocks):
            super().__init__()
            self.sides = [side]
            layers = []
            prev = in_channels
            for w in widths:
                layers.append(nn.Conv2d(prev, w, 3, 2, 1))
                layers.extend(blocks(w, num_res_blocks))
                self.sides.append(halve(self.sides[-1]))
                prev = w
            self.net = nn.Sequential(*layers)

        def forward(self, x):
            return self.net(x)

    class Idm(nn.Module):
        def __init__(self):
            super().__init__()
            widths = [c * spec["idm_encoder_scale"] for c in spec["idm_encoder_channels"]]
            in_channels = RGB * (spec["frame_stack"] + 1)
            self.trunk = Trunk(
                in_channels, spec["img_size"], widths, spec["idm_encoder_num_res_blocks"]
            )
            last = self.trunk.sides[-1]
            self.head = nn.Linear(widths[-1] * last * last, spec["latent_action_dim"])

        def forward(self, stack, next_obs):
            x = self.trunk(torch.cat([stack, next_obs], 1))
            return self.head(nn.functional.relu6(x).flatten(1))

    class PixelFdm(nn.Module):
        def __init__(self):
            super().__init__()
            widths = [c * spec["fdm_encoder_scale"] for c in spec["fdm_encoder_channels"]]
            res = spec["fdm_encoder_num_res_blocks"]
            self.encoder = Trunk(RGB, spec["img_size"], widths, res)
            sides = self.encoder.sides
            self.bottleneck = (widths[-1], sides[-1], sides[-1])
            self.act_proj = nn.Linear(
                spec["latent_action_dim"], widths[-1] * sides[-1] * sides[-1]
            )
            layers = []
            in_channels = 2 * widths[-1]
            for k in reversed(range(len(widths))):
                small, big = sides[k + 1], sides[k]
                if big == 2 * small:
                    up = nn.ConvTranspose2d(in_channels, widths[k], 2, 2)
                else:
                    pad = big - (2 * small - 1)
                    up = nn.ConvTranspose2d(in_channels, widths[k], 3, 2, 1, output_padding=pad)
                layers.append(up)
                layers.extend(blocks(widths[k], res))
                in_channels = widths[k]
            self.decoder = nn.Sequential(*layers)
            self.out = nn.Conv2d(widths[0], RGB, 1)

        def forward(self, obs, z):
            action = self.act_proj(z).reshape(z.shape[0], *self.bottleneck)
            x = self.decoder(torch.cat([self.encoder(obs), action], 1))
            return torch.tanh(self.out(nn.functional.relu6(x)))

    probe = nn.Linear(spec["latent_action_dim"], spec["action_dim"])
    return Idm(), PixelFdm(), probe


def count(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def frames_to_tensor(frames, batch, n, side, device):
    """uint8 [B, n, H, W, 3] on the host -> float [B, 3n, H, W] in [0, 1] on the device."""
    import torch

    return (
        frames.to(device)
        .view(batch, n, side, side, RGB)
        .permute(0, 1, 4, 2, 3)
        .reshape(batch, RGB * n, side, side)
        .to(torch.float32)
        / 255.0
    )


def torch_trial(args):
    import torch

    with open(args.spec) as f:
        spec = json.load(f)["model"]
    if spec["target"] not in ("next", "twin"):
        sys.exit(f"lam.target {spec['target']}: only pixel targets are benchmarked")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    idm, fdm, probe = build_nets(spec)
    idm, fdm, probe = idm.to(device), fdm.to(device), probe.to(device)
    betas, eps = (0.9, 0.999), 1e-8
    opt = torch.optim.AdamW(
        list(idm.parameters()) + list(fdm.parameters()),
        lr=spec["learning_rate"],
        betas=betas,
        eps=eps,
        weight_decay=spec["weight_decay"],
    )
    probe_opt = torch.optim.AdamW(
        probe.parameters(), lr=spec["probe_learning_rate"], betas=betas, eps=eps, weight_decay=0.0
    )
    params = list(idm.parameters()) + list(fdm.parameters())

    b, k, s = spec["batch_size"], spec["frame_stack"], spec["img_size"]
    gen = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (b, k + 1, s, s, RGB), dtype=torch.uint8, generator=gen)
    clean_next = torch.randint(0, 256, (b, 1, s, s, RGB), dtype=torch.uint8, generator=gen)
    actions = torch.rand(b, spec["action_dim"], generator=gen) * 2 - 1

    def step():
        frames_all = frames_to_tensor(frames, b, k + 1, s, device)
        stack = frames_all[:, : RGB * k]
        current = frames_all[:, RGB * (k - 1) : RGB * k]
        next_obs = frames_all[:, RGB * k :]
        if spec["target"] == "twin":
            target_frame = frames_to_tensor(clean_next, b, 1, s, device)
        else:
            target_frame = next_obs
        z = idm(stack, next_obs)
        loss = torch.nn.functional.mse_loss(fdm(current, z), target_frame * 2.0 - 1.0)
        opt.zero_grad()
        loss.backward()
        if spec["grad_norm"] is not None:
            torch.nn.utils.clip_grad_norm_(params, spec["grad_norm"])
        opt.step()
        probe_loss = torch.nn.functional.mse_loss(probe(z.detach()), actions.to(device))
        probe_opt.zero_grad()
        probe_loss.backward()
        probe_opt.step()
        return loss.item(), probe_loss.item()

    times = []
    loss = float("nan")
    for i in range(args.warmup + args.steps):
        start = time.perf_counter()
        loss, _ = step()
        ms = (time.perf_counter() - start) * 1e3
        if i >= args.warmup:
            times.append(ms)
    result = {
        "side": "pytorch",
        "device": str(device),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "parameters": {"idm": count(idm), "fdm": count(fdm), "probe": count(probe)},
        "warmup": args.warmup,
        "steps": args.steps,
        "step_ms": times,
        "median_ms": statistics.median(times),
        "mean_ms": statistics.fmean(times),
        "final_fdm_loss": loss,
    }
    text = json.dumps(result, indent=2)
    if args.out:
        write_atomic(args.out, text)
    print(text)


def write_atomic(path, text):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_json(cmd, out):
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with open(out) as f:
        return json.load(f)


def compare(args):
    common = ["--warmup", str(args.warmup), "--steps", str(args.steps), "--device", args.device]
    sets = [a for kv in args.set for a in ("--set", kv)]
    tch_runs, torch_runs = [], []
    with tempfile.TemporaryDirectory(prefix="lam-bench-") as tmp:
        for trial in range(args.trials):
            out = os.path.join(tmp, f"tch-{trial}.json")
            cmd = [args.trainer, "bench-lam", *common, "--img-size", str(args.img_size)]
            tch = run_json(cmd + sets + ["--out", out], out)
            tch_runs.append(tch)
            print(f"trial {trial}: tch     {tch['median_ms']:9.1f} ms/step", file=sys.stderr)
            spec = os.path.join(tmp, "tch-0.json")
            out = os.path.join(tmp, f"torch-{trial}.json")
            cmd = [sys.executable, __file__, "torch", "--spec", spec]
            cmd += ["--threads", str(tch["threads"]), *common, "--out", out]
            pt = run_json(cmd, out)
            torch_runs.append(pt)
            print(f"trial {trial}: pytorch {pt['median_ms']:9.1f} ms/step", file=sys.stderr)
            if pt["parameters"] != tch["parameters"]:
                sys.exit(f"parameter counts differ: tch {tch['parameters']}, pytorch {pt['parameters']}")
            if pt["threads"] != tch["threads"]:
                sys.exit(f"thread counts differ: tch {tch['threads']}, pytorch {pt['threads']}")

    def summary(runs):
        all_steps = [ms for r in runs for ms in r["step_ms"]]
        return {
            "trial_medians_ms": [r["median_ms"] for r in runs],
            "median_ms": statistics.median(all_steps),
            "mean_ms": statistics.fmean(all_steps),
        }

    tch_s, torch_s = summary(tch_runs), summary(torch_runs)
    result = {
        "device": tch_runs[0]["device"],
        "threads": tch_runs[0]["threads"],
        "torch": torch_runs[0]["torch"],
        "load_average": os.getloadavg(),
        "model": tch_runs[0]["model"],
        "parameters": tch_runs[0]["parameters"],
        "trials": args.trials,
        "warmup": args.warmup,
        "steps": args.steps,
        "tch": tch_s,
        "pytorch": torch_s,
        "ratio_tch_over_pytorch": tch_s["median_ms"] / torch_s["median_ms"],
    }
    p = result["parameters"]
    print(
        f"parameters (equal on both sides): IDM {p['idm']:,}, FDM {p['fdm']:,}, probe {p['probe']:,}\n"
        f"device {result['device']}, {result['threads']} threads, torch {result['torch']}, "
        f"load average {' '.join(f'{x:.2f}' for x in result['load_average'])}\n"
        f"tch     median {tch_s['median_ms']:9.1f} ms/step (mean {tch_s['mean_ms']:.1f})\n"
        f"pytorch median {torch_s['median_ms']:9.1f} ms/step (mean {torch_s['mean_ms']:.1f})\n"
        f"ratio tch / pytorch: {result['ratio_tch_over_pytorch']:.3f}"
    )
    if args.out:
        write_atomic(args.out, json.dumps(result, indent=2))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    for name in ("compare", "torch"):
        p = sub.add_parser(name)
        p.add_argument("--warmup", type=int, default=2)
        p.add_argument("--steps", type=int, default=5)
        p.add_argument("--device", default="cpu")
        p.add_argument("--out")
    c = sub.choices["compare"]
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    c.add_argument("--trainer", default=os.path.join(repo, "target", "release", "trainer"))
    c.add_argument("--trials", type=int, default=3)
    c.add_argument("--img-size", type=int, default=128)
    c.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    t = sub.choices["torch"]
    t.add_argument("--spec", required=True, help="a `trainer bench-lam` JSON result")
    t.add_argument("--threads", type=int, required=True)
    args = parser.parse_args()
    compare(args) if args.mode == "compare" else torch_trial(args)


if __name__ == "__main__":
    main()
