"""Tiny random-weight InstructBLIP checkpoints and their transformers reference outputs.

Usage: make_instructblip.py OUT

InstructBLIP (Salesforce/instructblip-vicuna-7b) is `model_type` `instructblip`
(`InstructBlipForConditionalGeneration`): the EVA/BLIP vision tower (patch conv
with bias, class token, learned positions, pre-norm layers with one fused `qkv`
whose bias is stored whole, `projection`, `post_layernorm` over every token);
the Q-Former (BERT-style post-norm layers over the learned `query_tokens` and
the instruction's tokens from its own WordPiece tokenizer, the queries
cross-attending to the image every `cross_attention_frequency` layers, separate
feed-forwards for queries and text); `language_projection`; a Llama decoder
whose `num_query_tokens` image tokens, put by the processor before the BOS,
take the projected query outputs. No chat template: the prompt is the
instruction as written, to both tokenizers. Images go through
`BlipImageProcessorPil` (resize to the square, BICUBIC unless set; rescale;
normalize). Writes, with the .venv transformers (eager attention) and the
helpers of make_llava.py:

  instructblip/      as transformers 5.23 saves it (processor_config.json with
                     the image processor and num_query_tokens, tokenizer files,
                     qformer_tokenizer/): cross-attention every 2nd of 3
                     Q-Former layers, 6 queries, q/k/v biases on the fused
                     qkv, GQA, an untied head, `<image>` among the
                     tokenizer's special tokens.
  instructblip-hub/  the same in the hub's file layout (preprocessor_config.json
                     + processor_config.json, `rope_theta` in text_config, the
                     Q-Former's `position_ids` buffer that transformers 4 saved);
                     its weight names are the same module paths (the class has
                     no conversion map).
  instructblip-f1/   cross-attention in every layer, no qkv bias, 4 queries, an
                     image size that is no multiple of the patch, BILINEAR and
                     its own mean/std, tanh GELU in the tower and gelu_new in
                     the Q-Former, a tied head with attention and MLP biases;
                     its tokenizer has no image token, which the processor adds.
  refs/              <model>__<image>__<prompt>.safetensors: pixel_values
                     ([1, 3, s, s]), qformer_input_ids, input_ids,
                     hidden_states.<i>, greedy ids and the hidden states at the
                     generated positions; cases.json.
"""

import json
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import (
    BertTokenizer,
    BlipImageProcessorPil,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    InstructBlipProcessor,
    PreTrainedTokenizerFast,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_llava import (  # noqa: E402
    CORPUS,
    MAX_NEW_TOKENS,
    SEED,
    SPECIAL_TOKENS,
    perturb,
    test_images,
    tokenizer_for,
    trained_tokenizer,
)

# The second has words the WordPiece vocabulary lacks (pieces or [UNK]),
# capitals the BERT normaliser lowers and punctuation it splits.
PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing near the Zebra-STRIPED window?",
}

BERT_SPECIALS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]

VARIANTS = {
    "instructblip": dict(
        vision=dict(image_size=28, patch_size=7, qkv_bias=True, hidden_act="gelu", layer_norm_eps=1e-6),
        qformer=dict(num_hidden_layers=3, cross_attention_frequency=2, hidden_act="gelu", layer_norm_eps=1e-12),
        queries=6,
        text=dict(num_key_value_heads=2, tie_word_embeddings=False),
        images=dict(),
        image_token_in_vocab=True,
    ),
    "instructblip-f1": dict(
        vision=dict(image_size=30, patch_size=7, qkv_bias=False, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-5),
        qformer=dict(num_hidden_layers=2, cross_attention_frequency=1, hidden_act="gelu_new", layer_norm_eps=1e-6),
        queries=4,
        text=dict(num_key_value_heads=4, attention_bias=True, mlp_bias=True, tie_word_embeddings=True),
        images=dict(resample=2, image_mean=[0.5, 0.45, 0.4], image_std=[0.25, 0.3, 0.27]),
        image_token_in_vocab=False,
    ),
}


def qformer_tokenizer() -> BertTokenizer:
    """A bert-base-uncased-style WordPiece tokenizer trained here, with the
    `[DEC]` BOS the checkpoint's adds and its left truncation side."""
    tok = Tokenizer(models.WordPiece(unk_token="[UNK]"))
    tok.normalizer = normalizers.BertNormalizer(lowercase=True)
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    trainer = trainers.WordPieceTrainer(vocab_size=150, special_tokens=BERT_SPECIALS, show_progress=False)
    tok.train_from_iterator(CORPUS, trainer)
    bert = BertTokenizer(vocab=tok.get_vocab(), truncation_side="left")
    bert.add_special_tokens({"bos_token": "[DEC]"})
    return bert


def lm_tokenizer(with_image_token: bool) -> PreTrainedTokenizerFast:
    """A byte-level BPE with a BOS post-processor (Vicuna's adds its BOS),
    with `<image>` among its special tokens or without it, which the
    processor then adds. (A tokenizer naming an `image_token` of its own
    makes transformers 5.23's InstructBlipProcessor fail: it reads
    `.content` of that string.)"""
    specials = [t for t in SPECIAL_TOKENS if with_image_token or t != "<image>"] + ["[PAD]"]
    base = tokenizer_for(trained_tokenizer(specials), "<s>", "</s>", "[PAD]")
    return PreTrainedTokenizerFast(
        tokenizer_object=base.backend_tokenizer,
        bos_token="<s>",
        eos_token="</s>",
        pad_token="[PAD]",
        unk_token="<unk>",
        model_max_length=4096,
    )


def build(kind: str, noise_seed: int):
    v = VARIANTS[kind]
    tok = lm_tokenizer(v["image_token_in_vocab"])
    qtok = qformer_tokenizer()
    side = v["vision"]["image_size"]
    images = BlipImageProcessorPil(size={"height": side, "width": side}, **v["images"])
    processor = InstructBlipProcessor(
        image_processor=images, tokenizer=tok, qformer_tokenizer=qtok, num_query_tokens=v["queries"]
    )
    # The processor adds `<image>` where the tokenizer has none.
    tok = processor.tokenizer
    image_id = tok.convert_tokens_to_ids(processor.image_token.content)
    vision = dict(
        model_type="instructblip_vision_model",
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=2,
        num_attention_heads=2,
        **v["vision"],
    )
    qformer = dict(
        model_type="instructblip_qformer",
        vocab_size=len(qtok) + 3,
        hidden_size=48,
        num_attention_heads=4,
        intermediate_size=40,
        max_position_embeddings=64,
        **v["qformer"],
    )
    text = dict(
        model_type="llama",
        vocab_size=len(tok) + 5,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=4,
        num_attention_heads=4,
        rms_norm_eps=1e-5,
        max_position_embeddings=4096,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
        bos_token_id=tok.convert_tokens_to_ids("<s>"),
        eos_token_id=tok.convert_tokens_to_ids("</s>"),
        pad_token_id=tok.convert_tokens_to_ids("[PAD]"),
        **v["text"],
    )
    config = InstructBlipConfig(
        vision_config=vision, qformer_config=qformer, text_config=text, num_query_tokens=v["queries"],
        image_token_index=image_id,
    )
    torch.manual_seed(SEED)
    model = InstructBlipForConditionalGeneration._from_config(config, attn_implementation="eager").eval()
    perturb(model, noise_seed)
    model.tie_weights()
    lm = model.language_model
    tied = lm.lm_head.weight.data_ptr() == lm.model.embed_tokens.weight.data_ptr()
    assert tied == v["text"]["tie_word_embeddings"], f"{kind}: lm_head tied {tied}"
    # The fused qkv's bias is one parameter: its k part is noise too.
    if v["vision"]["qkv_bias"]:
        assert model.vision_model.encoder.layers[0].self_attn.qkv.bias.abs().min() > 0
    return model, processor


def write_hub(src: Path, dst: Path) -> None:
    """`src` in the hub's layout: `rope_theta` beside the text config, the
    image processor in preprocessor_config.json, the Q-Former's position ids
    among the weights (a persistent buffer in transformers 4)."""
    dst.mkdir(parents=True, exist_ok=True)
    config = json.loads((src / "config.json").read_text())
    text = config["text_config"]
    text["rope_theta"] = text.pop("rope_parameters")["rope_theta"]
    (dst / "config.json").write_text(json.dumps(config, indent=2))
    processor = json.loads((src / "processor_config.json").read_text())
    pre = dict(processor.pop("image_processor"))
    pre["image_processor_type"] = "BlipImageProcessor"
    pre["processor_class"] = "InstructBlipProcessor"
    (dst / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    (dst / "processor_config.json").write_text(json.dumps(processor, indent=2))
    for f in ("tokenizer.json", "tokenizer_config.json", "generation_config.json"):
        if (src / f).exists():
            (dst / f).write_bytes((src / f).read_bytes())
    shutil.copytree(src / "qformer_tokenizer", dst / "qformer_tokenizer")
    weights = load_file(src / "model.safetensors")
    positions = config["qformer_config"]["max_position_embeddings"]
    weights["qformer.embeddings.position_ids"] = torch.arange(positions)[None]
    save_file(weights, dst / "model.safetensors", metadata={"format": "pt"})


@torch.no_grad()
def reference(model, processor, image, prompt: str, want_generation: bool) -> dict:
    inputs = processor(images=[image], text=[prompt], return_tensors="pt")
    out = model(**inputs, output_hidden_states=True)
    states = out.language_model_outputs.hidden_states
    t = {
        "pixel_values": inputs["pixel_values"].float().clone().contiguous(),
        "qformer_input_ids": inputs["qformer_input_ids"][0].to(torch.int64).clone().contiguous(),
        "input_ids": inputs["input_ids"][0].to(torch.int64).clone().contiguous(),
    }
    for i, h in enumerate(states):
        t[f"hidden_states.{i}"] = h[0].clone().contiguous()
    if want_generation:
        gen = model.generate(**inputs, max_new_tokens=MAX_NEW_TOKENS, do_sample=False, num_beams=1)
        n = inputs["input_ids"].shape[1]
        assert torch.equal(gen[0, :n], inputs["input_ids"][0]), "generate returns the prompt first"
        new = gen[0, n:]
        assert model.config.image_token_id not in new.tolist(), "the answer has an image token: pick another seed"
        full = dict(inputs)
        full["input_ids"] = gen
        full["attention_mask"] = torch.ones_like(gen)
        out = model(**full, output_hidden_states=True)
        t["generated_ids"] = new.to(torch.int64).clone().contiguous()
        for i, h in enumerate(out.language_model_outputs.hidden_states):
            t[f"generated.{i}"] = h[0, n:].clone().contiguous()
    return t


def main() -> None:
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    cases = []
    for i, kind in enumerate(VARIANTS):
        model, processor = build(kind, SEED + 70 + i)
        model.save_pretrained(out / kind)
        processor.save_pretrained(out / kind)
        if kind == "instructblip":
            write_hub(out / kind, out / f"{kind}-hub")
        for image_name, image in images.items():
            for prompt_name, prompt in PROMPTS.items():
                want_generation = prompt_name == "doing"
                t = reference(model, processor, image, prompt, want_generation)
                case = f"{kind}__{image_name}__{prompt_name}"
                save_file(t, refs / f"{case}.safetensors")
                cases.append(
                    {"model": kind, "image": image_name, "prompt": prompt, "case": case, "generated": want_generation}
                )
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
