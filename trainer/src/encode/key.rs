//! The dataset key of a set of embeddings: readable enough to pick by eye in
//! `h5ls`, safe as an HDF5 link name and a file name, and unique through a
//! short hash of everything that changes the vectors.

use std::fmt::Write as _;

/// Bumped when the key's recipe changes, so old keys never collide with new.
const KEY_VERSION: u32 = 1;

/// Everything that determines a frame's embedding, besides the frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeySpec {
    /// `model.name` from the server's `GET /info` (a hub id or folder name).
    pub model: String,
    pub revision: Option<String>,
    /// The table name of the prompt (`best`, `custom`, ...), if any.
    pub prompt_name: Option<String>,
    /// The filled prompt sent with every frame, if any.
    pub prompt: Option<String>,
    pub layer: i64,
    /// `prompt` or `generated`.
    pub source: String,
    /// `mean` or `last`.
    pub reduce: String,
    /// The model's input size (height, width), from `GET /info`; `None`
    /// for a text embedding (a task instruction through a text tower).
    pub image_size: Option<(usize, usize)>,
}

/// Lower-case ASCII letters and digits, every other run of characters one
/// `-`, at most `max` characters: safe in HDF5 paths and file names.
fn slug(text: &str, max: usize) -> String {
    let mut out = String::new();
    for c in text.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('-') && !out.is_empty() {
            out.push('-');
        }
    }
    out.truncate(max);
    out.trim_end_matches('-').to_string()
}

/// 64-bit FNV-1a: stable across platforms and releases (unlike std's hasher).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x100000001b3)
    })
}

impl KeySpec {
    /// Every field, one `name=value` line each: what the hash covers.
    fn canonical(&self) -> String {
        let mut s = format!("promptlam-embedding-key v{KEY_VERSION}\n");
        let _ = writeln!(s, "model={}", self.model);
        let _ = writeln!(s, "revision={}", self.revision.as_deref().unwrap_or(""));
        let _ = writeln!(s, "prompt={}", self.prompt.as_deref().unwrap_or(""));
        let _ = writeln!(s, "layer={}", self.layer);
        let _ = writeln!(s, "source={}", self.source);
        let _ = writeln!(s, "reduce={}", self.reduce);
        match self.image_size {
            Some((h, w)) => {
                let _ = writeln!(s, "image_size={h}x{w}");
            }
            None => s.push_str("input=text\n"),
        }
        s
    }

    /// `MODEL[-REV]__PROMPT__layerL-SOURCE-REDUCE-HxW__HASH`, e.g.
    /// `allenai-molmo-7b-d-0924__best__layer-2-prompt-mean-336x336__1f0c3a9b2e`;
    /// `text` instead of `HxW` for a text embedding.
    /// The prompt part is the template's name (a slug of the text for custom
    /// prompts, `noprompt` without one); the hash tells apart what the
    /// readable part shortens.
    pub fn key(&self) -> String {
        let mut model = slug(&self.model, 40);
        if let Some(rev) = self.revision.as_deref().map(|r| slug(r, 8))
            && !rev.is_empty()
        {
            model = format!("{model}-{rev}");
        }
        let prompt = match (&self.prompt, self.prompt_name.as_deref()) {
            (None, _) => "noprompt".to_string(),
            (Some(_), Some(name)) if name != "custom" => slug(name, 24),
            (Some(text), _) => format!("custom-{}", slug(text, 24)),
        };
        let hash = fnv1a(self.canonical().as_bytes());
        let input = match self.image_size {
            Some((h, w)) => format!("{h}x{w}"),
            None => "text".to_string(),
        };
        format!(
            "{model}__{prompt}__layer{}-{}-{}-{input}__{:010x}",
            self.layer,
            slug(&self.source, 12),
            slug(&self.reduce, 12),
            hash >> 24
        )
    }
}

/// The source part (`prompt`, `generated`, `otter`) of a key that
/// [`KeySpec::key`] made, so a report can name a run by what its target is
/// (OTTER's features are a method of their own); `None` for any other text.
pub fn key_source(key: &str) -> Option<&str> {
    let mut parts = key.split("__");
    let (_model, _prompt, recipe) = (parts.next()?, parts.next()?, parts.next()?);
    let layer = recipe.strip_prefix("layer")?;
    let layer = layer.strip_prefix('-').unwrap_or(layer);
    let digits = layer.find(|c: char| !c.is_ascii_digit())?;
    let rest = layer[digits..].strip_prefix('-').filter(|_| digits > 0)?;
    rest.split('-').next().filter(|s| !s.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> KeySpec {
        KeySpec {
            model: "allenai/Molmo-7B-D-0924".into(),
            revision: Some("ac032b93b84a7f10c9578ec59f9f20ee9a8990a2".into()),
            prompt_name: Some("best".into()),
            prompt: Some(
                "Do not describe background features. Focus on the robot arm and the drawer."
                    .into(),
            ),
            layer: -2,
            source: "prompt".into(),
            reduce: "mean".into(),
            image_size: Some((336, 336)),
        }
    }

    #[test]
    fn is_readable_safe_and_stable() {
        let key = spec().key();
        assert!(
            key.starts_with(
                "allenai-molmo-7b-d-0924-ac032b93__best__layer-2-prompt-mean-336x336__"
            ),
            "{key}"
        );
        assert!(
            key.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || "-_".contains(c)),
            "{key}"
        );
        assert_eq!(key.rsplit("__").next().map(str::len), Some(10));
        // The recipe is part of every stored key: it must not drift.
        assert_eq!(key, spec().key());
        assert_eq!(fnv1a(b"a"), 0xaf63dc4c8601ec8c);
    }

    #[test]
    fn every_field_changes_the_key() {
        let base = spec().key();
        let changes: [fn(&mut KeySpec); 9] = [
            |s| s.model = "other".into(),
            |s| s.revision = None,
            |s| s.prompt = Some("Segment a robot.".into()),
            |s| s.prompt = None,
            |s| s.layer = -1,
            |s| s.source = "generated".into(),
            |s| s.reduce = "last".into(),
            |s| s.image_size = Some((224, 224)),
            |s| s.image_size = None,
        ];
        for change in changes {
            let mut s = spec();
            change(&mut s);
            assert_ne!(s.key(), base, "{s:?}");
        }
        // The same filled text under two names is the same embedding, but
        // the readable part differs; the hash covers the text only.
        let mut custom = spec();
        custom.prompt_name = Some("custom".into());
        assert!(custom.key().contains("__custom-do-not-describe-backgrou__"));
        assert_eq!(custom.key().rsplit("__").next(), base.rsplit("__").next());
    }

    #[test]
    fn image_encoders_have_no_prompt_part() {
        let s = KeySpec {
            model: "dinov2".into(),
            revision: None,
            prompt_name: None,
            prompt: None,
            layer: -1,
            source: "prompt".into(),
            reduce: "last".into(),
            image_size: Some((32, 32)),
        };
        assert!(
            s.key()
                .starts_with("dinov2__noprompt__layer-1-prompt-last-32x32__"),
            "{}",
            s.key()
        );
    }

    #[test]
    fn text_embeddings_say_so_in_place_of_the_image_size() {
        let s = KeySpec {
            model: "t5-base".into(),
            revision: None,
            prompt_name: Some("instruction".into()),
            prompt: Some("open the drawer".into()),
            layer: -1,
            source: "prompt".into(),
            reduce: "mean".into(),
            image_size: None,
        };
        assert!(
            s.key()
                .starts_with("t5-base__instruction__layer-1-prompt-mean-text__"),
            "{}",
            s.key()
        );
    }

    #[test]
    fn the_source_reads_back_from_any_key() {
        for layer in [-12, -1, 0, 7] {
            for source in ["prompt", "generated", "otter"] {
                for image_size in [Some((336, 336)), None] {
                    let mut s = spec();
                    s.layer = layer;
                    s.source = source.into();
                    s.image_size = image_size;
                    assert_eq!(key_source(&s.key()), Some(source), "{}", s.key());
                }
            }
        }
        for not_a_key in ["vlm", "dinov2", "a__b__layer-x-prompt", "a__b__layer-1", ""] {
            assert_eq!(key_source(not_a_key), None, "{not_a_key}");
        }
    }

    #[test]
    fn slugs_collapse_and_trim() {
        assert_eq!(slug("  A/b..C  ", 40), "a-b-c");
        assert_eq!(slug("abc def", 4), "abc");
        assert_eq!(slug("///", 4), "");
    }
}
