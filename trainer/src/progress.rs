//! A progress bar for the stages, on stderr.

use indicatif::{ProgressBar, ProgressStyle};

use crate::stages::StageProgress;

pub struct Bar(ProgressBar);

impl Bar {
    pub fn new() -> Self {
        Self(ProgressBar::hidden())
    }
}

impl Default for Bar {
    fn default() -> Self {
        Self::new()
    }
}

impl StageProgress for Bar {
    fn start(&self, stage: &str, total_steps: usize, done: usize) {
        self.0
            .set_draw_target(indicatif::ProgressDrawTarget::stderr());
        self.0.set_length(total_steps as u64);
        self.0.set_position(done as u64);
        self.0.set_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} steps {per_sec} eta {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        self.0.set_prefix(stage.to_string());
    }

    fn step(&self, step: usize, values: &[(&str, f64)]) {
        self.0.set_position(step as u64);
        if step.is_multiple_of(10) {
            let shown: Vec<String> = values.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
            self.0.set_message(shown.join(" "));
        }
    }

    fn finish(&self) {
        self.0.finish_and_clear();
    }
}
