//! Prometheus metrics, kept in plain atomics and rendered in the text
//! exposition format at `GET /metrics`.
//!
//! Written by hand rather than through a metrics crate: the server has a
//! handful of series and their shape is part of its API.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Duration;

/// A cumulative histogram with fixed upper bounds.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    buckets: Vec<AtomicU64>,
    count: AtomicU64,
    /// Sum of observations, in micro-units, so it fits an atomic integer.
    sum_micros: AtomicU64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            buckets: bounds.iter().map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            sum_micros: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, value: f64) {
        for (bound, bucket) in self.bounds.iter().zip(&self.buckets) {
            if value <= *bound {
                bucket.fetch_add(1, Relaxed);
            }
        }
        self.count.fetch_add(1, Relaxed);
        self.sum_micros
            .fetch_add((value.max(0.0) * 1e6) as u64, Relaxed);
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (bound, bucket) in self.bounds.iter().zip(&self.buckets) {
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{bound}\"}} {}",
                bucket.load(Relaxed)
            );
        }
        let count = self.count.load(Relaxed);
        let braces = |extra: &str| {
            if labels.is_empty() && extra.is_empty() {
                String::new()
            } else {
                format!(
                    "{{{labels}{}{extra}}}",
                    if extra.is_empty() { "" } else { sep }
                )
            }
        };
        let _ = writeln!(out, "{name}_bucket{} {count}", braces("le=\"+Inf\""));
        let _ = writeln!(
            out,
            "{name}_sum{} {}",
            braces(""),
            self.sum_micros.load(Relaxed) as f64 / 1e6
        );
        let _ = writeln!(out, "{name}_count{} {count}", braces(""));
    }
}

const SECONDS: &[f64] = &[
    0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
];
const BATCH_SIZES: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];

/// Every series the server exports.
#[derive(Debug)]
pub struct Metrics {
    /// Requests by (route, status code).
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    /// Failed requests by error type (the envelope's `type`).
    failures: Mutex<BTreeMap<&'static str, u64>>,
    request_seconds: Histogram,
    batch_size: Histogram,
    batch_seconds: Histogram,
    items: AtomicU64,
    /// Items decoded and preprocessed, and items whose preprocessing never
    /// started because their request had failed, gone or passed its deadline.
    items_preprocessed: AtomicU64,
    items_abandoned: AtomicU64,
    /// Items run through the model, by pass (`forward`, `generate`): with
    /// several outputs per request an item still costs one of each.
    passes: Mutex<BTreeMap<&'static str, u64>>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            requests: Mutex::default(),
            failures: Mutex::default(),
            request_seconds: Histogram::new(SECONDS),
            batch_size: Histogram::new(BATCH_SIZES),
            batch_seconds: Histogram::new(SECONDS),
            items: AtomicU64::new(0),
            items_preprocessed: AtomicU64::new(0),
            items_abandoned: AtomicU64::new(0),
            passes: Mutex::default(),
        }
    }
}

impl Metrics {
    pub fn record_request(&self, route: &str, status: u16, elapsed: Duration) {
        if let Ok(mut map) = self.requests.lock() {
            *map.entry((route.to_string(), status)).or_default() += 1;
        }
        self.request_seconds.observe(elapsed.as_secs_f64());
    }

    pub fn record_failure(&self, kind: &'static str) {
        if let Ok(mut map) = self.failures.lock() {
            *map.entry(kind).or_default() += 1;
        }
    }

    pub fn record_batch(&self, items: usize, elapsed: Duration) {
        self.batch_size.observe(items as f64);
        self.batch_seconds.observe(elapsed.as_secs_f64());
        self.items.fetch_add(items as u64, Relaxed);
    }

    pub fn record_preprocessed(&self) {
        self.items_preprocessed.fetch_add(1, Relaxed);
    }

    pub fn record_passes(&self, kind: &'static str, items: usize) {
        if let Ok(mut map) = self.passes.lock() {
            *map.entry(kind).or_default() += items as u64;
        }
    }

    pub fn record_abandoned(&self) {
        self.items_abandoned.fetch_add(1, Relaxed);
    }

    /// The text exposition format; `queued` is the current queue length.
    pub fn render(&self, queued: usize) -> String {
        let mut out = String::new();
        out.push_str("# HELP embed_server_requests_total HTTP requests by route and status.\n");
        out.push_str("# TYPE embed_server_requests_total counter\n");
        if let Ok(map) = self.requests.lock() {
            for ((route, status), n) in map.iter() {
                let _ = writeln!(
                    out,
                    "embed_server_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}"
                );
            }
        }
        out.push_str("# HELP embed_server_request_failures_total Failed requests by error type.\n");
        out.push_str("# TYPE embed_server_request_failures_total counter\n");
        if let Ok(map) = self.failures.lock() {
            for (kind, n) in map.iter() {
                let _ = writeln!(
                    out,
                    "embed_server_request_failures_total{{type=\"{kind}\"}} {n}"
                );
            }
        }
        out.push_str("# HELP embed_server_request_duration_seconds Time to answer a request.\n");
        out.push_str("# TYPE embed_server_request_duration_seconds histogram\n");
        self.request_seconds
            .render(&mut out, "embed_server_request_duration_seconds", "");
        out.push_str("# HELP embed_server_queue_size Items waiting for the model.\n");
        out.push_str("# TYPE embed_server_queue_size gauge\n");
        let _ = writeln!(out, "embed_server_queue_size {queued}");
        out.push_str("# HELP embed_server_batch_size Items per model batch.\n");
        out.push_str("# TYPE embed_server_batch_size histogram\n");
        self.batch_size
            .render(&mut out, "embed_server_batch_size", "");
        out.push_str("# HELP embed_server_batch_duration_seconds Model time per batch.\n");
        out.push_str("# TYPE embed_server_batch_duration_seconds histogram\n");
        self.batch_seconds
            .render(&mut out, "embed_server_batch_duration_seconds", "");
        out.push_str("# HELP embed_server_items_total Items embedded.\n");
        out.push_str("# TYPE embed_server_items_total counter\n");
        let _ = writeln!(out, "embed_server_items_total {}", self.items.load(Relaxed));
        out.push_str(
            "# HELP embed_server_items_preprocessed_total Items decoded and preprocessed.\n",
        );
        out.push_str("# TYPE embed_server_items_preprocessed_total counter\n");
        let _ = writeln!(
            out,
            "embed_server_items_preprocessed_total {}",
            self.items_preprocessed.load(Relaxed)
        );
        out.push_str("# HELP embed_server_items_abandoned_total Items never preprocessed: their request had failed, gone or timed out.\n");
        out.push_str("# TYPE embed_server_items_abandoned_total counter\n");
        let _ = writeln!(
            out,
            "embed_server_items_abandoned_total {}",
            self.items_abandoned.load(Relaxed)
        );
        out.push_str(
            "# HELP embed_server_item_passes_total Items run through the model, by pass.\n",
        );
        out.push_str("# TYPE embed_server_item_passes_total counter\n");
        if let Ok(map) = self.passes.lock() {
            for (kind, n) in map.iter() {
                let _ = writeln!(out, "embed_server_item_passes_total{{pass=\"{kind}\"}} {n}");
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_series_are_labelled() {
        let m = Metrics::default();
        m.record_batch(3, Duration::from_millis(20));
        m.record_batch(32, Duration::from_millis(200));
        m.record_request("/v1/embed", 200, Duration::from_millis(30));
        m.record_request("/v1/embed", 429, Duration::from_millis(1));
        m.record_failure("overloaded");
        let text = m.render(7);
        for line in [
            "embed_server_batch_size_bucket{le=\"4\"} 1",
            "embed_server_batch_size_bucket{le=\"32\"} 2",
            "embed_server_batch_size_bucket{le=\"+Inf\"} 2",
            "embed_server_batch_size_sum 35",
            "embed_server_batch_size_count 2",
            "embed_server_requests_total{route=\"/v1/embed\",status=\"429\"} 1",
            "embed_server_request_failures_total{type=\"overloaded\"} 1",
            "embed_server_queue_size 7",
            "embed_server_items_total 35",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "missing `{line}` in\n{text}"
            );
        }
    }
}
