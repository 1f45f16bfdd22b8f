//! The HTTP / websocket front: axum routes, the openpi websocket session, OFT's `POST
//! /act`, health, metrics and metadata endpoints, session limits and graceful shutdown.
//!
//! Routes: `GET /` (websocket upgrade, the openpi protocol), `POST /act` (OpenVLA-OFT),
//! `GET /healthz` (`OK`), `GET /metrics` (Prometheus text), `GET /metadata` (the policy
//! metadata as JSON, the same map the websocket sends first). A websocket session sends the
//! metadata as its first binary frame, then answers each binary msgpack observation with
//! one binary msgpack reply. Any failure of a request is sent as a text frame naming the
//! problem, followed by a close with code 1011, as openpi's server does; other sessions are
//! unaffected. Connections beyond `--max-sessions` are refused before the upgrade with HTTP
//! 503 and a message. On shutdown the listener stops accepting, every session finishes the
//! request it is serving, closes with 1001 ("going away"), and the model worker drains its
//! queue before [`Server::run`] returns.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use avavla_data::UnnormStatistics;
use avavla_model::vla::check_pruning;
use avavla_model::{EpisodeState, VlaModel};
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::serve::ListenerExt;
use axum::{Json, Router};
use rmpv::Value as Mp;
use tokio::net::TcpListener;
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};
use tracing::Instrument;

use crate::batcher::Batcher;
use crate::episodes::{ActEpisodes, ConnectionEpisode};
use crate::error::{RequestError, ServeError};
use crate::metrics::Metrics;
use crate::observation::{RequestAdapter, EPISODE_ID_KEY, RESET_KEY};
use crate::options::ServerConfig;
use crate::protocol::{json_numpy, msgpack_numpy, NdArray};

/// How long a closing session waits for the client's close frame, so that the TCP
/// connection ends cleanly and the client reads the error before the socket goes away.
const CLOSE_LINGER: Duration = Duration::from_secs(2);
/// How long a session whose read side failed keeps its socket open after the close frame.
const BROKEN_READ_LINGER: Duration = Duration::from_millis(300);
/// How long shutdown waits for websocket sessions to finish their request in flight.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(30);

struct AppState {
    model: Arc<VlaModel>,
    pre: RequestAdapter,
    batcher: Batcher,
    metrics: Arc<Metrics>,
    sessions: Arc<Semaphore>,
    config: ServerConfig,
    metadata: serde_json::Value,
    metadata_frame: Bytes,
    act_episodes: ActEpisodes,
    shutdown: watch::Receiver<bool>,
    next_session: AtomicU64,
}

/// Stops a running [`Server`]; cloneable, usable from any thread.
#[derive(Debug, Clone)]
pub struct ShutdownHandle(Arc<watch::Sender<bool>>);

impl ShutdownHandle {
    pub fn shutdown(&self) {
        self.0.send_replace(true);
    }
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    state: Arc<AppState>,
    shutdown: Arc<watch::Sender<bool>>,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("addr", &self.listener.local_addr().ok())
            .finish_non_exhaustive()
    }
}

impl Server {
    /// Starts the model worker and binds `addr` (port 0 picks a free port). `stats`
    /// are the dataset statistics (one `unnorm_key`); `None` serves normalised actions.
    pub async fn bind<A>(
        model: Arc<VlaModel>,
        stats: Option<UnnormStatistics>,
        config: ServerConfig,
        addr: A,
    ) -> Result<Self, ServeError>
    where
        A: tokio::net::ToSocketAddrs + std::fmt::Debug,
    {
        config.validate()?;
        let cfg = model.config();
        check_pruning(&config.pruning()?, cfg.use_ava)
            .map_err(|e| ServeError::Config(format!("--prune: {e}")))?;
        let pre = RequestAdapter::new(cfg, config.mapping.clone(), stats)?;
        let metadata = metadata(&model, &pre, &config);
        let metadata_frame =
            Bytes::from(msgpack_numpy::encode(&msgpack_numpy::from_json(&metadata)));
        let metrics = Arc::new(Metrics::default());
        let listener = TcpListener::bind(&addr)
            .await
            .map_err(|source| ServeError::Bind {
                addr: format!("{addr:?}"),
                source,
            })?;
        let batcher = Batcher::start(model.clone(), config.batcher()?, metrics.clone())?;
        let (tx, rx) = watch::channel(false);
        let state = Arc::new(AppState {
            model,
            pre,
            batcher,
            metrics,
            sessions: Arc::new(Semaphore::new(config.max_sessions)),
            act_episodes: ActEpisodes::new(
                config.act_max_episodes,
                Duration::from_secs(config.act_episode_ttl_s),
            ),
            config,
            metadata,
            metadata_frame,
            shutdown: rx,
            next_session: AtomicU64::new(1),
        });
        Ok(Self {
            listener,
            state,
            shutdown: Arc::new(tx),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound TCP listener has an address")
    }

    pub fn shutdown_handle(&self) -> ShutdownHandle {
        ShutdownHandle(self.shutdown.clone())
    }

    /// The policy metadata sent to every websocket client and served at `/metadata`.
    pub fn metadata(&self) -> &serde_json::Value {
        &self.state.metadata
    }

    /// Serves until the shutdown handle fires, then drains sessions and the model worker.
    pub async fn run(self) -> Result<(), ServeError> {
        let Server {
            listener,
            state,
            shutdown,
        } = self;
        let addr = listener.local_addr()?;
        tracing::info!(%addr, "avavla policy server listening (websocket /, POST /act, /healthz, /metrics)");
        let mut rx = shutdown.subscribe();
        let app = router(state.clone());
        // Replies are small and latency-bound: without TCP_NODELAY, Nagle's algorithm
        // holds a short frame (the close after an error text, a reply's tail) until the
        // peer's delayed ACK, about 40 ms on Linux. Python's asyncio (openpi's server)
        // sets it too.
        let listener = listener.tap_io(|tcp| {
            if let Err(e) = tcp.set_nodelay(true) {
                tracing::debug!(error = %e, "cannot set TCP_NODELAY");
            }
        });
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = rx.wait_for(|stop| *stop).await;
            })
            .await?;
        // Upgraded websocket connections are no longer tracked by axum; each session
        // holds a permit, so all permits back means all sessions are done.
        let all = state.config.max_sessions as u32;
        if tokio::time::timeout(SHUTDOWN_GRACE, state.sessions.acquire_many(all))
            .await
            .is_err()
        {
            tracing::warn!("some websocket sessions did not finish within {SHUTDOWN_GRACE:?}");
        }
        state.batcher.close();
        let st = state.clone();
        let _ = tokio::task::spawn_blocking(move || st.batcher.join()).await;
        tracing::info!("avavla policy server stopped");
        drop(shutdown);
        Ok(())
    }
}

fn metadata(model: &VlaModel, pre: &RequestAdapter, config: &ServerConfig) -> serde_json::Value {
    let cfg = model.config();
    let m = pre.mapping();
    serde_json::json!({
        "server": "avavla-serve",
        "version": env!("CARGO_PKG_VERSION"),
        "model": cfg.name,
        "cameras": cfg.cameras,
        "image_keys": m.images,
        "state_key": m.state,
        "prompt_key": m.prompt,
        "image_size": cfg.image_size,
        "image_input": if model.preprocesses_images() {
            "uint8 (or float in [0, 1]) RGB, (H, W, 3) or (3, H, W), any size: the checkpoint's own pre-processing (OpenVLA-OFT: optional 90 % center crop to 224, bicubic resize to image_size)"
        } else {
            "uint8 (or float in [0, 1]) RGB, (H, W, 3) or (3, H, W), any size: resized to image_size"
        },
        "rotate_180": m.rotate_180,
        "proprio_dim": cfg.proprio_dim,
        "action_chunk": cfg.chunk_len,
        "action_dim": cfg.action_dim,
        "action_space": if pre.has_statistics() { "unnormalized (robot units, q01/q99 statistics)" } else { "normalized [-1, 1] (no dataset statistics)" },
        "recurrent": cfg.recurrent(),
        "episode": {
            "convention": "one websocket connection is one episode; an observation with \"reset\": true, or with an \"episode_id\" (str or int) different from the previous one, starts a new episode on the same connection",
            "reset_key": RESET_KEY,
            "episode_id_key": EPISODE_ID_KEY,
        },
        "prune_ratio": config.prune_ratio,
        "prune_rule": config.prune_rule,
        "max_batch": config.max_batch,
        "max_frame_bytes": config.max_frame_bytes,
    })
}

fn router(state: Arc<AppState>) -> Router {
    let limit = state.config.max_frame_bytes;
    Router::new()
        .route("/", get(ws_handler))
        .route("/act", post(act_handler))
        .route("/healthz", get(|| async { "OK" }))
        .route("/metrics", get(metrics_handler))
        .route("/metadata", get(metadata_handler))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

async fn metrics_handler(State(state): State<Arc<AppState>>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}

async fn metadata_handler(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(state.metadata.clone())
}

async fn ws_handler(
    State(state): State<Arc<AppState>>,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => {
            return (
                e.status(),
                format!("{}: this is the openpi websocket endpoint; connect with a websocket client (POST /act serves OpenVLA-OFT clients)\n", e.body_text()),
            )
                .into_response()
        }
    };
    if *state.shutdown.borrow() {
        return (StatusCode::SERVICE_UNAVAILABLE, "server is shutting down\n").into_response();
    }
    let Ok(permit) = state.sessions.clone().try_acquire_owned() else {
        let n = state.config.max_sessions;
        state.metrics.error("max_sessions");
        tracing::warn!(
            max_sessions = n,
            "refusing a websocket connection: all sessions in use"
        );
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "server full: all {n} sessions are in use (--max-sessions {n}); try again later\n"
            ),
        )
            .into_response();
    };
    // Frames up to twice the limit are read whole so that they can be answered with a
    // proper error; only beyond that does the websocket layer itself refuse them.
    let transport_limit = state.config.max_frame_bytes.saturating_mul(2);
    ws.max_message_size(transport_limit)
        .max_frame_size(transport_limit)
        .on_upgrade(move |socket| {
            let id = state.next_session.fetch_add(1, Ordering::Relaxed);
            session(state, socket, permit).instrument(tracing::info_span!("session", id))
        })
}

/// Decrements the session gauge however the session ends.
struct SessionGuard(Arc<Metrics>);

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.0.session_closed();
    }
}

/// What [`WebSocket::recv`] yields: `None` once the stream has ended.
type Received = Option<Result<Message, axum::Error>>;

/// What one websocket message asks of the session.
enum Incoming {
    /// A request, served or failed: reply to it.
    Request(Result<Vec<u8>, RequestError>),
    /// Nothing to answer (ping, pong).
    Ignore,
    /// The client closed the connection or went away.
    End,
}

/// One websocket connection: the metadata frame, then one reply per observation until
/// the client leaves, a request fails or the server shuts down.
async fn session(state: Arc<AppState>, mut socket: WebSocket, permit: OwnedSemaphorePermit) {
    let _permit = permit;
    state.metrics.session_opened();
    let _guard = SessionGuard(state.metrics.clone());
    tracing::info!("websocket session opened");
    if socket
        .send(Message::Binary(state.metadata_frame.clone()))
        .await
        .is_err()
    {
        return;
    }
    let mut shutdown = state.shutdown.clone();
    let mut episode = ConnectionEpisode::default();
    let mut prev_total_ms = None;
    while let Some(msg) = recv_unless_shutdown(&mut socket, &mut shutdown).await {
        let t0 = Instant::now();
        let read_broken = matches!(msg, Some(Err(_)));
        let result = match incoming(&state, msg, &mut episode, prev_total_ms, t0).await {
            Incoming::Request(result) => result,
            Incoming::Ignore => continue,
            Incoming::End => break,
        };
        let served = reply(&state, &mut socket, result, t0, read_broken, episode.steps).await;
        match served {
            Some(total_ms) => prev_total_ms = Some(total_ms),
            None => break,
        }
    }
    tracing::info!(episodes = episode.episodes, "websocket session closed");
}

/// What the socket yields next, or `None` after closing the session with 1001 because
/// the server is shutting down.
async fn recv_unless_shutdown(
    socket: &mut WebSocket,
    shutdown: &mut watch::Receiver<bool>,
) -> Option<Received> {
    tokio::select! {
        // A frame that has already arrived is served before the shutdown is noticed.
        biased;
        m = socket.recv() => Some(m),
        _ = async {
            // A dropped sender is not a shutdown request; wait forever then.
            if shutdown.wait_for(|stop| *stop).await.is_err() {
                std::future::pending::<()>().await;
            }
        } => {
            tracing::info!("closing the session: server shutting down");
            close(socket, close_code::AWAY, "server shutting down", false).await;
            None
        }
    }
}

/// Serves a binary frame; classifies everything else the socket can yield.
async fn incoming(
    state: &AppState,
    msg: Received,
    episode: &mut ConnectionEpisode,
    prev_total_ms: Option<f64>,
    t0: Instant,
) -> Incoming {
    match msg {
        None => Incoming::End,
        Some(Ok(Message::Binary(data))) => {
            Incoming::Request(handle_frame(state, &data, episode, prev_total_ms, t0).await)
        }
        Some(Ok(Message::Text(_))) => Incoming::Request(Err(RequestError::TextFrame)),
        Some(Ok(Message::Ping(_) | Message::Pong(_))) => Incoming::Ignore,
        Some(Ok(Message::Close(_))) => Incoming::End,
        Some(Err(e)) => {
            let msg = e.to_string();
            if client_gone(&msg) {
                tracing::debug!(error = %msg, "client went away");
                return Incoming::End;
            }
            Incoming::Request(Err(transport_error(&msg, state.config.max_frame_bytes)))
        }
    }
}

/// Sends the reply to a served request and returns the request's total time in ms, or,
/// for a failed one, sends the error as a text frame, closes the session with 1011 and
/// returns `None` (also when the reply cannot be sent). `step` is the episode's step,
/// for the log.
async fn reply(
    state: &AppState,
    socket: &mut WebSocket,
    result: Result<Vec<u8>, RequestError>,
    t0: Instant,
    read_broken: bool,
    step: u64,
) -> Option<f64> {
    match result {
        Ok(reply) => {
            // Counted before the send: a client that reads /metrics right after its
            // reply must already see this request (the HELP text promises the time
            // "to having its reply", not to delivering it).
            let secs = t0.elapsed().as_secs_f64();
            state.metrics.request("ws", "ok", secs);
            let sent = socket.send(Message::Binary(reply.into())).await.is_ok();
            sent.then_some(secs * 1e3)
        }
        Err(e) => {
            state.metrics.error(e.kind());
            state
                .metrics
                .request("ws", "error", t0.elapsed().as_secs_f64());
            tracing::warn!(error = %e, step, "request failed; closing the session");
            let _ = socket.send(Message::Text(e.to_string().into())).await;
            close(socket, close_code::ERROR, &e.to_string(), read_broken).await;
            None
        }
    }
}

/// A read error that only means the peer vanished (dropped without a close handshake,
/// reset, broken pipe): not a bad request, and nobody is left to tell.
fn client_gone(msg: &str) -> bool {
    msg.contains("without closing handshake")
        || msg.starts_with("IO error")
        || msg.contains("Connection reset")
        || msg.contains("Broken pipe")
}

/// A failed read from the socket. tungstenite only says "Space limit exceeded: Message
/// too long: N > M" for oversized frames, so the size is recovered from that text.
fn transport_error(msg: &str, limit: usize) -> RequestError {
    if msg.contains("Space limit exceeded") || msg.contains("too long") {
        let size = msg
            .split("too long: ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(limit.saturating_add(1));
        RequestError::FrameTooLarge { size, limit }
    } else {
        RequestError::Decode(format!("websocket protocol error: {msg}"))
    }
}

/// Sends a close frame and waits briefly for the client's close reply. `read_broken`:
/// the socket's read side already failed (tokio-tungstenite ends the stream after any
/// read error, typically an oversized frame whose rest is still unread), so there is no
/// reply to wait for; the socket then stays open a moment instead, because dropping it
/// with unread data resets the connection and can discard the error and close frames
/// before the client has read them.
async fn close(socket: &mut WebSocket, code: u16, reason: &str, read_broken: bool) {
    // A close reason must fit in 123 bytes; cut at a char boundary.
    let mut end = reason.len().min(120);
    while !reason.is_char_boundary(end) {
        end -= 1;
    }
    let frame = CloseFrame {
        code,
        reason: Utf8Bytes::from(reason[..end].to_string()),
    };
    if socket.send(Message::Close(Some(frame))).await.is_err() {
        return;
    }
    if read_broken {
        tokio::time::sleep(BROKEN_READ_LINGER).await;
        return;
    }
    let _ = tokio::time::timeout(CLOSE_LINGER, async {
        while let Some(Ok(m)) = socket.recv().await {
            if matches!(m, Message::Close(_)) {
                break;
            }
        }
    })
    .await;
}

async fn handle_frame(
    state: &AppState,
    data: &[u8],
    episode: &mut ConnectionEpisode,
    prev_total_ms: Option<f64>,
    t0: Instant,
) -> Result<Vec<u8>, RequestError> {
    let limit = state.config.max_frame_bytes;
    if data.len() > limit {
        return Err(RequestError::FrameTooLarge {
            size: data.len(),
            limit,
        });
    }
    let doc = msgpack_numpy::decode(data)?;
    let req = state.pre.openpi(&doc)?;
    state
        .model
        .validate(&req.observation)
        .map_err(|e| RequestError::Observation(e.to_string()))?;
    let from = episode.begin_step(&req.control);
    let out = state.batcher.step(req.observation, from).await?;
    episode.end_step(out.state);
    let mut actions = out.actions;
    state.pre.unnormalize_actions(&mut actions);
    let rows = actions.len();
    let cols = actions.first().map_or(0, Vec::len);
    let arr = NdArray::from_f32(vec![rows, cols], &actions.concat());
    // openpi omits prev_total_ms on the first request of a connection; so do we.
    let mut server_timing = vec![("infer_ms", Mp::F64(t0.elapsed().as_secs_f64() * 1e3))];
    if let Some(p) = prev_total_ms {
        server_timing.push(("prev_total_ms", Mp::F64(p)));
    }
    let reply = msgpack_numpy::str_map(vec![
        ("actions", msgpack_numpy::ndarray_value(&arr)),
        (
            "policy_timing",
            msgpack_numpy::str_map(vec![("infer_ms", Mp::F64(out.infer_ms))]),
        ),
        ("server_timing", msgpack_numpy::str_map(server_timing)),
    ]);
    Ok(msgpack_numpy::encode(&reply))
}

async fn act_handler(
    State(state): State<Arc<AppState>>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let t0 = Instant::now();
    match act(&state, body).await {
        Ok(resp) => {
            state
                .metrics
                .request("act", "ok", t0.elapsed().as_secs_f64());
            resp
        }
        Err(e) => {
            state.metrics.error(e.kind());
            state
                .metrics
                .request("act", "error", t0.elapsed().as_secs_f64());
            tracing::warn!(error = %e, "/act request failed");
            let status = match &e {
                e if e.is_client_error() => StatusCode::BAD_REQUEST,
                RequestError::Busy { .. } | RequestError::ShuttingDown => {
                    StatusCode::SERVICE_UNAVAILABLE
                }
                _ => StatusCode::INTERNAL_SERVER_ERROR,
            };
            (status, Json(serde_json::json!({ "error": e.to_string() }))).into_response()
        }
    }
}

async fn act(
    state: &AppState,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, RequestError> {
    let limit = state.config.max_frame_bytes;
    let body = body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            RequestError::FrameTooLarge {
                size: limit.saturating_add(1),
                limit,
            }
        } else {
            RequestError::Decode(e.body_text())
        }
    })?;
    let parsed = json_numpy::decode_body(&body)?;
    let req = state.pre.oft(&parsed.value)?;
    state
        .model
        .validate(&req.observation)
        .map_err(|e| RequestError::Observation(e.to_string()))?;
    let mut actions = match &req.control.episode_id {
        None => {
            state
                .batcher
                .step(req.observation, EpisodeState::default())
                .await?
                .actions
        }
        Some(id) => {
            let slot = state.act_episodes.get(id);
            let mut current = slot.lock().await;
            if req.control.reset {
                current.reset();
            }
            let out = state.batcher.step(req.observation, current.clone()).await?;
            *current = out.state;
            out.actions
        }
    };
    state.pre.unnormalize_actions(&mut actions);
    // OFT answers a double-encoded request with a double-encoded (JSON string) response.
    Ok(if parsed.encoded {
        let inner =
            serde_json::to_string(&actions).map_err(|e| RequestError::Model(e.to_string()))?;
        Json(serde_json::Value::String(inner)).into_response()
    } else {
        Json(actions).into_response()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oversize_messages_from_tungstenite() {
        let e = transport_error(
            "Space limit exceeded: Message too long: 2000000 > 1048576",
            1_048_576,
        );
        assert_eq!(
            e,
            RequestError::FrameTooLarge {
                size: 2_000_000,
                limit: 1_048_576
            }
        );
        assert!(matches!(
            transport_error("Invalid opcode", 10),
            RequestError::Decode(_)
        ));
        assert!(client_gone(
            "WebSocket protocol error: Connection reset without closing handshake"
        ));
        assert!(client_gone(
            "IO error: Connection reset by peer (os error 104)"
        ));
        assert!(!client_gone(
            "Space limit exceeded: Message too long: 5 > 4"
        ));
    }
}
