//! The text a family's processor reads as image layout, which a user's
//! prompt must not carry.
//!
//! transformers' processors find their image placeholders (`<image>`,
//! `<|image_pad|>`, `[IMG]`, `<|image_1|>`, ...) by searching the rendered
//! text, so a prompt holding one as plain text gets image tokens of its own
//! and no image features to fill them: transformers raises, and so did we,
//! for the whole batch. Encoding the prompt so such strings stay text would
//! give ids transformers never gives for that prompt, so the served vector
//! would match no reference; refusing the item (400, naming the string) is
//! the one answer that is both safe and faithful. Each family lists its
//! strings ([`ImageMarkers`]); the service checks every prompt against them
//! in one place before any tokenising.

use super::ModelError;

/// The strings a family's processor reads as image layout: its placeholder
/// (as the template writes it and as its token), the tokens it expands or
/// lays out around an image, and any alias the processor replaces.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ImageMarkers(Vec<String>);

static NONE: ImageMarkers = ImageMarkers(Vec::new());

impl ImageMarkers {
    pub fn new<S: Into<String>>(strings: impl IntoIterator<Item = S>) -> Self {
        let mut markers = Self::default();
        markers.extend(strings);
        markers
    }

    /// A family without image placeholders (encoders, text-only models).
    pub fn none() -> &'static Self {
        &NONE
    }

    /// Adds `strings` (empty ones are ignored: they would match any text).
    pub fn extend<S: Into<String>>(&mut self, strings: impl IntoIterator<Item = S>) {
        for s in strings {
            let s = s.into();
            if !s.is_empty() && !self.0.contains(&s) {
                self.0.push(s);
            }
        }
    }

    pub fn strings(&self) -> &[String] {
        &self.0
    }

    /// The first marker `prompt` holds, as a [`ModelError::ImageMarkerInPrompt`].
    pub fn check(&self, prompt: &str) -> Result<(), ModelError> {
        match self.0.iter().find(|m| prompt.contains(m.as_str())) {
            Some(marker) => Err(ModelError::ImageMarkerInPrompt {
                marker: marker.clone(),
            }),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_prompt_holding_a_marker_is_refused_by_name() {
        let markers = ImageMarkers::new(["<image>", "", "[IMG]", "<image>"]);
        assert_eq!(markers.strings(), ["<image>", "[IMG]"]);
        assert!(markers.check("describe the image").is_ok());
        assert!(markers.check("an IMG tag, <img>").is_ok());
        let err = markers.check("look: [IMG] here").unwrap_err();
        assert!(err.to_string().contains("`[IMG]`"), "{err}");
        assert!(ImageMarkers::none().check("<image>").is_ok());
    }
}
