"""Real tokenizers from PyPI packages, as `tokenizer.json`, with reference ids.

Usage: make_real_tokenizers.py OUT

The checkpoints' tokenizers are too big to commit; the packages ship them:

  OUT/llama3/tokenizer.json   Llama 3's tiktoken BPE (`llama-models`,
                              llama_models/llama3/tokenizer.model) converted
                              with transformers' TikTokenConverter, as E5-V's
                              Llama-3 `tokenizer.json` is made
  OUT/tekken/tokenizer.json   Mistral's Tekken v3 (`mistral-common`,
                              data/tekken_240911.json, Pixtral's) converted
                              with transformers' MistralConverter
  OUT/cases.json              per tokenizer and prompt: the package's own ids
                              (tiktoken / Tekkenizer, no BOS or EOS) and
                              transformers' (`add_special_tokens=False`)

The prompts are tests/parity/paper_prompts.json (the paper's templates
filled per task, from trainer/src/prompts.rs).
"""

import json
import os
import sys
from pathlib import Path

import mistral_common
from llama_models.llama3.tokenizer import Tokenizer as Llama3Tokenizer
from mistral_common.tokens.tokenizers.tekken import Tekkenizer
from transformers import PreTrainedTokenizerFast
from transformers.convert_slow_tokenizer import TikTokenConverter
from transformers.integrations.mistral.tokenizer import MistralConverter

HERE = Path(__file__).resolve().parent


def llama3(out: Path):
    tok = Llama3Tokenizer.get_instance()
    model = Path(sys.modules[Llama3Tokenizer.__module__].__file__).parent / "tokenizer.model"
    specials = sorted(tok.special_tokens, key=tok.special_tokens.get)
    converted = TikTokenConverter(vocab_file=str(model), pattern=tok.pat_str, extra_special_tokens=specials).converted()
    out.mkdir(parents=True, exist_ok=True)
    converted.save(str(out / "tokenizer.json"))
    return lambda text: tok.encode(text, bos=False, eos=False)


def tekken(out: Path):
    path = Path(mistral_common.__file__).parent / "data" / "tekken_240911.json"
    tok = Tekkenizer.from_file(str(path))
    out.mkdir(parents=True, exist_ok=True)
    MistralConverter(vocab_file=str(path)).converted().save(str(out / "tokenizer.json"))
    return lambda text: tok.encode(text, bos=False, eos=False)


def main() -> None:
    out = Path(sys.argv[1])
    prompts = json.loads((HERE / "paper_prompts.json").read_text())["prompts"]
    cases = []
    for name, make in (("llama3", llama3), ("tekken", tekken)):
        package = make(out / name)
        fast = PreTrainedTokenizerFast(tokenizer_file=os.fspath(out / name / "tokenizer.json"))
        for prompt in prompts:
            ids = package(prompt)
            hf = fast(prompt, add_special_tokens=False)["input_ids"]
            if hf != ids:
                raise SystemExit(f"{name}: transformers and the package disagree on {prompt!r}")
            cases.append({"tokenizer": name, "prompt": prompt, "ids": ids})
    (out / "cases.json").write_text(json.dumps({"cases": cases}, indent=1))


if __name__ == "__main__":
    main()
