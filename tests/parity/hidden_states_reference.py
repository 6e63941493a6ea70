"""Reference hidden states from transformers, for the Rust parity test.

Usage: hidden_states_reference.py SPEC.json OUT_DIR

SPEC.json:
  {
    "models":  [{"name": "clip", "dir": "/path/to/model"}, ...],
    "images":  ["/path/a.png", "/path/b.jpg", ...],
    "prompts": ["Focus on the robot arm.", ...],
    "resize":  {"sizes": [[width, height], ...],
                "filters": ["bicubic", "bilinear", "lanczos", "box", "hamming"]},
    "decode":  ["/path/c.jpg", ...]
  }

For each model, OUT_DIR/<name>.safetensors holds (float32 unless noted):
  pixel_values                [N, 3, H, W]  the image processor's output (PIL backend)
  vision.hidden_states.<i>    [N, T, D]     every entry of the vision tower's hidden_states
  text.input_ids              [P, L] int64  for models with a text tower
  text.attention_mask         [P, L] int64
  text.hidden_states.<i>      [P, L, D]     every entry of the text tower's hidden_states
with the images (and prompts) run as one batch, output_hidden_states=True and
eager attention. Text padding follows each family's usage: CLIP pads to the
longest prompt, SigLIP to max_length (as it was trained); both truncate to
max_position_embeddings.

OUT_DIR/resize.safetensors holds, as uint8 [h, w, 3] arrays, for image k:
  <k>.rgb                     the image after transformers' convert_to_rgb
  <k>.<filter>.<w>x<h>        that RGB image resized with PIL's Image.resize
  decode.<j>                  image j of "decode" as Pillow decodes it, in RGB
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file
from transformers import AutoImageProcessor, AutoModel, AutoTokenizer
from transformers.image_transforms import convert_to_rgb

FILTERS = {
    "bicubic": Image.Resampling.BICUBIC,
    "bilinear": Image.Resampling.BILINEAR,
    "lanczos": Image.Resampling.LANCZOS,
    "box": Image.Resampling.BOX,
    "hamming": Image.Resampling.HAMMING,
}

# model_type -> how the text tower's prompts are padded.
TEXT_PADDING = {"clip": "longest", "siglip": "max_length"}


def hidden_states_dict(prefix: str, hidden_states) -> dict:
    return {f"{prefix}.hidden_states.{i}": h.detach().float().contiguous().numpy() for i, h in enumerate(hidden_states)}


def run_model(entry: dict, image_paths: list, prompts: list, out_dir: Path) -> None:
    model_dir = entry["dir"]
    processor = AutoImageProcessor.from_pretrained(model_dir, backend="pil")
    if not type(processor).__name__.endswith("Pil"):
        sys.exit(f"{model_dir}: expected a PIL-backend image processor, got {type(processor).__name__}")
    images = [Image.open(p) for p in image_paths]
    pixel_values = processor(images=images, return_tensors="pt")["pixel_values"]

    model = AutoModel.from_pretrained(model_dir, attn_implementation="eager").eval()
    model_type = model.config.model_type
    tensors = {"pixel_values": pixel_values.float().numpy()}
    with torch.no_grad():
        vision = model.vision_model if hasattr(model, "vision_model") else model
        out = vision(pixel_values=pixel_values, output_hidden_states=True)
        tensors.update(hidden_states_dict("vision", out.hidden_states))

        if model_type in TEXT_PADDING:
            tokenizer = AutoTokenizer.from_pretrained(model_dir)
            max_len = model.config.text_config.max_position_embeddings
            enc = tokenizer(
                prompts,
                padding=TEXT_PADDING[model_type],
                truncation=True,
                max_length=max_len,
                return_tensors="pt",
            )
            out = model.text_model(
                input_ids=enc["input_ids"], attention_mask=enc["attention_mask"], output_hidden_states=True
            )
            tensors["text.input_ids"] = enc["input_ids"].numpy().astype(np.int64)
            tensors["text.attention_mask"] = enc["attention_mask"].numpy().astype(np.int64)
            tensors.update(hidden_states_dict("text", out.hidden_states))

    save_file(tensors, str(out_dir / f"{entry['name']}.safetensors"))


def run_resize(image_paths: list, spec: dict, out_dir: Path) -> None:
    sizes, filters = spec["resize"]["sizes"], spec["resize"]["filters"]
    tensors = {}
    for k, path in enumerate(image_paths):
        rgb = convert_to_rgb(Image.open(path), return_numpy=True)
        tensors[f"{k}.rgb"] = np.ascontiguousarray(rgb)
        pil = Image.fromarray(rgb)
        for name in filters:
            for w, h in sizes:
                resized = np.asarray(pil.resize((w, h), resample=FILTERS[name]))
                tensors[f"{k}.{name}.{w}x{h}"] = np.ascontiguousarray(resized)
    for j, path in enumerate(spec.get("decode", [])):
        tensors[f"decode.{j}"] = np.ascontiguousarray(np.asarray(Image.open(path).convert("RGB")))
    save_file(tensors, str(out_dir / "resize.safetensors"))


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(f"usage: {sys.argv[0]} SPEC.json OUT_DIR")
    spec = json.loads(Path(sys.argv[1]).read_text())
    out_dir = Path(sys.argv[2])
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    for entry in spec["models"]:
        run_model(entry, spec["images"], spec["prompts"], out_dir)
    run_resize(spec["images"], spec, out_dir)


if __name__ == "__main__":
    main()
