//! The accept loop: the router behind hyper (HTTP/1.1), with what
//! keeps slow, idle or numerous clients from starving the others at the
//! connection level:
//!
//! - **Header-read timeout** (`--header-read-timeout-secs`): a new
//!   connection, and a kept-alive one from the first byte of its next
//!   request, must deliver the request's headers within it, else it is
//!   closed.
//! - **Keep-alive timeout** (`--keep-alive-timeout-secs`): a connection with
//!   no request in flight that receives nothing for this long after its
//!   last response is closed.
//! - **Connection cap** (`--max-connections`, lowered to what the
//!   descriptor limit leaves): a connection over it gets a 503 in the one
//!   error shape and is closed; one warning a minute says how many were
//!   refused, instead of a log line per connection. Accept errors (e.g.
//!   `EMFILE`) are likewise logged once a minute, with a short pause.
//!
//! Requests in flight are bounded by the request timeout (408, see
//! [`super::limits`]), not by these.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::time::{Instant, Sleep};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;
use tracing::{debug, info, warn};

/// The connection-level limits.
#[derive(Debug, Clone, Copy)]
pub struct ServerLimits {
    pub header_read_timeout: Duration,
    pub keep_alive_timeout: Duration,
    pub max_connections: usize,
}

/// Descriptors kept free for the database, the workers and the logs when
/// the connection cap is fitted under the descriptor limit.
pub const DESCRIPTOR_RESERVE: usize = 64;

/// The connection cap in force: `wanted`, at most the soft descriptor limit
/// less [`DESCRIPTOR_RESERVE`] (at least 1).
pub fn effective_max_connections(wanted: usize) -> usize {
    match descriptor_limit() {
        Some(limit) => wanted.min(limit.saturating_sub(DESCRIPTOR_RESERVE)).max(1),
        None => wanted.max(1),
    }
}

#[cfg(unix)]
fn descriptor_limit() -> Option<usize> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we pass and nothing else.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } == 0;
    (ok && r.rlim_cur != libc::RLIM_INFINITY)
        .then(|| usize::try_from(r.rlim_cur).unwrap_or(usize::MAX))
}

#[cfg(not(unix))]
fn descriptor_limit() -> Option<usize> {
    None
}

/// The answer to a connection over the cap (written before closing it).
pub const REFUSAL: &str = concat!(
    "HTTP/1.1 503 Service Unavailable\r\n",
    "content-type: application/json\r\n",
    "retry-after: 1\r\n",
    "connection: close\r\n",
    "content-length: 107\r\n",
    "\r\n",
    r#"{"error": {"code": "busy", "message": "too many connections at once (--max-connections); retry after 1 s"}}"#,
);

/// At most one log line per `every`, counting what it stood for.
struct Throttled {
    every: Duration,
    last: Option<Instant>,
    pending: u64,
}

impl Throttled {
    fn new(every: Duration) -> Self {
        Self {
            every,
            last: None,
            pending: 0,
        }
    }

    /// `Some(events since the last line, this one included)` when a line is due.
    fn hit(&mut self) -> Option<u64> {
        self.hit_at(Instant::now())
    }

    fn hit_at(&mut self, now: Instant) -> Option<u64> {
        self.pending += 1;
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.every)
        {
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.pending))
    }
}

/// Serves `app` on `listener` until `stop` is cancelled, then stops
/// accepting, lets each connection finish its request in flight
/// (graceful shutdown) and returns when all are closed.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ServerLimits,
    stop: CancellationToken,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let tracker = TaskTracker::new();
    let refusing = Arc::new(AtomicUsize::new(0));
    let mut refused_log = Throttled::new(Duration::from_secs(60));
    let mut accept_log = Throttled::new(Duration::from_secs(60));
    loop {
        let accepted = tokio::select! {
            r = listener.accept() => r,
            () = stop.cancelled() => break,
        };
        let (stream, peer) = match accepted {
            Ok(x) => x,
            Err(e) if is_connection_error(&e) => continue,
            Err(e) => {
                if let Some(n) = accept_log.hit() {
                    warn!(error = %e, failures = n, "accepting a connection failed (descriptor limit?); pausing briefly");
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            metrics::counter!("pilcod_connections_refused_total").increment(1);
            if let Some(n) = refused_log.hit() {
                warn!(
                    max_connections = limits.max_connections,
                    refused = n,
                    "connection limit reached: new connections get 503 until some close \
                     (--max-connections; at most one such line a minute)"
                );
            }
            refuse(stream, &refusing);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let stop = stop.clone();
        let app = app.clone();
        tracker.spawn(async move {
            let _slot = slot;
            serve_connection(stream, peer, app, limits, stop).await;
        });
    }
    drop(listener);
    tracker.close();
    tracker.wait().await;
    info!("all connections closed");
}

/// Answers 503 and closes; when few refusals are in progress the socket is
/// drained for a moment first, so that the client reads the answer rather
/// than a reset.
fn refuse(stream: TcpStream, refusing: &Arc<AtomicUsize>) {
    let _ = stream.try_write(REFUSAL.as_bytes());
    if refusing.fetch_add(1, Ordering::Relaxed) >= 32 {
        refusing.fetch_sub(1, Ordering::Relaxed);
        return;
    }
    let refusing = refusing.clone();
    tokio::spawn(async move {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut stream = stream;
        let _ = stream.shutdown().await;
        let mut sink = [0u8; 4096];
        let drain = async { while matches!(stream.read(&mut sink).await, Ok(n) if n > 0) {} };
        let _ = tokio::time::timeout(Duration::from_millis(500), drain).await;
        refusing.fetch_sub(1, Ordering::Relaxed);
    });
}

fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

async fn serve_connection(
    stream: TcpStream,
    peer: SocketAddr,
    app: Router,
    limits: ServerLimits,
    stop: CancellationToken,
) {
    let shared = Arc::new(ConnShared::default());
    let io = TokioIo::new(WatchedIo::new(stream, shared.clone(), limits));
    let service = hyper::service::service_fn(move |req: hyper::Request<Incoming>| {
        let in_flight = InFlight::start(shared.clone());
        let app = app.clone();
        async move {
            let response = app.oneshot(req.map(Body::new)).await;
            drop(in_flight);
            response
        }
    });
    let conn = hyper::server::conn::http1::Builder::new()
        .timer(TokioTimer::new())
        // Our own header deadline ([`WatchedIo`]) starts at the first byte.
        .header_read_timeout(None)
        .serve_connection(io, service)
        .with_upgrades();
    tokio::pin!(conn);
    let result = tokio::select! {
        r = conn.as_mut() => r,
        () = stop.cancelled() => {
            conn.as_mut().graceful_shutdown();
            conn.await
        }
    };
    if let Err(e) = result {
        debug!(%peer, error = %e, "connection closed");
    }
}

/// What a connection's requests tell its socket: how many are in flight,
/// and a count bumped whenever one ends. hyper does not read again after
/// a response by itself (its read interest from before still stands), so
/// the end of a request wakes the connection's task, whose next read arms
/// the keep-alive deadline.
#[derive(Debug, Default)]
struct ConnShared {
    in_flight: AtomicUsize,
    finished: AtomicU64,
    reader: Mutex<Option<Waker>>,
}

struct InFlight(Arc<ConnShared>);

impl InFlight {
    fn start(shared: Arc<ConnShared>) -> Self {
        shared.in_flight.fetch_add(1, Ordering::SeqCst);
        Self(shared)
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.finished.fetch_add(1, Ordering::SeqCst);
        if self.0.in_flight.fetch_sub(1, Ordering::SeqCst) == 1 {
            let waker = self.0.reader.lock().ok().and_then(|mut w| w.take());
            if let Some(w) = waker {
                w.wake();
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Waiting for a request's headers (since the connection opened or the
    /// next request's first byte).
    Headers,
    /// Kept alive after a response, nothing received yet.
    Idle,
}

/// The socket, closing itself (a read error) when a timeout of
/// [`ServerLimits`] expires while no request is in flight.
struct WatchedIo {
    inner: TcpStream,
    shared: Arc<ConnShared>,
    seen_finished: u64,
    phase: Phase,
    deadline: Pin<Box<Sleep>>,
    limits: ServerLimits,
}

impl WatchedIo {
    fn new(inner: TcpStream, shared: Arc<ConnShared>, limits: ServerLimits) -> Self {
        Self {
            inner,
            shared,
            seen_finished: 0,
            phase: Phase::Headers,
            deadline: Box::pin(tokio::time::sleep(limits.header_read_timeout)),
            limits,
        }
    }

    fn idle(&self) -> bool {
        self.shared.in_flight.load(Ordering::SeqCst) == 0
    }

    /// After a request ended: idle, with the keep-alive deadline.
    fn sync(&mut self) {
        let finished = self.shared.finished.load(Ordering::SeqCst);
        if finished != self.seen_finished {
            self.seen_finished = finished;
            self.phase = Phase::Idle;
            let at = Instant::now() + self.limits.keep_alive_timeout;
            self.deadline.as_mut().reset(at);
        }
    }
}

impl AsyncRead for WatchedIo {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        this.sync();
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before && this.phase == Phase::Idle && this.idle() {
                    this.phase = Phase::Headers;
                    let at = Instant::now() + this.limits.header_read_timeout;
                    this.deadline.as_mut().reset(at);
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                if !this.idle() {
                    if let Ok(mut w) = this.shared.reader.lock() {
                        match w.as_ref() {
                            Some(old) if old.will_wake(cx.waker()) => {}
                            _ => *w = Some(cx.waker().clone()),
                        }
                    }
                    // The request may have ended meanwhile.
                    this.sync();
                    if !this.idle() {
                        return Poll::Pending;
                    }
                }
                match this.deadline.as_mut().poll(cx) {
                    Poll::Ready(()) => {
                        let what = match this.phase {
                            Phase::Headers => {
                                "request headers not received within the header-read timeout"
                            }
                            Phase::Idle => "idle past the keep-alive timeout",
                        };
                        metrics::counter!("pilcod_connections_timed_out_total").increment(1);
                        Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, what)))
                    }
                    Poll::Pending => Poll::Pending,
                }
            }
            other => other,
        }
    }
}

impl AsyncWrite for WatchedIo {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.inner).poll_write(cx, buf);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) && this.phase == Phase::Idle && this.idle() {
            // Still sending the last response: the keep-alive wait starts after it.
            let at = Instant::now() + this.limits.keep_alive_timeout;
            this.deadline.as_mut().reset(at);
        }
        r
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.inner).poll_write_vectored(cx, bufs);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) && this.phase == Phase::Idle && this.idle() {
            let at = Instant::now() + this.limits.keep_alive_timeout;
            this.deadline.as_mut().reset(at);
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_refusal_is_the_error_shape() {
        let (head, body) = REFUSAL.split_once("\r\n\r\n").unwrap();
        let v: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(v["error"]["code"], "busy");
        assert!(head.contains(&format!("content-length: {}", body.len())));
    }

    #[test]
    fn throttled_logs_once_per_period_with_a_count() {
        let mut t = Throttled::new(Duration::from_secs(60));
        let start = Instant::now();
        assert_eq!(t.hit_at(start), Some(1));
        for k in 0..99 {
            assert_eq!(t.hit_at(start + Duration::from_millis(k * 500)), None);
        }
        assert_eq!(t.hit_at(start + Duration::from_secs(61)), Some(100));
    }
}
