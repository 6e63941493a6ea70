"""Tiny random-weight LLaVA-family checkpoints and their transformers reference outputs.

Usage: make_llava.py OUT

Writes, with the .venv transformers (PIL image processors, eager attention):

  llava_next-mistral/      LlavaNextForConditionalGeneration (CLIP vision +
                           Mistral with an explicit head_dim and a sliding
                           window shorter than the prompts), as transformers 5
                           as transformers 5 names its modules (`model.vision_tower.*`,
                           `model.language_model.*`, `lm_head.*`, processor_config.json,
                           chat_template.jinja)
  llava_next-mistral-hub/  the same in the hub layout (`vision_tower.vision_model.*`,
                           `language_model.model.*`, `language_model.lm_head`,
                           preprocessor_config.json, chat_template.json,
                           `rope_theta` in text_config)
  llava_next-llama/        CLIP + Llama with llama3 rope scaling, q/k/v/o and MLP
                           biases and the BOS both in the template and added by
                           the tokenizer (E5-V's Llama-3 format), tied embeddings
  llava_next-llama-hub/    the same in the hub layout
  llava_onevision/         LlavaOnevisionForConditionalGeneration (SigLIP with
                           an image size that is no multiple of the patch +
                           Qwen2), anyres_max_2 so that big tile grids are
                           downsampled bilinearly
  llava_onevision-hub/     the same in the hub layout
  llava_onevision-saved/   hub files with the weight names transformers 5.23
                           writes (`vision_tower.*`, `language_model.model.*`)
  refs/                    <model>__<image>__<prompt>.safetensors: pixel_values
                           ([tiles, 3, s, s]), image_sizes, input_ids,
                           hidden_states.<i> (every entry), greedy ids and the
                           hidden states at the generated positions; cases.json
                           lists them.

Images cover both unpad branches (wider and taller than the chosen grid),
square and non-square, one tile and several. Every parameter gets seeded noise,
so no norm weight is 1 and no bias 0. No hub access is needed: the tokenizer
is trained here.
"""

import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import (
    LlavaNextConfig,
    LlavaNextForConditionalGeneration,
    LlavaNextImageProcessorPil,
    LlavaNextProcessor,
    LlavaOnevisionConfig,
    LlavaOnevisionForConditionalGeneration,
    LlavaOnevisionImageProcessorPil,
    LlavaOnevisionProcessor,
    PreTrainedTokenizerFast,
)

SEED = 1357
ROOT = Path(__file__).resolve().parents[2]
# The Molmo fixtures (`make setup` unpacks tests/fixtures/molmo.tar.xz).
MOLMO_FIXTURES = Path(os.environ.get("PROMPTLAM_MOLMO_FIXTURES", ROOT / ".deps" / "fixtures" / "molmo"))
MAX_NEW_TOKENS = 5

SPECIAL_TOKENS = [
    "<unk>",
    "<s>",
    "</s>",
    "<image>",
    "<video>",
    "[INST]",
    "[/INST]",
    "<|begin_of_text|>",
    "<|start_header_id|>",
    "<|end_header_id|>",
    "<|eot_id|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|endoftext|>",
]

# llava-hf/llava-v1.6-mistral-7b-hf's chat_template.json.
MISTRAL_TEMPLATE = (
    "{% for message in messages %}{% if message['role'] == 'system' %}"
    "{{ '<<SYS>>\\n' + message['content'][0]['text'] + '\\n<</SYS>>\\n\\n' }}"
    "{% elif message['role'] == 'user' %}{{ '[INST] ' }}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'image') %}{{ '<image>\\n' }}{% endfor %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}{{ content['text'] }}{% endfor %}"
    "{{' [/INST]' }}{% elif message['role'] == 'assistant' %}{{ ' ' + message['content'][0]['text'] + '</s> '}}"
    "{% else %}{{ raise_exception('Only user and assistant roles are supported!') }}{% endif %}{% endfor %}"
)

# A Llama-3 (E5-V / llama3-llava-next) format: bos_token in the template.
LLAMA3_TEMPLATE = (
    "{% for message in messages %}{% if loop.index0 == 0 %}{{ bos_token }}{% endif %}"
    "{{ '<|start_header_id|>' + message['role'] + '<|end_header_id|>\\n\\n' }}"
    "{% for content in message['content'] %}{% if content['type'] == 'image' %}{{ '<image>\\n' }}"
    "{% elif content['type'] == 'text' %}{{ content['text'] | trim }}{% endif %}{% endfor %}{{ '<|eot_id|>' }}"
    "{% endfor %}{% if add_generation_prompt %}{{ '<|start_header_id|>assistant<|end_header_id|>\\n\\n' }}{% endif %}"
)

# llava-hf/llava-onevision-qwen2-7b-ov-hf's template (images, then text).
ONEVISION_TEMPLATE = (
    "{% for message in messages %}{{'<|im_start|>' + message['role'] + ' '}}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'image') %}{{ '<image>' }}{% endfor %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'video') %}{{ '<video>' }}{% endfor %}"
    "{% for content in message['content'] | selectattr('type', 'equalto', 'text') %}{{ '\\n' + content['text'] }}{% endfor %}"
    "{{'<|im_end|>\\n'}}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}"
)

CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "The robot arm is opening the window.",
    "What is the robot doing? It is opening the door.",
    "user assistant system",
    "pick and place the block, then press the button from the top",
]

PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing?",
}


def perturb(model: torch.nn.Module, seed: int) -> None:
    """Seeded noise on every parameter, so no norm is 1 and no bias 0."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(model.named_parameters()):
            p.add_(torch.randn(p.shape, generator=gen) * 0.1)


def trained_tokenizer(special_tokens: list[str] = SPECIAL_TOKENS) -> Tokenizer:
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=380,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=special_tokens,
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    return tok


def tokenizer_for(base: Tokenizer, bos: str | None, eos: str, pad: str) -> PreTrainedTokenizerFast:
    """`base` with a post-processor that adds `bos` (as Llama/Mistral
    tokenizers do), or none (Qwen2)."""
    tok = Tokenizer.from_str(base.to_str())
    if bos is not None:
        bos_id = tok.token_to_id(bos)
        tok.post_processor = processors.TemplateProcessing(
            single=f"{bos} $A", pair=f"{bos} $A {bos} $B", special_tokens=[(bos, bos_id)]
        )
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=bos,
        eos_token=eos,
        pad_token=pad,
        unk_token="<unk>",
        model_max_length=4096,
    )


def clip_vision(image_size: int) -> dict:
    return dict(
        model_type="clip_vision_model",
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=3,
        num_attention_heads=2,
        image_size=image_size,
        patch_size=7,
        hidden_act="quick_gelu",
        layer_norm_eps=1e-5,
        projection_dim=16,
    )


def build(kind: str, base: Tokenizer):
    if kind == "llava_next-mistral":
        tok = tokenizer_for(base, "<s>", "</s>", "<unk>")
        text = dict(
            model_type="mistral",
            vocab_size=len(tok) + 5,
            hidden_size=64,
            intermediate_size=96,
            num_hidden_layers=3,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=8,
            sliding_window=40,
            rms_norm_eps=1e-5,
            max_position_embeddings=4096,
            rope_parameters={"rope_type": "default", "rope_theta": 1000000.0},
            bos_token_id=tok.bos_token_id,
            eos_token_id=tok.eos_token_id,
        )
        pinpoints = [[28, 56], [56, 28], [56, 56], [84, 28], [28, 84]]
        config = LlavaNextConfig(
            vision_config=clip_vision(28),
            text_config=text,
            image_grid_pinpoints=pinpoints,
            image_token_index=tok.convert_tokens_to_ids("<image>"),
            projector_hidden_act="gelu",
            vision_feature_layer=-2,
            vision_feature_select_strategy="default",
            tie_word_embeddings=False,
        )
        template = MISTRAL_TEMPLATE
    elif kind == "llava_next-llama":
        tok = tokenizer_for(base, "<|begin_of_text|>", "<|eot_id|>", "<|endoftext|>")
        text = dict(
            model_type="llama",
            vocab_size=len(tok) + 3,
            hidden_size=64,
            intermediate_size=80,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=1,
            head_dim=24,
            attention_bias=True,
            mlp_bias=True,
            rms_norm_eps=1e-5,
            max_position_embeddings=4096,
            rope_parameters={
                "rope_type": "llama3",
                "rope_theta": 500000.0,
                "factor": 8.0,
                "low_freq_factor": 1.0,
                "high_freq_factor": 4.0,
                "original_max_position_embeddings": 64,
            },
            bos_token_id=tok.bos_token_id,
            eos_token_id=tok.eos_token_id,
            tie_word_embeddings=True,
        )
        pinpoints = [[35, 70], [70, 35], [70, 70], [105, 35], [35, 105]]
        config = LlavaNextConfig(
            vision_config=clip_vision(35),
            text_config=text,
            image_grid_pinpoints=pinpoints,
            image_token_index=tok.convert_tokens_to_ids("<image>"),
            projector_hidden_act="gelu",
            vision_feature_layer=-1,
            vision_feature_select_strategy="default",
            multimodal_projector_bias=False,
            tie_word_embeddings=True,
        )
        template = LLAMA3_TEMPLATE
    else:
        tok = tokenizer_for(base, None, "<|im_end|>", "<|endoftext|>")
        text = dict(
            model_type="qwen2",
            vocab_size=len(tok) + 9,
            hidden_size=64,
            intermediate_size=96,
            num_hidden_layers=3,
            num_attention_heads=4,
            num_key_value_heads=2,
            rms_norm_eps=1e-6,
            max_position_embeddings=4096,
            rope_parameters={"rope_type": "default", "rope_theta": 1000000.0},
            bos_token_id=None,
            eos_token_id=tok.eos_token_id,
        )
        pinpoints = [[h, w] for h in (30, 60, 90) for w in (30, 60, 90)]
        config = LlavaOnevisionConfig(
            vision_config=dict(
                model_type="siglip_vision_model",
                hidden_size=32,
                intermediate_size=48,
                num_hidden_layers=2,
                num_attention_heads=2,
                image_size=30,
                patch_size=7,
                vision_use_head=False,
                layer_norm_eps=1e-6,
            ),
            text_config=text,
            image_grid_pinpoints=pinpoints,
            image_token_index=tok.convert_tokens_to_ids("<image>"),
            video_token_index=tok.convert_tokens_to_ids("<video>"),
            projector_hidden_act="gelu",
            vision_feature_layer=-1,
            vision_feature_select_strategy="full",
            vision_aspect_ratio="anyres_max_2",
            tie_word_embeddings=False,
        )
        template = ONEVISION_TEMPLATE
    torch.manual_seed(SEED)
    if kind.startswith("llava_next"):
        model = LlavaNextForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
        side = config.vision_config.image_size
        images = LlavaNextImageProcessorPil(
            size={"shortest_edge": side},
            crop_size={"height": side, "width": side},
            image_grid_pinpoints=pinpoints,
            image_mean=[0.5, 0.45, 0.4],
            image_std=[0.25, 0.3, 0.27],
        )
        processor = LlavaNextProcessor(
            image_processor=images,
            tokenizer=tok,
            patch_size=config.vision_config.patch_size,
            vision_feature_select_strategy=config.vision_feature_select_strategy,
            num_additional_image_tokens=1,
            chat_template=template,
        )
    else:
        from transformers import LlavaOnevisionVideoProcessor

        model = LlavaOnevisionForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
        side = config.vision_config.image_size
        images = LlavaOnevisionImageProcessorPil(
            size={"height": side, "width": side},
            image_grid_pinpoints=pinpoints,
            image_mean=[0.5, 0.5, 0.5],
            image_std=[0.5, 0.5, 0.5],
        )
        grid = side // config.vision_config.patch_size
        processor = LlavaOnevisionProcessor(
            image_processor=images,
            tokenizer=tok,
            video_processor=LlavaOnevisionVideoProcessor(),
            num_image_tokens=grid * grid,
            vision_feature_select_strategy="full",
            vision_aspect_ratio="anyres_max_2",
            chat_template=template,
        )
    perturb(model, SEED + len(kind))
    if config.tie_word_embeddings:
        model.tie_weights()
    return model, processor, template


def renamed(name: str, layout: str) -> str:
    """A weight name as transformers 5.23 saves it (`vision_tower.*`,
    `language_model.model.*`, `language_model.lm_head.*`) in the hub layout
    (`vision_tower.vision_model.*`) or as the module paths of transformers 5
    (`model.vision_tower.*`, `model.language_model.*`, `lm_head.*`)."""
    table = {
        "hub": (("vision_tower.", "vision_tower.vision_model."),),
        "module": (
            ("vision_tower.", "model.vision_tower."),
            ("multi_modal_projector.", "model.multi_modal_projector."),
            ("language_model.model.", "model.language_model."),
            ("language_model.lm_head.", "lm_head."),
            ("image_newline", "model.image_newline"),
        ),
    }[layout]
    for saved, new in table:
        if name.startswith(saved):
            return new + name[len(saved) :]
    return name


def rename_weights(folder: Path, layout: str) -> None:
    weights = load_file(folder / "model.safetensors")
    save_file({renamed(k, layout): v.contiguous() for k, v in weights.items()}, folder / "model.safetensors", metadata={"format": "pt"})


def write_hub_layout(src: Path, dst: Path, template: str, rename: bool = True) -> None:
    """`src` (as transformers 5.23 saves it) in the hub's file layout; with
    `rename`, CLIP/SigLIP towers get the hub's `vision_tower.vision_model.*`."""
    dst.mkdir(parents=True, exist_ok=True)
    config = json.loads((src / "config.json").read_text())
    text = config["text_config"]
    rope = text.pop("rope_parameters")
    text["rope_theta"] = rope.pop("rope_theta")
    if rope.get("rope_type") not in (None, "default"):
        rope["type"] = rope.pop("rope_type")
        text["rope_scaling"] = rope
    vision = config["vision_config"]
    if "rope_parameters" in vision:
        vision["rope_theta"] = vision.pop("rope_parameters")["rope_theta"]
    (dst / "config.json").write_text(json.dumps(config, indent=2))
    processor = json.loads((src / "processor_config.json").read_text())
    pre = dict(processor.pop("image_processor"))
    pre["image_processor_type"] = pre.get("image_processor_type", "").removesuffix("Pil")
    (dst / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    # The processor's own keys (patch size, image tokens, ...) stay in
    # processor_config.json, as the hub keeps them.
    (dst / "processor_config.json").write_text(json.dumps(processor, indent=2))
    (dst / "chat_template.json").write_text(json.dumps({"chat_template": template}, indent=2))
    for f in ("tokenizer.json", "tokenizer_config.json", "generation_config.json"):
        if (src / f).exists():
            (dst / f).write_bytes((src / f).read_bytes())
    (dst / "model.safetensors").write_bytes((src / "model.safetensors").read_bytes())
    if rename:
        rename_weights(dst, "hub")


def test_images() -> dict:
    """Square and non-square frames: wider than their grid (first unpad
    branch), taller (second), one tile and several."""
    frame = Image.open(MOLMO_FIXTURES / "images" / "frame_128x128.png").convert("RGB")
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:45, 0:31]
    small = np.stack([(xx * 8) % 256, (yy * 5) % 256, ((xx * yy) * 3) % 256], -1).astype(np.uint8)
    wide = rng.integers(0, 256, (60, 150, 3), dtype=np.uint8)
    tall = rng.integers(0, 256, (130, 50, 3), dtype=np.uint8)
    big = np.asarray(Image.open(MOLMO_FIXTURES / "images" / "synth_320x240.png").convert("RGB"))
    return {
        "frame": frame,
        "small": Image.fromarray(small),
        "wide": Image.fromarray(wide),
        "tall": Image.fromarray(tall),
        "big": Image.fromarray(big),
    }


def messages(prompt: str) -> list:
    return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[text], images=[image], return_tensors="pt")
    inputs.pop("batch_num_images", None)
    out = model(**inputs, output_hidden_states=True)
    # One item's tiles `[tiles, 3, s, s]`; Pixtral's one image stays `[1, 3, H, W]`.
    pixels = inputs["pixel_values"]
    pixels = pixels[0] if pixels.dim() == 5 else pixels
    t = {
        "pixel_values": pixels.float().clone().contiguous(),
        "image_sizes": inputs["image_sizes"][0].to(torch.int64).clone().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).clone().contiguous(),
    }
    for i, h in enumerate(out.hidden_states):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1, repetition_penalty=1.0)
        n = inputs["input_ids"].shape[1]
        new = gen[0, n:]
        full = dict(inputs)
        full["input_ids"] = gen
        full["attention_mask"] = torch.ones_like(gen)
        out = model(**full, output_hidden_states=True)
        t["generated_ids"] = new.to(torch.int64).clone().contiguous()
        for i, h in enumerate(out.hidden_states):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def main() -> None:
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    base = trained_tokenizer()
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    cases = []
    for kind in ("llava_next-mistral", "llava_next-llama", "llava_onevision"):
        model, processor, template = build(kind, base)
        model.save_pretrained(out / kind)
        processor.save_pretrained(out / kind)
        write_hub_layout(out / kind, out / f"{kind}-hub", template)
        if kind == "llava_onevision":
            write_hub_layout(out / kind, out / f"{kind}-saved", template)
            (out / f"{kind}-saved" / "model.safetensors").write_bytes((out / kind / "model.safetensors").read_bytes())
        rename_weights(out / kind, "module")
        for image_name, image in images.items():
            for prompt_name, prompt in PROMPTS.items():
                want_generation = prompt_name == "doing"
                t = reference(model, processor, image, prompt, want_generation)
                case = f"{kind}__{image_name}__{prompt_name}"
                save_file(t, refs / f"{case}.safetensors")
                cases.append({"model": kind, "image": image_name, "prompt": prompt, "case": case,
                              "generated": want_generation})
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
