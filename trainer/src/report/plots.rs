//! PNG plots of the report, drawn with plotters' bitmap backend.
//!
//! Text (titles, tick labels, legends) needs a TrueType font: plotters'
//! `ab_glyph` renderer draws only fonts registered at run time, and the
//! report registers the first one it finds among [`FONT_ENV`] and
//! [`FONT_FILES`] (DejaVu Sans from Debian's `fonts-dejavu-core` first).
//! Without one the plots are drawn without any text; `report.md` then names
//! the colours.

use std::error::Error;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::register_font;

use super::ReportError;
use super::stats::Estimate;

/// Size of every plot, in pixels.
pub const WIDTH: u32 = 960;
pub const HEIGHT: u32 = 600;

/// A TrueType/OpenType font file to use for plot text, before [`FONT_FILES`].
pub const FONT_ENV: &str = "PROMPTLAM_REPORT_FONT";

/// Where Debian's packages put a sans-serif font: `fonts-dejavu-core`,
/// `fonts-liberation2`, `fonts-liberation`, `fonts-freefont-ttf`.
pub const FONT_FILES: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation2/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
];

/// The name the font is registered under. Not plotters' "sans-serif", so
/// that nothing falls back to a font that may be missing.
const FAMILY: &str = "promptlam-report";

/// Tableau's ten colours; method `i` gets `PALETTE[i % 10]`.
const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The colour of series `index`, as `#rrggbb`.
pub fn colour_name(index: usize) -> String {
    let (r, g, b) = PALETTE[index % PALETTE.len()];
    format!("#{r:02x}{g:02x}{b:02x}")
}

fn colour(index: usize) -> RGBColor {
    let (r, g, b) = PALETTE[index % PALETTE.len()];
    RGBColor(r, g, b)
}

/// Whether plots carry text, and in which registered font.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Text {
    font: Option<&'static str>,
}

impl Text {
    /// No text at all.
    pub const OFF: Text = Text { font: None };

    /// Text in the first font found (see the module docs); loaded and
    /// registered once per process.
    pub fn from_system() -> Text {
        static FONT: OnceLock<Option<&'static str>> = OnceLock::new();
        let font = *FONT.get_or_init(|| {
            let candidates = std::env::var_os(FONT_ENV)
                .map(PathBuf::from)
                .into_iter()
                .chain(FONT_FILES.iter().map(PathBuf::from));
            for path in candidates {
                let Ok(bytes) = std::fs::read(&path) else {
                    continue;
                };
                // plotters keeps registered fonts for the whole process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if register_font(FAMILY, FontStyle::Normal, bytes).is_ok() {
                    tracing::debug!(font = %path.display(), "plot font");
                    return Some(FAMILY);
                }
                tracing::warn!(font = %path.display(), "not a usable font; skipped");
            }
            tracing::warn!(
                "no font for plot text (install Debian's fonts-dejavu-core or set {FONT_ENV}); \
                 plots are drawn without text"
            );
            None
        });
        Text { font }
    }

    pub fn is_on(self) -> bool {
        self.font.is_some()
    }
}

/// One method's curve: mean over runs with a band, at increasing `x`.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    pub label: String,
    pub colour: usize,
    /// `(x, mean, band low, band high)`.
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// One method's estimates at several labelled-trajectory counts.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub colour: usize,
    pub points: Vec<(usize, Estimate)>,
}

/// One method's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub label: String,
    pub colour: usize,
    pub estimate: Estimate,
}

/// One group's scores, drawn as a box over a strip of dots (Fig. 5).
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub label: String,
    pub colour: usize,
    pub values: Vec<f64>,
}

/// One bar of a ranking (Fig. 11): a combination and its score.
#[derive(Debug, Clone, PartialEq)]
pub struct Ranked {
    pub label: String,
    pub colour: usize,
    pub value: f64,
}

/// Names x ticks.
type Names<'a> = &'a dyn Fn(&f64) -> String;
type DrawResult = Result<(), Box<dyn Error>>;
type Root<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws into `path` atomically: a temporary PNG beside it, then a rename.
fn render(path: &Path, draw: impl FnOnce(&Root<'_>) -> DrawResult) -> Result<(), ReportError> {
    let plot_err = |e: &dyn std::fmt::Display| ReportError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    // The encoder picks the format from the extension: keep `.png` last.
    let tmp = path.with_extension("tmp.png");
    let drawn = (|| -> DrawResult {
        let root = BitMapBackend::new(&tmp, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
        Ok(())
    })();
    if let Err(e) = drawn {
        let _ = std::fs::remove_file(&tmp);
        return Err(plot_err(&e));
    }
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|e| plot_err(&e))
}

/// `lo..hi` widened by 5% (or around a single value), for an axis.
fn padded(lo: f64, hi: f64) -> Range<f64> {
    let span = hi - lo;
    let pad = if span > 0.0 {
        0.05 * span
    } else {
        (0.1 * lo.abs()).max(1e-3)
    };
    (lo - pad)..(hi + pad)
}

/// Smallest and largest of `values` (`(0, 1)` when there are none).
fn extent(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo <= hi { (lo, hi) } else { (0.0, 1.0) }
}

/// The chart frame: title and label areas only when there is text.
fn builder<'a, 'b>(
    root: &'a Root<'b>,
    text: Text,
    title: &str,
) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut builder = ChartBuilder::on(root);
    builder.margin(18);
    if let Some(font) = text.font {
        builder
            .caption(title, (font, 24))
            .x_label_area_size(56)
            .y_label_area_size(80);
    }
    builder
}

/// Grid, and with text the tick labels and axis names. With `categories`,
/// `(names, n)`, x ticks fall on `0..n` (the key points of `-0.5..n-0.5`
/// with at most `n` ticks are the integers) and are named by `names`;
/// without, x ticks are written as whole numbers (training steps).
fn mesh(
    chart: &mut Chart<'_, '_>,
    text: Text,
    (x_desc, y_desc): (&str, &str),
    categories: Option<(Names<'_>, usize)>,
) -> DrawResult {
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(210, 210, 210));
    if let Some(font) = text.font {
        mesh.label_style((font, 15))
            .axis_desc_style((font, 17))
            .x_desc(x_desc)
            .y_desc(y_desc);
    }
    let whole = |x: &f64| format!("{x:.0}");
    match categories {
        Some((names, n)) => mesh.x_labels(n).x_label_formatter(names).max_light_lines(0),
        None => mesh.x_label_formatter(&whole),
    };
    mesh.draw()?;
    Ok(())
}

/// A legend, when there is text to write it with.
fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, text: Text) -> DrawResult {
    if let Some(font) = text.font {
        chart
            .configure_series_labels()
            .label_font((font, 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

/// Curves over training steps, each a mean line over a shaded band.
pub fn curves(
    path: &Path,
    text: Text,
    title: &str,
    y_desc: &str,
    curves: &[Curve],
) -> Result<(), ReportError> {
    render(path, |root| {
        let points = || curves.iter().flat_map(|c| c.points.iter());
        let (x_lo, x_hi) = extent(points().map(|p| p.0));
        let (y_lo, y_hi) = extent(points().flat_map(|p| [p.1, p.2, p.3]));
        let mut chart = builder(root, text, title)
            .build_cartesian_2d(padded(x_lo, x_hi), padded(y_lo, y_hi))?;
        mesh(&mut chart, text, ("step", y_desc), None)?;
        for curve in curves {
            let c = colour(curve.colour);
            let mut band: Vec<(f64, f64)> = curve.points.iter().map(|p| (p.0, p.3)).collect();
            band.extend(curve.points.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.2).filled())))?;
            let line: Vec<(f64, f64)> = curve.points.iter().map(|p| (p.0, p.1)).collect();
            let drawn =
                chart.draw_series(std::iter::once(PathElement::new(line, c.stroke_width(2))))?;
            if text.is_on() {
                drawn.label(curve.label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(3))
                });
            }
        }
        legend(&mut chart, text)
    })
}

/// A dot at `e.point` with a bar over its interval, centred on `x`.
fn draw_estimate(chart: &mut Chart<'_, '_>, x: f64, e: &Estimate, c: RGBColor) -> DrawResult {
    let cap = 0.06;
    let bar = c.stroke_width(2);
    chart.draw_series([
        PathElement::new(vec![(x, e.lower), (x, e.upper)], bar),
        PathElement::new(vec![(x - cap, e.lower), (x + cap, e.lower)], bar),
        PathElement::new(vec![(x - cap, e.upper), (x + cap, e.upper)], bar),
    ])?;
    chart.draw_series(std::iter::once(Circle::new((x, e.point), 5, c.filled())))?;
    Ok(())
}

/// One estimate per method, with its interval as an error bar.
pub fn estimates(
    path: &Path,
    text: Text,
    title: &str,
    y_desc: &str,
    points: &[Point],
) -> Result<(), ReportError> {
    render(path, |root| {
        let n = points.len().max(1);
        let (y_lo, y_hi) = extent(
            points
                .iter()
                .flat_map(|p| [p.estimate.lower, p.estimate.upper, p.estimate.point]),
        );
        let x = -0.5..n as f64 - 0.5;
        let mut chart = builder(root, text, title).build_cartesian_2d(x, padded(y_lo, y_hi))?;
        let labels: Vec<&str> = points.iter().map(|p| p.label.as_str()).collect();
        let name = category(&labels);
        mesh(&mut chart, text, ("method", y_desc), Some((&name, n)))?;
        for (i, p) in points.iter().enumerate() {
            draw_estimate(&mut chart, i as f64, &p.estimate, colour(p.colour))?;
        }
        Ok(())
    })
}

/// Estimates in [0, 1] per count on the x axis (`x_desc`: labelled
/// trajectories, latent action dimensions), one series per method.
pub fn by_count(
    path: &Path,
    text: Text,
    title: &str,
    (x_desc, y_desc): (&str, &str),
    series: &[Series],
) -> Result<(), ReportError> {
    render(path, |root| {
        let mut counts: Vec<usize> = series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0))
            .collect();
        counts.sort_unstable();
        counts.dedup();
        let n = counts.len().max(1);
        let x = -0.5..n as f64 - 0.5;
        let mut chart = builder(root, text, title).build_cartesian_2d(x, -0.02..1.02)?;
        let count_labels: Vec<String> = counts.iter().map(usize::to_string).collect();
        let labels: Vec<&str> = count_labels.iter().map(String::as_str).collect();
        let name = category(&labels);
        mesh(&mut chart, text, (x_desc, y_desc), Some((&name, n)))?;
        let spread = 0.6 / series.len().max(1) as f64;
        for (j, s) in series.iter().enumerate() {
            let c = colour(s.colour);
            let offset = (j as f64 - (series.len() as f64 - 1.0) / 2.0) * spread;
            let at =
                |count: usize| counts.iter().position(|&k| k == count).unwrap_or(0) as f64 + offset;
            let line: Vec<(f64, f64)> = s.points.iter().map(|(k, e)| (at(*k), e.point)).collect();
            let drawn = chart.draw_series(std::iter::once(PathElement::new(
                line,
                c.mix(0.6).stroke_width(2),
            )))?;
            if text.is_on() {
                drawn
                    .label(s.label.as_str())
                    .legend(move |(x, y)| Circle::new((x + 10, y), 5, c.filled()));
            }
            for (k, e) in &s.points {
                draw_estimate(&mut chart, at(*k), e, c)?;
            }
        }
        legend(&mut chart, text)
    })
}

/// The label of category `x` (an integer x) among `labels`, else empty.
fn category<'a>(labels: &'a [&'a str]) -> impl Fn(&f64) -> String + 'a {
    move |x: &f64| {
        let i = x.round();
        labels
            .get(i as usize)
            .filter(|_| i >= 0.0 && (x - i).abs() < 1e-6)
            .map(|l| l.to_string())
            .unwrap_or_default()
    }
}

/// Each group's distribution: a box from the first to the third quartile
/// with the median, whiskers to the extremes, and every score as a dot
/// (spread sideways so equal scores stay visible).
pub fn distributions(
    path: &Path,
    text: Text,
    title: &str,
    y_desc: &str,
    groups: &[Group],
) -> Result<(), ReportError> {
    distributions_with_lines(path, text, title, y_desc, groups, &[])
}

/// [`distributions`] with reference scores as labelled horizontal lines
/// across the chart (the paper's Fig. 3a: LAPO with and without
/// distractors over the VLMs' boxes).
pub fn distributions_with_lines(
    path: &Path,
    text: Text,
    title: &str,
    y_desc: &str,
    groups: &[Group],
    lines: &[Ranked],
) -> Result<(), ReportError> {
    render(path, |root| {
        let n = groups.len().max(1);
        let (y_lo, y_hi) = extent(
            groups
                .iter()
                .flat_map(|g| g.values.iter().copied())
                .chain(lines.iter().map(|l| l.value)),
        );
        let mut chart = builder(root, text, title)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, padded(y_lo, y_hi))?;
        let labels: Vec<&str> = groups.iter().map(|g| g.label.as_str()).collect();
        let name = category(&labels);
        mesh(&mut chart, text, ("", y_desc), Some((&name, n)))?;
        for (i, g) in groups.iter().enumerate() {
            let c = colour(g.colour);
            let x = i as f64;
            let mut sorted: Vec<f64> = g.values.iter().copied().filter(|v| v.is_finite()).collect();
            sorted.sort_unstable_by(f64::total_cmp);
            let q = |p: f64| super::stats::quantile_sorted(&sorted, p);
            if let (Some(lo), Some(q1), Some(med), Some(q3), Some(hi)) =
                (q(0.0), q(0.25), q(0.5), q(0.75), q(1.0))
            {
                let w = 0.3;
                chart.draw_series([Rectangle::new(
                    [(x - w, q1), (x + w, q3)],
                    c.mix(0.25).filled(),
                )])?;
                let line = c.stroke_width(2);
                chart.draw_series([
                    PathElement::new(
                        vec![
                            (x - w, q1),
                            (x + w, q1),
                            (x + w, q3),
                            (x - w, q3),
                            (x - w, q1),
                        ],
                        line,
                    ),
                    PathElement::new(vec![(x - w, med), (x + w, med)], BLACK.stroke_width(2)),
                    PathElement::new(vec![(x, lo), (x, q1)], line),
                    PathElement::new(vec![(x, q3), (x, hi)], line),
                ])?;
            }
            let spread = 0.25;
            let count = g.values.len().max(2) as f64 - 1.0;
            chart.draw_series(g.values.iter().enumerate().map(|(j, &v)| {
                let dx = if g.values.len() > 1 {
                    spread * (2.0 * j as f64 / count - 1.0)
                } else {
                    0.0
                };
                Circle::new((x + dx, v), 4, c.filled())
            }))?;
        }
        for line in lines {
            let c = colour(line.colour);
            let drawn = chart.draw_series(std::iter::once(PathElement::new(
                vec![(-0.5, line.value), (n as f64 - 0.5, line.value)],
                c.stroke_width(3),
            )))?;
            if text.is_on() {
                drawn.label(line.label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(3))
                });
            }
        }
        if lines.is_empty() {
            return Ok(());
        }
        legend(&mut chart, text)
    })
}

/// Combinations as bars in the given order (best first), with reference
/// scores as labelled horizontal lines across the chart. Bars are named
/// when there are few enough to read; otherwise x is the rank.
pub fn ranking(
    path: &Path,
    text: Text,
    title: &str,
    y_desc: &str,
    bars: &[Ranked],
    lines: &[Ranked],
) -> Result<(), ReportError> {
    /// Most bar names that fit under a chart of [`WIDTH`] pixels.
    const NAMED_BARS: usize = 12;
    render(path, |root| {
        let n = bars.len().max(1);
        let (_, y_hi) = extent(bars.iter().chain(lines).map(|b| b.value));
        let mut chart = builder(root, text, title)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, padded(0.0, y_hi))?;
        let labels: Vec<String> = if bars.len() <= NAMED_BARS {
            bars.iter().map(|b| b.label.clone()).collect()
        } else {
            (1..=bars.len()).map(|r| r.to_string()).collect()
        };
        let labels: Vec<&str> = labels.iter().map(String::as_str).collect();
        let name = category(&labels);
        let x_desc = if bars.len() <= NAMED_BARS {
            "combination"
        } else {
            "rank"
        };
        mesh(
            &mut chart,
            text,
            (x_desc, y_desc),
            Some((&name, n.min(NAMED_BARS))),
        )?;
        chart.draw_series(bars.iter().enumerate().map(|(i, b)| {
            let x = i as f64;
            Rectangle::new(
                [(x - 0.4, 0.0), (x + 0.4, b.value)],
                colour(b.colour).filled(),
            )
        }))?;
        for line in lines {
            let c = colour(line.colour);
            let drawn = chart.draw_series(std::iter::once(PathElement::new(
                vec![(-0.5, line.value), (n as f64 - 0.5, line.value)],
                c.stroke_width(3),
            )))?;
            if text.is_on() {
                drawn.label(line.label.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(3))
                });
            }
        }
        legend(&mut chart, text)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("report-plots-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn e(point: f64, lower: f64, upper: f64) -> Estimate {
        Estimate {
            point,
            lower,
            upper,
        }
    }

    /// Decodes `path` and checks it is a WIDTH x HEIGHT PNG.
    fn decode(path: &Path) -> image::RgbImage {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
        let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT), "{}", path.display());
        img
    }

    /// Pixels within 40 levels of `c` on every channel.
    fn count_near(img: &image::RgbImage, c: (u8, u8, u8)) -> usize {
        img.pixels()
            .filter(|p| {
                let d = |a: u8, b: u8| a.abs_diff(b) <= 40;
                d(p[0], c.0) && d(p[1], c.1) && d(p[2], c.2)
            })
            .count()
    }

    fn dark_pixels(img: &image::RgbImage, rows: Range<u32>) -> usize {
        rows.flat_map(|y| (0..WIDTH).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&v| v < 100))
            .count()
    }

    fn sample(text: Text, dir: &Path) -> [PathBuf; 3] {
        let paths = [
            dir.join("curve.png"),
            dir.join("points.png"),
            dir.join("counts.png"),
        ];
        let ramp = |scale: f64| {
            (0..50)
                .map(|i| {
                    (
                        i as f64 * 10.0,
                        scale / (1.0 + i as f64),
                        0.8 * scale / (1.0 + i as f64),
                        1.2 * scale / (1.0 + i as f64),
                    )
                })
                .collect()
        };
        curves(
            &paths[0],
            text,
            "probe MSE",
            "MSE",
            &[
                Curve {
                    label: "LAPO".into(),
                    colour: 0,
                    points: ramp(1.0),
                },
                Curve {
                    label: "LAPO+VLM(siglip)".into(),
                    colour: 1,
                    points: ramp(0.5),
                },
            ],
        )
        .unwrap();
        estimates(
            &paths[1],
            text,
            "final probe MSE",
            "MSE",
            &[
                Point {
                    label: "LAPO".into(),
                    colour: 0,
                    estimate: e(0.3, 0.2, 0.4),
                },
                Point {
                    label: "LAPO-Twin".into(),
                    colour: 1,
                    estimate: e(0.1, 0.05, 0.2),
                },
            ],
        )
        .unwrap();
        by_count(
            &paths[2],
            text,
            "success",
            ("labelled trajectories", "success rate"),
            &[
                Series {
                    label: "LAPO".into(),
                    colour: 0,
                    points: vec![(2, e(0.2, 0.1, 0.3)), (16, e(0.6, 0.5, 0.7))],
                },
                Series {
                    label: "LAPO-Trans".into(),
                    colour: 1,
                    points: vec![(4, e(0.3, 0.2, 0.5))],
                },
            ],
        )
        .unwrap();
        paths
    }

    #[test]
    fn plots_are_pngs_of_the_expected_size_in_the_series_colours() {
        let dir = temp_dir("size");
        for path in sample(Text::OFF, &dir) {
            let img = decode(&path);
            for c in [PALETTE[0], PALETTE[1]] {
                assert!(
                    count_near(&img, c) > 50,
                    "{} lacks colour {c:?}",
                    path.display()
                );
            }
            assert!(!path.with_extension("tmp.png").exists());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn text_is_drawn_when_a_font_is_installed() {
        let text = Text::from_system();
        let installed = FONT_FILES.iter().any(|f| Path::new(f).is_file());
        assert!(
            !installed || text.is_on(),
            "a font is installed but was not loaded"
        );
        let dir = temp_dir("text");
        let plain = sample(Text::OFF, &dir).map(|p| decode(&p));
        for img in &plain {
            // Without text nothing dark is drawn above the chart.
            assert_eq!(dark_pixels(img, 0..16), 0);
        }
        if text.is_on() {
            let labelled = sample(text, &dir).map(|p| decode(&p));
            for (with, without) in labelled.iter().zip(&plain) {
                // The title sits in the top margin; tick labels below the plot.
                assert!(dark_pixels(with, 0..50) > 100);
                assert!(
                    dark_pixels(with, HEIGHT - 60..HEIGHT)
                        > dark_pixels(without, HEIGHT - 60..HEIGHT) + 50
                );
            }
        } else {
            eprintln!("no font installed: plots carry no text");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn drawing_errors_name_the_file() {
        let path = Path::new("/nonexistent-dir-for-report-plots/plot.png");
        let err = estimates(path, Text::OFF, "t", "y", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("plot.png"), "{err}");
    }
}
