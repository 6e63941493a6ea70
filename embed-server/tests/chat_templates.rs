//! Released chat templates (tests/data/chat_templates, sources in its
//! README) render with our minijinja set-up exactly as transformers'
//! `render_jinja_template` renders them (golden.json, written by
//! make_goldens.py there): every conversation, byte for byte, and a
//! conversation transformers refuses is refused here too.

use std::path::{Path, PathBuf};

use embed_server::models::chat::ChatTemplate;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/chat_templates")
}

fn golden() -> serde_json::Value {
    let text = std::fs::read_to_string(data().join("golden.json")).expect("golden.json");
    serde_json::from_str(&text).expect("golden.json is JSON")
}

#[test]
fn released_templates_render_as_transformers_renders_them() {
    let golden = golden();
    let conversations = golden["conversations"].as_array().expect("conversations");
    let rows = golden["rows"].as_object().expect("rows");
    // Every template folder has goldens (make_goldens.py was rerun).
    let mut folders: Vec<String> = std::fs::read_dir(data())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    folders.sort();
    let mut named: Vec<String> = rows.keys().cloned().collect();
    named.sort();
    assert_eq!(folders, named, "rerun make_goldens.py");

    let mut failures = Vec::new();
    for (row, cases) in rows {
        // A string-content template (Phi-4's) loads as its family loads it,
        // with a placeholder written into the turn's text.
        let dir = data().join(row);
        let template = ChatTemplate::load(&dir)
            .or_else(|_| ChatTemplate::load_with(&dir, Some("<|image_1|>")))
            .unwrap_or_else(|e| panic!("{row}: {e}"))
            .unwrap_or_else(|| panic!("{row}: no template found"));
        for (i, (case, conversation)) in cases
            .as_array()
            .unwrap()
            .iter()
            .zip(conversations)
            .enumerate()
        {
            let got = template.render_messages(
                &conversation["messages"],
                conversation["add_generation_prompt"].as_bool().unwrap(),
            );
            match (case["rendered"].as_str(), got) {
                (Some(want), Ok(got)) if got == want => {}
                (Some(want), got) => {
                    failures.push(format!("{row} #{i}:\n  want {want:?}\n  got  {got:?}"))
                }
                (None, Err(_)) => {}
                (None, Ok(got)) => failures.push(format!(
                    "{row} #{i}: transformers refuses ({}), we render {got:?}",
                    case["error"]
                )),
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The OneVision template with its `{% generation %}` block (the one that
/// stopped the server with "unknown statement generation") loads, and
/// renders the server's one user turn.
#[test]
fn the_onevision_template_with_generation_tags_loads() {
    let template = ChatTemplate::load(&data().join("llava-onevision"))
        .expect("loads")
        .expect("found");
    assert_eq!(
        template.render_user_turn("Focus on the arm.").unwrap(),
        "<|im_start|>user <image>\nFocus on the arm.<|im_end|><|im_start|>assistant\n"
    );
}

/// A released template with the family that serves it: the checkpoint's
/// special tokens where the template writes them (its
/// tokenizer_config.json's, which the folder does not keep), the image placeholder the family's prompter looks for in the
/// rendered turn (an image token it replaces by the image's ids, or a marker
/// its processor expands as text), and the turn the server renders.
struct Served {
    folder: &'static str,
    family: &'static str,
    bos: &'static str,
    eos: &'static str,
    placeholder: &'static str,
    /// transformers' rendering (make_goldens.py's renderer) of one user turn
    /// [image, "Focus on the arm."] with add_generation_prompt.
    want: &'static str,
}

const SERVED: &[Served] = &[
    Served {
        folder: "gemma-3",
        family: "gemma3 (marker `<start_of_image>`, expanded as full_image_sequence; the template writes <bos>)",
        bos: "<bos>",
        eos: "<eos>",
        placeholder: "<start_of_image>",
        want: "<bos><start_of_turn>user\n<start_of_image>Focus on the arm.<end_of_turn>\n<start_of_turn>model\n",
    },
    Served {
        folder: "janus-pro",
        family: "janus (token `<image_placeholder>`; the default system prompt is the prompter's prefix)",
        bos: "",
        eos: "",
        placeholder: "<image_placeholder>",
        want: "<|User|>: <image_placeholder>\nFocus on the arm.\n\n<|Assistant|>:",
    },
    Served {
        folder: "smolvlm2",
        family: "smolvlm (marker `<image>`, expanded as get_image_prompt_string's text)",
        bos: "",
        eos: "",
        placeholder: "<image>",
        want: "<|im_start|>User:<image>Focus on the arm.<end_of_utterance>\nAssistant:",
    },
    Served {
        folder: "llava-next-vicuna",
        family: "llava (token `<image>`, repeated per feature)",
        bos: "",
        eos: "",
        placeholder: "<image>",
        want: "USER: <image>\nFocus on the arm. ASSISTANT:",
    },
    Served {
        folder: "llama-3.2-vision",
        family: "mllama, being ported (token `<|image|>`; the template writes <|begin_of_text|>)",
        bos: "<|begin_of_text|>",
        eos: "<|eot_id|>",
        placeholder: "<|image|>",
        want: "<|begin_of_text|><|start_header_id|>user<|end_header_id|>\n\n<|image|>Focus on the arm.<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n",
    },
];

fn template_text(folder: &str) -> String {
    let path = data().join(folder).join("chat_template.json");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    json["chat_template"].as_str().unwrap().to_string()
}

/// Each served family's released template renders the server's one turn
/// with the family's image placeholder once, before the prompt, where the
/// family's prompter replaces or expands it, and passes the prompter's
/// load-time checks.
#[test]
fn served_families_place_their_image_in_their_released_templates() {
    let prompt = "Focus on the arm.";
    for s in SERVED {
        let template = ChatTemplate::new(
            data().join(s.folder),
            template_text(s.folder),
            s.bos.into(),
            s.eos.into(),
        )
        .unwrap_or_else(|e| panic!("{}: {e}", s.folder));
        let got = template.render_user_turn(prompt).unwrap();
        assert_eq!(got, s.want, "{} for {}", s.folder, s.family);
        assert_eq!(got.matches(s.placeholder).count(), 1, "{}", s.folder);
        let image = got.find(s.placeholder).unwrap();
        let text = got.find(prompt).unwrap();
        assert!(image < text, "{}: the image comes first", s.folder);
        template
            .check_renders_prompt()
            .unwrap_or_else(|e| panic!("{}: {e}", s.folder));
    }
}

/// Pixtral's first hub revision (the copy kept in `pixtral/`) reads a text
/// part's `content`: transformers renders the server's turn without its
/// prompt, and so do we; the prompter refuses it at load, naming the file,
/// rather than embedding every request as the image alone.
#[test]
fn pixtrals_first_template_drops_the_prompt_and_is_refused() {
    let template = ChatTemplate::new(
        data().join("pixtral"),
        template_text("pixtral"),
        "<s>".into(),
        "</s>".into(),
    )
    .unwrap();
    assert_eq!(
        template.render_user_turn("Focus on the arm.").unwrap(),
        "<s>[INST][IMG][/INST]"
    );
    let err = template.check_renders_prompt().unwrap_err().to_string();
    assert!(
        err.contains("pixtral") && err.contains("drops the prompt"),
        "{err}"
    );
}

/// Phi-4-multimodal's hub template takes string content only (the text of
/// `phi-4-mini-instruct/`, which tests/parity/make_phi4_mm.py records as the
/// multimodal checkpoint's too): typed content fails there, as in
/// transformers, so the family renders the model card's turn, its
/// `<|image_1|>` before the prompt, which the prompter turns into the image
/// token.
#[test]
fn phi4_multimodal_serves_its_string_content_template() {
    let dir = data().join("phi-4-mini-instruct");
    assert!(ChatTemplate::load(&dir).is_err(), "typed content fails");
    let template = ChatTemplate::load_with(&dir, Some("<|image_1|>"))
        .unwrap()
        .unwrap();
    assert_eq!(template.text_image(), Some("<|image_1|>"));
    assert_eq!(
        template.render_user_turn("Focus on the arm.").unwrap(),
        "<|user|><|image_1|>Focus on the arm.<|end|><|assistant|>"
    );
    template.check_renders_prompt().unwrap();
}
