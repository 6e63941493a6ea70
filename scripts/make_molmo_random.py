"""A random-weight Molmo v1 checkpoint with any config, by default exactly
Molmo-7B-D-0924's, in the released layout: bf16 safetensors shards of at
most --shard-gb with `model.safetensors.index.json`, `config.json`, and the
real Qwen2 tokenizer from the Molmo fixtures.

For memory and speed measurements at real scale (~16 GB for 7B-D; write it
to a git-ignored folder such as runs/). Tensors are streamed to disk one at
a time, so the script needs little memory. `--config-from DIR` takes another
config.json (e.g. a fixture's tiny one) to check the layout against it.

Usage: python scripts/make_molmo_random.py OUT_DIR [--config-from DIR] [--shard-gb 5]
"""

import argparse
import json
import os
import shutil
import struct
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps/fixtures/molmo"))

# Molmo-7B-D-0924's config.json (remote code; the vision side is hard-coded
# there: CLIP ViT-L/14-336 without its last block, vit_layers [-2, -9]).
MOLMO_7B_D = {
    "architectures": ["MolmoForCausalLM"],
    "auto_map": {
        "AutoConfig": "config_molmo.MolmoConfig",
        "AutoModelForCausalLM": "modeling_molmo.MolmoForCausalLM",
    },
    "model_type": "molmo",
    "attention_layer_norm": False,
    "clip_qkv": None,
    "embedding_size": 152064,
    "hidden_size": 3584,
    "initializer_range": 0.02,
    "intermediate_size": 37888,
    "layer_norm_eps": 1e-06,
    "layer_norm_type": "rms",
    "max_position_embeddings": 4096,
    "norm_after": False,
    "num_attention_heads": 28,
    "num_hidden_layers": 28,
    "num_key_value_heads": 4,
    "qkv_bias": True,
    "rope_theta": 1000000.0,
    "tie_word_embeddings": False,
    "torch_dtype": "float32",
    "use_cache": True,
    "use_position_ids": True,
    "vocab_size": 152064,
    "weight_tying": False,
}

# What the remote code hard-codes (FullMolmoConfig field names), used when
# config.json does not override it.
VISION = {
    "image_default_input_size": [336, 336],
    "image_patch_size": 14,
    "image_emb_dim": 1024,
    "image_num_heads": 16,
    "image_num_key_value_heads": 16,
    "image_num_layers": 23,
    "image_head_dim": 64,
    "image_mlp_dim": 4096,
    "image_num_pos": 577,
}
ADDITIONAL_VOCAB = 128


def shapes(config: dict) -> list:
    """(name, shape) of every tensor, in the released checkpoints' names."""
    v = {**VISION, **config.get("vision_backbone", {})}
    d, inter = config["hidden_size"], config["intermediate_size"]
    heads = config["num_attention_heads"]
    kv = config.get("num_key_value_heads") or heads
    hd = d // heads
    e, vh, vhd = v["image_emb_dim"], v["image_num_heads"], v["image_head_dim"]
    vkv = v["image_num_key_value_heads"]
    vit_layers = config.get("vit_layers", [-2, -9])
    out = []
    t = "model.transformer"
    out.append((f"{t}.wte.embedding", [config["embedding_size"], d]))
    out.append((f"{t}.wte.new_embedding", [config.get("additional_vocab_size", ADDITIONAL_VOCAB), d]))
    for i in range(config["num_hidden_layers"]):
        b = f"{t}.blocks.{i}"
        qkv = d + 2 * kv * hd
        out.append((f"{b}.att_proj.weight", [qkv, d]))
        if config.get("qkv_bias"):
            out.append((f"{b}.att_proj.bias", [qkv]))
        if config.get("attention_layer_norm"):
            out.append((f"{b}.q_norm.weight", [d]))
            out.append((f"{b}.k_norm.weight", [kv * hd]))
        out.append((f"{b}.attn_norm.weight", [d]))
        out.append((f"{b}.attn_out.weight", [d, d]))
        out.append((f"{b}.ff_norm.weight", [d]))
        out.append((f"{b}.ff_out.weight", [d, inter // 2]))
        out.append((f"{b}.ff_proj.weight", [inter, d]))
    out.append((f"{t}.ln_f.weight", [d]))
    if not config.get("weight_tying"):
        out.append((f"{t}.ff_out.weight", [config["embedding_size"], d]))
    vb = "model.vision_backbone"
    pool_in = e * len(vit_layers)
    for w in ("wq", "wk", "wv"):
        out.append((f"{vb}.image_pooling_2d.{w}.weight", [vh * vhd, pool_in]))
        out.append((f"{vb}.image_pooling_2d.{w}.bias", [vh * vhd]))
    out.append((f"{vb}.image_pooling_2d.wo.weight", [e, vh * vhd]))
    out.append((f"{vb}.image_pooling_2d.wo.bias", [e]))
    out.append((f"{vb}.image_projector.w1.weight", [inter // 2, e]))
    out.append((f"{vb}.image_projector.w2.weight", [d, inter // 2]))
    out.append((f"{vb}.image_projector.w3.weight", [inter // 2, e]))
    vit = f"{vb}.image_vit"
    patch = v["image_patch_size"]
    out.append((f"{vit}.class_embedding", [e]))
    out.append((f"{vit}.patch_embedding.weight", [e, patch * patch * 3]))
    out.append((f"{vit}.positional_embedding", [v["image_num_pos"], e]))
    out.append((f"{vit}.pre_ln.bias", [e]))
    out.append((f"{vit}.pre_ln.weight", [e]))
    for i in range(v["image_num_layers"]):
        r = f"{vit}.transformer.resblocks.{i}"
        for w, rows in (("wq", vh), ("wk", vkv), ("wv", vkv)):
            out.append((f"{r}.attention.{w}.bias", [rows * vhd]))
            out.append((f"{r}.attention.{w}.weight", [rows * vhd, e]))
        out.append((f"{r}.attention.wo.bias", [e]))
        out.append((f"{r}.attention.wo.weight", [e, vh * vhd]))
        for n in ("attention_norm", "ffn_norm"):
            out.append((f"{r}.{n}.bias", [e]))
            out.append((f"{r}.{n}.weight", [e]))
        out.append((f"{r}.feed_forward.w1.bias", [v["image_mlp_dim"]]))
        out.append((f"{r}.feed_forward.w1.weight", [v["image_mlp_dim"], e]))
        out.append((f"{r}.feed_forward.w2.bias", [e]))
        out.append((f"{r}.feed_forward.w2.weight", [e, v["image_mlp_dim"]]))
    # Added to padded patches before pooling: the pooled input width.
    out.append((f"{vb}.pad_embed", [2, pool_in]))
    return out


def bf16_chunks(rng, n: int, chunk: int = 1 << 24):
    """n random normal values * 0.02 as bf16 bytes, chunk by chunk."""
    done = 0
    while done < n:
        k = min(chunk, n - done)
        x = (rng.standard_normal(k, dtype=np.float32) * 0.02).view(np.uint32)
        yield (x >> 16).astype(np.uint16).tobytes()
        done += k


def write_shards(out: Path, tensors: list, shard_bytes: int, seed: int) -> dict:
    shards, current, size = [], [], 0
    for name, shape in tensors:
        nbytes = 2 * int(np.prod(shape))
        if current and size + nbytes > shard_bytes:
            shards.append(current)
            current, size = [], 0
        current.append((name, shape, nbytes))
        size += nbytes
    shards.append(current)
    rng = np.random.default_rng(seed)
    weight_map, total = {}, 0
    for s, shard in enumerate(shards):
        file = f"model-{s + 1:05d}-of-{len(shards):05d}.safetensors"
        header, offset = {}, 0
        for name, shape, nbytes in shard:
            header[name] = {"dtype": "BF16", "shape": shape, "data_offsets": [offset, offset + nbytes]}
            offset += nbytes
            weight_map[name] = file
        raw = json.dumps(header).encode()
        raw += b" " * (-len(raw) % 8)
        tmp = out / (file + ".partial")
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(raw)))
            f.write(raw)
            for name, shape, nbytes in shard:
                for chunk in bf16_chunks(rng, nbytes // 2):
                    f.write(chunk)
        tmp.replace(out / file)
        total += offset
        print(f"{file}: {offset / 2**30:.2f} GiB", flush=True)
    return {"metadata": {"total_size": total}, "weight_map": weight_map}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--config-from", type=Path)
    parser.add_argument("--shard-gb", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = MOLMO_7B_D
    if args.config_from:
        config = json.loads((args.config_from / "config.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    tensors = shapes(config)
    params = sum(int(np.prod(s)) for _, s in tensors)
    print(f"{len(tensors)} tensors, {params:,} parameters, {2 * params / 2**30:.2f} GiB in bf16", flush=True)
    index = write_shards(args.out, tensors, int(args.shard_gb * 2**30), args.seed)
    (args.out / "model.safetensors.index.json").write_text(json.dumps(index, indent=2))
    (args.out / "config.json").write_text(json.dumps(config, indent=2))
    # The config's own tokenizer, or the real Qwen2 vocabulary with Molmo's
    # image tokens and the Qwen2 tokenizer config the fixtures share.
    source = args.config_from or FIXTURES / "tokenizer-real"
    shutil.copy(source / "tokenizer.json", args.out / "tokenizer.json")
    config_dir = args.config_from or FIXTURES / "tiny-d"
    shutil.copy(config_dir / "tokenizer_config.json", args.out / "tokenizer_config.json")


if __name__ == "__main__":
    main()
