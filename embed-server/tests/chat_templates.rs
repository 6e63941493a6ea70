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
        let template = ChatTemplate::load(&data().join(row))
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
