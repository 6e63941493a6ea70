//! A checkpoint's own chat template, so that fine-tunes with their own
//! format (Cosmos-Reason1, MiMo-VL, ...) are prompted as their authors
//! format them.
//!
//! The template is the Jinja text transformers renders in
//! `apply_chat_template`; like text-generation-inference we render it with
//! minijinja, set up as transformers sets up jinja2 (see [`super::chat_jinja`]:
//! `trim_blocks`, `lstrip_blocks`, loop controls, `{% generation %}`, its
//! `tojson`, `raise_exception`, `strftime_now`, Python string methods). Every
//! prompt is ONE user turn whose content is the image then the text, with
//! `add_generation_prompt=True`.

use std::path::{Path, PathBuf};

use minijinja::{Environment, context};
use serde::Serialize;

use super::{ImageMarkers, ModelError, Result, read_json};

/// Where a checkpoint keeps its template, in the order transformers looks.
const TEMPLATE_FILES: [&str; 3] = [
    "chat_template.jinja",
    "chat_template.json",
    "tokenizer_config.json",
];

/// The text of the turn a template is checked with.
const PROBE: &str = "Describe the image.";

/// A loaded, checked chat template.
#[derive(Debug)]
pub struct ChatTemplate {
    env: Environment<'static>,
    bos_token: String,
    eos_token: String,
    /// The file it came from, for errors.
    path: PathBuf,
    /// For templates that only take string content (Phi-4-multimodal's hub
    /// template): the placeholder written before the prompt where the
    /// image goes, as the model card writes the turn.
    text_image: Option<String>,
}

#[derive(Serialize)]
struct TextMessage<'a> {
    role: &'static str,
    content: &'a str,
}

#[derive(Serialize)]
struct Part<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    text: Option<&'a str>,
}

#[derive(Serialize)]
struct Message<'a> {
    role: &'static str,
    content: Vec<Part<'a>>,
}

/// A special token in `tokenizer_config.json`: a string, or an added-token
/// object with `content`.
pub(crate) fn token_text(config: &serde_json::Value, key: &str) -> String {
    match config.get(key) {
        Some(serde_json::Value::String(s)) => s.clone(),
        Some(v) => v
            .get("content")
            .and_then(|c| c.as_str())
            .unwrap_or_default()
            .to_string(),
        None => String::new(),
    }
}

/// The template text of a `chat_template` value: a string, or a list of
/// named templates of which transformers takes `default`.
fn template_text(value: &serde_json::Value) -> Option<String> {
    match value {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Array(named) => named
            .iter()
            .find(|t| t.get("name").and_then(|n| n.as_str()) == Some("default"))
            .and_then(|t| t.get("template"))
            .and_then(|t| t.as_str())
            .map(str::to_string),
        _ => None,
    }
}

fn bad(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Config {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

impl ChatTemplate {
    /// The template of the checkpoint in `dir` (`chat_template.jinja`,
    /// `chat_template.json`, or `chat_template` in `tokenizer_config.json`),
    /// `None` when it has none. A template that does not render one user
    /// turn is an error naming its file.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        Self::load_with(dir, None)
    }

    /// As [`Self::load`]; a template that cannot render typed content but
    /// renders a string is used with `text_image` + the prompt as the
    /// user turn's content.
    pub fn load_with(dir: &Path, text_image: Option<&str>) -> Result<Option<Self>> {
        let config_path = dir.join("tokenizer_config.json");
        let config = if config_path.is_file() {
            read_json(&config_path)?
        } else {
            serde_json::Value::Null
        };
        let mut found = None;
        for file in TEMPLATE_FILES {
            let path = dir.join(file);
            if !path.is_file() {
                continue;
            }
            let text = match file {
                "chat_template.jinja" => {
                    std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
                        path: path.clone(),
                        source,
                    })?
                }
                "chat_template.json" => read_json(&path)?
                    .get("chat_template")
                    .and_then(template_text)
                    .ok_or_else(|| bad(&path, "no string `chat_template`"))?,
                _ => match config.get("chat_template").and_then(template_text) {
                    Some(text) => text,
                    None => continue,
                },
            };
            found = Some((path, text));
            break;
        }
        let Some((path, text)) = found else {
            return Ok(None);
        };
        let (bos, eos) = (
            token_text(&config, "bos_token"),
            token_text(&config, "eos_token"),
        );
        let typed = Self::new(path.clone(), text.clone(), bos.clone(), eos.clone());
        match (typed, text_image) {
            (Ok(t), _) => Ok(Some(t)),
            (Err(typed_error), Some(marker)) => {
                let mut t = Self::build(path, text, bos, eos)?;
                t.text_image = Some(marker.to_string());
                match t.probe() {
                    Ok(()) => Ok(Some(t)),
                    Err(_) => Err(typed_error),
                }
            }
            (Err(e), None) => Err(e),
        }
    }

    /// A template from its text; checked by rendering a probe turn.
    pub fn new(path: PathBuf, text: String, bos_token: String, eos_token: String) -> Result<Self> {
        let template = Self::build(path, text, bos_token, eos_token)?;
        template.probe()?;
        Ok(template)
    }

    /// A template of string content only, from its text: the user turn's
    /// content is `text_image` + the prompt; checked by rendering a probe.
    pub fn with_string_content(path: PathBuf, text: String, text_image: &str) -> Result<Self> {
        let mut template = Self::build(path, text, String::new(), String::new())?;
        template.text_image = Some(text_image.to_string());
        template.probe()?;
        Ok(template)
    }

    /// Renders a probe turn; an error names the template's file.
    fn probe(&self) -> Result<()> {
        self.render_user_turn(PROBE)
            .map(|_| ())
            .map_err(|e| match e {
                ModelError::InvalidInput(message) => bad(&self.path, message),
                other => other,
            })
    }

    fn build(path: PathBuf, text: String, bos_token: String, eos_token: String) -> Result<Self> {
        let env = super::chat_jinja::environment("chat", &text)
            .map_err(|e| bad(&path, format!("the chat template does not parse: {e:#}")))?;
        Ok(Self {
            env,
            bos_token,
            eos_token,
            path,
            text_image: None,
        })
    }

    /// Checks that the server's turn carries its prompt: the probe turn's
    /// rendering holds the probe's text. A template that reads a text part
    /// by another key renders no prompt (Pixtral's first hub revision takes
    /// `chunk["content"]`, transformers' parts carry `text`), and every
    /// request would be embedded as its image alone; transformers renders
    /// the same empty turn, so this is refused, naming the file.
    pub fn check_renders_prompt(&self) -> Result<()> {
        let rendered = self.render_user_turn(PROBE)?;
        if rendered.contains(PROBE) {
            Ok(())
        } else {
            Err(bad(
                &self.path,
                format!(
                    "the chat template drops the prompt: one user turn of an image and the text {PROBE:?} renders as {rendered:?} (does it read the text part by a key other than `text`?)"
                ),
            ))
        }
    }

    /// The placeholder of a string-content template, if that is how it is
    /// rendered.
    pub fn text_image(&self) -> Option<&str> {
        self.text_image.as_deref()
    }

    /// One user turn of the image, then `prompt`, ready for the assistant.
    pub fn render_user_turn(&self, prompt: &str) -> Result<String> {
        let rendered = match &self.text_image {
            Some(marker) => {
                let content = format!("{marker}{prompt}");
                let messages = [TextMessage {
                    role: "user",
                    content: &content,
                }];
                self.render(minijinja::Value::from_serialize(messages), true)
            }
            None => self.render(
                minijinja::Value::from_serialize(Self::typed_turn(prompt)),
                true,
            ),
        };
        rendered.map_err(|e| {
            ModelError::InvalidInput(format!(
                "the chat template of {} does not render one user turn: {e:#}",
                self.path.display()
            ))
        })
    }

    /// Any conversation (`messages` as transformers takes them), rendered
    /// as transformers' `render_jinja_template` renders it: `tools` and
    /// `documents` are None, the special tokens are variables.
    pub fn render_messages(
        &self,
        messages: &serde_json::Value,
        add_generation_prompt: bool,
    ) -> Result<String> {
        self.render(
            minijinja::Value::from_serialize(messages),
            add_generation_prompt,
        )
        .map_err(|e| {
            ModelError::InvalidInput(format!(
                "the chat template of {} does not render: {e:#}",
                self.path.display()
            ))
        })
    }

    fn render(
        &self,
        messages: minijinja::Value,
        add_generation_prompt: bool,
    ) -> std::result::Result<String, minijinja::Error> {
        self.env.get_template("chat")?.render(context! {
            messages => messages,
            tools => (),
            documents => (),
            add_generation_prompt => add_generation_prompt,
            bos_token => self.bos_token,
            eos_token => self.eos_token,
        })
    }

    fn typed_turn(prompt: &str) -> [Message<'_>; 1] {
        [Message {
            role: "user",
            content: vec![
                Part {
                    kind: "image",
                    text: None,
                },
                Part {
                    kind: "text",
                    text: Some(prompt),
                },
            ],
        }]
    }
}

/// How the rendered chat template marks the image, which a family's
/// processor then expands.
#[derive(Debug, Clone, Copy)]
pub enum ImageSlot<'a> {
    /// The image token itself (Qwen-VL, LLaVA, Pixtral).
    Token,
    /// A hub template that takes string content only: the turn is this
    /// text + the prompt, and the text stands for the image token, as the
    /// family's processor replaces it (Phi-4-multimodal's `<|image_1|>`).
    StringContent(&'a str),
    /// A marker of the template that the processor replaces with text of
    /// its own before tokenising (Aya-Vision's `<image>`).
    Marker(&'a str),
    /// A string-content template whose turn is `content` + the prompt, and
    /// `marker` in it replaced as [`ImageSlot::Marker`] is (InternVL's
    /// original layout: `<image>\n`, then `<image>` expanded).
    StringMarker { content: &'a str, marker: &'a str },
}

impl ImageSlot<'_> {
    /// The text a string-content slot puts before the prompt.
    fn text_image(&self) -> Option<&str> {
        match *self {
            ImageSlot::StringContent(text) | ImageSlot::StringMarker { content: text, .. } => {
                Some(text)
            }
            _ => None,
        }
    }
}

/// What one image becomes in the token ids, as the family's processor
/// gives it; the prompter expands the template's slot with it.
#[derive(Debug, Clone)]
pub enum ImageText {
    /// The image token repeated once per image feature.
    Repeated(usize),
    /// The image token replaced by these ids (a layout of image and marker
    /// tokens, e.g. Pixtral's rows closed by `[IMG_BREAK]`).
    Ids(Vec<u32>),
    /// The template's [`ImageSlot::Marker`] replaced by this text, tokenised
    /// with the rest.
    Text(String),
}

/// The text side of a chat VLM's processor: the chat template, the
/// tokenizer, and where the image goes ([`ImageSlot`]), which each item's
/// [`ImageText`] fills.
pub struct ImagePrompter {
    template: ChatTemplate,
    tokenizer: tokenizers::Tokenizer,
    image_token_id: u32,
    /// The image token's text, which a string-content template's
    /// placeholder becomes before tokenising.
    image_token: String,
    /// The template's marker a processor replaces with text, if any.
    marker: Option<String>,
    /// What a prompt must not hold: the image token, the template's
    /// placeholder, and the family's own layout tokens ([`Self::reserve`]).
    markers: ImageMarkers,
    /// Text the processor puts before the rendered template
    /// ([`Self::set_prefix`]).
    prefix: String,
    /// Whether the tokenizer adds its special tokens (BOS) to the rendered
    /// text ([`Self::set_special_tokens`]).
    special_tokens: bool,
}

impl ImagePrompter {
    /// The template and `tokenizer.json` of the checkpoint in `dir`, whose
    /// image placeholder token is `image_token_id`, with the image in
    /// `slot`; the template must render that slot for an image turn, or no
    /// prompt could carry the image.
    pub fn load(dir: &Path, image_token_id: u32, slot: ImageSlot<'_>) -> Result<Self> {
        let template = ChatTemplate::load_with(dir, slot.text_image())?.ok_or_else(|| ModelError::Config {
            path: dir.to_path_buf(),
            message: "no chat template (chat_template.jinja, chat_template.json or tokenizer_config.json's chat_template): a chat VLM checkpoint ships one".into(),
        })?;
        Self::with_template(dir, template, image_token_id, slot)
    }

    /// As [`Self::load`] with a `template` the family gives, for a
    /// checkpoint whose code formats its prompt itself rather than through
    /// the tokenizer's chat template (Sa2VA's `templates.py`).
    pub fn with_template(
        dir: &Path,
        template: ChatTemplate,
        image_token_id: u32,
        slot: ImageSlot<'_>,
    ) -> Result<Self> {
        let text_image = slot.text_image();
        let path = dir.join("tokenizer.json");
        let tokenizer =
            tokenizers::Tokenizer::from_file(&path).map_err(|e| ModelError::Tokenizer {
                dir: dir.to_path_buf(),
                message: e.to_string(),
            })?;
        let image_token =
            tokenizer
                .id_to_token(image_token_id)
                .ok_or_else(|| ModelError::Config {
                    path: path.clone(),
                    message: format!(
                        "the image token id {image_token_id} is not in the vocabulary"
                    ),
                })?;
        let marker = match slot {
            ImageSlot::Marker(marker) | ImageSlot::StringMarker { marker, .. } => {
                Some(marker.to_string())
            }
            _ => None,
        };
        let markers = ImageMarkers::new(
            [Some(image_token.as_str()), text_image, marker.as_deref()]
                .into_iter()
                .flatten(),
        );
        let prompter = Self {
            template,
            tokenizer,
            image_token_id,
            image_token,
            marker,
            markers,
            prefix: String::new(),
            special_tokens: true,
        };
        prompter.template.check_renders_prompt()?;
        let probe = PROBE;
        let rendered = match &prompter.marker {
            Some(marker) => prompter
                .template
                .render_user_turn(probe)?
                .contains(marker.as_str()),
            None => prompter
                .ids(probe, &ImageText::Repeated(1))?
                .contains(&image_token_id),
        };
        if !rendered {
            let what = match &prompter.marker {
                Some(marker) => format!("`{marker}`"),
                None => format!("image token (id {image_token_id})"),
            };
            return Err(ModelError::Config {
                path: dir.to_path_buf(),
                message: format!("the chat template renders no {what} for an image turn"),
            });
        }
        Ok(prompter)
    }

    /// What a prompt must not hold ([`ImageMarkers`]).
    pub fn markers(&self) -> &ImageMarkers {
        &self.markers
    }

    /// Adds the family's own image-layout strings to [`Self::markers`].
    pub fn reserve<S: Into<String>>(&mut self, strings: impl IntoIterator<Item = S>) {
        self.markers.extend(strings);
    }

    /// Adds the text of the vocabulary's tokens `ids` (layout tokens the
    /// family places around an image) to [`Self::markers`].
    pub fn reserve_ids(&mut self, ids: impl IntoIterator<Item = u32>) {
        let strings: Vec<String> = ids
            .into_iter()
            .filter_map(|id| self.tokenizer.id_to_token(id))
            .collect();
        self.markers.extend(strings);
    }

    /// Text the family's processor puts before the rendered template, as
    /// Janus's default system prompt (tokenised with it, after any BOS the
    /// tokenizer adds).
    pub fn set_prefix(&mut self, prefix: &str) {
        self.prefix = prefix.to_string();
    }

    /// Whether the tokenizer adds its special tokens to the rendered turn:
    /// off for a template that writes its own BOS (Gemma's), tokenised as
    /// transformers' `apply_chat_template(tokenize=True)` does, without
    /// them.
    pub fn set_special_tokens(&mut self, add: bool) {
        self.special_tokens = add;
    }

    /// The id of a token of the vocabulary (special tokens included).
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.tokenizer.token_to_id(token)
    }

    /// The ids of one user turn (image, then `prompt`), the image's slot
    /// filled with `image`.
    pub fn ids(&self, prompt: &str, image: &ImageText) -> Result<Vec<u32>> {
        let mut text = self.prefix.clone() + &self.template.render_user_turn(prompt)?;
        let placeholder = match (image, &self.marker) {
            (ImageText::Text(image_text), Some(marker)) => {
                let text = text.replace(marker.as_str(), image_text);
                return Ok(self.encode(&text)?.get_ids().to_vec());
            }
            (ImageText::Repeated(n), None) => vec![self.image_token_id; *n],
            (ImageText::Ids(ids), None) => ids.clone(),
            _ => {
                return Err(ModelError::InvalidInput(
                    "the image text does not match the template's image slot".into(),
                ));
            }
        };
        if let Some(marker) = self.template.text_image() {
            text = text.replace(marker, &self.image_token);
        }
        let encoding = self.encode(&text)?;
        let mut ids = Vec::with_capacity(encoding.len() + placeholder.len());
        for &id in encoding.get_ids() {
            if id == self.image_token_id {
                ids.extend_from_slice(&placeholder);
            } else {
                ids.push(id);
            }
        }
        Ok(ids)
    }

    /// The text of `ids`, special tokens written out.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.tokenizer
            .decode(ids, false)
            .map_err(|e| ModelError::Tokenizer {
                dir: Default::default(),
                message: e.to_string(),
            })
    }

    fn encode(&self, text: &str) -> Result<tokenizers::Encoding> {
        self.tokenizer
            .encode(text, self.special_tokens)
            .map_err(|e| ModelError::Tokenizer {
                dir: Default::default(),
                message: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("embed-server-chat-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// A template in the style of the Qwen-VL family: a default system turn,
    /// typed content parts, the vision markers and a generation prompt. The
    /// expected strings of these tests are what transformers 5.23's
    /// `render_jinja_template` gives for the same template and turn.
    const QWEN_STYLE: &str = "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

    #[test]
    fn one_user_turn_renders_as_transformers_does() {
        let t =
            ChatTemplate::new("t".into(), QWEN_STYLE.into(), String::new(), String::new()).unwrap();
        assert_eq!(
            t.render_user_turn("Focus on the arm.").unwrap(),
            "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Focus on the arm.<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn blocks_are_trimmed_and_python_methods_and_specials_work() {
        let text = "{{ bos_token }}\n{% for m in messages %}\n  {% for c in m.content %}\n    {% if c.type == 'text' %}[INST] {{ c.text.strip() | upper }} [/INST]{% endif %}\n  {% endfor %}\n{% endfor %}";
        let t = ChatTemplate::new("t".into(), text.into(), "<s>".into(), "</s>".into()).unwrap();
        assert_eq!(
            t.render_user_turn("  hi  ").unwrap(),
            "<s>\n[INST] HI [/INST]"
        );
    }

    #[test]
    fn templates_are_found_where_transformers_looks_and_bad_ones_are_named() {
        let d = dir("find");
        assert!(ChatTemplate::load(&d).unwrap().is_none());
        std::fs::write(
            d.join("tokenizer_config.json"),
            serde_json::json!({
                "bos_token": {"content": "<B>"},
                "chat_template": [{"name": "tool_use", "template": "no"}, {"name": "default", "template": "{{ bos_token }}{{ messages[0].content[1].text }}"}],
            })
            .to_string(),
        )
        .unwrap();
        let t = ChatTemplate::load(&d).unwrap().unwrap();
        assert_eq!(t.render_user_turn("x").unwrap(), "<B>x");
        std::fs::write(
            d.join("chat_template.json"),
            r#"{"chat_template": "json:{{ messages[0].role }}"}"#,
        )
        .unwrap();
        assert_eq!(
            ChatTemplate::load(&d)
                .unwrap()
                .unwrap()
                .render_user_turn("x")
                .unwrap(),
            "json:user"
        );
        std::fs::write(
            d.join("chat_template.jinja"),
            "jinja:{{ add_generation_prompt }}",
        )
        .unwrap();
        assert_eq!(
            ChatTemplate::load(&d)
                .unwrap()
                .unwrap()
                .render_user_turn("x")
                .unwrap(),
            "jinja:True"
        );
        std::fs::write(
            d.join("chat_template.jinja"),
            "{% if messages[0].role == 'user' %}{{ raise_exception('no user turns') }}{% endif %}",
        )
        .unwrap();
        let err = ChatTemplate::load(&d).unwrap_err().to_string();
        assert!(
            err.contains("chat_template.jinja") && err.contains("no user turns"),
            "{err}"
        );
        std::fs::write(d.join("chat_template.jinja"), "{% for %}").unwrap();
        let err = ChatTemplate::load(&d).unwrap_err().to_string();
        assert!(err.contains("does not parse"), "{err}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_template_that_drops_the_prompt_is_refused_by_name() {
        // Pixtral's first hub revision reads a text part's `content`; the
        // server's parts (as transformers') carry `text`.
        let text = "{{ bos_token }}{% for m in messages %}[INST]{% for c in m['content'] %}{% if c['type'] == 'text' %}{{ c['content'] }}{% elif c['type'] == 'image' %}[IMG]{% endif %}{% endfor %}[/INST]{% endfor %}";
        let t = ChatTemplate::new("old.jinja".into(), text.into(), "<s>".into(), "</s>".into())
            .expect("loads: it renders a turn");
        assert_eq!(t.render_user_turn("Hi").unwrap(), "<s>[INST][IMG][/INST]");
        let err = t.check_renders_prompt().unwrap_err().to_string();
        assert!(
            err.contains("old.jinja") && err.contains("drops the prompt"),
            "{err}"
        );
        let t =
            ChatTemplate::new("t".into(), QWEN_STYLE.into(), String::new(), String::new()).unwrap();
        t.check_renders_prompt().unwrap();
    }

    #[test]
    fn string_content_templates_get_the_image_placeholder_before_the_prompt() {
        let d = dir("text");
        std::fs::write(
            d.join("chat_template.jinja"),
            "{% for m in messages %}{{ '<|' + m['role'] + '|>' + m['content'] + '<|end|>' }}{% endfor %}{% if add_generation_prompt %}<|assistant|>{% endif %}",
        )
        .unwrap();
        assert!(ChatTemplate::load(&d).is_err());
        let t = ChatTemplate::load_with(&d, Some("<|image_1|>"))
            .unwrap()
            .unwrap();
        assert_eq!(t.text_image(), Some("<|image_1|>"));
        assert_eq!(
            t.render_user_turn("Hi").unwrap(),
            "<|user|><|image_1|>Hi<|end|><|assistant|>"
        );
        // A typed template stays typed.
        std::fs::write(d.join("chat_template.jinja"), QWEN_STYLE).unwrap();
        let t = ChatTemplate::load_with(&d, Some("<|image_1|>"))
            .unwrap()
            .unwrap();
        assert_eq!(t.text_image(), None);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
