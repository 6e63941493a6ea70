//! A blocking client for embed-server's `GET /info` and `POST /v1/embed`:
//! several replicas (least-loaded first), and bounded retries with
//! exponential backoff for what a restart or a full queue causes. A replica
//! that just failed sits out its backoff while the others take its work, so
//! a killed replica costs one failed try, not a backoff per request.

use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use base64::Engine;
use serde::Deserialize;

/// Longest `Retry-After` honoured, so a confused server cannot stall a run.
const MAX_RETRY_AFTER: Duration = Duration::from_secs(300);

/// Longest one request may take (the server's own deadline is shorter).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(300);

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{url}: gave up after {attempts} attempts; last failure: {last}")]
    GaveUp {
        url: String,
        attempts: u32,
        last: String,
    },
    #[error("{url}: {message}")]
    Rejected { url: String, message: String },
    #[error("--server is needed (one or more embed-server URLs)")]
    NoServer,
    #[error("the servers disagree: {0} serves {1}, {2} serves {3}; give replicas of one model")]
    Disagree(String, String, String, String),
    #[error("could not build the HTTP client: {0}")]
    Build(String),
}

/// How often and how long to wait before trying again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Tries per request, the first included.
    pub max_attempts: u32,
    /// Wait after the first failure; doubles after each further one.
    pub base_delay: Duration,
    /// Longest backoff (a `Retry-After` may ask for more, up to 5 minutes).
    pub max_delay: Duration,
}

impl Default for RetryPolicy {
    /// About a minute of retries in all: enough for a server restart.
    fn default() -> Self {
        Self {
            max_attempts: 8,
            base_delay: Duration::from_millis(500),
            max_delay: Duration::from_secs(30),
        }
    }
}

impl RetryPolicy {
    /// The wait after `failures` failed tries (1 for the first), or `None`
    /// when no try is left. The server's `Retry-After` wins over backoff.
    pub fn delay(&self, failures: u32, retry_after: Option<Duration>) -> Option<Duration> {
        if failures >= self.max_attempts {
            return None;
        }
        if let Some(after) = retry_after {
            return Some(after.min(MAX_RETRY_AFTER));
        }
        Some(self.backoff(failures))
    }

    /// The backoff after `failures` in a row: `base_delay` doubled per
    /// further failure, at most `max_delay`.
    fn backoff(&self, failures: u32) -> Duration {
        let doubling = 2u32.saturating_pow(failures.saturating_sub(1));
        self.base_delay.saturating_mul(doubling).min(self.max_delay)
    }
}

/// One failed try: worth another, or final.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Failure {
    Retry {
        reason: String,
        retry_after: Option<Duration>,
    },
    Fatal(String),
}

/// What an HTTP error status means for the caller: 429 (full queue), 5xx
/// (restarting, draining, deadline) are passing; any other error is the
/// request's own fault and fails at once with the server's message.
pub fn classify(status: u16, retry_after: Option<&str>, body: &str) -> Failure {
    let message = serde_json::from_str::<serde_json::Value>(body)
        .ok()
        .and_then(|v| v["error"]["message"].as_str().map(str::to_string))
        .unwrap_or_else(|| body.chars().take(300).collect());
    let reason = format!("HTTP {status}: {message}");
    if status == 429 || (500..600).contains(&status) {
        let retry_after = retry_after
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s >= 0.0)
            .map(Duration::from_secs_f64);
        Failure::Retry {
            reason,
            retry_after,
        }
    } else {
        Failure::Fatal(reason)
    }
}

/// One server and the requests it has in flight from us.
#[derive(Debug)]
struct Replica {
    url: String,
    in_flight: AtomicUsize,
    /// Until when (milliseconds since the client was made) its last failure
    /// keeps it out of the rotation; 0 when it is healthy.
    sick_until_ms: AtomicU64,
    /// Its failures since its last success: the longer it stays down, the
    /// longer it sits out.
    failures: AtomicU32,
}

/// The model a server has loaded, as `GET /info` describes it.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct ServedModel {
    pub name: String,
    pub revision: Option<String>,
    pub model_type: String,
    pub hidden_size: usize,
    pub image_size: ImageSize,
    /// Takes an image and a prompt together (Molmo); image encoders (CLIP,
    /// DINOv2) do not, so prompts mean nothing to them.
    pub promptable: bool,
    /// Can pool a greedy answer (`source: generated`).
    pub can_generate: bool,
    /// OTTER's text-aware features (`source: otter`), when served.
    #[serde(default)]
    pub otter: Option<OtterFeatures>,
    /// The text tower, for models that embed a prompt alone (CLIP, SigLIP,
    /// text encoders); absent from older servers' `/info`.
    #[serde(default)]
    pub text: Option<ServedTextTower>,
}

/// What `source: otter` gives, from `GET /info`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub struct OtterFeatures {
    /// Width of the features (CLIP's joint space).
    pub projection_dim: usize,
}

/// A served text tower, as `GET /info` describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub struct ServedTextTower {
    pub hidden_size: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub struct ImageSize {
    pub height: usize,
    pub width: usize,
}

#[derive(Deserialize)]
struct Info {
    model: Option<ServedModel>,
    /// Absent from servers older than the limits in `/info`.
    limits: Option<ServedLimits>,
}

/// What one request to a server may hold, from `GET /info`.
#[derive(Debug, Clone, Copy, Deserialize)]
struct ServedLimits {
    max_items_per_request: usize,
}

#[derive(Deserialize)]
struct EmbedResponse {
    hidden_size: usize,
    data: Vec<EmbedData>,
}

#[derive(Deserialize)]
struct EmbedData {
    index: usize,
    /// The vector of a single-output request.
    embedding: Option<String>,
    /// One vector per requested output (`outputs`).
    embeddings: Option<Vec<String>>,
}

/// Clients of one model on one or more servers.
#[derive(Debug)]
pub struct Client {
    http: reqwest::blocking::Client,
    replicas: Vec<Replica>,
    /// Rotates the start of the least-loaded search, so ties go round robin.
    turn: AtomicUsize,
    policy: RetryPolicy,
    /// The clock of the replicas' `sick_until_ms`.
    started: Instant,
    /// The fewest items any replica takes in one request, once
    /// [`Client::model`] has read their `/info` (`usize::MAX` until then).
    max_items: AtomicUsize,
}

/// A replica taken for one try; gives its slot back when dropped.
struct Lease<'a>(&'a Replica);

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Client {
    pub fn new(urls: &[String], policy: RetryPolicy) -> Result<Self, ClientError> {
        if urls.is_empty() {
            return Err(ClientError::NoServer);
        }
        let http = reqwest::blocking::Client::builder()
            .timeout(REQUEST_TIMEOUT)
            .build()
            .map_err(|e| ClientError::Build(e.to_string()))?;
        Ok(Self {
            http,
            replicas: urls
                .iter()
                .map(|u| Replica {
                    url: u.trim_end_matches('/').to_string(),
                    in_flight: AtomicUsize::new(0),
                    sick_until_ms: AtomicU64::new(0),
                    failures: AtomicU32::new(0),
                })
                .collect(),
            turn: AtomicUsize::new(0),
            policy,
            started: Instant::now(),
            max_items: AtomicUsize::new(usize::MAX),
        })
    }

    fn now_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    fn is_sick(&self, replica: &Replica) -> bool {
        replica.sick_until_ms.load(Ordering::SeqCst) > self.now_ms()
    }

    /// Whether some replica is out of its backoff.
    fn any_healthy(&self) -> bool {
        self.replicas.iter().any(|r| !self.is_sick(r))
    }

    /// The healthy replica with the fewest of our requests in flight (a
    /// sick one only when all are).
    fn lease(&self) -> Lease<'_> {
        let start = self.turn.fetch_add(1, Ordering::Relaxed);
        let n = self.replicas.len();
        let replica = (0..n)
            .map(|i| &self.replicas[(start + i) % n])
            .min_by_key(|r| (self.is_sick(r), r.in_flight.load(Ordering::SeqCst)))
            .unwrap_or(&self.replicas[0]);
        replica.in_flight.fetch_add(1, Ordering::SeqCst);
        Lease(replica)
    }

    /// Runs `attempt` on a replica chosen afresh for every try, until it
    /// succeeds, fails for good, or the policy gives up.
    fn with_retries<T>(
        &self,
        what: &str,
        mut attempt: impl FnMut(&str) -> Result<T, Failure>,
    ) -> Result<T, ClientError> {
        let mut failures = 0;
        loop {
            let lease = self.lease();
            let replica = lease.0;
            let url = replica.url.clone();
            let result = attempt(&url);
            drop(lease);
            match result {
                Ok(value) => {
                    replica.failures.store(0, Ordering::SeqCst);
                    replica.sick_until_ms.store(0, Ordering::SeqCst);
                    return Ok(value);
                }
                Err(Failure::Fatal(message)) => return Err(ClientError::Rejected { url, message }),
                Err(Failure::Retry {
                    reason,
                    retry_after,
                }) => {
                    failures += 1;
                    let Some(wait) = self.policy.delay(failures, retry_after) else {
                        return Err(ClientError::GaveUp {
                            url,
                            attempts: failures,
                            last: reason,
                        });
                    };
                    tracing::warn!(%url, what, failures, ?wait, %reason, "retrying");
                    let down = replica.failures.fetch_add(1, Ordering::SeqCst) + 1;
                    let sits_out = wait.max(self.policy.backoff(down));
                    let until = self.now_ms() + sits_out.as_millis() as u64;
                    replica.sick_until_ms.fetch_max(until, Ordering::SeqCst);
                    // Another replica can take the request now; with none,
                    // wait out the backoff.
                    if !self.any_healthy() {
                        std::thread::sleep(wait);
                    }
                }
            }
        }
    }

    /// Sends one request; lost connections, timeouts and passing statuses
    /// are worth retrying.
    fn send(request: reqwest::blocking::RequestBuilder) -> Result<String, Failure> {
        let lost = |e: reqwest::Error| Failure::Retry {
            reason: format!("connection: {e}"),
            retry_after: None,
        };
        let response = request.send().map_err(lost)?;
        let status = response.status();
        let retry_after = response
            .headers()
            .get(reqwest::header::RETRY_AFTER)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let body = response.text().map_err(lost)?;
        if status.is_success() {
            Ok(body)
        } else {
            Err(classify(status.as_u16(), retry_after.as_deref(), &body))
        }
    }

    /// The model every replica serves; they must all serve the same one.
    pub fn model(&self) -> Result<ServedModel, ClientError> {
        let mut first: Option<(String, ServedModel)> = None;
        for replica in &self.replicas {
            let url = format!("{}/info", replica.url);
            let model = self.with_retries("info", |_| {
                let body = Self::send(self.http.get(&url))?;
                let info: Info = serde_json::from_str(&body)
                    .map_err(|e| Failure::Fatal(format!("GET /info: {e}")))?;
                if let Some(limits) = info.limits {
                    self.max_items
                        .fetch_min(limits.max_items_per_request.max(1), Ordering::SeqCst);
                }
                info.model.ok_or_else(|| {
                    Failure::Fatal("no model is loaded (start embed-server with --model)".into())
                })
            })?;
            match &first {
                None => first = Some((replica.url.clone(), model)),
                Some((u, m)) if *m != model => {
                    return Err(ClientError::Disagree(
                        u.clone(),
                        format!("{m:?}"),
                        replica.url.clone(),
                        format!("{model:?}"),
                    ));
                }
                Some(_) => {}
            }
        }
        first.map(|(_, m)| m).ok_or(ClientError::NoServer)
    }

    /// The most items every replica takes in one request, as their `/info`
    /// said when [`Client::model`] read it; `None` before that or when the
    /// servers do not say.
    pub fn max_items_per_request(&self) -> Option<usize> {
        Some(self.max_items.load(Ordering::SeqCst)).filter(|&n| n != usize::MAX)
    }

    /// `POST /v1/embed` with a prepared JSON `body` of `items` items asking
    /// for `outputs` representations (a list when more than one); per
    /// output, the vectors come back concatenated in item order, each
    /// `hidden_size` long.
    pub fn embed(
        &self,
        body: &[u8],
        items: usize,
        outputs: usize,
        hidden_size: usize,
    ) -> Result<Vec<Vec<f32>>, ClientError> {
        self.with_retries("embed", |base| {
            let text = Self::send(
                self.http
                    .post(format!("{base}/v1/embed"))
                    .header(reqwest::header::CONTENT_TYPE, "application/json")
                    .body(body.to_vec()),
            )?;
            decode_vectors(&text, items, outputs, hidden_size).map_err(Failure::Fatal)
        })
    }
}

/// Little-endian f32 vectors out of a base64 `/v1/embed` response: per
/// output, every item's vector in item order.
fn decode_vectors(
    text: &str,
    items: usize,
    outputs: usize,
    hidden_size: usize,
) -> Result<Vec<Vec<f32>>, String> {
    let response: EmbedResponse =
        serde_json::from_str(text).map_err(|e| format!("POST /v1/embed response: {e}"))?;
    if response.hidden_size != hidden_size || response.data.len() != items {
        return Err(format!(
            "POST /v1/embed gave {} vectors of {}, expected {items} of {hidden_size} (did the server's model change?)",
            response.data.len(),
            response.hidden_size
        ));
    }
    let mut out = vec![Vec::with_capacity(items * hidden_size); outputs];
    for (i, d) in response.data.into_iter().enumerate() {
        let vectors = match (d.embedding, d.embeddings) {
            (Some(one), None) if outputs == 1 => vec![one],
            (None, Some(many)) if many.len() == outputs && outputs > 1 => many,
            _ => return Err(format!("item {i}: not {outputs} vectors")),
        };
        for (j, vector) in vectors.iter().enumerate() {
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(vector)
                .map_err(|e| format!("item {i}: {e}"))?;
            if d.index != i || bytes.len() != hidden_size * 4 {
                return Err(format!(
                    "item {i}: index {} with {} bytes, expected index {i} with {}",
                    d.index,
                    bytes.len(),
                    hidden_size * 4
                ));
            }
            out[j].extend(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_cap_and_stops() {
        let p = RetryPolicy {
            max_attempts: 6,
            base_delay: Duration::from_millis(100),
            max_delay: Duration::from_millis(500),
        };
        let waits: Vec<_> = (1..=6).map(|n| p.delay(n, None)).collect();
        let ms = |m| Some(Duration::from_millis(m));
        assert_eq!(waits, [ms(100), ms(200), ms(400), ms(500), ms(500), None]);
        // Retry-After wins over backoff, but within bounds.
        assert_eq!(p.delay(1, Some(Duration::from_secs(2))), ms(2000));
        assert_eq!(
            p.delay(1, Some(Duration::from_secs(10_000))),
            Some(MAX_RETRY_AFTER)
        );
        assert_eq!(p.delay(6, Some(Duration::from_secs(1))), None);
        // Huge failure counts do not overflow.
        let long = RetryPolicy {
            max_attempts: u32::MAX,
            ..p
        };
        assert_eq!(long.delay(200, None), ms(500));
    }

    #[test]
    fn passing_statuses_retry_and_request_errors_do_not() {
        let envelope =
            r#"{"error":{"message":"queue full","type":"overloaded","param":null,"code":"x"}}"#;
        assert_eq!(
            classify(429, Some("3"), envelope),
            Failure::Retry {
                reason: "HTTP 429: queue full".into(),
                retry_after: Some(Duration::from_secs(3))
            }
        );
        for status in [500, 502, 503, 504] {
            assert!(matches!(
                classify(status, None, "oops"),
                Failure::Retry {
                    retry_after: None,
                    ..
                }
            ));
        }
        // An HTTP date or garbage in Retry-After falls back to backoff.
        assert!(matches!(
            classify(429, Some("Wed, 21 Oct 2015 07:28:00 GMT"), ""),
            Failure::Retry {
                retry_after: None,
                ..
            }
        ));
        let bad = r#"{"error":{"message":"prompt given to an image encoder","type":"invalid_request_error","param":"items[0].prompt","code":null}}"#;
        assert_eq!(
            classify(422, None, bad),
            Failure::Fatal("HTTP 422: prompt given to an image encoder".into())
        );
        assert!(matches!(classify(400, None, ""), Failure::Fatal(_)));
    }

    #[test]
    fn vectors_are_checked_against_the_request() {
        let b64 = |v: &[f32]| {
            base64::engine::general_purpose::STANDARD
                .encode(v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>())
        };
        let body = |hidden: usize, items: &[(usize, &[f32])]| {
            let data: Vec<_> = items
                .iter()
                .map(|(i, v)| serde_json::json!({"index": i, "embedding": b64(v), "n_tokens": 5}))
                .collect();
            serde_json::json!({"model": "m", "hidden_size": hidden, "data": data}).to_string()
        };
        let ok = body(2, &[(0, &[1.0, 2.0]), (1, &[3.0, -0.5])]);
        assert_eq!(
            decode_vectors(&ok, 2, 1, 2).unwrap(),
            [vec![1.0, 2.0, 3.0, -0.5]]
        );
        assert!(decode_vectors(&ok, 3, 1, 2).is_err());
        assert!(decode_vectors(&ok, 2, 1, 3).is_err());
        assert!(
            decode_vectors(&ok, 2, 2, 2).is_err(),
            "one vector, two outputs"
        );
        let swapped = body(2, &[(1, &[1.0, 2.0]), (0, &[3.0, -0.5])]);
        assert!(decode_vectors(&swapped, 2, 1, 2).is_err());
        let short = body(2, &[(0, &[1.0])]);
        assert!(decode_vectors(&short, 1, 1, 2).is_err());
        // Several outputs come back per item and are split per output.
        let b64 = |v: &[f32]| {
            base64::engine::general_purpose::STANDARD
                .encode(v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
        };
        let listed = serde_json::json!({"hidden_size": 1, "data": [
            {"index": 0, "embeddings": [b64(&[1.0]), b64(&[2.0])]},
            {"index": 1, "embeddings": [b64(&[3.0]), b64(&[4.0])]},
        ]})
        .to_string();
        assert_eq!(
            decode_vectors(&listed, 2, 2, 1).unwrap(),
            [vec![1.0, 3.0], vec![2.0, 4.0]]
        );
    }

    #[test]
    fn ties_go_round_robin_and_load_goes_to_the_idlest() {
        let client = Client::new(
            &["http://a/".into(), "http://b".into()],
            RetryPolicy::default(),
        )
        .unwrap();
        let first = client.lease();
        let second = client.lease();
        assert_ne!(first.0.url, second.0.url);
        assert!(!first.0.url.ends_with('/'));
        drop(second);
        // `a` or `b` is busy: the next lease goes to the other.
        let third = client.lease();
        assert_ne!(third.0.url, first.0.url);
    }

    #[test]
    fn a_failed_replica_sits_out_while_another_takes_the_work() {
        let policy = RetryPolicy {
            max_attempts: 4,
            ..RetryPolicy::default()
        };
        let client = Client::new(&["http://dead".into(), "http://live".into()], policy).unwrap();
        let tries = std::sync::Mutex::new(Vec::new());
        let started = Instant::now();
        for _ in 0..4 {
            let got = client.with_retries("embed", |url| {
                tries.lock().unwrap().push(url.to_string());
                if url.ends_with("dead") {
                    Err(Failure::Retry {
                        reason: "connection refused".into(),
                        retry_after: None,
                    })
                } else {
                    Ok(url.to_string())
                }
            });
            assert_eq!(got.unwrap(), "http://live");
        }
        // The dead replica was tried once, then left alone during its
        // backoff; nobody slept through it.
        let tries = tries.into_inner().unwrap();
        assert_eq!(
            tries.iter().filter(|u| u.ends_with("dead")).count(),
            1,
            "{tries:?}"
        );
        assert_eq!(tries.len(), 5, "{tries:?}");
        assert!(
            started.elapsed() < policy.delay(1, None).unwrap(),
            "{:?}",
            started.elapsed()
        );
        // With every replica sick, the client still tries (and waits).
        let alone = Client::new(&["http://dead".into()], policy).unwrap();
        let mut n = 0;
        let err = alone.with_retries("embed", |_| -> Result<(), Failure> {
            n += 1;
            Err(Failure::Retry {
                reason: "connection refused".into(),
                retry_after: Some(Duration::from_millis(1)),
            })
        });
        assert!(err.is_err());
        assert_eq!(n, 4);
    }
}
