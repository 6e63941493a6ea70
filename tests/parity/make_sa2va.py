"""A tiny random-weight Sa2VA checkpoint and the reference outputs of its
own remote code (ByteDance/Sa2VA-4B's `Sa2VAChatModel`).

Usage: PYTHONPATH=DEPS make_sa2va.py SRC OUT   (DEPS: einops and timm,
which the code imports and the .venv lacks)

SRC is an extracted copy of github.com/bytedance/Sa2VA at the last commit
that has `projects/llava_sam2/` (d01bf3fa8ee239325a007e7b64ee2fd22578b045):
its `projects/llava_sam2/hf/models/` is what `convert_to_hf.py` copies into
the released checkpoint. The code is run, never copied into OUT: its files
are imported from a temporary package, with these shims (the code itself
is not edited):

  1. `sam2.py` is replaced by a stub `SAM2` (one small linear, the
     `hidden_dim` `text_hidden_fcs` reads, and the `preprocess_image` that
     `predict_forward` calls): SAM2 makes masks, never embeddings.
  2. `torch.Tensor.cuda` is the identity while the code runs, so
     `predict_forward`'s hard-wired `.cuda()` stays on the CPU.
  3. `preparing_for_generation` is called with `torch_dtype=float32`, and
     the tile side it hard-wires for the released checkpoint (448 px,
     patch 14: 256 tokens a tile) is set afterwards to this config's (28 px,
     patch 7: 4 tokens a tile), its transform rebuilt with the same steps
     at that side; min/max tiles (1, 12), the thumbnail and the
     downsample ratio 0.5 stay as it sets them.
  4. `_llm_forward` counts calls in `self._count`, which nothing creates:
     it is set to 0 before the reference passes.

The checkpoint is written as `convert_to_hf.py` writes one: config.json
from `Sa2VAChatConfig.to_dict()` with its `auto_map`, `template` and
`llm_config.vocab_size = len(tokenizer)`; model.safetensors with the
model's own state-dict names (`vision_model.*`, `mlp1.*`,
`language_model.*`, `grounding_encoder.*`, `text_hidden_fcs.*`); the
tokenizer's files. The prompt is the code's: `predict_forward` with
`"<image>" + prompt` (the model card's form), the `qwen_chat` template of
`templates.py`; its greedy answer (MAX_NEW_TOKENS, its stop words) and a
forward of `_llm_forward` over the prompt and over prompt + answer give
every hidden state.

  sa2va/   the checkpoint (InternViT with LayerNorm and qkv biases, as
           InternViT-300M; select_layer -1; a Qwen2 decoder, GQA, tied
           embeddings as Qwen2.5-3B's; `qwen_chat`).
  sa2va-phi3/  Sa2VA-4B's `phi3_chat` template, InternViT-6B's qk-norm and
           RMSNorm without qkv biases, select_layer -2, an untied head.
  refs/    <case>.safetensors: pixel_values, input_ids, hidden_states.<i>,
           generated_ids and generated.<i>; cases.json.
"""

import hashlib
import importlib
import json
import shutil
import sys
import tempfile
import types
from pathlib import Path

import torch
import torchvision
import torchvision.transforms as T
import transformers
from safetensors.torch import save_file
from torchvision.transforms.functional import InterpolationMode
from transformers import PreTrainedTokenizerFast

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_llava import (  # noqa: E402
    MAX_NEW_TOKENS,
    PROMPTS,
    SEED,
    SPECIAL_TOKENS,
    perturb,
    test_images,
    tokenizer_for,
    trained_tokenizer,
)

torch.set_num_threads(1)

# The tokens Sa2VA's tokenizer adds to Qwen2.5's (its `[SEG]`, the image
# and visual-prompt layout tokens).
SA2VA_TOKENS = ["<img>", "</img>", "<IMG_CONTEXT>", "[SEG]", "<p>", "</p>", "<vp>", "</vp>"]
TILE = 28
PATCH = 7

VARIANTS = {
    # Sa2VA-1B/4B's tower (InternViT-300M: LayerNorm, qkv biases), the last
    # layer, tied embeddings, `qwen_chat`.
    "sa2va": dict(
        vision=dict(qkv_bias=True, qk_normalization=False, norm_type="layer_norm"),
        select_layer=-1,
        tied=True,
        template="qwen_chat",
        images=("frame", "wide", "tall", "small", "one"),
    ),
    # Sa2VA-4B's `phi3_chat` template (its `<|user|>`, `<|end|>` plain text
    # to a Qwen2 tokenizer), the 6B tower's qk-norm and RMSNorm without
    # biases, an earlier layer, an untied head.
    "sa2va-phi3": dict(
        vision=dict(qkv_bias=False, qk_normalization=True, norm_type="rms_norm"),
        select_layer=-2,
        tied=False,
        template="phi3_chat",
        images=("frame", "wide", "tall"),
    ),
}
PACKAGE = "sa2va_hf"


def import_code(src: Path):
    """The remote code as a package in a temporary folder, `sam2` stubbed."""
    code = src / "projects" / "llava_sam2" / "hf" / "models"
    root = Path(tempfile.mkdtemp(prefix="sa2va-code-"))
    shutil.copytree(code, root / PACKAGE)
    (root / PACKAGE / "__init__.py").touch()
    sys.path.insert(0, str(root))

    class SAM2(torch.nn.Module):
        """Shim 1: the grounding encoder's stub."""

        hidden_dim = 8

        def __init__(self):
            super().__init__()
            self.sam2_model = torch.nn.Linear(2, 2)

        def preprocess_image(self, image):
            return image.float()

    stub = types.ModuleType(f"{PACKAGE}.sam2")
    stub.SAM2 = SAM2
    sys.modules[f"{PACKAGE}.sam2"] = stub
    config = importlib.import_module(f"{PACKAGE}.configuration_sa2va_chat")
    model = importlib.import_module(f"{PACKAGE}.modeling_sa2va_chat")
    return config.Sa2VAChatConfig, model.Sa2VAChatModel, root


def build_tokenizer() -> PreTrainedTokenizerFast:
    return tokenizer_for(trained_tokenizer(SPECIAL_TOKENS + SA2VA_TOKENS), None, "<|im_end|>", "<|endoftext|>")


def build_config(Sa2VAChatConfig, tok, v: dict):
    vision = dict(
        architectures=["InternVisionModel"],
        model_type="intern_vit_6b",
        hidden_size=32,
        intermediate_size=48,
        num_attention_heads=2,
        num_hidden_layers=3,
        image_size=TILE,
        patch_size=PATCH,
        num_channels=3,
        **v["vision"],
        layer_norm_eps=1e-6,
        hidden_act="gelu",
        drop_path_rate=0.0,
        initializer_factor=0.1,
    )
    llm = dict(
        architectures=["Qwen2ForCausalLM"],
        model_type="qwen2",
        vocab_size=len(tok),
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        rms_norm_eps=1e-6,
        max_position_embeddings=4096,
        rope_theta=10000.0,
        hidden_act="silu",
        bos_token_id=None,
        eos_token_id=tok.eos_token_id,
        pad_token_id=tok.pad_token_id,
        tie_word_embeddings=v["tied"],
    )
    return Sa2VAChatConfig(
        vision_config=vision,
        llm_config=llm,
        select_layer=v["select_layer"],
        force_image_size=TILE,
        downsample_ratio=0.5,
        template=v["template"],
        dynamic_image_size=True,
        use_thumbnail=True,
        ps_version="v2",
        min_dynamic_patch=1,
        max_dynamic_patch=12,
    )


def public(value):
    """`value` without transformers' private keys, which `save_pretrained`
    leaves out."""
    if isinstance(value, dict):
        return {k: public(v) for k, v in value.items() if not str(k).startswith("_")}
    return value


def write_checkpoint(dst: Path, model, config, tok) -> None:
    """As `convert_to_hf.py` + `save_pretrained` write it."""
    dst.mkdir(parents=True, exist_ok=True)
    state = model.state_dict()
    lm = model.language_model
    if lm.lm_head.weight.data_ptr() == lm.model.embed_tokens.weight.data_ptr():
        # save_pretrained drops the tied head.
        state.pop("language_model.lm_head.weight")
    save_file({k: v.contiguous() for k, v in state.items()}, dst / "model.safetensors", metadata={"format": "pt"})
    c = public(config.to_dict())
    c["transformers_version"] = transformers.__version__
    c["architectures"] = ["Sa2VAChatModel"]
    c["auto_map"] = {
        "AutoConfig": "configuration_sa2va_chat.Sa2VAChatConfig",
        "AutoModel": "modeling_sa2va_chat.Sa2VAChatModel",
        "AutoModelForCausalLM": "modeling_sa2va_chat.Sa2VAChatModel",
    }
    c["llm_config"]["vocab_size"] = len(tok)
    c["template"] = config.template
    c["torch_dtype"] = "float32"
    (dst / "config.json").write_text(json.dumps(c, indent=2, default=str))
    tok.save_pretrained(dst)


def tiny_settings(model) -> None:
    """Shim 3: the tile side `preparing_for_generation` hard-wires, set to
    this config's, its transform rebuilt with the same steps."""
    model.image_size = TILE
    model.patch_size = PATCH
    model.patch_token = int((TILE // PATCH) ** 2 * (model.downsample_ratio**2))
    model.transformer = T.Compose(
        [
            T.Lambda(lambda img: img.convert("RGB") if img.mode != "RGB" else img),
            T.Resize((TILE, TILE), interpolation=InterpolationMode.BICUBIC),
            T.ToTensor(),
            T.Normalize(mean=model.IMAGENET_MEAN, std=model.IMAGENET_STD),
        ]
    )


@torch.no_grad()
def reference(model, tok, image, prompt: str, want_generation: bool) -> dict:
    seen = {}
    generate = type(model).generate

    def recording_generate(**kwargs):
        seen.update(kwargs)
        out = generate(model, **kwargs)
        seen["out"] = out
        return out

    model.generate = recording_generate
    try:
        model.predict_forward(image=image, text="<image>" + prompt, tokenizer=tok)
    finally:
        del model.generate
    pixel_values, ids = seen["pixel_values"], seen["input_ids"]
    flags = torch.ones(pixel_values.shape[0], 1, dtype=torch.long)
    model._count = 0  # shim 4

    def states(input_ids):
        out = model._llm_forward(
            pixel_values=pixel_values,
            input_ids=input_ids,
            attention_mask=torch.ones_like(input_ids),
            image_flags=flags,
            output_hidden_states=True,
            return_dict=True,
            use_cache=False,
        )
        return out.hidden_states

    t = {
        "pixel_values": pixel_values.float().clone().contiguous(),
        "input_ids": ids[0].to(torch.int64).clone().contiguous(),
    }
    for i, h in enumerate(states(ids)):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        new = seen["out"].sequences[0]
        assert model.img_context_token_id not in new.tolist(), "the answer has an image token: pick another seed"
        full = torch.cat([ids, new[None].to(ids.dtype)], 1)
        n = ids.shape[1]
        t["generated_ids"] = new.to(torch.int64).clone().contiguous()
        for i, h in enumerate(states(full)):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def write_readme(src: Path, out: Path) -> None:
    """What made the fixture: this script's doc (code commit, shims), the
    command, and the digests of the remote-code files it ran."""
    code = src / "projects" / "llava_sam2" / "hf" / "models"
    digests = "\n".join(
        f"    {hashlib.sha256(f.read_bytes()).hexdigest()}  {f.relative_to(src)}" for f in sorted(code.glob("*.py"))
    )
    text = (
        "# Sa2VA golden fixture\n\n"
        "Made by `tests/parity/make_sa2va.py` (packed with\n"
        "`tar -cJf tests/fixtures/sa2va.tar.xz -C OUT sa2va`):\n\n"
        "    git --git-dir=/work/.mirror/bytedance+Sa2VA/repo archive \\\n"
        "        d01bf3fa8ee239325a007e7b64ee2fd22578b045 projects/llava_sam2 | tar -x -C SRC\n"
        "    .venv/bin/pip install --target DEPS --no-deps einops timm  # the code imports both\n"
        "    PYTHONPATH=DEPS nice -n 10 .venv/bin/python tests/parity/make_sa2va.py SRC OUT/sa2va\n\n"
        f"with transformers {transformers.__version__}, torch {torch.__version__}, "
        f"torchvision {torchvision.__version__}.\n\n"
        "```\n" + (__doc__ or "").strip() + "\n```\n\n"
        "The remote-code files run (sha256):\n\n" + digests + "\n"
    )
    (out / "README.md").write_text(text)


def main() -> None:
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    Sa2VAChatConfig, Sa2VAChatModel, code = import_code(src)
    real_cuda = torch.Tensor.cuda
    torch.Tensor.cuda = lambda self, *a, **k: self  # shim 2
    try:
        tok = build_tokenizer()
        images = {k: v for k, v in test_images().items() if k in ("frame", "wide", "tall", "small")}
        # Small enough for one tile (no thumbnail).
        images["one"] = images["frame"].resize((36, 36))
        for image_name, image in images.items():
            image.save(out / f"{image_name}.png")
        cases = []
        for i, (kind, v) in enumerate(VARIANTS.items()):
            config = build_config(Sa2VAChatConfig, tok, v)
            torch.manual_seed(SEED + i)
            model = Sa2VAChatModel(config, use_flash_attn=False).eval()
            perturb(model, SEED + 60 + i)
            model.preparing_for_generation(tokenizer=tok, max_new_tokens=MAX_NEW_TOKENS, torch_dtype=torch.float32)
            tiny_settings(model)
            write_checkpoint(out / kind, model, config, tok)
            for image_name in v["images"]:
                for prompt_name, prompt in PROMPTS.items():
                    want_generation = prompt_name == "doing"
                    t = reference(model, tok, images[image_name], prompt, want_generation)
                    case = f"{kind}__{image_name}__{prompt_name}"
                    save_file(t, refs / f"{case}.safetensors")
                    cases.append({"model": kind, "image": image_name, "prompt": prompt, "case": case, "generated": want_generation})
        (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))
        write_readme(src, out)
    finally:
        torch.Tensor.cuda = real_cuda
        shutil.rmtree(code, ignore_errors=True)


if __name__ == "__main__":
    main()
