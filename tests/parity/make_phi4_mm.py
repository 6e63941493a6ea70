"""A tiny random-weight Phi-4-multimodal checkpoint and its transformers reference outputs.

Usage: make_phi4_mm.py OUT

Writes, with the .venv transformers (`phi4_multimodal`, eager attention, its
torchvision image processor):

  native/        Phi4MultimodalForCausalLM as transformers 5 saves it
                 (nested vision/audio config, processor_config.json,
                 chat_template.jinja), with `vision-lora/`: a PEFT LoRA
                 adapter on the decoder's qkv/o/gate_up/down projections named
                 as the transformers conversion script writes it (no
                 `base_model.model.` prefix), and a `speech-lora/` the server
                 must ignore
  hub/           the same weights in the hub's main-branch layout (remote code,
                 `model_type` `phi4mm`): flat phi3 config with `rope_scaling`,
                 `embd_layer`, `vision_lora`/`speech_lora`, the adapted layers
                 as `base_layer` plus inline `lora_A.vision`/`lora_A.speech`
                 tensors, `img_projection.0/2`, `glb_GN`/`sub_GN`,
                 preprocessor_config.json, the hub's string-content chat
                 template and the adapter folders. The remote
                 code fixes the vision tower to SigLIP-so400m at 448 px and the
                 image token to 200010; this tiny checkpoint names its own in
                 `vision_config`.
  refs/          <case>.safetensors: image_pixel_values, image_sizes,
                 image_attention_mask, input_ids, hidden_states.<i> (every
                 entry), mean/last of entry -2, greedy ids and the hidden states at the generated
                 positions (generated.<i>); cases.json lists them.

The decoder has GQA, a partial rotary factor, LongRoPE whose short and long
factors differ (`original_max_position_embeddings` 1024: one-crop images stay
below it, multi-crop ones go above) and a sliding window shorter than the long
prompts. The images give one crop (upscaled), a padded wide crop, 2x2 and 1x3
grids, and one whose crop count exceeds `dynamic_hd` (aspect-ratio search).
Every parameter gets seeded noise, so no norm weight is 1 and no bias 0.
"""

import json
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    Phi4MultimodalConfig,
    Phi4MultimodalFeatureExtractor,
    Phi4MultimodalForCausalLM,
    Phi4MultimodalImageProcessor,
    Phi4MultimodalProcessor,
    PreTrainedTokenizerFast,
)

from make_tiny_models import perturb  # seeded noise on every parameter

SEED = 2718
ROOT = Path(__file__).resolve().parents[2]
# The Molmo fixtures (`make setup` unpacks tests/fixtures/molmo.tar.xz).
MOLMO_FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps" / "fixtures" / "molmo"))
MAX_NEW_TOKENS = 6
IMAGE_TOKEN = "<|endoftext10|>"
AUDIO_TOKEN = "<|endoftext11|>"
SPECIAL_TOKENS = ["<|endoftext|>", "<|system|>", "<|user|>", "<|assistant|>", "<|end|>", IMAGE_TOKEN, AUDIO_TOKEN]
# The LoRA targets of both Phi-4-multimodal adapters.
LORA_TARGETS = r"model.layers.\d+.((self_attn.(qkv|o)_proj)|(mlp.(gate_up|down)_proj))"

# One user turn of typed content: the image placeholder, then the text.
TEMPLATE = (
    "{% for message in messages %}{{ '<|' + message['role'] + '|>' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for content in message['content'] %}{% if content['type'] == 'image' %}" + IMAGE_TOKEN +
    "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}{% endif %}"
    "{{ '<|end|>' }}{% endfor %}{% if add_generation_prompt %}{{ '<|assistant|>' }}{% endif %}"
)

# The hub checkpoint's own template (tokenizer_config.json): string content
# only; its model card writes the turn as `<|user|><|image_1|>...<|end|>`.
HUB_TEMPLATE = (
    "{% for message in messages %}{% if message['role'] == 'system' and 'tools' in message and "
    "message['tools'] is not none %}{{ '<|' + message['role'] + '|>' + message['content'] + '<|tool|>' + "
    "message['tools'] + '<|/tool|>' + '<|end|>' }}{% else %}{{ '<|' + message['role'] + '|>' + "
    "message['content'] + '<|end|>' }}{% endif %}{% endfor %}{% if add_generation_prompt %}"
    "{{ '<|assistant|>' }}{% else %}{{ eos_token }}{% endif %}"
)

CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "What is the robot doing? It is opening the door.",
    "pick and place the block, then press the button from the top",
    "The robot arm is opening the window.",
]

PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing?",
}


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(r"""[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s+"""), behavior="isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=360,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=SPECIAL_TOKENS,
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|endoftext|>",
        eos_token="<|end|>",
        pad_token="<|endoftext|>",
        unk_token=None,
        extra_special_tokens={"image_token": IMAGE_TOKEN, "audio_token": AUDIO_TOKEN},
        model_max_length=4096,
    )


def build(tokenizer):
    image_id = tokenizer.convert_tokens_to_ids(IMAGE_TOKEN)
    audio_id = tokenizer.convert_tokens_to_ids(AUDIO_TOKEN)
    head_dim, rotary = 16, 12  # partial_rotary_factor 0.75
    gen = np.random.default_rng(SEED)
    long_factor = [round(float(x), 4) for x in 1.0 + np.sort(gen.uniform(0.0, 6.0, rotary // 2))]
    short_factor = [round(float(x), 4) for x in 1.0 + np.sort(gen.uniform(0.0, 0.5, rotary // 2))]
    config = Phi4MultimodalConfig(
        vocab_size=len(tokenizer) + 5,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=4096,
        original_max_position_embeddings=1024,
        rope_parameters={
            "rope_type": "longrope",
            "rope_theta": 10000.0,
            "partial_rotary_factor": 0.75,
            "short_factor": short_factor,
            "long_factor": long_factor,
        },
        sliding_window=700,
        rms_norm_eps=1e-5,
        tie_word_embeddings=True,
        bos_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
        pad_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
        eos_token_id=[tokenizer.convert_tokens_to_ids("<|end|>"), tokenizer.convert_tokens_to_ids("<|endoftext|>")],
        vision_config=dict(
            hidden_size=32,
            intermediate_size=48,
            num_hidden_layers=3,
            num_attention_heads=2,
            image_size=448,
            patch_size=14,
            crop_size=448,
            image_token_id=image_id,
            feature_layer=-2,
        ),
        audio_config=dict(
            hidden_size=16,
            intermediate_size=16,
            num_blocks=1,
            num_attention_heads=2,
            input_size=16,
            nemo_conv_channels=8,
            ext_pw_out_channel=16,
            depthwise_separable_out_channel=16,
            audio_token_id=audio_id,
        ),
    )
    assert config.hidden_size // config.num_attention_heads == head_dim
    torch.manual_seed(SEED)
    model = Phi4MultimodalForCausalLM._from_config(config, attn_implementation="eager").eval()
    # transformers initialises the tower's attention and MLP weights with
    # std 1, which at this width saturates every softmax and drives the
    # activations to ~100: LeCun-normal instead, as a trained tower's scale.
    with torch.no_grad():
        gen = torch.Generator().manual_seed(SEED + 3)
        for module in model.model.embed_tokens_extend.image_embed.img_processor.modules():
            if isinstance(module, torch.nn.Linear):
                module.weight.copy_(torch.randn(module.weight.shape, generator=gen) * module.in_features**-0.5)
    perturb(model, SEED)
    model.tie_weights()
    processor = Phi4MultimodalProcessor(
        image_processor=Phi4MultimodalImageProcessor(dynamic_hd=4),
        audio_processor=Phi4MultimodalFeatureExtractor(),
        tokenizer=tokenizer,
        chat_template=TEMPLATE,
    )
    return model, processor


def lora_adapters(model, out: Path):
    """A vision and a speech adapter (non-zero B); the model with the vision one active."""
    from peft import LoraConfig, get_peft_model

    adapters = {}
    for name, r, alpha, seed in (("speech", 6, 10, SEED + 2), ("vision", 4, 12, SEED + 1)):
        config = LoraConfig(r=r, lora_alpha=alpha, target_modules=LORA_TARGETS, lora_dropout=0.0, init_lora_weights=False)
        torch.manual_seed(seed)
        peft_model = get_peft_model(model, config).eval()
        folder = out / f"{name}-lora"
        peft_model.save_pretrained(folder)
        # The conversion script's naming: module paths without PEFT's prefix.
        weights = load_file(folder / "adapter_model.safetensors")
        weights = {k.removeprefix("base_model.model."): v.contiguous() for k, v in weights.items()}
        save_file(weights, folder / "adapter_model.safetensors", metadata={"format": "pt"})
        adapters[name] = (weights, r, alpha)
        if name == "speech":
            model = peft_model.unload()
        else:
            model = peft_model
    return model, adapters


def hub_layout(native: Path, hub: Path, adapters: dict) -> None:
    """The main-branch layout of the hub checkpoint."""
    hub.mkdir(parents=True, exist_ok=True)
    config = json.loads((native / "config.json").read_text())
    rope = dict(config.pop("rope_parameters"))
    vision = config.pop("vision_config")
    config.pop("audio_config")
    flat = {k: v for k, v in config.items() if k not in ("architectures", "transformers_version", "dtype")}
    flat.update(
        model_type="phi4mm",
        architectures=["Phi4MMForCausalLM"],
        rope_theta=rope.pop("rope_theta"),
        partial_rotary_factor=rope.pop("partial_rotary_factor"),
        rope_scaling={"type": "longrope", "short_factor": rope["short_factor"], "long_factor": rope["long_factor"]},
        embd_layer={
            "embedding_cls": "image_audio",
            "image_embd_layer": {
                "crop_size": vision["crop_size"],
                "embedding_cls": "tune_image",
                "hd_transform_order": "sub_glb",
                "image_token_compression_cls": "avg_pool_2d",
                "projection_cls": "mlp",
                "use_hd_transform": True,
                "with_learnable_separator": True,
            },
            "audio_embd_layer": {"embedding_cls": "audio", "projection_cls": "mlp"},
        },
        img_processor=None,
        vision_lora={"dp": 0.0, "layer": "layers.*((self_attn\\.(qkv_proj|o_proj))|(mlp\\.(gate_up|down)_proj))",
                     "r": adapters["vision"][1], "lora_alpha": adapters["vision"][2]},
        speech_lora={"dp": 0.01, "layer": "layers.*", "r": adapters["speech"][1], "lora_alpha": adapters["speech"][2]},
        auto_map={"AutoConfig": "configuration_phi4mm.Phi4MMConfig", "AutoModelForCausalLM": "modeling_phi4mm.Phi4MMForCausalLM"},
        # The remote code's fixed tower, spelled out for this tiny one.
        vision_config={k: vision[k] for k in ("hidden_size", "intermediate_size", "num_hidden_layers",
                                              "num_attention_heads", "image_size", "patch_size", "image_token_id")},
    )
    (hub / "config.json").write_text(json.dumps(flat, indent=2))
    weights = load_file(native / "model.safetensors")
    renamed = {}
    adapted = {k.removesuffix(".lora_A.weight") for k in adapters["vision"][0] if k.endswith(".lora_A.weight")}
    for name, t in weights.items():
        stem = name.removesuffix(".weight")
        if stem in adapted:
            renamed[f"{stem}.base_layer.weight"] = t
            continue
        name = name.replace("image_embed.img_projection_up", "image_embed.img_projection.0")
        name = name.replace("image_embed.img_projection_down", "image_embed.img_projection.2")
        name = name.replace("image_embed.global_img_feature_extensor", "image_embed.glb_GN")
        name = name.replace("image_embed.sub_img_feature_extensor", "image_embed.sub_GN")
        renamed[name] = t
    for kind in ("vision", "speech"):
        for key, t in adapters[kind][0].items():
            renamed[re.sub(r"\.(lora_[AB])\.weight$", rf".\1.{kind}.weight", key)] = t
    renamed.pop("lm_head.weight", None)  # tied
    save_file({k: v.contiguous() for k, v in renamed.items()}, hub / "model.safetensors", metadata={"format": "pt"})
    processor = json.loads((native / "processor_config.json").read_text())["image_processor"]
    (hub / "preprocessor_config.json").write_text(json.dumps(
        {"dynamic_hd": processor["dynamic_hd"], "image_processor_type": "Phi4MMImageProcessor",
         "processor_class": "Phi4MMProcessor", "audio_compression_rate": 8}, indent=2))
    tok = json.loads((native / "tokenizer_config.json").read_text())
    tok["chat_template"] = HUB_TEMPLATE
    (hub / "tokenizer_config.json").write_text(json.dumps(tok, indent=2))
    for f in ("tokenizer.json", "generation_config.json"):
        if (native / f).exists():
            shutil.copy(native / f, hub / f)
    for kind in ("vision", "speech"):
        shutil.copytree(native / f"{kind}-lora", hub / f"{kind}-lora")


def test_images() -> dict:
    frame = Image.open(MOLMO_FIXTURES / "images" / "frame_128x128.png").convert("RGB")
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:500, 0:700]
    grid = np.stack([(xx * 3) % 256, (yy * 5) % 256, ((xx + yy) * 2) % 256], -1).astype(np.uint8)
    return {
        "frame": frame,
        "wide": Image.fromarray(rng.integers(0, 256, (60, 150, 3), dtype=np.uint8)),
        "grid": Image.fromarray(grid),
        "strip": Image.fromarray(rng.integers(0, 256, (300, 1000, 3), dtype=np.uint8)),
        "square": Image.fromarray(rng.integers(0, 256, (950, 900, 3), dtype=np.uint8)),
    }


def messages(prompt: str) -> list:
    return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[text], images=[image], return_tensors="pt")
    inputs.pop("num_img_tokens", None)
    out = model(**inputs, output_hidden_states=True)
    t = {
        "image_pixel_values": inputs["image_pixel_values"][0].float().contiguous(),
        "image_sizes": inputs["image_sizes"][0].to(torch.int64).contiguous(),
        "image_attention_mask": inputs["image_attention_mask"][0].float().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).contiguous(),
        "mean": out.hidden_states[-2][0].mean(0).clone().contiguous(),
        "last": out.hidden_states[-2][0, -1].clone().contiguous(),
    }
    for i, h in enumerate(out.hidden_states):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1, repetition_penalty=1.0)
        n = inputs["input_ids"].shape[1]
        full = dict(inputs)
        full["input_ids"] = gen
        full["attention_mask"] = torch.ones_like(gen)
        out = model(**full, output_hidden_states=True)
        t["generated_ids"] = gen[0, n:].to(torch.int64).contiguous()
        for i, h in enumerate(out.hidden_states):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def main() -> None:
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    tokenizer = tiny_tokenizer()
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    model, processor = build(tokenizer)
    native = out / "native"
    model.save_pretrained(native)
    processor.save_pretrained(native)
    # transformers drops the template on reload: keep it as the checkpoint's file.
    (native / "chat_template.jinja").write_text(TEMPLATE)
    model, adapters = lora_adapters(model, native)
    hub_layout(native, out / "hub", adapters)
    cases = []
    for image_name, image in images.items():
        for prompt_name, prompt in PROMPTS.items():
            if prompt_name == "doing" and image_name not in ("frame", "grid"):
                continue
            t = reference(model, processor, image, prompt, prompt_name == "doing")
            case = f"{image_name}__{prompt_name}"
            save_file(t, refs / f"{case}.safetensors")
            cases.append({"model": "native", "image": image_name, "prompt": prompt, "case": case,
                          "generated": prompt_name == "doing"})
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
