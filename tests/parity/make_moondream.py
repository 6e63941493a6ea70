"""A tiny random-weight Moondream-2 checkpoint and the reference outputs of
Moondream's own PyTorch code (github.com/vikhyat/moondream, `moondream/torch/`).

Usage: make_moondream.py MOONDREAM_SRC OUT

MOONDREAM_SRC is a folder holding the fetched `moondream/` package (e.g.
`git archive 44146f1 moondream | tar -x -C MOONDREAM_SRC`); it is run, never
copied. Writes, on CPU in float32:

  moondream/   the checkpoint in the hub's layout for its `HfMoondream`
               wrapper: config.json (`model_type` `moondream1`, the
               `MoondreamConfig` dict under `config`), model.safetensors with
               `HfMoondream`'s state-dict names (`model.vision.*`,
               `model.text.*`, `model.region.*`), tokenizer.json.
  refs/        crops__<image>.safetensors: the processor's uint8 crops
               (global first) and the tiling; normalise.safetensors: the
               crops' normalisation of each byte; prefix__<image>.safetensors:
               every hidden state of the BOS + image positions, which see
               only each other and so do not depend on the prompt (checked
               here); <case>.safetensors: input_ids, every hidden state of
               the prompt's positions after the image, greedy ids and the
               hidden states at the generated positions; cases.json.

The code exposes no `hidden_states`: they are defined as transformers does
(the embeddings, every block's output, the last one after the final norm
`post_ln`), taken by running the code's own `attn`/`mlp`/`layer_norm` block
by block, and checked against its `text_decoder` and its greedy answer.

Shims (the fetched files are not edited):
  - `Tokenizer.from_pretrained("moondream/starmie-v1")` (a hub download):
    the local tokenizer trained here.
  - `prepare_crops` casts the crops to bfloat16: the same steps in float32.
  - `HfMoondream`/`HfConfig` (transformers' PreTrainedModel, which resets
    `config` to `{}`): a plain module holding `MoondreamModel` as `model`,
    so the state-dict names are `HfMoondream`'s.
  - pyvips is not installed: the code's own PIL (LANCZOS) fallback resizes.
Weights are seeded normals rounded to bfloat16 values (as the released
checkpoint's are), stored as float32; prefix states are stored with their
mantissas rounded to 16 bits (relative error <= 2^-17), for the fixture's
size.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

torch.set_num_threads(1)

SEED = 2468
MAX_NEW_TOKENS = 5
PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing?",
}
CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "The robot arm is opening the window.",
    "What is the robot doing? It is opening the door.",
    "query caption detect point",
    "pick and place the block, then press the button from the top",
]
# Ids 0..9 as the 2025-06 TokenizerConfig uses them: 0 BOS/EOS, 1/2 around
# the task word, 3 answer, 4 thinking, 5 coord, 6 size, 7/9 grounding.
SPECIAL = ["<|endoftext|>"] + [f"<|md_reserved_{i}|>" for i in range(9)]
VOCAB = 320


def tokenizer() -> Tokenizer:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=SPECIAL,
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    return tok


def config_dict(tok: Tokenizer) -> dict:
    word = lambda w: tok.encode(w).ids  # noqa: E731
    task = lambda w: [1, *word(w), 2]  # noqa: E731
    return {
        # head_dim 64: the code rotates 32 dims (`rot_dim`, asserted); one
        # head keeps the 730-position states small enough to commit.
        "text": dict(dim=64, ff_dim=96, n_layers=2, vocab_size=VOCAB, max_context=2048, n_heads=1, n_kv_heads=1, prefix_attn=730),
        # 27 layers: the code pools the local grid to enc_n_layers² = 729.
        "vision": dict(enc_dim=16, enc_patch_size=14, enc_n_layers=27, enc_ff_dim=24, enc_n_heads=2, proj_out_dim=64, crop_size=378, in_channels=3, max_crops=12, overlap_margin=4, proj_inner_dim=40),
        "region": dict(dim=64, coord_feat_dim=16, coord_out_dim=8, size_feat_dim=16, size_out_dim=8, inner_dim=16),
        "tokenizer": dict(
            bos_id=0, eos_id=0, answer_id=3, thinking_id=4, coord_id=5, size_id=6, start_ground_points_id=7, end_ground_id=9,
            templates={
                "caption": {"short": task("caption") + [3], "normal": task("caption") + [3], "long": task("caption") + [3]},
                "query": {"prefix": task("query"), "suffix": [3]},
                "detect": {"prefix": task("detect"), "suffix": [3]},
                "point": {"prefix": task("point"), "suffix": [3]},
            },
        ),
    }


def test_images() -> dict:
    """A 128 px frame (one crop) and two images of flat blocks large enough
    for a 2x4 and a 4x2 grid of overlapping crops (flat blocks keep the
    crops' files small)."""
    yy, xx = np.mgrid[0:128, 0:128]
    frame = np.stack([(xx * 2) % 256, (yy * 2) % 256, ((xx + yy) * 3) % 256], -1)

    def blocks(h, w, side, seed):
        rng = np.random.default_rng(seed)
        colours = rng.integers(0, 256, (h // side + 1, w // side + 1, 3))
        yy, xx = np.mgrid[0:h, 0:w]
        return colours[yy // side, xx // side]

    return {
        "frame": Image.fromarray(frame.astype(np.uint8)),
        "wide": Image.fromarray(blocks(420, 560, 70, 5).astype(np.uint8)),
        "tall": Image.fromarray(blocks(700, 400, 50, 6).astype(np.uint8)),
    }


def round_mantissa(t: torch.Tensor, bits: int) -> torch.Tensor:
    """`t` (float32) with its mantissa rounded to `bits` bits."""
    drop = 23 - bits
    i = t.contiguous().view(torch.int32)
    i = (i + (1 << (drop - 1))) & ~((1 << drop) - 1)
    return i.view(torch.float32)


class Wrapper(torch.nn.Module):
    """`HfMoondream`'s naming: the model under `model`."""

    def __init__(self, model):
        super().__init__()
        self.model = model


def main() -> None:
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    sys.path.insert(0, str(src))
    import moondream.torch.moondream as md  # noqa: E402
    import moondream.torch.text as text  # noqa: E402
    import moondream.torch.vision as vision  # noqa: E402
    from moondream.torch.config import MoondreamConfig  # noqa: E402
    from moondream.torch.image_crops import HAS_VIPS, overlap_crop_image  # noqa: E402
    from moondream.torch.layers import layer_norm, mlp  # noqa: E402

    assert not HAS_VIPS, "pyvips is installed: the reference must take the PIL path"
    ckpt, refs = out / "moondream", out / "refs"
    ckpt.mkdir(parents=True, exist_ok=True)
    refs.mkdir(parents=True, exist_ok=True)

    tok = tokenizer()
    tok.save(str(ckpt / "tokenizer.json"))

    class LocalTokenizer:
        @staticmethod
        def from_pretrained(_name):
            return Tokenizer.from_file(str(ckpt / "tokenizer.json"))

    md.Tokenizer = LocalTokenizer

    def prepare_crops_f32(image, config, device):
        crops = overlap_crop_image(np.array(image.convert("RGB")), max_crops=config.max_crops, overlap_margin=config.overlap_margin)
        x = torch.from_numpy(np.transpose(crops["crops"], (0, 3, 1, 2))).to(device=device, dtype=torch.float32)
        return x.div_(255.0).sub_(0.5).div_(0.5), crops["tiling"]

    md.prepare_crops = prepare_crops_f32

    raw = config_dict(tok)
    config = MoondreamConfig.from_dict(raw)
    torch.manual_seed(SEED)
    model = md.MoondreamModel(config, dtype=torch.float32, setup_caches=True)
    gen = torch.Generator().manual_seed(SEED)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            noise = torch.randn(p.shape, generator=gen) * 0.2
            # Norm weights near 1, so the states keep a useful scale.
            if "ln" in name and name.endswith("weight"):
                noise += 1.0
            p.copy_(noise.to(torch.bfloat16).float())
    model.eval()
    weights = {k: v.contiguous() for k, v in Wrapper(model).state_dict().items()}
    # HfMoondream builds its model without caches: none in its state dict.
    weights = {k: v for k, v in weights.items() if "kv_cache" not in k}
    save_file(weights, ckpt / "model.safetensors", metadata={"format": "pt"})
    (ckpt / "config.json").write_text(json.dumps({
        "architectures": ["HfMoondream"],
        "auto_map": {"AutoConfig": "hf_moondream.HfConfig", "AutoModelForCausalLM": "hf_moondream.HfMoondream"},
        "config": raw,
        "model_type": "moondream1",
        "torch_dtype": "float32",
        "transformers_version": "4.44.0",
    }, indent=1))

    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    # Decoded back, as the server sees them.
    images = {name: Image.open(out / f"{name}.png") for name in images}

    # `prepare_crops`' normalisation of every byte value, as torch computes it.
    save_file({"normalised": torch.arange(256, dtype=torch.uint8).to(torch.float32).div_(255.0).sub_(0.5).div_(0.5)},
              refs / "normalise.safetensors")

    c = config.text
    prefix_len = 1 + (config.vision.crop_size // config.vision.enc_patch_size) ** 2

    def hidden_states(x: torch.Tensor) -> list:
        """The code's blocks over `x` `[1, T, D]` with its mask, no cache."""
        t = x.shape[1]
        mask = model.attn_mask[:, :, :t, :t]
        pos = torch.arange(t, dtype=torch.long)
        states = [x]
        for block in model.text.blocks:
            l_in = layer_norm(x, block.ln)
            a = text.attn(l_in, block.attn, freqs_cis=model.text.freqs_cis, kv_cache=None, attn_mask=mask,
                          n_heads=c.n_heads, n_kv_heads=c.n_kv_heads, position_ids=pos, lora=None)
            x = x + a + mlp(l_in, block.mlp)
            states.append(x)
        # The code's own decoder (with its cache) must give the same output.
        model._setup_caches()
        whole = text.text_decoder(states[0], model.text, model.attn_mask[:, :, :t, :], pos, c, None)
        assert torch.allclose(whole, x, atol=1e-4, rtol=1e-4), (whole - x).abs().max()
        states[-1] = layer_norm(x, model.text.post_ln)
        return [s[0] for s in states]

    cases = []
    prefixes = {}
    with torch.inference_mode():
        for image_name, image in images.items():
            crops = overlap_crop_image(np.array(image.convert("RGB")), max_crops=config.vision.max_crops, overlap_margin=config.vision.overlap_margin)
            save_file({
                "crops": torch.from_numpy(crops["crops"]).contiguous(),
                "tiling": torch.tensor(crops["tiling"], dtype=torch.int64),
            }, refs / f"crops__{image_name}.safetensors")
            img_emb = model._run_vision_encoder(image)
            for prompt_name, prompt in PROMPTS.items():
                want_generation = prompt_name == "doing"
                # The code's own query, greedy; every id it embeds recorded.
                seen = []
                encoder = md.text_encoder

                def recording(ids, w):
                    seen.append(ids.reshape(-1).tolist())
                    return encoder(ids, w)

                md.text_encoder = recording
                model._setup_caches()
                answer = model.query(image, prompt, settings={"temperature": 0, "max_tokens": MAX_NEW_TOKENS, "variant": None})["answer"]
                md.text_encoder = encoder
                bos, prompt_ids, generated = seen[0], seen[1], [s[0] for s in seen[2:]]
                assert bos == [config.tokenizer.bos_id] and all(len(s) == 1 for s in seen[2:]), seen
                assert tok.decode(generated) == answer, (generated, answer)
                input_ids = bos + prompt_ids
                embeds = torch.cat([text.text_encoder(torch.tensor([bos]), model.text), img_emb[None],
                                    text.text_encoder(torch.tensor([prompt_ids]), model.text)], 1)
                states = hidden_states(embeds)
                if image_name in prefixes:
                    for a, b in zip(prefixes[image_name], states):
                        # Equal but for the float sums' order (another length).
                        d = ((a - b[:prefix_len]).abs() - 1e-6 * a.abs()).max()
                        assert d <= 1e-5, f"the prefix depends on the prompt: {d}"
                else:
                    prefixes[image_name] = [s[:prefix_len].clone() for s in states]
                t = {"input_ids": torch.tensor(input_ids, dtype=torch.int64)}
                for i, h in enumerate(states):
                    t[f"hidden_states.{i}"] = h[prefix_len:].clone().contiguous()
                if want_generation:
                    assert len(generated) > 0, "an empty answer: pick another seed"
                    n = embeds.shape[1]
                    full = torch.cat([embeds, text.text_encoder(torch.tensor([generated]), model.text)], 1)
                    states = hidden_states(full)
                    # Greedy as the code decodes: after the first token the
                    # answer id is never picked.
                    logits = model.text.lm_head(states[-1])
                    for step, tid in enumerate(generated):
                        row = logits[n - 1 + step].clone()
                        if step > 0:
                            row[config.tokenizer.answer_id] = float("-inf")
                        assert int(row.argmax()) == tid, (step, tid)
                    t["generated_ids"] = torch.tensor(generated, dtype=torch.int64)
                    for i, h in enumerate(states):
                        t[f"generated.{i}"] = h[n:].clone().contiguous()
                case = f"moondream__{image_name}__{prompt_name}"
                save_file(t, refs / f"{case}.safetensors")
                cases.append({"model": "moondream", "image": image_name, "prompt": prompt, "case": case, "generated": want_generation})
        for image_name, states in prefixes.items():
            save_file({f"hidden_states.{i}": round_mantissa(s, 16) for i, s in enumerate(states)}, refs / f"prefix__{image_name}.safetensors")
    (refs / "cases.json").write_text(json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "prefix_len": prefix_len, "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
