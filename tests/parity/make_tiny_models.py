"""Build tiny random-weight vision(-language) models in the real on-disk formats.

Usage: make_tiny_models.py DIR

Writes one folder per model under DIR, each made with `save_pretrained` by
transformers itself (config.json, model.safetensors, preprocessor_config.json
and, for models with a text tower, the tokenizer files), so the Rust loaders
read exactly what they would read from a hub checkpoint:

  clip/            CLIPModel (vision + text towers, quick_gelu)
  clip_vision/     CLIPVisionModel holding the vision tower of clip/
  siglip/          SiglipModel (vision + text towers, gelu_pytorch_tanh)
  siglip_vision/   SiglipVisionModel holding the vision tower of siglip/
  dinov2/          Dinov2Model, pretrained grid 5x5 run on a 4x4 grid, so the
                   bicubic position-embedding interpolation is exercised
  dinov2_swiglu/   Dinov2Model with the SwiGLU MLP and no qkv bias, run on its
                   pretrained grid (no interpolation), saved in shards

Every parameter gets seeded random noise on top of transformers' init, so
LayerNorm weights, biases and layer scales are not the identity (a swapped
weight/bias or a skipped layer scale would otherwise go unnoticed).

No hub access is needed: the tokenizers are trained here on a small corpus.
"""

import json
import sys
from pathlib import Path

import torch
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import (
    BitImageProcessorPil,
    CLIPConfig,
    CLIPImageProcessorPil,
    CLIPModel,
    CLIPTokenizer,
    CLIPVisionModel,
    Dinov2Config,
    Dinov2Model,
    PreTrainedTokenizerFast,
    SiglipConfig,
    SiglipImageProcessorPil,
    SiglipModel,
    SiglipVisionModel,
)

SEED = 1234
TEXT_MAX_POSITIONS = 16

CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "Focus on the robot arm and the door handle.",
    "The robot arm is opening the window.",
    "The robot arm is closing the drawer.",
    "A robot pushes the puck to the goal.",
    "pick and place the block, then press the button from the top",
    "insert the peg into the hole on the side",
    "reach the red target with the gripper",
    "What is the robot doing? It is opening the door.",
]


def perturb(model: torch.nn.Module, seed: int) -> None:
    """Add seeded noise to every parameter, in place."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(model.named_parameters()):
            p.add_(torch.randn(p.shape, generator=gen) * 0.1)


def clip_tokenizer() -> CLIPTokenizer:
    """A CLIP byte-level BPE: the 256 byte symbols, the same with `</w>`, then
    merges learned on CORPUS, then the two special tokens, as in OpenAI's vocab."""
    byte_symbols = list(pre_tokenizers.ByteLevel.alphabet())
    byte_symbols.sort()
    normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()]
    )
    pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(
                Regex(
                    r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
                ),
                behavior="removed",
                invert=True,
            ),
            pre_tokenizers.ByteLevel(add_prefix_space=False),
        ]
    )
    trainer_tok = Tokenizer(models.BPE(continuing_subword_prefix="", end_of_word_suffix="</w>"))
    trainer_tok.normalizer = normalizer
    trainer_tok.pre_tokenizer = pre_tokenizer
    trainer = trainers.BpeTrainer(
        vocab_size=700,
        min_frequency=2,
        end_of_word_suffix="</w>",
        initial_alphabet=byte_symbols,
        show_progress=False,
    )
    trainer_tok.train_from_iterator(CORPUS, trainer)
    learned = json.loads(trainer_tok.to_str())["model"]["merges"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in learned]

    vocab_list = byte_symbols + [s + "</w>" for s in byte_symbols]
    seen = set(vocab_list)
    kept_merges = []
    for a, b in merges:
        # Only merges whose parts are already in the vocab (the trainer may
        # learn merges of `</w>` symbols that our fixed base alphabet has).
        if a in seen and b in seen and a + b not in seen:
            vocab_list.append(a + b)
            seen.add(a + b)
            kept_merges.append((a, b))
    vocab_list += ["<|startoftext|>", "<|endoftext|>"]
    vocab = {tok: i for i, tok in enumerate(vocab_list)}
    return CLIPTokenizer(vocab=vocab, merges=kept_merges, model_max_length=TEXT_MAX_POSITIONS)


def siglip_tokenizer() -> PreTrainedTokenizerFast:
    """A SentencePiece-style Unigram tokenizer with SigLIP's special tokens
    (<pad>=0, </s>=1 used as EOS and padding, <unk>=2) and an EOS appended."""
    tok = Tokenizer(models.Unigram())
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    trainer = trainers.UnigramTrainer(
        vocab_size=150,
        special_tokens=["<pad>", "</s>", "<unk>"],
        unk_token="<unk>",
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    eos_id = tok.token_to_id("</s>")
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", eos_id)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="</s>",
        pad_token="</s>",
        unk_token="<unk>",
        model_max_length=TEXT_MAX_POSITIONS,
    )


def make_clip(out: Path) -> None:
    tokenizer = clip_tokenizer()
    config = CLIPConfig(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
            max_position_embeddings=TEXT_MAX_POSITIONS,
            hidden_act="quick_gelu",
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
            pad_token_id=tokenizer.pad_token_id,
        ),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=3,
            num_attention_heads=4,
            image_size=32,
            patch_size=8,
            hidden_act="quick_gelu",
        ),
        projection_dim=16,
    )
    torch.manual_seed(SEED)
    model = CLIPModel(config).eval()
    perturb(model, SEED)
    # Shortest edge 30 with a 32x32 crop: the crop pads, as HF's center_crop does.
    processor = CLIPImageProcessorPil(size={"shortest_edge": 30}, crop_size={"height": 32, "width": 32})
    model.save_pretrained(out / "clip")
    processor.save_pretrained(out / "clip")
    tokenizer.save_pretrained(out / "clip")

    vision = CLIPVisionModel(config.vision_config).eval()
    vision.load_state_dict(model.vision_model.state_dict())
    vision.save_pretrained(out / "clip_vision")
    processor.save_pretrained(out / "clip_vision")


def make_siglip(out: Path) -> None:
    tokenizer = siglip_tokenizer()
    config = SiglipConfig(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
            max_position_embeddings=TEXT_MAX_POSITIONS,
            pad_token_id=tokenizer.pad_token_id,
            bos_token_id=None,
            eos_token_id=tokenizer.eos_token_id,
        ),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=24,
            patch_size=8,
        ),
    )
    torch.manual_seed(SEED + 1)
    model = SiglipModel(config).eval()
    perturb(model, SEED + 1)
    processor = SiglipImageProcessorPil(size={"height": 24, "width": 24})
    model.save_pretrained(out / "siglip")
    processor.save_pretrained(out / "siglip")
    tokenizer.save_pretrained(out / "siglip")

    vision = SiglipVisionModel(config.vision_config).eval()
    vision.load_state_dict(model.vision_model.state_dict())
    vision.save_pretrained(out / "siglip_vision")
    processor.save_pretrained(out / "siglip_vision")


def make_dinov2(out: Path, name: str, seed: int, max_shard_size: str = "50GB", **overrides) -> None:
    config = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=3,
        num_attention_heads=4,
        mlp_ratio=4,
        patch_size=8,
        layerscale_value=0.5,
        **overrides,
    )
    torch.manual_seed(seed)
    model = Dinov2Model(config).eval()
    perturb(model, seed)
    crop = 32
    processor = BitImageProcessorPil(
        size={"shortest_edge": 36},
        crop_size={"height": crop, "width": crop},
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
    )
    model.save_pretrained(out / name, max_shard_size=max_shard_size)
    processor.save_pretrained(out / name)


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} DIR")
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    make_clip(out)
    make_siglip(out)
    # Pretrained grid 40/8 = 5x5, preprocessed images 32/8 = 4x4: interpolated.
    make_dinov2(out, "dinov2", SEED + 2, image_size=40)
    # Saved in shards (model.safetensors.index.json), as large checkpoints are.
    make_dinov2(
        out, "dinov2_swiglu", SEED + 3, max_shard_size="80KB", image_size=32, use_swiglu_ffn=True, qkv_bias=False
    )


if __name__ == "__main__":
    main()
