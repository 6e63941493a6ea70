"""A tiny random-weight Pixtral checkpoint and its transformers reference outputs.

Usage: make_pixtral.py OUT

Pixtral (mistral-community/pixtral-12b) is `model_type` `llava`: a `pixtral`
vision encoder (2-D RoPE, RMSNorm, gated MLP, images at their own size), the
LLaVA projector and a `mistral` decoder. Writes, with the .venv transformers
(PIL image processor, eager attention) and the helpers of make_llava.py:

  pixtral/        LlavaForConditionalGeneration, as transformers 5 names its
                  modules (`model.vision_tower.*`, `model.language_model.*`,
                  `lm_head.*`, processor_config.json, chat_template.jinja)
  pixtral-hub/    the same in the hub layout (`vision_tower.*`,
                  `language_model.model.*`, `language_model.lm_head.*` — also
                  what transformers 5.23 saves —, preprocessor_config.json and
                  the processor's keys in processor_config.json,
                  chat_template.json, `rope_theta` in both sub-configs)
  refs/           <model>__<image>__<prompt>.safetensors as make_llava.py
                  writes them (pixel_values `[1, 3, H, W]`, image_sizes the
                  resized `(H, W)`); cases.json lists them.

The vision features are two of the encoder's layers concatenated, the
decoder has no sliding window (as pixtral-12b) and GQA with an explicit
head_dim. The images (square, wider, taller, smaller than `longest_edge`)
give several patch rows of different lengths, so every prompt has
`[IMG_BREAK]`s and one `[IMG_END]`.
"""

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file
from transformers import (
    LlavaConfig,
    LlavaForConditionalGeneration,
    PixtralImageProcessorPil,
    PixtralProcessor,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_llava import (  # noqa: E402
    MAX_NEW_TOKENS,
    PROMPTS,
    SEED,
    SPECIAL_TOKENS,
    perturb,
    reference,
    rename_weights,
    test_images,
    tokenizer_for,
    trained_tokenizer,
    write_hub_layout,
)

IMAGE_TOKENS = ["[IMG]", "[IMG_BREAK]", "[IMG_END]"]

# The [INST] format of pixtral-12b's template: BOS, then each user turn's
# text and [IMG] parts in their order inside [INST]...[/INST].
PIXTRAL_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{% if message['role'] == 'user' %}{{ '[INST]' }}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for chunk in message['content'] %}"
    "{% if chunk['type'] == 'text' %}{{ chunk['text'] }}"
    "{% elif chunk['type'] == 'image' %}{{ '[IMG]' }}"
    "{% else %}{{ raise_exception('Unrecognized content type!') }}{% endif %}"
    "{% endfor %}{% endif %}{{ '[/INST]' }}"
    "{% elif message['role'] == 'assistant' %}{{ message['content'][0]['text'] + eos_token }}"
    "{% else %}{{ raise_exception('Only user and assistant roles are supported!') }}{% endif %}"
    "{% endfor %}"
)


def build(noise_seed: int = SEED + 8):
    """The model and processor; `noise_seed` is one whose greedy answers
    emit no `[IMG]` (the reference's full forward over prompt + answer
    would count it as an image placeholder)."""
    tok = tokenizer_for(trained_tokenizer(SPECIAL_TOKENS + IMAGE_TOKENS), "<s>", "</s>", "<unk>")
    vision = dict(
        model_type="pixtral",
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=3,
        num_attention_heads=2,
        image_size=48,
        patch_size=8,
        hidden_act="silu",
        rope_parameters={"rope_type": "axial", "rope_theta": 500.0},
    )
    text = dict(
        model_type="mistral",
        vocab_size=len(tok) + 5,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        sliding_window=None,
        rms_norm_eps=1e-5,
        max_position_embeddings=4096,
        rope_parameters={"rope_type": "default", "rope_theta": 1000000000.0},
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    config = LlavaConfig(
        vision_config=vision,
        text_config=text,
        image_token_index=tok.convert_tokens_to_ids("[IMG]"),
        projector_hidden_act="gelu",
        vision_feature_layer=[-1, 1],
        vision_feature_select_strategy="full",
        tie_word_embeddings=False,
    )
    torch.manual_seed(SEED)
    model = LlavaForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
    images = PixtralImageProcessorPil(
        size={"longest_edge": vision["image_size"]},
        patch_size={"height": 8, "width": 8},
        image_mean=[0.5, 0.45, 0.4],
        image_std=[0.25, 0.3, 0.27],
    )
    processor = PixtralProcessor(
        image_processor=images,
        tokenizer=tok,
        patch_size=vision["patch_size"],
        chat_template=PIXTRAL_TEMPLATE,
    )
    perturb(model, noise_seed)
    return model, processor


def main() -> None:
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    kind = "pixtral"
    model, processor = build()
    model.save_pretrained(out / kind)
    processor.save_pretrained(out / kind)
    # transformers 5.23 saves the hub's weight names; the module paths are
    # the other layout.
    write_hub_layout(out / kind, out / f"{kind}-hub", PIXTRAL_TEMPLATE, rename=False)
    rename_weights(out / kind, "module")
    cases = []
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
