//! Accepting connections and draining them: hyper's HTTP/1 server driven by
//! hand, because `axum::serve` has no read timeouts and no way to close a
//! connection that never sent a whole request.
//!
//! - A client gets `client_timeout` to send its request head, and again to
//!   send its body ([`BodyDeadline`]); a late body is a 408 envelope.
//! - On shutdown the listener closes, connections with no request in
//!   progress (idle keep-alive, half-sent heads) are closed within
//!   [`HEAD_GRACE`], and the rest finish their response within `drain`.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::Request;
use http_body::{Body as HttpBody, Frame, SizeHint};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::TcpListener;
use tokio::task::JoinSet;
use tower::ServiceExt;

use crate::http::BodyTimedOut;

/// How connections are read and drained.
#[derive(Debug, Clone, Copy)]
pub struct ServeOptions {
    /// Time a client has to send the request head, and then the body.
    pub client_timeout: Duration,
    /// Time in-flight requests get to finish after the shutdown signal.
    pub drain: Duration,
}

/// How a drain ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Drained {
    /// Every connection closed in time.
    Clean,
    /// This many connections still had a request in progress at the drain
    /// deadline.
    TimedOut { requests_in_flight: usize },
}

/// Serves `app` on `listener` until `shutdown` resolves, then drains.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    options: ServeOptions,
    shutdown: impl Future<Output = ()>,
) -> Drained {
    let in_flight = Arc::new(AtomicUsize::new(0));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut connections = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let stream = match accepted {
                    Ok((stream, _)) => stream,
                    Err(e) => {
                        // Out of file descriptors and the like: back off, keep serving.
                        tracing::warn!(error = %e, "accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let _ = stream.set_nodelay(true);
                connections.spawn(connection(
                    stream,
                    app.clone(),
                    options.client_timeout,
                    in_flight.clone(),
                    stop_rx.clone(),
                ));
            }
            // Reap finished connections so the set does not grow.
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            () = &mut shutdown => break,
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let drained = tokio::time::timeout(options.drain, async {
        while connections.join_next().await.is_some() {}
    })
    .await;
    match drained {
        Ok(()) => Drained::Clean,
        Err(_) => Drained::TimedOut {
            requests_in_flight: in_flight.load(Ordering::SeqCst),
        },
    }
}

/// One connection: serves requests until the client leaves, or until
/// shutdown, when it closes at once unless a request is in progress.
async fn connection(
    stream: tokio::net::TcpStream,
    app: Router,
    client_timeout: Duration,
    server_in_flight: Arc<AtomicUsize>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let active = Arc::new(AtomicUsize::new(0));
    let conn_active = active.clone();
    let service = hyper::service::service_fn(move |request: Request<Incoming>| {
        let guard = InFlight::enter(&conn_active, &server_in_flight);
        let request = request.map(|body| Body::new(BodyDeadline::new(body, client_timeout)));
        let app = app.clone();
        async move {
            let response = app.oneshot(request).await?;
            // The request counts as in progress until its body is written.
            Ok::<_, std::convert::Infallible>(response.map(|body| {
                Body::new(Guarded {
                    body,
                    _guard: guard,
                })
            }))
        }
    });
    let conn = hyper::server::conn::http1::Builder::new()
        .timer(TokioTimer::new())
        .header_read_timeout(client_timeout)
        // Above the server's own limits, so that those answer with the
        // envelope (hyper's own 431 has an empty body).
        .max_headers(10 * crate::http::MAX_HEADERS)
        .serve_connection(TokioIo::new(stream), service);
    tokio::pin!(conn);
    if !*stop.borrow() {
        tokio::select! {
            result = conn.as_mut() => {
                if let Err(e) = result {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                return;
            }
            _ = stop.changed() => {}
        }
    }
    conn.as_mut().graceful_shutdown();
    if active.load(Ordering::SeqCst) == 0 {
        // Idle, or a request head still arriving: a head that completes in
        // a moment is served, a slow or idle client is closed.
        let finished = tokio::time::timeout(HEAD_GRACE, conn.as_mut())
            .await
            .is_ok();
        if finished || active.load(Ordering::SeqCst) == 0 {
            return;
        }
    }
    let _ = conn.await;
}

/// How long a connection with no request in progress may still deliver a
/// request head after the shutdown signal.
const HEAD_GRACE: Duration = Duration::from_millis(500);

/// Counts a request on its connection and on the server while alive.
struct InFlight {
    connection: Arc<AtomicUsize>,
    server: Arc<AtomicUsize>,
}

impl InFlight {
    fn enter(connection: &Arc<AtomicUsize>, server: &Arc<AtomicUsize>) -> Self {
        connection.fetch_add(1, Ordering::SeqCst);
        server.fetch_add(1, Ordering::SeqCst);
        Self {
            connection: connection.clone(),
            server: server.clone(),
        }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.connection.fetch_sub(1, Ordering::SeqCst);
        self.server.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A response body that keeps its request counted until hyper drops it.
struct Guarded {
    body: Body,
    _guard: InFlight,
}

impl HttpBody for Guarded {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.body).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

/// A request body that fails with [`BodyTimedOut`] once `timeout` has passed
/// since the head arrived.
struct BodyDeadline {
    body: Incoming,
    timeout: Duration,
    sleep: Pin<Box<tokio::time::Sleep>>,
}

impl BodyDeadline {
    fn new(body: Incoming, timeout: Duration) -> Self {
        Self {
            body,
            timeout,
            sleep: Box::pin(tokio::time::sleep(timeout)),
        }
    }
}

impl HttpBody for BodyDeadline {
    type Data = axum::body::Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.body).poll_frame(cx) {
            return Poll::Ready(frame.map(|f| f.map_err(Into::into)));
        }
        if self.sleep.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Some(Err(Box::new(BodyTimedOut(self.timeout)))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}
