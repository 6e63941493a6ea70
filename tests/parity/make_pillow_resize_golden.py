"""Golden outputs of Pillow's Image.resize for a seeded set of random sizes,
for embed-server/tests/pillow_resize.rs.

Usage: make_pillow_resize_golden.py OUT.json

Each case resizes an RGB noise image of in_w x in_h to out_w x out_h with one
filter, as transformers' PIL backend calls it (`Image.resize((w, h),
resample=filter)`, no box, no reducing_gap). Sizes are drawn so that every
combination occurs: both axes up, both down, one of each, one unchanged,
non-integer and integer scales, extreme ratios and one-pixel sides, plus a
few fixed real-world cases (the DINOv2 / CLIP shortest-edge resizes).

The input pixels are not stored: byte i of case k's image (row-major RGB) is
the top byte of splitmix64 at state `seed_k + (i + 1) * golden`, written the
same way in the Rust test. The fixture stores, per case, the FNV-1a 64-bit
hash of the input (so a generator disagreement is told apart from a resize
one) and of Pillow's output bytes; a resize equal to Pillow's gives the same
hash, so the comparison is exact.
"""

import json
import sys
from pathlib import Path

import numpy as np
import PIL
from PIL import Image

FILTERS = {
    "nearest": Image.Resampling.NEAREST,
    "box": Image.Resampling.BOX,
    "bilinear": Image.Resampling.BILINEAR,
    "hamming": Image.Resampling.HAMMING,
    "bicubic": Image.Resampling.BICUBIC,
    "lanczos": Image.Resampling.LANCZOS,
}
CASES_PER_FILTER = 40
SEED = 20261222
GOLDEN = 0x9E3779B97F4A7C15
MASK = (1 << 64) - 1

# (in_w, in_h, out_w, out_h): DINOv2's 256-shortest-edge resize of a 250x140
# image and of a 128 frame, CLIP's 224 of a 640x480 photo, a large downscale,
# and a strip.
FIXED = [(250, 140, 457, 256), (128, 128, 256, 256), (640, 480, 298, 224), (1203, 917, 224, 171), (3, 300, 1, 77)]


def noise(seed: int, n: int) -> np.ndarray:
    """splitmix64's top byte for states seed + golden, seed + 2 golden, ..."""
    with np.errstate(over="ignore"):
        z = np.uint64(seed) + np.arange(1, n + 1, dtype=np.uint64) * np.uint64(GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(56)).astype(np.uint8)


def fnv1a(data: bytes) -> str:
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & MASK
    return f"{h:016x}"


def random_sizes(rng: np.random.Generator) -> tuple:
    """One (in_w, in_h, out_w, out_h), each axis up, down or unchanged."""
    sizes = []
    for _ in range(2):
        n = int(rng.integers(1, 97))
        kind = rng.choice(["up", "down", "same", "tiny", "extreme"], p=[0.35, 0.35, 0.1, 0.1, 0.1])
        if kind == "up":
            m = int(rng.integers(n + 1, 3 * n + 2))
        elif kind == "down":
            m = int(rng.integers(1, n + 1)) if n > 1 else 1
        elif kind == "same":
            m = n
        elif kind == "tiny":
            m = int(rng.integers(1, 4))
        else:
            m = int(rng.integers(5 * n, 7 * n + 1)) if n < 20 else max(1, n // int(rng.integers(5, 9)))
        sizes.append((n, m))
    (in_w, out_w), (in_h, out_h) = sizes
    return in_w, in_h, out_w, out_h


def case(k: int, name: str, in_w: int, in_h: int, out_w: int, out_h: int) -> dict:
    seed = (SEED * 1_000_003 + k) & MASK
    pixels = noise(seed, in_w * in_h * 3)
    image = Image.fromarray(pixels.reshape(in_h, in_w, 3), mode="RGB")
    out = np.asarray(image.resize((out_w, out_h), resample=FILTERS[name]))
    if out.shape != (out_h, out_w, 3):
        sys.exit(f"case {k}: Pillow returned {out.shape}")
    return {
        "filter": name,
        "seed": seed,
        "in_w": in_w,
        "in_h": in_h,
        "out_w": out_w,
        "out_h": out_h,
        "input_fnv1a": fnv1a(pixels.tobytes()),
        "output_fnv1a": fnv1a(np.ascontiguousarray(out).tobytes()),
    }


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} OUT.json")
    rng = np.random.default_rng(SEED)
    cases = []
    for name in FILTERS:
        for sizes in FIXED:
            cases.append(case(len(cases), name, *sizes))
        for _ in range(CASES_PER_FILTER):
            cases.append(case(len(cases), name, *random_sizes(rng)))
    head = {"generator": "tests/parity/make_pillow_resize_golden.py", "pillow": PIL.__version__}
    # One case per line, so a regenerated fixture diffs case by case.
    lines = ",\n".join(json.dumps(c) for c in cases)
    Path(sys.argv[1]).write_text(json.dumps(head)[:-1] + ', "cases": [\n' + lines + "\n]}\n")


if __name__ == "__main__":
    main()
