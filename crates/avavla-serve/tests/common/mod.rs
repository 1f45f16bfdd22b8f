//! Shared helpers of the integration tests: the `tiny` model, statistics, a server on a
//! loopback port 0, an openpi-style client written directly on rmpv (independent of the
//! crate's own codec, so that encoder bugs cannot cancel out), deterministic observation
//! sequences and the single-episode `Policy` reference they are compared with.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use avavla_data::stats::default_action_mask;
use avavla_data::{FeatureStats, UnnormStatistics};
use avavla_model::{Observation, Policy, PromptTokenizer, RgbImage, VlaConfig, VlaModel};
use avavla_serve::{Server, ServerConfig, ShutdownHandle};
use futures_util::{SinkExt, StreamExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rmpv::Value as Mp;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

pub type Ws = WebSocketStream<MaybeTlsStream<tokio::net::TcpStream>>;

pub const WORDS: &[&str] = &[
    "put", "the", "red", "block", "in", "bowl", "pick", "up", "open", "drawer", "top",
];
pub const TIMEOUT: Duration = Duration::from_secs(30);

pub fn tiny_model() -> Arc<VlaModel> {
    let cfg = VlaConfig::preset("tiny").unwrap();
    let tok = PromptTokenizer::word_level(WORDS.iter().copied()).unwrap();
    Arc::new(VlaModel::random(&cfg, tok, 0, &candle_core::Device::Cpu).unwrap())
}

fn feature(q01: Vec<f64>, q99: Vec<f64>, mask: Vec<bool>) -> FeatureStats {
    FeatureStats {
        mean: vec![0.0; q01.len()],
        std: vec![1.0; q01.len()],
        max: q99.clone(),
        min: q01.clone(),
        q01,
        q99,
        mask,
    }
}

/// Statistics whose action range differs from [-1, 1] so un-normalisation is visible.
pub fn test_stats() -> UnnormStatistics {
    UnnormStatistics {
        action: feature(
            (0..7).map(|d| -0.1 * (d + 1) as f64).collect(),
            (0..7).map(|d| 0.2 * (d + 1) as f64).collect(),
            default_action_mask(7),
        ),
        proprio: feature(
            vec![-0.5; 8],
            (0..8).map(|d| 0.25 * (d + 1) as f64).collect(),
            vec![true; 8],
        ),
        num_transitions: 100,
        num_trajectories: 2,
    }
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub handle: ShutdownHandle,
    join: tokio::task::JoinHandle<Result<(), avavla_serve::ServeError>>,
}

impl TestServer {
    pub async fn start(
        model: Arc<VlaModel>,
        stats: Option<UnnormStatistics>,
        config: ServerConfig,
    ) -> Self {
        let server = Server::bind(model, stats, config, "127.0.0.1:0")
            .await
            .unwrap();
        let addr = server.local_addr();
        let handle = server.shutdown_handle();
        let join = tokio::spawn(server.run());
        Self { addr, handle, join }
    }

    pub async fn stop(self) {
        self.handle.shutdown();
        tokio::time::timeout(TIMEOUT, self.join)
            .await
            .expect("server stops")
            .unwrap()
            .unwrap();
    }

    pub fn url(&self) -> String {
        format!("ws://{}/", self.addr)
    }
}

/// A server on the `tiny` model with [`test_stats`] and `config`, with the model and the
/// statistics that [`reference`] needs.
pub async fn start_with_stats(
    config: ServerConfig,
) -> (Arc<VlaModel>, UnnormStatistics, TestServer) {
    let model = tiny_model();
    let stats = test_stats();
    let srv = TestServer::start(model.clone(), Some(stats.clone()), config).await;
    (model, stats, srv)
}

/// A server on the `tiny` model without statistics, with the default config as `edit`
/// changes it, and a websocket session on it.
pub async fn start_and_connect(edit: impl FnOnce(&mut ServerConfig)) -> (TestServer, Ws) {
    let mut config = ServerConfig::default();
    edit(&mut config);
    let srv = TestServer::start(tiny_model(), None, config).await;
    let (ws, _) = connect(&srv.url()).await;
    (srv, ws)
}

/// One observation of a test episode: images already at the model size (so the test's
/// expectation needs no resizing), raw state in robot units, prompt.
#[derive(Debug, Clone)]
pub struct RawObs {
    pub images: Vec<Vec<u8>>,
    pub size: usize,
    pub state: Vec<f64>,
    pub prompt: String,
}

pub fn episode(seed: u64, steps: usize, size: usize, prompt: &str) -> Vec<RawObs> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..steps)
        .map(|_| RawObs {
            images: (0..2)
                .map(|_| (0..size * size * 3).map(|_| rng.random::<u8>()).collect())
                .collect(),
            size,
            state: (0..8).map(|_| rng.random_range(-1.0..1.5)).collect(),
            prompt: prompt.to_string(),
        })
        .collect()
}

pub fn bin(s: &str) -> Mp {
    Mp::Binary(s.as_bytes().to_vec())
}

/// An array exactly as openpi_client.msgpack_numpy packs it.
pub fn nd(dtype: &str, shape: &[usize], data: Vec<u8>) -> Mp {
    Mp::Map(vec![
        (bin("__ndarray__"), Mp::Boolean(true)),
        (bin("data"), Mp::Binary(data)),
        (bin("dtype"), Mp::from(dtype)),
        (
            bin("shape"),
            Mp::Array(shape.iter().map(|&d| Mp::from(d as u64)).collect()),
        ),
    ])
}

pub fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The LIBERO-style observation map of `o`, plus `extra` entries.
pub fn obs_map(o: &RawObs, extra: Vec<(&str, Mp)>) -> Vec<(Mp, Mp)> {
    let s = o.size;
    let mut m = vec![
        (
            Mp::from("observation/image"),
            nd("|u1", &[s, s, 3], o.images[0].clone()),
        ),
        (
            Mp::from("observation/wrist_image"),
            nd("|u1", &[s, s, 3], o.images[1].clone()),
        ),
        (
            Mp::from("observation/state"),
            nd("<f8", &[8], f64_bytes(&o.state)),
        ),
        (Mp::from("prompt"), Mp::from(o.prompt.as_str())),
    ];
    for (k, v) in extra {
        m.push((Mp::from(k), v));
    }
    m
}

pub fn pack(v: &Mp) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

pub fn obs_frame(o: &RawObs, extra: Vec<(&str, Mp)>) -> Vec<u8> {
    pack(&Mp::Map(obs_map(o, extra)))
}

fn map_get<'a>(m: &'a Mp, key: &Mp) -> Option<&'a Mp> {
    m.as_map()?.iter().find(|(k, _)| k == key).map(|(_, v)| v)
}

/// Decodes a reply the way openpi's client does: `actions` must be a BIN-keyed ndarray.
pub fn decode_reply(bytes: &[u8]) -> (Vec<usize>, Vec<f32>, Mp) {
    let v = rmpv::decode::read_value(&mut &bytes[..]).unwrap();
    let actions = map_get(&v, &Mp::from("actions")).expect("actions key");
    assert_eq!(
        map_get(actions, &bin("__ndarray__")),
        Some(&Mp::Boolean(true)),
        "BIN key __ndarray__"
    );
    assert_eq!(
        map_get(actions, &bin("dtype")).and_then(Mp::as_str),
        Some("<f4")
    );
    let shape: Vec<usize> = map_get(actions, &bin("shape"))
        .and_then(Mp::as_array)
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let data = match map_get(actions, &bin("data")) {
        Some(Mp::Binary(b)) => b.clone(),
        other => panic!("data: {other:?}"),
    };
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (shape, values, v)
}

pub fn field<'a>(v: &'a Mp, path: &[&str]) -> Option<&'a Mp> {
    path.iter()
        .try_fold(v, |cur, k| map_get(cur, &Mp::from(*k)))
}

/// Connects and reads the metadata frame.
pub async fn connect(url: &str) -> (Ws, Mp) {
    // Nagle off, as the openpi client's `websockets` library does.
    let (mut ws, _) = tokio_tungstenite::connect_async_with_config(url, None, true)
        .await
        .unwrap();
    let first = tokio::time::timeout(TIMEOUT, ws.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let Message::Binary(b) = first else {
        panic!("first frame must be binary metadata, got {first:?}")
    };
    let meta = rmpv::decode::read_value(&mut &b[..]).unwrap();
    (ws, meta)
}

#[derive(Debug)]
pub enum Outcome {
    Actions(Vec<usize>, Vec<f32>),
    /// A text error frame and the close code that followed it.
    Error(String, Option<u16>),
    /// Anything else (connection dropped, wrong frame order).
    Other(String),
}

/// Reads the answer to one request.
pub async fn answer(ws: &mut Ws) -> Outcome {
    let next = tokio::time::timeout(TIMEOUT, ws.next())
        .await
        .expect("answer in time");
    match next {
        Some(Ok(Message::Binary(b))) => {
            let (shape, values, _) = decode_reply(&b);
            Outcome::Actions(shape, values)
        }
        Some(Ok(Message::Text(t))) => {
            let code = loop {
                match tokio::time::timeout(TIMEOUT, ws.next())
                    .await
                    .expect("close in time")
                {
                    Some(Ok(Message::Close(Some(f)))) => break Some(u16::from(f.code)),
                    Some(Ok(Message::Close(None))) | None | Some(Err(_)) => break None,
                    Some(Ok(_)) => continue,
                }
            };
            Outcome::Error(t.to_string(), code)
        }
        other => Outcome::Other(format!("{other:?}")),
    }
}

pub async fn step(ws: &mut Ws, frame: Vec<u8>) -> Outcome {
    ws.send(Message::binary(frame)).await.unwrap();
    answer(ws).await
}

pub async fn step_ok(ws: &mut Ws, frame: Vec<u8>) -> Vec<f32> {
    match step(ws, frame).await {
        Outcome::Actions(shape, v) => {
            assert_eq!(shape, vec![8, 7]);
            v
        }
        other => panic!("expected actions, got {other:?}"),
    }
}

/// What a single-episode `Policy` returns for `seq` (resets where `resets[t]`), in robot
/// units (`None`: no statistics, proprio and actions in the normalised space): the
/// reference the server must reproduce.
pub fn reference(
    model: &Arc<VlaModel>,
    stats: Option<&UnnormStatistics>,
    seq: &[RawObs],
    resets: &[bool],
) -> Vec<Vec<f32>> {
    let mut policy = Policy::new(model.clone());
    seq.iter()
        .enumerate()
        .map(|(t, o)| {
            if resets.get(t).copied().unwrap_or(false) {
                policy.reset();
            }
            let mut proprio: Vec<f32> = o.state.iter().map(|&v| v as f32).collect();
            if let Some(stats) = stats {
                stats.proprio.normalize(&mut proprio).unwrap();
            }
            let obs = Observation {
                images: o
                    .images
                    .iter()
                    .map(|p| RgbImage {
                        width: o.size,
                        height: o.size,
                        data: p.clone(),
                    })
                    .collect(),
                proprio,
                instruction: o.prompt.clone(),
            };
            let out = policy.step(&obs).unwrap();
            let mut flat = out.actions.concat();
            if let Some(stats) = stats {
                stats.action.unnormalize(&mut flat).unwrap();
            }
            flat
        })
        .collect()
}

pub fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let worst = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= tol,
        "{what}: max abs difference {worst} > {tol}\n got  {got:?}\n want {want:?}"
    );
}

pub fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A minimal HTTP/1.1 client (loopback only): returns (status, body).
pub async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<(&str, &[u8])>,
) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    if let Some((ctype, b)) = body {
        req.push_str(&format!(
            "Content-Type: {ctype}\r\nContent-Length: {}\r\n",
            b.len()
        ));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    if let Some((_, b)) = body {
        s.write_all(b).await.unwrap();
    }
    let mut raw = Vec::new();
    tokio::time::timeout(TIMEOUT, s.read_to_end(&mut raw))
        .await
        .unwrap()
        .unwrap();
    let text = String::from_utf8_lossy(&raw).to_string();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

/// The value of one sample line of a Prometheus exposition.
pub fn metric(text: &str, name_and_labels: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| {
            l.strip_prefix(name_and_labels)
                .and_then(|rest| rest.strip_prefix(' '))
        })
        .and_then(|v| v.trim().parse().ok())
}
