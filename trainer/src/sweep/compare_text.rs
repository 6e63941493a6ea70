//! `sweep compare`'s tables as text: one CSV per table (full precision,
//! empty cells for missing values) and `compare.md` with all of them, the
//! notes and the figures.

use std::fmt::Write as _;

use super::cross_model::{KindScore, Pair, Score};
use super::model::ModelKind;
use super::{Row, csv, csv_field, markdown_table};
use crate::report::stats::{Bootstrap, Estimate};
use crate::report::{cell, num};

/// Everything `compare` computed, to be written.
pub(crate) struct Tables<'a> {
    pub tasks: &'a [String],
    pub notes: &'a [String],
    pub bootstrap: &'a Bootstrap,
    /// Models and references, ranked.
    pub scores: &'a [Score],
    pub pairs: &'a [Pair],
    pub kinds: &'a [KindScore],
    /// Every model's combinations with the references, ranked.
    pub combinations: &'a [Row],
    /// Each combination averaged over models, ranked.
    pub averaged: &'a [Row],
}

fn kind_name(kind: Option<ModelKind>, reference: bool) -> &'static str {
    match (kind, reference) {
        (_, true) => "reference",
        (Some(k), false) => k.as_str(),
        (None, false) => "unknown",
    }
}

fn opt(v: Option<f64>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

fn estimate_csv(e: Option<Estimate>) -> String {
    match e {
        Some(e) => format!("{},{},{}", e.point, e.lower, e.upper),
        None => ",,".into(),
    }
}

fn estimate_md(e: Option<Estimate>) -> String {
    match e {
        Some(e) => format!("{} | [{}, {}]", num(e.point), num(e.lower), num(e.upper)),
        None => "— | —".into(),
    }
}

fn model_md(s: &Score) -> String {
    let name = cell(&s.label);
    if s.reference {
        format!("**{name}**")
    } else if s.random_weights {
        format!("{name} (random weights)")
    } else {
        name
    }
}

impl Tables<'_> {
    /// `(file name, contents)` of every table.
    pub(crate) fn files(&self) -> Vec<(String, String)> {
        vec![
            ("models.csv".into(), self.models_csv()),
            ("best_per_task.csv".into(), self.best_csv()),
            ("pairwise.csv".into(), self.pairs_csv()),
            ("kinds.csv".into(), self.kinds_csv()),
            (
                "combinations.csv".into(),
                csv(self.combinations, self.tasks),
            ),
            (
                "combinations_averaged.csv".into(),
                csv(self.averaged, self.tasks),
            ),
            ("compare.md".into(), self.markdown()),
        ]
    }

    fn models_csv(&self) -> String {
        let mut out = String::from(
            "rank,model,kind,random_weights,tasks,iqm,iqm_lower,iqm_upper,mean,mean_lower,mean_upper,median_all,values\n",
        );
        for (i, s) in self.scores.iter().enumerate() {
            let _ = writeln!(
                out,
                "{},{},{},{},{},{},{},{},{}",
                i + 1,
                csv_field(&s.label),
                csv_field(kind_name(s.kind, s.reference)),
                s.random_weights,
                s.best.len(),
                estimate_csv(s.iqm),
                estimate_csv(s.mean),
                opt(s.median()),
                s.values.len()
            );
        }
        out
    }

    fn best_csv(&self) -> String {
        let mut out = String::from("model,kind,task,best_probe_mse,combination\n");
        for s in self.scores {
            for task in self.tasks {
                let (value, combination) = s
                    .best
                    .get(task)
                    .map(|b| (b.value.to_string(), b.combination.clone()))
                    .unwrap_or_default();
                let _ = writeln!(
                    out,
                    "{},{},{},{value},{}",
                    csv_field(&s.label),
                    csv_field(kind_name(s.kind, s.reference)),
                    csv_field(task),
                    csv_field(&combination)
                );
            }
        }
        out
    }

    fn pairs_csv(&self) -> String {
        let mut out = String::from("model_a,model_b,tasks,a_wins,b_wins,ties,mean_difference\n");
        for p in self.pairs {
            let _ = writeln!(
                out,
                "{},{},{},{},{},{},{}",
                csv_field(&p.a),
                csv_field(&p.b),
                p.tasks,
                p.a_wins,
                p.b_wins,
                p.tasks - p.a_wins - p.b_wins,
                opt(p.mean_difference)
            );
        }
        out
    }

    fn kinds_csv(&self) -> String {
        let mut out = String::from(
            "kind,models,runs,iqm_all,iqm_all_lower,iqm_all_upper,iqm_best,iqm_best_lower,iqm_best_upper\n",
        );
        for k in self.kinds {
            let _ = writeln!(
                out,
                "{},{},{},{},{}",
                csv_field(kind_name(k.kind, false)),
                csv_field(&k.models.join(" ")),
                k.runs,
                estimate_csv(k.all),
                estimate_csv(k.best)
            );
        }
        out
    }

    fn markdown(&self) -> String {
        let b = self.bootstrap;
        let ci = format!("{:.0}% CI", 100.0 * b.confidence);
        let models: Vec<&Score> = self.scores.iter().filter(|s| !s.reference).collect();
        let mut md = String::from("# Sweeps compared: action-probe MSE across models\n\n");
        let _ = writeln!(
            md,
            "{} models, {} task(s): {}. Lower is better everywhere. IQM: the mean of the middle \
             50% (25% trimmed from each end); intervals: {ci} percentile intervals of {} \
             bootstrap replicates (ChaCha8 seed {}).\n",
            models.len(),
            self.tasks.len(),
            self.tasks.join(", "),
            b.reps,
            b.seed
        );
        for note in self.notes {
            let _ = writeln!(md, "{note}\n");
        }

        md.push_str("## Models ranked by their best combination per task (Fig. 3b)\n\n");
        md.push_str(
            "Per task each model's lowest final probe MSE over its combinations, aggregated over \
             tasks; the bootstrap redraws tasks. `median` is the median over every combination \
             and task (Fig. 3a). References in bold.\n\n",
        );
        md.push_str("| rank | model | kind | tasks | IQM of bests | ");
        let _ = write!(md, "{ci} | mean of bests | {ci} | median of all |");
        for task in self.tasks {
            let _ = write!(md, " best on {} |", cell(task));
        }
        md.push_str("\n|---:|---|---|---:|---:|---|---:|---|---:|");
        md.push_str(&"---|".repeat(self.tasks.len()));
        md.push('\n');
        for (i, s) in self.scores.iter().enumerate() {
            let _ = write!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} |",
                i + 1,
                model_md(s),
                kind_name(s.kind, s.reference),
                s.best.len(),
                estimate_md(s.iqm),
                estimate_md(s.mean),
                s.median().map_or_else(|| "—".into(), num)
            );
            for task in self.tasks {
                let text = match s.best.get(task) {
                    Some(b) if s.reference => num(b.value),
                    Some(b) => format!("{} (`{}`)", num(b.value), cell(&b.combination)),
                    None => "—".into(),
                };
                let _ = write!(md, " {text} |");
            }
            md.push('\n');
        }

        md.push_str("\n## Pairwise: each model's best per task against each other's\n\n");
        md.push_str(
            "Row model against column model: tasks where the row's best is lower / tasks both \
             have, and the mean difference of the bests (row minus column; negative: the row is \
             better).\n\n",
        );
        md.push_str("| model |");
        for m in &models {
            let _ = write!(md, " {} |", cell(&m.label));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(models.len()));
        md.push('\n');
        for a in &models {
            let _ = write!(md, "| {} |", model_md(a));
            for b in &models {
                let text = self
                    .pairs
                    .iter()
                    .find(|p| p.a == a.label && p.b == b.label)
                    .map_or_else(
                        || "—".to_string(),
                        |p| match p.mean_difference {
                            Some(d) => format!("{}/{} ({})", p.a_wins, p.tasks, num(d)),
                            None => "0/0".into(),
                        },
                    );
                let _ = write!(md, " {text} |");
            }
            md.push('\n');
        }

        md.push_str("\n## By kind of model (image encoders, chat VLMs, embedding VLMs)\n\n");
        let _ = writeln!(
            md,
            "| kind | models | runs | IQM of every combination | {ci} | IQM of the models' bests | {ci} |"
        );
        md.push_str("|---|---|---:|---:|---|---:|---|\n");
        for k in self.kinds {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} |",
                kind_name(k.kind, false),
                cell(&k.models.join(", ")),
                k.runs,
                estimate_md(k.all),
                estimate_md(k.best)
            );
        }

        md.push_str("\n## Figures\n\n");
        for (file, what) in [
            (
                "probe_by_model.png",
                "every combination and task per model, LAPO as lines (Fig. 3a)",
            ),
            (
                "best_by_model.png",
                "IQM of the per-task bests with CI (Fig. 3b)",
            ),
            ("probe_by_kind.png", "every combination per kind of model"),
            ("ranking.png", "every model's combinations ranked"),
        ] {
            let _ = writeln!(md, "![{file}]({file})\n\n{what}.\n");
        }

        md.push_str("## Every combination of every model (appendix ranking)\n\n");
        md.push_str(&markdown_table(self.combinations, self.tasks));
        md.push_str("\n## Each combination averaged over the models that ran it\n\n");
        md.push_str(&markdown_table(self.averaged, self.tasks));
        md
    }
}
