"""Golden renderings of the released chat templates kept beside this script.

Usage: .venv/bin/python embed-server/tests/data/chat_templates/make_goldens.py

Every folder here holds one checkpoint's template file as the checkpoint
ships it (chat_template.jinja, chat_template.json or tokenizer_config.json;
sources in README.md). Each is rendered with transformers' own renderer
(`render_jinja_template`, the function `apply_chat_template` calls) for the
conversations below, and golden.json records the text, or the error when
transformers refuses the conversation. embed-server/tests/chat_templates.rs
renders the same with our minijinja set-up and compares exactly.

Rerun after adding a template or a conversation; commit golden.json.
"""

import json
from pathlib import Path

import transformers
from transformers.utils.chat_template_utils import render_jinja_template

HERE = Path(__file__).resolve().parent

IMAGE = {"type": "image"}


def text(t):
    return {"type": "text", "text": t}


CONVERSATIONS = [
    # The turn the server renders for every prompt.
    {"messages": [{"role": "user", "content": [IMAGE, text("Describe the image.")]}], "add_generation_prompt": True},
    # A full exchange: system, user, assistant (inside OneVision's generation
    # block), user again; no generation prompt.
    {
        "messages": [
            {"role": "system", "content": [text("You are a careful robot observer.")]},
            {"role": "user", "content": [IMAGE, text("Where is the gripper?")]},
            {"role": "assistant", "content": [text("Above the drawer.")]},
            {"role": "user", "content": [text("And the puck?"), IMAGE]},
        ],
        "add_generation_prompt": False,
    },
    # Text needing escapes and unicode, with surrounding whitespace.
    {
        "messages": [
            {"role": "user", "content": [IMAGE, text('  Fokus: «Greifer» — 机器人 "arm"\n\tand \\ {{ braces }}  ')]},
        ],
        "add_generation_prompt": True,
    },
    # String content, as text-only clients send it.
    {
        "messages": [
            {"role": "user", "content": "Hello there"},
            {"role": "assistant", "content": "Hi!"},
        ],
        "add_generation_prompt": True,
    },
    # A role the template may refuse (raise_exception).
    {"messages": [{"role": "tool", "content": [text("42")]}], "add_generation_prompt": True},
]


def load(folder):
    """The template and special tokens the way transformers finds them."""
    bos = eos = ""
    config = folder / "tokenizer_config.json"
    if config.is_file():
        cfg = json.loads(config.read_text())

        def token(key):
            v = cfg.get(key)
            return v.get("content", "") if isinstance(v, dict) else (v or "")

        bos, eos = token("bos_token"), token("eos_token")
    for name in ["chat_template.jinja", "chat_template.json", "tokenizer_config.json"]:
        path = folder / name
        if not path.is_file():
            continue
        if name.endswith(".jinja"):
            return path.read_text(), bos, eos
        value = json.loads(path.read_text()).get("chat_template")
        if isinstance(value, list):
            value = next(t["template"] for t in value if t["name"] == "default")
        if value is not None:
            return value, bos, eos
    raise SystemExit(f"no chat template in {folder}")


def main():
    rows = {}
    for folder in sorted(p for p in HERE.iterdir() if p.is_dir()):
        template, bos, eos = load(folder)
        cases = []
        for conversation in CONVERSATIONS:
            try:
                rendered, _ = render_jinja_template(
                    conversations=[conversation["messages"]],
                    chat_template=template,
                    add_generation_prompt=conversation["add_generation_prompt"],
                    bos_token=bos,
                    eos_token=eos,
                )
                cases.append({"rendered": rendered[0], "error": None})
            except Exception as e:  # transformers refuses: so must we
                cases.append({"rendered": None, "error": f"{type(e).__name__}: {e}"})
        rows[folder.name] = cases
    out = {
        "transformers": transformers.__version__,
        "conversations": CONVERSATIONS,
        "rows": rows,
    }
    (HERE / "golden.json").write_text(json.dumps(out, indent=2, ensure_ascii=False) + "\n")
    print(f"wrote golden.json: {len(rows)} templates x {len(CONVERSATIONS)} conversations")


if __name__ == "__main__":
    main()
