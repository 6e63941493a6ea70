//! The real tokenizers PyPI packages ship, as the server reads them: Llama
//! 3's (`llama-models`, E5-V's decoder) and Mistral's Tekken v3
//! (`mistral-common`, Pixtral's), converted to `tokenizer.json` by
//! `tests/parity/make_real_tokenizers.py` with transformers' converters.
//! On every prompt of the paper (its templates filled per task), the ids the
//! `tokenizers` crate gives equal the package's own tokenizer's (which the
//! script checks equal transformers').

use serde::Deserialize;

// Only the script runner of the parity helpers is used here.
mod common;

#[derive(Deserialize)]
struct Case {
    tokenizer: String,
    prompt: String,
    ids: Vec<u32>,
}

#[derive(Deserialize)]
struct Cases {
    cases: Vec<Case>,
}

#[test]
fn paper_prompts_tokenize_as_the_packages_do() {
    let dir = common::run_script("make_real_tokenizers.py", "real_tokenizers");
    let cases: Cases =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    for name in ["llama3", "tekken"] {
        let tokenizer = tokenizers::Tokenizer::from_file(dir.join(name).join("tokenizer.json"))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let mine: Vec<&Case> = cases.cases.iter().filter(|c| c.tokenizer == name).collect();
        assert!(mine.len() > 40, "{name}: {} prompts", mine.len());
        for case in mine {
            let got = tokenizer.encode(case.prompt.as_str(), false).unwrap();
            assert_eq!(got.get_ids(), case.ids, "{name}: {}", case.prompt);
        }
    }
}
