"""Tiny random-weight Qwen-VL checkpoints and their transformers reference outputs.

Usage: make_qwen_vl.py OUT

Writes, with the .venv transformers (PIL image processor, eager attention):

  qwen2_vl/         Qwen2VLForConditionalGeneration as transformers 5 saves it
                    (nested text/vision config, processor_config.json,
                    chat_template.jinja), with the weight names of
                    transformers >= 4.52 (`model.language_model.*`,
                    `model.visual.*`)
  qwen2_vl-hub/     the same weights in the hub layout (flat config.json with
                    rope_scaling.type = mrope, preprocessor_config.json,
                    chat_template.json, `model.layers.*` / `visual.*` names)
  qwen2_5_vl/       Qwen2_5_VLForConditionalGeneration, transformers 5 layout,
                    with a chat template of its own (a post-trained checkpoint)
  qwen2_5_vl-hub/   the same in the hub layout
  lora/             a PEFT LoRA adapter on qwen2_vl/ (adapter_config.json +
                    adapter_model.safetensors), as VLM2Vec-V2 ships on Qwen2-VL-2B
  tokenizer-real/   the real Qwen2 vocabulary (the Molmo fixtures') with the
                    Qwen2-VL special tokens and the Qwen2-VL chat template
  refs/             <model>__<image>__<prompt>.safetensors: pixel_values,
                    image_grid_thw, input_ids, hidden_states.<i> (every entry),
                    mean/last of entry -2, greedy ids and the hidden states at
                    the generated positions (generated.<i>); cases.json lists
                    them; tokenizer-real.json holds real-vocabulary ids.

The tiny configs exercise GQA, unequal `mrope_section`, Qwen2.5's windowed
and full vision blocks with several (partial) windows, non-square images
upscaled to `min_pixels` and downscaled to `max_pixels`. Every parameter gets
seeded noise, so no norm weight is 1 and no bias 0. No hub access is needed:
the tokenizer is trained here.
"""

import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    PreTrainedTokenizerFast,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
    Qwen2VLImageProcessorPil,
    Qwen2VLProcessor,
    Qwen2VLVideoProcessor,
)

from make_tiny_models import perturb  # seeded noise on every parameter

SEED = 4321
ROOT = Path(__file__).resolve().parents[2]
# The Molmo fixtures (`make setup` unpacks tests/fixtures/molmo.tar.xz).
MOLMO_FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps" / "fixtures" / "molmo"))
MAX_NEW_TOKENS = 6

# Qwen2-VL's added tokens and their ids in the real vocabulary.
SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
REAL_FIRST_SPECIAL_ID = 151643

# The chat template Qwen2-VL checkpoints ship (chat_template.json).
QWEN2_VL_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}"
    "Picture {{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}"
    "Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

# A post-trained checkpoint's own template (Cosmos-Reason1 / MiMo-VL style:
# its own system prompt, the text before the image, a reasoning preamble).
OWN_TEMPLATE = (
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a robot-watching assistant. Answer briefly.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% for content in message['content'] %}"
    "{% if content['type'] == 'text' %}{{ content['text'] | trim }}\n{% endif %}{% endfor %}"
    "{% for content in message['content'] %}{% if content['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% endif %}{% endfor %}<|im_end|>\n"
    "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n<think>\n{% endif %}"
)

CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "Focus on the robot arm and the door handle.",
    "The robot arm is opening the window.",
    "What is the robot doing? It is opening the door.",
    "You are a helpful assistant.",
    "You are a robot-watching assistant. Answer briefly.",
    "system user assistant think",
    "pick and place the block, then press the button from the top",
]

PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing?",
}

# The paper's prompts, for the real-vocabulary check.
PAPER_PROMPTS = [
    "Do not describe background features. Focus on the robot arm and the door handle.",
    "What is the robot doing? The robot is opening the drawer.",
    "Point to the robotic arm gripper.",
    "Describe the image.",
]


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    """A Qwen2-style byte-level BPE trained on CORPUS, then the special tokens."""
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(
                Regex(r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""),
                behavior="isolated",
            ),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=SPECIAL_TOKENS,
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        unk_token=None,
        model_max_length=32768,
    )


def special_ids(tokenizer) -> dict:
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    return dict(
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )


def text_config(tokenizer, mrope_section, **extra) -> dict:
    return dict(
        vocab_size=len(tokenizer) + 7,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        rms_norm_eps=1e-6,
        max_position_embeddings=4096,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": mrope_section},
        bos_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
        eos_token_id=tokenizer.convert_tokens_to_ids("<|im_end|>"),
        pad_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
        **extra,
    )


def image_processor() -> Qwen2VLImageProcessorPil:
    # At least 4x4 merged tokens, at most 6x6: small frames are upscaled,
    # large ones downscaled.
    return Qwen2VLImageProcessorPil(
        size={"shortest_edge": 28 * 28 * 4, "longest_edge": 28 * 28 * 30},
        image_mean=[0.5, 0.45, 0.4],
        image_std=[0.25, 0.3, 0.27],
    )


def build(kind: str, tokenizer):
    if kind == "qwen2_vl":
        config = Qwen2VLConfig(
            text_config=text_config(tokenizer, [2, 3, 3]),
            vision_config=dict(
                depth=2,
                embed_dim=32,
                hidden_size=64,
                num_heads=2,
                mlp_ratio=2,
                hidden_act="quick_gelu",
                patch_size=14,
                spatial_merge_size=2,
                temporal_patch_size=2,
            ),
            tie_word_embeddings=False,
            **special_ids(tokenizer),
        )
        model_class, processor_class, template = Qwen2VLForConditionalGeneration, Qwen2VLProcessor, QWEN2_VL_TEMPLATE
    else:
        config = Qwen2_5_VLConfig(
            text_config=text_config(tokenizer, [4, 2, 2]),
            vision_config=dict(
                depth=4,
                hidden_size=32,
                intermediate_size=48,
                out_hidden_size=64,
                num_heads=2,
                hidden_act="silu",
                patch_size=14,
                spatial_merge_size=2,
                temporal_patch_size=2,
                window_size=56,
                fullatt_block_indexes=[1, 3],
            ),
            tie_word_embeddings=True,
            **special_ids(tokenizer),
        )
        model_class, processor_class, template = Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor, OWN_TEMPLATE
    torch.manual_seed(SEED)
    model = model_class._from_config(config, attn_implementation="eager").eval()
    perturb(model, SEED + len(kind))
    if config.tie_word_embeddings:
        model.tie_weights()
    processor = processor_class(
        image_processor=image_processor(), tokenizer=tokenizer, video_processor=Qwen2VLVideoProcessor(), chat_template=template
    )
    return model, processor


def module_name(name: str) -> str:
    """A hub weight name as the module path of transformers >= 4.52
    (`model.language_model.*`, `model.visual.*`), which checkpoints saved by
    those versions carry."""
    if name.startswith("visual."):
        return "model." + name
    if name.startswith("model."):
        return "model.language_model." + name[len("model.") :]
    return name


def rename_weights(folder: Path) -> None:
    weights = load_file(folder / "model.safetensors")
    save_file({module_name(k): v.contiguous() for k, v in weights.items()}, folder / "model.safetensors", metadata={"format": "pt"})


def write_hub_layout(src: Path, dst: Path, template: str) -> None:
    """The layout of the hub checkpoints: flat config, preprocessor_config.json,
    chat_template.json and the old weight names."""
    dst.mkdir(parents=True, exist_ok=True)
    config = json.loads((src / "config.json").read_text())
    text = config.pop("text_config")
    rope = dict(text.pop("rope_parameters"))
    flat = {k: v for k, v in config.items()}
    for k, v in text.items():
        if k not in ("model_type", "dtype"):
            flat.setdefault(k, v)
    flat["rope_theta"] = rope.pop("rope_theta")
    flat["rope_scaling"] = {"type": "mrope", "mrope_section": rope["mrope_section"]}
    flat["vision_config"].pop("rope_parameters", None)
    (dst / "config.json").write_text(json.dumps(flat, indent=2))
    processor = json.loads((src / "processor_config.json").read_text())["image_processor"]
    pre = {
        "min_pixels": processor["size"]["shortest_edge"],
        "max_pixels": processor["size"]["longest_edge"],
        "patch_size": processor["patch_size"],
        "temporal_patch_size": processor["temporal_patch_size"],
        "merge_size": processor["merge_size"],
        "image_mean": processor["image_mean"],
        "image_std": processor["image_std"],
        "image_processor_type": "Qwen2VLImageProcessor",
        "processor_class": "Qwen2VLProcessor",
    }
    (dst / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    (dst / "chat_template.json").write_text(json.dumps({"chat_template": template}, indent=2))
    for f in ("tokenizer.json", "tokenizer_config.json", "generation_config.json"):
        if (src / f).exists():
            (dst / f).write_bytes((src / f).read_bytes())
    (dst / "model.safetensors").write_bytes((src / "model.safetensors").read_bytes())


def test_images() -> dict:
    """Non-square inputs: the MetaWorld frame, a small image upscaled to
    min_pixels, a wide one and a large one downscaled to max_pixels."""
    frame = Image.open(MOLMO_FIXTURES / "images" / "frame_128x128.png").convert("RGB")
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:45, 0:31]
    small = np.stack([(xx * 8) % 256, (yy * 5) % 256, ((xx * yy) * 3) % 256], -1).astype(np.uint8)
    wide = rng.integers(0, 256, (60, 150, 3), dtype=np.uint8)
    big = np.asarray(Image.open(MOLMO_FIXTURES / "images" / "synth_320x240.png").convert("RGB"))
    return {
        "frame": frame,
        "small": Image.fromarray(small),
        "wide": Image.fromarray(wide),
        "big": Image.fromarray(big),
    }


def messages(prompt: str) -> list:
    return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[text], images=[image], return_tensors="pt")
    out = model(**inputs, output_hidden_states=True)
    hs = out.hidden_states
    t = {
        "pixel_values": inputs["pixel_values"].float().clone().contiguous(),
        "image_grid_thw": inputs["image_grid_thw"].to(torch.int64).clone().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).clone().contiguous(),
        "mean": hs[-2][0].mean(0).clone().contiguous(),
        "last": hs[-2][0, -1].clone().contiguous(),
    }
    for i, h in enumerate(hs):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1, repetition_penalty=1.0)
        new = gen[0, inputs["input_ids"].shape[1] :]
        full = dict(inputs)
        full["input_ids"] = gen
        full["attention_mask"] = torch.ones_like(gen)
        full["mm_token_type_ids"] = torch.cat(
            [inputs["mm_token_type_ids"], torch.zeros((1, new.shape[0]), dtype=inputs["mm_token_type_ids"].dtype)], 1
        )
        out = model(**full, output_hidden_states=True)
        n = inputs["input_ids"].shape[1]
        t["generated_ids"] = new.to(torch.int64).clone().contiguous()
        for i, h in enumerate(out.hidden_states):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def real_tokenizer(out: Path) -> dict:
    """The real Qwen2 vocabulary with Qwen2-VL's special tokens at their ids."""
    spec = json.loads((MOLMO_FIXTURES / "tokenizer-real" / "tokenizer.json").read_text())
    kept = [a for a in spec["added_tokens"] if a["id"] < REAL_FIRST_SPECIAL_ID]
    for i, content in enumerate(SPECIAL_TOKENS):
        kept.append(
            {"id": REAL_FIRST_SPECIAL_ID + i, "content": content, "single_word": False, "lstrip": False,
             "rstrip": False, "normalized": False, "special": True}
        )
    spec["added_tokens"] = kept
    tok = PreTrainedTokenizerFast(
        tokenizer_object=Tokenizer.from_str(json.dumps(spec)),
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
    )
    processor = Qwen2VLProcessor(
        image_processor=image_processor(), tokenizer=tok, video_processor=Qwen2VLVideoProcessor(), chat_template=QWEN2_VL_TEMPLATE
    )
    processor.save_pretrained(out)
    frame = test_images()["frame"]
    cases = []
    for prompt in PAPER_PROMPTS:
        text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
        ids = processor(text=[text], images=[frame], return_tensors="pt")["input_ids"][0].tolist()
        cases.append({"prompt": prompt, "text": text, "ids": ids})
    return {"image": "frame", "cases": cases}


def main() -> None:
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    tokenizer = tiny_tokenizer()
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    cases = []
    for kind in ("qwen2_vl", "qwen2_5_vl"):
        model, processor = build(kind, tokenizer)
        model.save_pretrained(out / kind)
        processor.save_pretrained(out / kind)
        template = QWEN2_VL_TEMPLATE if kind == "qwen2_vl" else OWN_TEMPLATE
        write_hub_layout(out / kind, out / f"{kind}-hub", template)
        rename_weights(out / kind)
        for image_name, image in images.items():
            for prompt_name, prompt in PROMPTS.items():
                want_generation = prompt_name == "doing"
                t = reference(model, processor, image, prompt, want_generation)
                case = f"{kind}__{image_name}__{prompt_name}"
                save_file(t, refs / f"{case}.safetensors")
                cases.append({"model": kind, "image": image_name, "prompt": prompt, "case": case,
                              "generated": want_generation})
        if kind == "qwen2_vl":
            lora_cases = make_lora(model, processor, out, images)
            cases.extend(lora_cases)
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))
    (refs / "tokenizer-real.json").write_text(json.dumps(real_tokenizer(out / "tokenizer-real"), indent=1))


def make_lora(model, processor, out: Path, images: dict) -> list:
    """A PEFT LoRA adapter on the language model's attention and MLP and the
    vision blocks' qkv, with non-zero B, and the outputs of the adapted model."""
    from peft import LoraConfig, get_peft_model

    config = LoraConfig(
        r=4,
        lora_alpha=12,
        lora_dropout=0.0,
        target_modules=["q_proj", "v_proj", "o_proj", "down_proj", "qkv"],
        init_lora_weights=False,
    )
    torch.manual_seed(SEED + 1)
    peft_model = get_peft_model(model, config).eval()
    peft_model.save_pretrained(out / "lora")
    adapter_config = json.loads((out / "lora" / "adapter_config.json").read_text())
    adapter_config["base_model_name_or_path"] = "../qwen2_vl"
    (out / "lora" / "adapter_config.json").write_text(json.dumps(adapter_config, indent=2))
    cases = []
    for image_name in ("frame", "wide"):
        t = reference(peft_model, processor, images[image_name], PROMPTS["focus"], False)
        case = f"lora__{image_name}__focus"
        save_file(t, out / "refs" / f"{case}.safetensors")
        cases.append({"model": "lora", "image": image_name, "prompt": PROMPTS["focus"], "case": case, "generated": False})
    return cases


if __name__ == "__main__":
    main()
