"""Tiny random-weight SAIL checkpoints and the reference outputs of SAIL's own code.

Usage: PYTHONPATH=/work/pydeps-sail make_sail.py SAIL_SRC OUT

SAIL (ByteDance-Seed/SAIL-7B) runs custom modelling code, not a transformers
class: SAIL_SRC is the extracted GitHub repository ByteDance-Seed/SAIL at
commit SAIL_COMMIT (modeling_sail.py, example.py), which this script imports
and runs, unmodified, with the shims listed in SHIMS. Its PYTHONPATH needs
`einops` (`pip install --target /work/pydeps-sail einops`); everything else is
the .venv's (transformers 5.23, torch 2.11, torchvision 0.26, Pillow).

SAIL has no vision encoder: the image is resized (torchvision `Resize` on the
PIL image, i.e. Pillow BILINEAR) to multiples of `vision_patch_size`, normalised
with the ImageNet mean/std, cut into raw patches, and `model.vis_embed` (one
bias-free linear layer) adds each patch to its `<vpatch>` token's embedding.
The prompt is example.py's: `<vision>` + `<vpatch>` x patches + `</vision>` +
bos + `[INST] {prompt} [/INST]`, tokenised without special tokens. The Mistral
decoder rotates by 3-D M-RoPE (sections 0/32/32 of a 128-wide head, hard-wired)
and the image block attends bidirectionally (example.py's prefix mask).

Writes into OUT (the fixture committed as tests/fixtures/sail.tar.xz):

  gqa-window/  config.json as the hub writes it (plain `mistral`, transformers
               4.42's keys, `architectures` SailForCausalLM), the checkpoint's
               key names (`model.embed_tokens`, `model.layers.*`,
               `model.vis_embed`, `model.norm`, `lm_head`), a Mistral-style
               tokenizer (SentencePiece BPE, `<s>`/`</s>`/`<unk>`) with SAIL's
               six vision tokens appended; GQA (2 heads, 1 key/value head), a
               sliding window (12) shorter than the image blocks and the
               prompts, 8-pixel patches, untied head.
  mha-tied/    one head, tied embeddings, no sliding window (`null`), 4-pixel
               patches, rope_theta 1e6, `architectures` MistralForCausalLM,
               `rms_norm_eps`/`hidden_act` left to MistralConfig's defaults.
  NAME.png     the test images (one with an alpha channel, which SAIL's
               `convert('RGB')` drops).
  refs/        <model>__<image>__<prompt>.safetensors: pixel_values ([patches,
               3 * p * p], example.py's `vision_patches`), grid ([rows, cols]),
               input_ids, position_ids ([3, T]), hidden_states.<i> (every
               entry), and for generated cases the greedy ids and the hidden
               states at the answer's positions (generated.<i>); cases.json
               lists them with the resize rule's sizes for large images.
  README.md    the commit, the command and the shims.

Every parameter gets seeded noise (no norm weight at 1), then is rounded to
bfloat16's precision and stored as float32 (the released checkpoint is
bfloat16, and the rounded values keep the fixture small under xz).
"""

import base64
import copy
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import DynamicCache, MistralConfig, PreTrainedTokenizerFast

torch.set_num_threads(1)
torch.manual_seed(0)

SAIL_COMMIT = "720c3fbf18f79eb9bc76acd67be0dcbd46cf0cf1"
# sha256 of the fetched files this script was checked against.
SOURCE_SHA256 = {
    "modeling_sail.py": "a8f4cf54b5c167fbe867fe2161cccdbcd3d8a48fe982b21eec512a8c2768a2da",
    "example.py": "aa05af185580a6fb10c51e3681fc810b67cf7e971b70aea5b727393948aee5a4",
}
SEED = 2468
MAX_NEW_TOKENS = 5
ROOT = Path(__file__).resolve().parents[2]
MOLMO_FRAME = ROOT / ".deps" / "fixtures" / "molmo" / "images" / "frame_128x128.png"

VISION_TOKENS = ["<vision>", "<vpatch>", "<vrow_sep>", "<vframe_sep>", "</vision>", "<|vis_cls|>"]

CORPUS = [
    "Do not describe background features.",
    "Focus on the robot arm and the drawer handle.",
    "The robot arm is opening the window.",
    "What is the robot doing? It is opening the door.",
    "[INST] [/INST]",
    "pick and place the block, then press the button from the top",
]

PROMPTS = {
    "focus": "Do not describe background features. Focus on the robot arm and the drawer handle.",
    "doing": "What is the robot doing?",
}

# Sizes (width, height) whose resize the Rust side checks against
# example.py's get_resize_output_image_size, at the released 32-px patch and
# the fixtures' 8-px one: the 4096-patch cap, extreme aspect ratios, and sizes
# whose cap rounds a side to 0.
RESIZE_SIZES = [
    (1, 1), (9, 5), (30, 30), (61, 22), (19, 45), (128, 128), (640, 480), (480, 640),
    (2017, 2017), (2048, 2048), (2049, 2049), (3000, 3000), (4000, 3000), (1000, 9000),
    (10000, 9000), (5000, 37), (37, 5000), (1, 20000), (200000, 10), (10, 200000), (4096, 1),
]

SHIMS = [
    "`einops`, which modeling_sail.py and example.py import and the .venv lacks, comes from "
    "PYTHONPATH (`pip install --target /work/pydeps-sail einops`).",
    "Float32 on the CPU: `get_transformer_and_tokenizer` hard-wires `torch_dtype=torch.bfloat16` "
    "(and example.py `.cuda()` and a bfloat16 cast of the patches); the script wraps "
    "`SailForCausalLM.from_pretrained` to load float32, never calls `.cuda()` and keeps the "
    "patches float32.",
    "The tokenizer path that example.py points at the hub is the checkpoint's own folder "
    "(tokenizer.json + tokenizer_config.json written here).",
    "transformers 5's MistralConfig keeps `rope_theta` inside `rope_parameters`; the attention "
    "module reads `config.rope_theta`, which the script sets from it on the config it loads and "
    "hands `from_pretrained` (with `use_cache=False`, which `get_transformer_and_tokenizer` passes, "
    "set on that config).",
    "transformers 5's weight initialisation recomputes the frequencies of every module named "
    "`*RotaryEmbedding` from a `rope_type` that SAIL's `MistralMultimodalRotaryEmbedding` lacks, and "
    "`from_pretrained` leaves non-persistent buffers unset until then; the script marks that class "
    "initialised (`_is_hf_initialized`) and, after loading, reruns the module's own `__init__`, which "
    "computes its frequencies (checked against its formula).",
    "transformers 5's `DynamicCache.get_max_length` returns -1 where 4.42's returned None (no "
    "maximum), which made `prepare_inputs_for_generation` crop the attention mask; the script "
    "makes it return None while SAIL runs.",
    "Greedy decoding is transformers 4.42's `generate` loop written out (the prefix cache of "
    "example.py, then `prepare_inputs_for_generation` + `forward` + argmax per step, stopping at "
    "the generation config's EOS) rather than transformers 5's `generate`, whose input preparation "
    "is not the 4.42 one the code was written for; every step runs the fetched `prepare_inputs_for_generation` and `forward` unchanged.",
]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def import_sail(src: Path):
    """modeling_sail and example from SAIL_SRC, with the shims applied."""
    sys.path.insert(0, str(src))
    import example  # noqa: E402  (imports modeling_sail)
    import modeling_sail  # noqa: E402

    original = modeling_sail.SailForCausalLM.from_pretrained.__func__

    def from_pretrained_f32(cls, path, *args, **kwargs):
        kwargs["torch_dtype"] = torch.float32
        config = MistralConfig.from_pretrained(path)
        config.rope_theta = config.rope_parameters["rope_theta"]
        if "use_cache" in kwargs:
            config.use_cache = kwargs.pop("use_cache")
        kwargs["config"] = config
        model = original(cls, path, *args, **kwargs)
        # The rotary buffers transformers 5 leaves unset, from SAIL's own __init__.
        for m in model.modules():
            if isinstance(m, modeling_sail.MistralMultimodalRotaryEmbedding):
                m.__init__(m.dim, max_position_embeddings=m.max_position_embeddings, base=m.base)
        return model

    modeling_sail.SailForCausalLM.from_pretrained = classmethod(from_pretrained_f32)
    # transformers 5's weight init rebuilds every `*RotaryEmbedding`'s
    # frequencies from `rope_type`, which SAIL's has not: keep its own.
    modeling_sail.MistralMultimodalRotaryEmbedding._is_hf_initialized = True
    DynamicCache.get_max_length = lambda self, layer_idx=None: None
    return modeling_sail, example


def sail_tokenizer() -> PreTrainedTokenizerFast:
    """A Mistral-7B-style tokenizer (transformers' legacy Llama conversion:
    `Prepend("▁")` + `Replace(" ", "▁")` normaliser, BPE, no pre-tokenizer),
    trained on CORPUS over printable ASCII, then SAIL's vision tokens."""
    tok = Tokenizer(models.BPE(unk_token="<unk>", fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    # Merges stay within words, as SentencePiece's do.
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="never")
    trainer = trainers.BpeTrainer(
        vocab_size=200,
        min_frequency=1,
        initial_alphabet=[chr(c) for c in range(33, 127)] + ["\u2581"],
        special_tokens=["<unk>", "<s>", "</s>"],
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer)
    spec = json.loads(tok.to_str())
    spec["pre_tokenizer"] = None
    spec["decoder"] = {
        "type": "Sequence",
        "decoders": [
            {"type": "Replace", "pattern": {"String": "\u2581"}, "content": " "},
            {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0},
        ],
    }
    tok = Tokenizer.from_str(json.dumps(spec))
    tok.add_special_tokens(VISION_TOKENS)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<s>",
        eos_token="</s>",
        unk_token="<unk>",
        model_max_length=4096,
    )


def hub_config(name: str, vocab: int) -> dict:
    """config.json as SAIL's hub checkpoint writes it: plain `mistral` with
    transformers 4.42's keys, plus `vision_patch_size`."""
    common = {"model_type": "mistral", "vocab_size": vocab, "bos_token_id": 1, "eos_token_id": 2,
              "max_position_embeddings": 4096, "initializer_range": 0.02, "use_cache": True,
              "attention_dropout": 0.0, "torch_dtype": "float32", "transformers_version": "4.42.0"}
    if name == "gqa-window":
        return {"architectures": ["SailForCausalLM"], **common, "hidden_size": 256, "intermediate_size": 32,
                "num_hidden_layers": 2, "num_attention_heads": 2, "num_key_value_heads": 1,
                "hidden_act": "silu", "rms_norm_eps": 1e-05, "rope_theta": 10000.0, "sliding_window": 12,
                "tie_word_embeddings": False, "vision_patch_size": 8}
    return {"architectures": ["MistralForCausalLM"], **common, "hidden_size": 128, "intermediate_size": 48,
            "num_hidden_layers": 2, "num_attention_heads": 1, "num_key_value_heads": 1,
            "rope_theta": 1000000.0, "sliding_window": None, "tie_word_embeddings": True,
            "vision_patch_size": 4}


def perturb_and_round(model: torch.nn.Module, seed: int) -> None:
    """Seeded noise on every parameter (no norm at 1), then bfloat16 precision."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in sorted(model.named_parameters()):
            p.add_(torch.randn(p.shape, generator=gen) * 0.1)
            p.copy_(p.to(torch.bfloat16).to(torch.float32))


def build(sail, name: str, tokenizer, out: Path, seed: int) -> None:
    """A random checkpoint in `out/name`, saved and then rewritten in the
    hub's layout (config.json, key names)."""
    dst = out / name
    dst.mkdir(parents=True, exist_ok=True)
    config_json = hub_config(name, len(tokenizer) + 3)
    (dst / "config.json").write_text(json.dumps(config_json, indent=2))
    config = MistralConfig.from_pretrained(dst)
    config.rope_theta = config.rope_parameters["rope_theta"]
    config._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    model = sail.SailForCausalLM(config).eval()
    perturb_and_round(model, seed)
    model.save_pretrained(dst, safe_serialization=True)
    # The hub's config.json and generation_config.json (transformers 4.42).
    (dst / "config.json").write_text(json.dumps(config_json, indent=2))
    (dst / "generation_config.json").write_text(
        json.dumps({"bos_token_id": 1, "eos_token_id": 2, "transformers_version": "4.42.0"}, indent=2)
    )
    tokenizer.save_pretrained(dst)
    # tokenizer_config.json as transformers 4.42 writes a fast tokenizer's,
    # so that every version loads tokenizer.json as it is.
    (dst / "tokenizer_config.json").write_text(json.dumps(
        {"add_bos_token": True, "add_eos_token": False, "bos_token": "<s>", "eos_token": "</s>",
         "unk_token": "<unk>", "model_max_length": 4096, "tokenizer_class": "PreTrainedTokenizerFast"},
        indent=2,
    ))
    names = sorted(load_file(dst / "model.safetensors"))
    want = {"model.embed_tokens.weight", "model.norm.weight", "model.vis_embed.weight"}
    assert want <= set(names), names
    assert ("lm_head.weight" in names) != config_json["tie_word_embeddings"], names
    assert all(n.startswith(("model.", "lm_head.")) for n in names), names


def test_images() -> dict:
    """Images that the resize rule enlarges, stretches and pads to the patch
    grid; `tall` has an alpha channel."""
    frame = Image.open(MOLMO_FRAME).convert("RGB").resize((30, 30), Image.LANCZOS)
    rng = np.random.default_rng(11)
    wide = rng.integers(0, 256, (22, 61, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:45, 0:19]
    tall = np.stack([(xx * 13) % 256, (yy * 5) % 256, ((xx * yy) * 3) % 256, (xx * 7 + yy * 3) % 256], -1)
    tiny = rng.integers(0, 256, (5, 9, 3), dtype=np.uint8)
    strip = rng.integers(0, 256, (33, 3, 3), dtype=np.uint8)
    return {
        "frame": frame,
        "wide": Image.fromarray(wide),
        "tall": Image.fromarray(tall.astype(np.uint8), "RGBA"),
        "tiny": Image.fromarray(tiny),
        "strip": Image.fromarray(strip),
    }


class Sail:
    """One checkpoint run as example.py runs it."""

    def __init__(self, sail, example, path: Path):
        self.example = example
        self.model, self.tokenizer = sail.get_transformer_and_tokenizer(str(path), str(path))
        self.model.eval()
        assert self.model.dtype == torch.float32
        self.raw_tokenizer = Tokenizer.from_file(str(path / "tokenizer.json"))
        for m in self.model.modules():
            if isinstance(m, sail.MistralMultimodalRotaryEmbedding):
                want = 1.0 / (m.base ** (torch.arange(0, m.dim, 2, dtype=torch.int64).float() / m.dim))
                assert torch.equal(m.inv_freq, want), "rotary frequencies were overwritten"
        self.patch = self.model.config.vision_patch_size
        self.eos = self.model.generation_config.eos_token_id

    def inputs(self, image_path: Path, prompt: str) -> dict:
        """example.py's __main__ up to the model call."""
        ex, tok = self.example, self.tokenizer
        image_patches = ex.convert_image_base64_to_patches(ex.load_image_to_base64(str(image_path)), self.patch)
        nh, nw = image_patches.shape[:2]
        image_tokens, image_tokens_len = ex.prepare_image_textual_seq_norowsep(nh, nw, tok, add_cls=False)
        prompt_inp = tok.bos_token + "[INST] {} [/INST]".format(prompt)
        input_ids = tok(image_tokens + prompt_inp, add_special_tokens=False, return_tensors="pt").input_ids
        assert input_ids[0].tolist() == self.raw_tokenizer.encode(image_tokens + prompt_inp, add_special_tokens=False).ids
        vision_patch_indices = torch.full_like(input_ids, fill_value=ex.NON_VISION_TOKEN_ID)
        vision_patches = image_patches.view(nh * nw, -1)
        assert (input_ids == tok.vis_patch_tok_id).sum() == vision_patches.size(0)
        assert (input_ids >= tok.vis_beg_tok_id).sum() == image_tokens_len
        vision_patch_indices[input_ids == tok.vis_patch_tok_id] = torch.arange(vision_patches.size(0))
        attention_mask = ex.create_single_prefix_mask(image_tokens_len, input_ids.size(-1)).unsqueeze(0).unsqueeze(0)
        position_ids = ex.generate_mm_pos_ids_singleit(
            input_ids.squeeze(0).numpy().tolist(), tok.vis_patch_tok_id, nh, nw
        ).unsqueeze(1)
        return dict(input_ids=input_ids.long(), vision_patch_indices=vision_patch_indices.long(),
                    vision_patches=vision_patches, position_ids=position_ids.long(),
                    attention_mask=attention_mask, prefix=image_tokens_len, grid=(nh, nw))

    @torch.no_grad()
    def prefix_cache(self, x: dict):
        """example.py's `cached_inputs` forward: the image block under its
        bidirectional prefix mask."""
        p = x["prefix"]
        cache = DynamicCache()
        out = self.model.forward(
            input_ids=x["input_ids"][:, :p], position_ids=x["position_ids"][:, :, :p],
            attention_mask=x["attention_mask"][:, :, :p, :p], vision_patches=x["vision_patches"],
            vision_patch_indices=x["vision_patch_indices"][:, :p], use_cache=True, past_key_values=cache,
            output_hidden_states=True,
        )
        return out.past_key_values, out.hidden_states

    @torch.no_grad()
    def step(self, x: dict, ids: torch.Tensor, cache, cache_position: torch.Tensor):
        """One step of transformers 4.42's generate loop over `ids` (prompt and
        answer so far), the prefix in `cache`."""
        model_inputs = self.model.prepare_inputs_for_generation(
            ids, past_key_values=cache, attention_mask=torch.ones_like(ids), cache_position=cache_position,
            use_cache=True, position_ids=x["position_ids"], vision_patches=x["vision_patches"],
            vision_patch_indices=x["vision_patch_indices"],
        )
        return self.model(**model_inputs, output_hidden_states=True, return_dict=True)

    @torch.no_grad()
    def hidden_states(self, x: dict, ids: torch.Tensor):
        """Every hidden state over `ids` as example.py computes them: the
        prefix pass, then the rest with the prefix cache."""
        p = x["prefix"]
        cache, prefix_states = self.prefix_cache(x)
        out = self.step(x, ids, copy.deepcopy(cache), torch.arange(p, ids.shape[1]))
        return [torch.cat([a, b], 1)[0] for a, b in zip(prefix_states, out.hidden_states)]

    @torch.no_grad()
    def greedy(self, x: dict, max_new_tokens: int) -> list:
        p, ids = x["prefix"], x["input_ids"]
        cache, _ = self.prefix_cache(x)
        cache = copy.deepcopy(cache)
        cache_position = torch.arange(p, ids.shape[1])
        new = []
        for _ in range(max_new_tokens):
            out = self.step(x, ids, cache, cache_position)
            cache = out.past_key_values
            token = int(out.logits[0, -1].argmax())
            new.append(token)
            ids = torch.cat([ids, torch.tensor([[token]])], 1)
            cache_position = cache_position[-1:] + 1
            if token == self.eos:
                break
        return new

    def reference(self, image_path: Path, prompt: str, want_generation: bool) -> dict:
        x = self.inputs(image_path, prompt)
        t = {
            "pixel_values": x["vision_patches"].float().clone().contiguous(),
            "grid": torch.tensor(x["grid"], dtype=torch.int64),
            "input_ids": x["input_ids"][0].clone().contiguous(),
            "position_ids": x["position_ids"][:, 0].clone().contiguous(),
        }
        for i, h in enumerate(self.hidden_states(x, x["input_ids"])):
            t[f"hidden_states.{i}"] = h.clone().contiguous()
        if want_generation:
            new = self.greedy(x, MAX_NEW_TOKENS)
            n = x["input_ids"].shape[1]
            full = torch.cat([x["input_ids"], torch.tensor([new])], 1)
            t["generated_ids"] = torch.tensor(new, dtype=torch.int64)
            for i, h in enumerate(self.hidden_states(x, full)):
                t[f"generated.{i}"] = h[n:].clone().contiguous()
        return t


def resize_table(example) -> list:
    rows = []
    for patch in (32, 8):
        for w, h in RESIZE_SIZES:
            nw, nh = example.get_resize_output_image_size((w, h), patch_size=patch)
            rows.append({"patch": patch, "size": [w, h], "resized": [nw, nh]})
    return rows


def readme(src: Path) -> str:
    shims = "\n".join(f"{i + 1}. {s}" for i, s in enumerate(SHIMS))
    return f"""# SAIL golden fixtures

Tiny random-weight SAIL checkpoints and the outputs of SAIL's own code on
them, made by `tests/parity/make_sail.py` (its docstring describes every
file). SAIL runs custom modelling code, not a transformers class, so CI
cannot regenerate these: they are committed as `tests/fixtures/sail.tar.xz`
and unpacked by `make setup` into `.deps/fixtures/sail`.

Reference code: GitHub ByteDance-Seed/SAIL at commit {SAIL_COMMIT}
(modeling_sail.py sha256 {sha256(src / 'modeling_sail.py')},
example.py sha256 {sha256(src / 'example.py')}), run unmodified.

Command (the .venv of `make setup`; einops on PYTHONPATH only):

    git --git-dir=<mirror of ByteDance-Seed/SAIL> archive {SAIL_COMMIT} | tar -x -C /tmp/sail-src
    .venv/bin/pip install --target /work/pydeps-sail einops
    PYTHONPATH=/work/pydeps-sail .venv/bin/python tests/parity/make_sail.py /tmp/sail-src OUT/sail
    tar --sort=name --mtime=2026-01-01 --owner=0 --group=0 --numeric-owner --mode=u+rwX,go+rX,go-w \\
        -C OUT -cJf tests/fixtures/sail.tar.xz sail

with transformers 5.23.0, torch 2.11.0, torchvision 0.26.0 and tokenizers
0.23 on the CPU, one thread, float32.

Shims (none edits the fetched files):

{shims}
"""


def main() -> None:
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    for f, digest in SOURCE_SHA256.items():
        assert sha256(src / f) == digest, f"{f} differs from commit {SAIL_COMMIT}"
    sail, example = import_sail(src)
    refs = out / "refs"
    refs.mkdir(parents=True, exist_ok=True)
    images = test_images()
    for name, image in images.items():
        image.save(out / f"{name}.png")
    tokenizer = sail_tokenizer()
    plan = {
        "gqa-window": [(img, prompt) for img in ("frame", "wide", "tall") for prompt in PROMPTS],
        "mha-tied": [("tiny", "doing"), ("strip", "focus")],
    }
    cases = []
    for i, (name, items) in enumerate(plan.items()):
        build(sail, name, tokenizer, out, SEED + i)
        model = Sail(sail, example, out / name)
        for image_name, prompt_name in items:
            want_generation = prompt_name == "doing"
            t = model.reference(out / f"{image_name}.png", PROMPTS[prompt_name], want_generation)
            case = f"{name}__{image_name}__{prompt_name}"
            save_file(t, refs / f"{case}.safetensors")
            cases.append({"model": name, "image": image_name, "prompt": PROMPTS[prompt_name], "case": case,
                          "generated": want_generation})
            print(case, tuple(t["hidden_states.0"].shape), t.get("generated_ids"))
    (refs / "cases.json").write_text(
        json.dumps({"max_new_tokens": MAX_NEW_TOKENS, "cases": cases, "resize": resize_table(example)}, indent=1)
    )
    (out / "README.md").write_text(readme(src))


if __name__ == "__main__":
    main()
