"""Tiny random-weight T5 encoders and their transformers hidden states.

Usage: make_t5.py OUT

Writes, with the .venv transformers (eager attention):

  t5/        T5EncoderModel, feed_forward_proj "relu", 8 relative-position
             buckets up to distance 12 (the prompts reach the log buckets)
  t5_gated/  T5ForConditionalGeneration (encoder, decoder, `shared`),
             "gated-gelu", d_kv * num_heads != d_model
  mt5/       MT5EncoderModel with mt5's defaults for what is not given
             (gated-gelu), "gated-silu" overriding nothing else
  refs/<model>__<k>.safetensors, per model and prompt k, from one batch of
             all PROMPTS (padding=True, as the server pads):
      input_ids, attention_mask  [1, L] int64
      hidden_states.<i>          [1, L, D] every entry of hidden_states
  refs/cases.json  the case list
  frame.png  an image, which a text-only model must refuse

Every parameter gets seeded noise (make_tiny_models.perturb), so no norm
weight is 1. The tokenizer (SentencePiece-style Unigram with <pad>=0,
</s>=1, <unk>=2 and </s> appended) is trained here; no hub access.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import (
    AutoTokenizer,
    MT5Config,
    MT5EncoderModel,
    PreTrainedTokenizerFast,
    T5Config,
    T5EncoderModel,
    T5ForConditionalGeneration,
)

from make_tiny_models import CORPUS, perturb

SEED = 5151
MAX_LENGTH = 48

PROMPTS = [
    "open the drawer",
    "Focus on the robot arm and the drawer handle, then push the puck to the goal.",
    "pick and place",
    "insert the peg into the hole on the side",
]


def t5_tokenizer() -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.Unigram())
    tok.normalizer = normalizers.NFKC()
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    trainer = trainers.UnigramTrainer(
        vocab_size=120, special_tokens=["<pad>", "</s>", "<unk>"], unk_token="<unk>", show_progress=False
    )
    tok.train_from_iterator(CORPUS + PROMPTS, trainer)
    eos_id = tok.token_to_id("</s>")
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", eos_id)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="</s>", pad_token="<pad>", unk_token="<unk>", model_max_length=MAX_LENGTH
    )


def save(model: torch.nn.Module, tokenizer, out: Path, seed: int) -> None:
    perturb(model, seed)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} OUT")
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    tokenizer = t5_tokenizer()
    common = dict(vocab_size=len(tokenizer), pad_token_id=0, eos_token_id=1, decoder_start_token_id=0)

    torch.manual_seed(SEED)
    relu = T5Config(
        d_model=32,
        d_kv=8,
        d_ff=40,
        num_layers=3,
        num_heads=4,
        relative_attention_num_buckets=8,
        relative_attention_max_distance=12,
        feed_forward_proj="relu",
        **common,
    )
    save(T5EncoderModel(relu).eval(), tokenizer, out / "t5", SEED)

    torch.manual_seed(SEED + 1)
    gated = T5Config(
        d_model=32,
        d_kv=6,
        d_ff=36,
        num_layers=2,
        num_decoder_layers=1,
        num_heads=4,
        feed_forward_proj="gated-gelu",
        layer_norm_epsilon=1e-5,
        **common,
    )
    save(T5ForConditionalGeneration(gated).eval(), tokenizer, out / "t5_gated", SEED + 1)

    torch.manual_seed(SEED + 2)
    mt5 = MT5Config(d_model=24, d_kv=8, d_ff=30, num_layers=2, num_heads=3, feed_forward_proj="gated-silu", **common)
    save(MT5EncoderModel(mt5).eval(), tokenizer, out / "mt5", SEED + 2)

    Image.fromarray(np.full((8, 8, 3), 128, dtype=np.uint8)).save(out / "frame.png")

    refs = out / "refs"
    refs.mkdir(exist_ok=True)
    cases = []
    for name in ["t5", "t5_gated", "mt5"]:
        model_dir = out / name
        tok = AutoTokenizer.from_pretrained(model_dir)
        encoder_class = MT5EncoderModel if name == "mt5" else T5EncoderModel
        encoder = encoder_class.from_pretrained(model_dir, attn_implementation="eager").eval()
        enc = tok(PROMPTS, padding=True, return_tensors="pt")
        with torch.no_grad():
            hidden = encoder(
                input_ids=enc["input_ids"], attention_mask=enc["attention_mask"], output_hidden_states=True
            ).hidden_states
        if len(hidden) != encoder.config.num_layers + 1:
            sys.exit(f"{name}: {len(hidden)} hidden states for {encoder.config.num_layers} layers")
        for k, prompt in enumerate(PROMPTS):
            tensors = {
                "input_ids": enc["input_ids"][k : k + 1].numpy().astype(np.int64),
                "attention_mask": enc["attention_mask"][k : k + 1].numpy().astype(np.int64),
            }
            for i, h in enumerate(hidden):
                tensors[f"hidden_states.{i}"] = h[k : k + 1].float().contiguous().numpy()
            case = f"{name}__{k}"
            save_file(tensors, refs / f"{case}.safetensors")
            cases.append({"model": name, "image": "", "prompt": prompt, "case": case, "generated": False})
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": 0, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
