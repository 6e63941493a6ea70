//! `report.md`: the tables, the plots and the run list as Markdown.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use super::stats::Estimate;
use super::{Summary, plots};

/// A number to four significant digits.
pub(crate) fn num(x: f64) -> String {
    let a = x.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{x:.3e}")
    } else {
        let decimals = (3 - a.log10().floor() as i32).max(0) as usize;
        format!("{x:.decimals$}")
    }
}

pub(crate) fn cell(text: &str) -> String {
    text.replace('|', "\\|")
}

fn estimate_cells(e: Option<Estimate>) -> String {
    match e {
        Some(e) => format!("{} | [{}, {}]", num(e.point), num(e.lower), num(e.upper)),
        None => "— | —".into(),
    }
}

pub(crate) fn markdown(summary: &Summary) -> String {
    let b = &summary.bootstrap;
    let tasks: BTreeSet<&str> = summary.runs.iter().map(|r| r.task.as_str()).collect();
    let mut md = String::new();
    let _ = writeln!(md, "# Results\n");
    let _ = writeln!(
        md,
        "{} runs, {} methods, {} tasks. IQM: the mean of the middle 50% of all runs' scores \
         pooled over tasks (25% trimmed from each end, as scipy's `trim_mean`); mean: the mean \
         over tasks of each task's mean. Intervals: {:.0}% percentile intervals of a bootstrap \
         that redraws each task's runs with replacement within that task ({} replicates, \
         ChaCha8 seed {}), as rliable (Agarwal et al. 2021).\n",
        summary.runs.len(),
        summary.colours.len(),
        tasks.len(),
        100.0 * b.confidence,
        b.reps,
        b.seed
    );
    for table in &summary.tables {
        if table.rows.is_empty() {
            continue;
        }
        let better = if table.lower_is_better {
            "lower is better"
        } else {
            "higher is better"
        };
        let _ = writeln!(md, "## {} ({better})\n", table.metric);
        let counts = table
            .rows
            .iter()
            .any(|r| r.num_labeled_trajectories.is_some());
        let ci = format!("{:.0}% CI", 100.0 * b.confidence);
        if counts {
            let _ = writeln!(
                md,
                "| method | labelled trajectories | runs | tasks | IQM | {ci} | mean | {ci} |"
            );
            let _ = writeln!(md, "|---|---:|---:|---:|---:|---|---:|---|");
        } else {
            let _ = writeln!(md, "| method | runs | tasks | IQM | {ci} | mean | {ci} |");
            let _ = writeln!(md, "|---|---:|---:|---:|---|---:|---|");
        }
        for row in &table.rows {
            let n = row
                .num_labeled_trajectories
                .map(|n| format!("{n} | "))
                .unwrap_or_default();
            let _ = writeln!(
                md,
                "| {} | {n}{} | {} | {} | {} |",
                cell(&row.method),
                row.runs,
                row.tasks,
                estimate_cells(row.iqm),
                estimate_cells(row.mean)
            );
        }
        let missing: Vec<String> = table
            .rows
            .iter()
            .filter(|r| r.missing > 0)
            .map(|r| format!("{} ({})", r.method, r.missing))
            .collect();
        if !missing.is_empty() {
            let _ = writeln!(
                md,
                "\nRuns left out for a non-finite value: {}.",
                missing.join(", ")
            );
        }
        let _ = writeln!(md);
    }
    if !summary.plots.is_empty() {
        let _ = writeln!(md, "## Plots\n");
        for plot in &summary.plots {
            let _ = writeln!(md, "![{plot}]({plot})\n");
        }
        let colours: Vec<String> = summary
            .colours
            .iter()
            .map(|(m, c)| format!("{m} `{c}`"))
            .collect();
        let _ = writeln!(md, "Colours: {}.", colours.join(", "));
        if !summary.plots_have_text {
            let _ = writeln!(
                md,
                "\nThe plots carry no text: no font was found (install Debian's `fonts-dejavu-core` \
                 or set `{}`). x: training step, method or labelled trajectories; y: the metric.",
                plots::FONT_ENV
            );
        }
        let _ = writeln!(md);
    }
    let _ = writeln!(md, "## Runs\n");
    let _ = writeln!(
        md,
        "| run | method | task | seed | steps | final probe MSE | final FDM loss |"
    );
    let _ = writeln!(md, "|---|---|---|---:|---:|---:|---:|");
    for r in &summary.runs {
        // A run with a LAM summary but no finite value diverged; one
        // without a LAM (an evaluation only) has nothing to show.
        let opt = |x: Option<f64>| match (x, r.steps) {
            (Some(x), _) => num(x),
            (None, Some(_)) => "diverged".into(),
            (None, None) => "—".into(),
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            cell(&r.dir.display().to_string()),
            cell(&r.method),
            cell(&r.task),
            r.seed,
            r.steps.map_or_else(|| "—".into(), |s| s.to_string()),
            opt(r.final_probe_mse),
            opt(r.final_fdm_loss)
        );
    }
    if !summary.unfinished.is_empty() {
        let _ = writeln!(md, "\n## Unfinished runs (left out)\n");
        for u in &summary.unfinished {
            let _ = writeln!(md, "- {}: {}", cell(&u.dir.display().to_string()), u.why);
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_keep_four_significant_digits() {
        assert_eq!(num(0.125), "0.1250");
        assert_eq!(num(12.3456), "12.35");
        assert_eq!(num(0.0), "0");
        assert_eq!(num(1.5e-5), "1.500e-5");
        assert_eq!(num(2500.0), "2500");
    }
}
