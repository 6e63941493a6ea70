"""Tiny random-weight Llama-3.2-Vision checkpoints and their transformers reference outputs.

Usage: make_mllama.py OUT

Llama-3.2-11B-Vision-Instruct is `model_type` `mllama`
(`MllamaForConditionalGeneration`): `MllamaImageProcessorPil` tiles each image
by the optimal-canvas rule (BILINEAR, padded, rescaled, normalized with the
released OpenAI-CLIP mean and std), the tiled vision model (gated pre/post tile
and position embeddings, a class token per tile, tiles padded to a multiple of
8 tokens, a local then a gated global transformer over all tiles, chosen local
layers appended), a linear projector, and a Llama-3.1 text model (RoPE llama3)
with cross-attention layers in its stack (q/k norms, tanh gates). The
template's `<|image|>` is one ordinary id past the head's vocabulary; queries
before it see every image state and lose the cross layers' MLP. The template
writes `<|begin_of_text|>`, so the rendered text is tokenised without special
tokens, as `apply_chat_template(tokenize=True)` does. Writes, with the .venv
transformers (eager attention) and the helpers of make_llava.py:

  mllama/        as transformers 5.23 saves it (`rope_parameters`,
                 processor_config.json, chat_template.jinja): 28-px tiles of
                 7-px patches (17 tokens, padded to 24), up to 4 tiles,
                 3 local + 2 global vision layers, intermediate layers [0, 2],
                 5 text layers with cross-attention layers [1, 3], GQA.
                 Its weights carry the hub's names (`vision_model.*`,
                 `multi_modal_projector.*`, `language_model.model.*`,
                 `language_model.lm_head.*`), which transformers 5.23
                 writes back on saving.
  mllama-hub/    the same in the hub's file layout (`rope_theta`,
                 `rope_scaling`; preprocessor_config.json,
                 chat_template.json).
  mllama-module/ the same with the weights under transformers 5's module
                 paths (`model.vision_model.*`, `model.language_model.*`,
                 `lm_head.*`).
  refs/          <model>__<image>__<prompt>.safetensors: pixel_values,
                 aspect_ratio_ids, aspect_ratio_mask, cross_attention_mask,
                 input_ids, hidden_states.<i>, greedy ids and the hidden
                 states at the generated positions; cases.json.
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from transformers import (
    MllamaConfig,
    MllamaForConditionalGeneration,
    MllamaImageProcessorPil,
    MllamaProcessor,
    PreTrainedTokenizerFast,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_llava import (  # noqa: E402
    MAX_NEW_TOKENS,
    PROMPTS,
    SEED,
    messages,
    perturb,
    test_images,
    trained_tokenizer,
)

torch.set_num_threads(1)

BOS, EOS, EOT, PAD, IMAGE = "<|begin_of_text|>", "<|end_of_text|>", "<|eot_id|>", "<|finetune_right_pad_id|>", "<|image|>"
LLAMA_TOKENS = ["<unk>", BOS, EOS, EOT, PAD, "<|start_header_id|>", "<|end_header_id|>", "<|python_tag|>"]
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]

# Written for this fixture in the format of Llama-3.2-11B-Vision-Instruct's
# chat_template.json (the hub file itself could not be fetched here):
# `{{- bos_token }}`, the system turn (knowledge and today's date) only when
# the user gives one or no message holds an image, then each turn as
# `<|start_header_id|>role<|end_header_id|>\n\n` + `<|image|>` per image +
# its text untrimmed + `<|eot_id|>`, and the assistant header.
MLLAMA_TEMPLATE = (
    "{{- bos_token }}"
    "{%- if not date_string is defined %}{%- set date_string = \"26 Jul 2024\" %}{%- endif %}"
    "{%- if messages[0]['role'] == 'system' %}"
    "{%- set system_message = messages[0]['content']|trim %}{%- set messages = messages[1:] %}"
    "{%- set user_supplied_system_message = true %}"
    "{%- else %}{%- set system_message = \"\" %}{%- set user_supplied_system_message = false %}{%- endif %}"
    "{%- set image_ns = namespace(has_images=false) %}"
    "{%- for message in messages %}{%- for content in message['content'] %}"
    "{%- if content['type'] == 'image' %}{%- set image_ns.has_images = true %}{%- endif %}"
    "{%- endfor %}{%- endfor %}"
    "{%- if user_supplied_system_message or not image_ns.has_images %}"
    "{{- \"<|start_header_id|>system<|end_header_id|>\\n\\n\" }}"
    "{{- \"Cutting Knowledge Date: December 2023\\n\" }}"
    "{{- \"Today Date: \" + date_string + \"\\n\\n\" }}"
    "{{- system_message }}{{- \"<|eot_id|>\" }}"
    "{%- endif %}"
    "{%- for message in messages %}"
    "{{- '<|start_header_id|>' + message['role'] + '<|end_header_id|>\\n\\n' }}"
    "{%- if message['content'] is string %}{{- message['content'] }}"
    "{%- else %}{%- for content in message['content'] %}"
    "{%- if content['type'] == 'image' %}{{- '<|image|>' }}"
    "{%- elif content['type'] == 'text' %}{{- content['text'] }}{%- endif %}"
    "{%- endfor %}{%- endif %}"
    "{{- '<|eot_id|>' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|start_header_id|>assistant<|end_header_id|>\\n\\n' }}{%- endif %}"
)


def mllama_tokenizer():
    """A BPE vocabulary with `<|image|>` added last, so its id is the
    head's `vocab_size` (as 128256 is the released one's)."""
    base = trained_tokenizer(LLAMA_TOKENS)
    base.add_special_tokens([IMAGE])
    from tokenizers import processors

    base.post_processor = processors.TemplateProcessing(
        single=f"{BOS} $A", pair=f"{BOS} $A {BOS} $B", special_tokens=[(BOS, base.token_to_id(BOS))]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=base,
        bos_token=BOS,
        eos_token=EOT,
        pad_token=PAD,
        unk_token="<unk>",
        model_max_length=4096,
        extra_special_tokens={"image_token": IMAGE},
    )


def build(noise_seed: int):
    tok = mllama_tokenizer()
    ids = tok.convert_tokens_to_ids
    image_id = ids(IMAGE)
    assert image_id == len(tok) - 1
    vision = dict(
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=3,
        num_global_layers=2,
        attention_heads=2,
        image_size=28,
        patch_size=7,
        max_num_tiles=4,
        intermediate_layers_indices=[0, 2],
        vision_output_dim=96,
        norm_eps=1e-5,
    )
    text = dict(
        vocab_size=image_id,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=5,
        num_attention_heads=4,
        num_key_value_heads=2,
        cross_attention_layers=[1, 3],
        rms_norm_eps=1e-5,
        max_position_embeddings=4096,
        rope_parameters={
            "rope_type": "llama3",
            "rope_theta": 500000.0,
            "factor": 8.0,
            "low_freq_factor": 1.0,
            "high_freq_factor": 4.0,
            "original_max_position_embeddings": 16,
        },
        bos_token_id=ids(BOS),
        eos_token_id=[ids(EOS), ids(EOT)],
        pad_token_id=ids(PAD),
    )
    config = MllamaConfig(vision_config=vision, text_config=text, image_token_index=image_id)
    torch.manual_seed(SEED)
    model = MllamaForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
    images = MllamaImageProcessorPil(
        size={"height": 28, "width": 28}, max_image_tiles=4, image_mean=CLIP_MEAN, image_std=CLIP_STD
    )
    processor = MllamaProcessor(image_processor=images, tokenizer=tok, chat_template=MLLAMA_TEMPLATE)
    # Gates, norms and biases off their init (zeros and ones) too.
    perturb(model, noise_seed)
    with torch.no_grad():
        gates = [p for name, p in sorted(model.named_parameters()) if "gate" in name.rsplit(".", 1)[-1]]
        assert len(gates) == 2 + 1 + 2 * 2 + 2 * 2, len(gates)
        for i, p in enumerate(gates):
            p.add_(((i * 0.61) % 2.4) - 1.2)
    return model, processor


# What transformers 5.23 saves (the hub's names) -> its module paths.
MODULE_NAMES = (
    ("vision_model.", "model.vision_model."),
    ("multi_modal_projector.", "model.multi_modal_projector."),
    ("language_model.model.", "model.language_model."),
    ("language_model.lm_head.", "lm_head."),
)


def write_hub(src: Path, dst: Path) -> None:
    """`src` in the hub's file layout: the rope keys beside the text config,
    the image processor in preprocessor_config.json, the template in
    chat_template.json."""
    dst.mkdir(parents=True, exist_ok=True)
    config = json.loads((src / "config.json").read_text())
    text = config["text_config"]
    rope = text.pop("rope_parameters")
    text["rope_theta"] = rope.pop("rope_theta")
    text["rope_scaling"] = rope
    (dst / "config.json").write_text(json.dumps(config, indent=2))
    processor = json.loads((src / "processor_config.json").read_text())
    pre = dict(processor.pop("image_processor"))
    pre["image_processor_type"] = "MllamaImageProcessor"
    (dst / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    (dst / "chat_template.json").write_text(json.dumps({"chat_template": MLLAMA_TEMPLATE}, indent=2))
    for f in ("tokenizer.json", "tokenizer_config.json", "generation_config.json", "model.safetensors"):
        if (src / f).exists():
            (dst / f).write_bytes((src / f).read_bytes())


def write_module(src: Path, dst: Path) -> None:
    """`src` with its weights under transformers 5's module paths."""
    shutil.copytree(src, dst)
    weights = load_file(src / "model.safetensors")
    renamed = {}
    for k, v in weights.items():
        for saved, module in MODULE_NAMES:
            if k.startswith(saved):
                k = module + k[len(saved):]
                break
        else:
            raise AssertionError(f"unexpected weight {k}")
        renamed[k] = v.contiguous()
    save_file(renamed, dst / "model.safetensors", metadata={"format": "pt"})


def images() -> dict:
    """make_llava's frames plus a 1-tile and a 2-tile one: frame (2x2 =
    the maximum), wide (1x3), tall (3x1), strip (1x2), tiny (1x1)."""
    out = test_images()
    rng = np.random.default_rng(23)
    out["strip"] = Image.fromarray(rng.integers(0, 256, (20, 50, 3), dtype=np.uint8))
    out["tiny"] = Image.fromarray(rng.integers(0, 256, (24, 20, 3), dtype=np.uint8))
    return {k: out[k] for k in ("frame", "wide", "tall", "strip", "tiny")}


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    text = processor.apply_chat_template(messages(prompt), add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[text], images=[[image]], return_tensors="pt", add_special_tokens=False)
    bos = processor.tokenizer.bos_token_id
    assert inputs["input_ids"][0, 0] == bos and (inputs["input_ids"][0] == bos).sum() == 1
    out = model(**inputs, output_hidden_states=True)
    assert len(out.hidden_states) == model.config.text_config.num_hidden_layers + 1
    t = {
        "pixel_values": inputs["pixel_values"][0, 0].float().clone().contiguous(),
        "aspect_ratio_ids": inputs["aspect_ratio_ids"][0].to(torch.int64).clone().contiguous(),
        "aspect_ratio_mask": inputs["aspect_ratio_mask"][0, 0].to(torch.int64).clone().contiguous(),
        "cross_attention_mask": inputs["cross_attention_mask"][0, :, 0].to(torch.int64).clone().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).clone().contiguous(),
    }
    for i, h in enumerate(out.hidden_states):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1)
        n = inputs["input_ids"].shape[1]
        new = gen[0, n:]
        full = dict(inputs)
        full["input_ids"] = gen
        full["attention_mask"] = torch.ones_like(gen)
        mask = inputs["cross_attention_mask"]
        full["cross_attention_mask"] = torch.cat([mask, mask[:, -1:].expand(-1, len(new), -1, -1)], 1)
        out = model(**full, output_hidden_states=True)
        t["generated_ids"] = new.to(torch.int64).clone().contiguous()
        for i, h in enumerate(out.hidden_states):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def main() -> None:
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    pictures = images()
    for name, image in pictures.items():
        image.save(out / f"{name}.png")
    cases = []
    kind = "mllama"
    model, processor = build(SEED + 70)
    model.save_pretrained(out / kind)
    processor.save_pretrained(out / kind)
    write_hub(out / kind, out / f"{kind}-hub")
    write_module(out / kind, out / f"{kind}-module")
    for image_name, image in pictures.items():
        for prompt_name, prompt in PROMPTS.items():
            want_generation = prompt_name == "doing"
            t = reference(model, processor, image, prompt, want_generation)
            case = f"{kind}__{image_name}__{prompt_name}"
            save_file(t, refs / f"{case}.safetensors")
            cases.append({"model": kind, "image": image_name, "prompt": prompt, "case": case, "generated": want_generation})
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
