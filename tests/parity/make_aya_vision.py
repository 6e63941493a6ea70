"""Tiny random-weight Aya-Vision checkpoints and their transformers reference outputs.

Usage: make_aya_vision.py OUT

Aya-Vision (CohereLabs/aya-vision-8b) is `model_type` `aya_vision`: a SigLIP
vision tower, the pixel-shuffle projector (shuffle by `downsample_factor`,
LayerNorm, linear_1, SwiGLU, linear_2) and a `cohere2` decoder (LayerNorm
without bias, parallel attention + MLP, interleaved RoPE on the
sliding-window layers only, global layers without positions, logit scale,
tied embeddings). Images are tiled by `GotOcr2ImageProcessorPil`
(`crop_to_patches`: the tile grid closest to the image's aspect, then a
thumbnail). Writes, with the .venv transformers (eager attention) and the
helpers of make_llava.py:

  aya_vision/      AyaVisionForConditionalGeneration as transformers 5 names
                   its modules (`model.vision_tower.*`,
                   `model.language_model.*`; no `lm_head`, it is tied),
                   processor_config.json, chat_template.jinja. Downsample 2,
                   `sliding_window_pattern` 2 with a window shorter than
                   every prompt, GQA.
  aya_vision-hub/  the same in the hub layout (`vision_tower.vision_model.*`,
                   `language_model.model.*`, preprocessor_config.json +
                   processor_config.json, chat_template.json, `rope_theta`)
  aya_vision-saved/ hub files with the weight names transformers 5.23 writes
                   (`vision_tower.*`, `language_model.model.*`)
  aya_vision-ds3/  downsample 3, explicit `layer_types` (full first),
                   attention biases, no GQA, more tiles allowed
  refs/            <model>__<image>__<prompt>.safetensors: pixel_values
                   ([tiles, 3, s, s]), input_ids, hidden_states.<i>, greedy
                   ids and the hidden states at the generated positions;
                   cases.json lists them.
"""

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file
from transformers import (
    AyaVisionConfig,
    AyaVisionForConditionalGeneration,
    AyaVisionProcessor,
    GotOcr2ImageProcessorPil,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_llava import (  # noqa: E402
    MAX_NEW_TOKENS,
    PROMPTS,
    SEED,
    SPECIAL_TOKENS,
    messages,
    perturb,
    rename_weights,
    test_images,
    tokenizer_for,
    trained_tokenizer,
    write_hub_layout,
)

COHERE_TOKENS = [
    "<BOS_TOKEN>",
    "<|START_OF_TURN_TOKEN|>",
    "<|END_OF_TURN_TOKEN|>",
    "<|USER_TOKEN|>",
    "<|CHATBOT_TOKEN|>",
    "<|START_OF_IMG|>",
    "<|END_OF_IMG|>",
    "<|IMG_PATCH|>",
    "<|IMG_LINE_BREAK|>",
    "TILE",
    "TILE_GLOBAL",
]

# The Cohere turn format of aya-vision-8b's template: BOS, the user turn's
# parts in order (an image is the processor's `<image>`, expanded as text),
# then the chatbot turn.
AYA_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{% if message['role'] == 'user' %}{{ '<|START_OF_TURN_TOKEN|><|USER_TOKEN|>' }}"
    "{% elif message['role'] == 'assistant' %}{{ '<|START_OF_TURN_TOKEN|><|CHATBOT_TOKEN|>' }}"
    "{% else %}{{ '<|START_OF_TURN_TOKEN|><|SYSTEM_TOKEN|>' }}{% endif %}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for item in message['content'] %}{% if item['type'] == 'image' %}{{ '<image>' }}"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}{% endfor %}{% endif %}"
    "{{ '<|END_OF_TURN_TOKEN|>' }}{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|START_OF_TURN_TOKEN|><|CHATBOT_TOKEN|>' }}{% endif %}"
)

VARIANTS = {
    # (downsample, vision image_size, patch, text extras, processor extras)
    "aya_vision": dict(
        downsample=2,
        image_size=42,
        patch=7,
        text=dict(num_key_value_heads=2, sliding_window=12, sliding_window_pattern=2, attention_bias=False),
        max_patches=4,
    ),
    "aya_vision-ds3": dict(
        downsample=3,
        image_size=42,
        patch=7,
        text=dict(
            num_key_value_heads=4,
            sliding_window=20,
            layer_types=["full_attention", "sliding_attention", "sliding_attention", "full_attention"],
            attention_bias=True,
        ),
        max_patches=6,
    ),
}


def build(kind: str, noise_seed: int):
    v = VARIANTS[kind]
    tok = tokenizer_for(trained_tokenizer(SPECIAL_TOKENS + COHERE_TOKENS), None, "<|END_OF_TURN_TOKEN|>", "<unk>")
    tok.bos_token = "<BOS_TOKEN>"
    vision = dict(
        model_type="siglip_vision_model",
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=3,
        num_attention_heads=2,
        image_size=v["image_size"],
        patch_size=v["patch"],
        hidden_act="gelu_pytorch_tanh",
        layer_norm_eps=1e-6,
        vision_use_head=False,
    )
    text = dict(
        model_type="cohere2",
        vocab_size=len(tok) + 5,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=4,
        num_attention_heads=4,
        layer_norm_eps=1e-5,
        logit_scale=0.5,
        max_position_embeddings=4096,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
        bos_token_id=tok.convert_tokens_to_ids("<BOS_TOKEN>"),
        eos_token_id=tok.eos_token_id,
        pad_token_id=tok.convert_tokens_to_ids("<unk>"),
        **v["text"],
    )
    config = AyaVisionConfig(
        vision_config=vision,
        text_config=text,
        downsample_factor=v["downsample"],
        adapter_layer_norm_eps=1e-5,
        image_token_index=tok.convert_tokens_to_ids("<|IMG_PATCH|>"),
        vision_feature_layer=-1,
        vision_feature_select_strategy="full",
    )
    config.alignment_intermediate_size = 80
    torch.manual_seed(SEED)
    model = AyaVisionForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
    images = GotOcr2ImageProcessorPil(
        size={"height": v["image_size"], "width": v["image_size"]},
        crop_to_patches=True,
        min_patches=1,
        max_patches=v["max_patches"],
        image_mean=[0.5, 0.45, 0.4],
        image_std=[0.25, 0.3, 0.27],
    )
    processor = AyaVisionProcessor(
        image_processor=images,
        tokenizer=tok,
        patch_size=v["patch"],
        img_size=v["image_size"],
        downsample_factor=v["downsample"],
        chat_template=AYA_TEMPLATE,
    )
    perturb(model, noise_seed)
    model.tie_weights()
    return model, processor


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[text], images=[image], return_tensors="pt")
    inputs.pop("num_patches", None)
    out = model(**inputs, output_hidden_states=True)
    t = {
        "pixel_values": inputs["pixel_values"].float().clone().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).clone().contiguous(),
    }
    for i, h in enumerate(out.hidden_states):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1, repetition_penalty=1.0)
        n = inputs["input_ids"].shape[1]
        new = gen[0, n:]
        assert model.config.image_token_id not in new.tolist(), "the answer has an image token: pick another seed"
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
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    cases = []
    for i, kind in enumerate(VARIANTS):
        model, processor = build(kind, SEED + 20 + i)
        model.save_pretrained(out / kind)
        processor.save_pretrained(out / kind)
        if kind == "aya_vision":
            write_hub_layout(out / kind, out / f"{kind}-hub", AYA_TEMPLATE)
            write_hub_layout(out / kind, out / f"{kind}-saved", AYA_TEMPLATE)
            (out / f"{kind}-saved" / "model.safetensors").write_bytes((out / kind / "model.safetensors").read_bytes())
        rename_weights(out / kind, "module")
        for image_name, image in images.items():
            for prompt_name, prompt in PROMPTS.items():
                want_generation = prompt_name == "doing"
                t = reference(model, processor, image, prompt, want_generation)
                case = f"{kind}__{image_name}__{prompt_name}"
                save_file(t, refs / f"{case}.safetensors")
                cases.append({"model": kind, "image": image_name, "prompt": prompt, "case": case, "generated": want_generation})
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
