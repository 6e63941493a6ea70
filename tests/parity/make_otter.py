"""The tiny CLIP and reference OTTER text-aware features computed from it.

Usage: make_otter.py OUT

Writes, with the .venv transformers (PIL image processor, eager attention):

  clip/, clip_vision/  the tiny CLIP of make_tiny_models.py
  <image>.png          the test images
  refs/<case>.safetensors, one per (image, prompt):
      pixel_values  [1, 3, H, W]   the image processor's output
      ids           [K] int64      the prompt's OTTER token ids
      patches       [1, N, P]      patch features (projected, L2-normed)
      text          [1, K, P]      text features (projected, L2-normed)
      rows          [1, K, P]      the text-aware features
      pooled        [1, P]         their mean over the K rows
  refs/cases.json      the case list

The features follow OTTER's published code (Huang et al. 2025, its
`extract_clip_features` and `TextAwareVisualExtraction`): the output of the
last vision block's attention module, caught by a forward hook as OTTER
catches it, without its class token, through `post_layernorm` and the
visual projection, L2-normed; the prompt laid out as `clip.tokenize` lays
it out (start, words, end, zeros up to the context length), run through
the whole text model under its causal mask, its first K = min(15, context)
positions through `final_layer_norm` (inside transformers' text model) and
the text projection, L2-normed; a softmax over patches of their dot products
at temperature 0.07, weighting the patches plus a sin-cos position
embedding (written here in numpy). No hub access is needed.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file
from transformers import AutoImageProcessor, AutoTokenizer, CLIPModel

from make_tiny_models import make_clip

FIRST_K_TOKENS = 15
TEMPERATURE = 0.07
SEED = 777

PROMPTS = {
    "short": "Hi",
    "task": "Focus on the robot arm and the drawer handle.",
    # 16 tokens with the start and end ones: the end token falls outside
    # the K = 15 positions.
    "long": "Focus on the robot arm and the door handle, now.",
}

# (name, width, height, mode)
IMAGES = [("wide", 41, 29, "RGB"), ("tall", 23, 37, "RGB"), ("gray", 32, 32, "L")]


def sincos_position_embedding(n: int, dim: int) -> np.ndarray:
    """[n, dim]: sin(p f_i) for the first half, cos(p f_i) for the second,
    f_i = 10000^(-2i/dim), in float32 as OTTER's torch buffer."""
    inv_freq = (1.0 / (np.float32(10000.0) ** (np.arange(0, dim, 2, dtype=np.float32) / np.float32(dim)))).astype(
        np.float32
    )
    angles = np.arange(n, dtype=np.float32)[:, None] * inv_freq[None, :]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=-1).astype(np.float32)


def l2(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} OUT")
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    make_clip(out)
    model_dir = out / "clip"
    model = CLIPModel.from_pretrained(model_dir, attn_implementation="eager").eval()
    tokenizer = AutoTokenizer.from_pretrained(model_dir)
    processor = AutoImageProcessor.from_pretrained(model_dir, backend="pil")
    context = model.config.text_config.max_position_embeddings
    k = min(FIRST_K_TOKENS, context)

    rng = np.random.default_rng(SEED)
    for name, w, h, mode in IMAGES:
        channels = 1 if mode == "L" else 3
        pixels = rng.integers(0, 256, size=(h, w, channels), dtype=np.uint8)
        Image.fromarray(pixels.squeeze(-1) if channels == 1 else pixels, mode).save(out / f"{name}.png")

    caught = {}
    last_block = model.vision_model.encoder.layers[-1]
    last_block.self_attn.register_forward_hook(lambda _m, _i, output: caught.update(attn=output[0]))

    refs = out / "refs"
    refs.mkdir(exist_ok=True)
    cases = []
    with torch.no_grad():
        for prompt_name, prompt in PROMPTS.items():
            tokens = tokenizer(prompt)["input_ids"]
            if len(tokens) > context:
                sys.exit(f"prompt {prompt_name!r} has {len(tokens)} tokens, more than the context {context}")
            # clip.tokenize: zeros up to the context length.
            padded = torch.tensor([tokens + [0] * (context - len(tokens))])
            text = model.text_model(input_ids=padded).last_hidden_state[:, :k]
            text = l2(model.text_projection(text))
            ids = padded[0, :k]
            for image_name, _, _, _ in IMAGES:
                image = Image.open(out / f"{image_name}.png")
                pixel_values = processor(images=[image], return_tensors="pt")["pixel_values"]
                model.vision_model(pixel_values=pixel_values)
                patches = caught["attn"][:, 1:]
                patches = model.vision_model.post_layernorm(patches)
                patches = l2(model.visual_projection(patches))
                pos = torch.from_numpy(sincos_position_embedding(patches.shape[1], patches.shape[2]))
                similarity = torch.einsum("bij,bkj->bik", text, patches)
                attention = torch.softmax(similarity / TEMPERATURE, dim=-1)
                rows = torch.einsum("bik,bkj->bij", attention, patches + pos)
                case = f"{image_name}__{prompt_name}"
                save_file(
                    {
                        "pixel_values": pixel_values.float().numpy(),
                        "ids": ids.numpy().astype(np.int64),
                        "patches": patches.float().numpy(),
                        "text": text.float().numpy(),
                        "rows": rows.float().numpy(),
                        "pooled": rows.mean(dim=1).float().numpy(),
                    },
                    refs / f"{case}.safetensors",
                )
                cases.append(
                    {"model": "clip", "image": image_name, "prompt": prompt, "case": case, "generated": False}
                )
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": 0, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
