//! Hostile and broken input on the websocket: hundreds of mutated frames (byte flips,
//! truncations, random garbage) plus targeted ones (wrong dtypes and shapes, NaN, missing
//! keys, a text frame, oversized frames). Each must be answered with a text error frame
//! and a close with code 1011 (or, for a flip that happens to leave a valid observation,
//! with actions), and the server must go on serving a valid request afterwards.

mod common;

use avavla_serve::ServerConfig;
use common::*;
use futures_util::SinkExt;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rmpv::Value as Mp;
use tokio_tungstenite::tungstenite::Message;

const LIMIT: usize = 64 * 1024;

async fn send_one(url: &str, msg: Message) -> Outcome {
    let (mut ws, _) = connect(url).await;
    ws.send(msg).await.unwrap();
    answer(&mut ws).await
}

fn replace(o: &RawObs, key: &str, v: Option<Mp>) -> Vec<u8> {
    let mut m = obs_map(o, vec![]);
    m.retain(|(k, _)| k.as_str() != Some(key));
    if let Some(v) = v {
        m.push((Mp::from(key), v));
    }
    pack(&Mp::Map(m))
}

/// The targeted bad frames, each with the text its error must contain.
fn targeted(o: &RawObs, valid: &[u8]) -> Vec<(&'static str, Message)> {
    let s = o.size;
    let img = o.images[0].clone();
    let mut nan_state = o.state.clone();
    nan_state[2] = f64::NAN;
    let mut inf_img: Vec<f32> = img.iter().map(|&p| p as f32 / 255.0).collect();
    inf_img[5] = f32::INFINITY;
    let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();

    vec![
        ("expected a binary msgpack frame, got a text frame", Message::text("hello")),
        ("frame too large: 100000 bytes, the limit is 65536", Message::binary(vec![0x80; 100_000])),
        ("frame too large", Message::binary(vec![0x80; 3 * LIMIT])),
        ("malformed msgpack", Message::binary(Vec::new())),
        ("trailing bytes", Message::binary([valid.to_vec(), vec![0xc0]].concat())),
        ("the observation must be a map, found a list", Message::binary(pack(&Mp::Array(vec![Mp::from(1)])))),
        ("observation/image: missing (the observation has keys:", Message::binary(replace(o, "observation/image", None))),
        ("observation/wrist_image: missing", Message::binary(replace(o, "observation/wrist_image", None))),
        ("observation/state: missing", Message::binary(replace(o, "observation/state", None))),
        ("prompt: missing", Message::binary(replace(o, "prompt", None))),
        (
            "observation/state: expected 8 values, found 7",
            Message::binary(replace(o, "observation/state", Some(nd("<f8", &[7], f64_bytes(&o.state[..7]))))),
        ),
        (
            "observation/state[2] is not finite (NaN)",
            Message::binary(replace(o, "observation/state", Some(nd("<f8", &[8], f64_bytes(&nan_state))))),
        ),
        (
            "observation/state: dtype \"<U5\" is not supported",
            Message::binary(replace(o, "observation/state", Some(nd("<U5", &[8], vec![0; 160])))),
        ),
        (
            "observation/state: array of dtype float64 and shape (8,) needs 64 bytes of data, found 63",
            Message::binary(replace(o, "observation/state", Some(nd("<f8", &[8], vec![0; 63])))),
        ),
        (
            "observation/image: expected an RGB image of shape (H, W, 3) or (3, H, W), found shape (32, 96)",
            Message::binary(replace(o, "observation/image", Some(nd("|u1", &[s, s * 3], img.clone())))),
        ),
        (
            "observation/image: float images must be in [0, 1], found 255",
            Message::binary(replace(o, "observation/image", Some(nd("<f4", &[1, 1, 3], f32_bytes(&[0.0, 255.0, 1.0]))))),
        ),
        (
            "observation/image: value at flat index 5 is not finite (inf)",
            Message::binary(replace(o, "observation/image", Some(nd("<f4", &[s, s, 3], f32_bytes(&inf_img))))),
        ),
        (
            "observation/wrist_image: dtype bool is not an image dtype",
            Message::binary(replace(o, "observation/wrist_image", Some(nd("|b1", &[s, s, 3], vec![1; s * s * 3])))),
        ),
        ("prompt: expected a str, found an int", Message::binary(replace(o, "prompt", Some(Mp::from(3))))),
        ("prompt: is empty", Message::binary(replace(o, "prompt", Some(Mp::from("  "))))),
        ("reset: expected a bool, found a str", Message::binary(obs_frame(o, vec![("reset", Mp::from("yes"))]))),
        (
            "episode_id: expected a str or an int, found a float",
            Message::binary(obs_frame(o, vec![("episode_id", Mp::F64(1.5))])),
        ),
        (
            "observation/image: array shape entries must be non-negative integers",
            Message::binary(replace(
                o,
                "observation/image",
                Some(Mp::Map(vec![
                    (bin("__ndarray__"), Mp::Boolean(true)),
                    (bin("data"), Mp::Binary(img.clone())),
                    (bin("dtype"), Mp::from("|u1")),
                    (bin("shape"), Mp::Array(vec![Mp::from(-1), Mp::from(32), Mp::from(3)])),
                ])),
            )),
        ),
    ]
}

/// Sends `msg` on a fresh connection; the answer must be a text error containing `want`
/// and a close with 1011.
async fn expect_error(url: &str, want: &str, msg: Message) {
    match send_one(url, msg).await {
        Outcome::Error(text, code) => {
            assert!(
                text.contains(want),
                "expected an error containing {want:?}, got {text:?}"
            );
            assert_eq!(code, Some(1011), "close code for {want:?}");
        }
        other => panic!("{want:?}: expected a text error + close 1011, got {other:?}"),
    }
}

/// `valid` with one to four random bits flipped, biased towards the structure: the first
/// 64 bytes and the tail hold keys, headers and the state.
fn flip_bits(valid: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut f = valid.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let i = if rng.random_bool(0.6) {
            let head = rng.random_range(0..64.min(f.len()));
            if rng.random_bool(0.5) {
                head
            } else {
                f.len() - 1 - head
            }
        } else {
            rng.random_range(0..f.len())
        };
        f[i] ^= 1 << rng.random_range(0..8);
    }
    f
}

/// Sends 200 byte-flipped copies of `valid`: most break the framing; flips inside pixel
/// data leave a valid request. Returns how many were errors and how many were served.
async fn send_byte_flips(url: &str, valid: &[u8], rng: &mut ChaCha8Rng) -> (usize, usize) {
    let (mut errors, mut served) = (0usize, 0usize);
    for _ in 0..200 {
        match send_one(url, Message::binary(flip_bits(valid, rng))).await {
            Outcome::Error(_, code) => {
                assert_eq!(code, Some(1011));
                errors += 1;
            }
            Outcome::Actions(shape, v) => {
                assert_eq!(shape, vec![8, 7]);
                assert!(v.iter().all(|x| x.is_finite()));
                served += 1;
            }
            Outcome::Other(o) => panic!("byte flip: neither actions nor an error: {o}"),
        }
    }
    (errors, served)
}

/// Sends 100 truncations of `valid` and 50 frames of random garbage, never valid
/// observations; returns how many were errors (all of them).
async fn send_truncated_and_garbage(url: &str, valid: &[u8], rng: &mut ChaCha8Rng) -> usize {
    let mut errors = 0usize;
    for i in 0..150 {
        let f = if i < 100 {
            valid[..rng.random_range(0..valid.len())].to_vec()
        } else {
            (0..rng.random_range(0..300))
                .map(|_| rng.random::<u8>())
                .collect()
        };
        match send_one(url, Message::binary(f)).await {
            Outcome::Error(_, code) => {
                assert_eq!(code, Some(1011));
                errors += 1;
            }
            other => panic!("truncated / random frame {i}: expected an error, got {other:?}"),
        }
    }
    errors
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutated_frames_get_text_errors_and_close_1011() {
    let cfg = ServerConfig {
        max_frame_bytes: LIMIT,
        ..ServerConfig::default()
    };
    let (model, stats, srv) = start_with_stats(cfg).await;
    let url = srv.url();
    let seq = episode(31, 1, 32, "put the red block in the bowl");
    let valid = obs_frame(&seq[0], vec![]);

    let mut errors = 0usize;
    for (want, msg) in targeted(&seq[0], &valid) {
        expect_error(&url, want, msg).await;
        errors += 1;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (flip_errors, served) = send_byte_flips(&url, &valid, &mut rng).await;
    errors += flip_errors;
    errors += send_truncated_and_garbage(&url, &valid, &mut rng).await;
    println!("{errors} errors, {served} byte-flipped frames still valid");
    assert!(errors >= 250, "too few frames were rejected: {errors}");

    // Still serving, correctly.
    let want = reference(&model, Some(&stats), &seq, &[]);
    let (mut ws, _) = connect(&url).await;
    let got = step_ok(&mut ws, valid.clone()).await;
    assert_close(&got, &want[0], 1e-4, "valid request after the storm");
    ws.close(None).await.unwrap();
    assert_eq!(http(srv.addr, "GET", "/healthz", None).await.0, 200);
    let (_, m) = http(srv.addr, "GET", "/metrics", None).await;
    assert_eq!(
        metric(
            &m,
            "avavla_requests_total{endpoint=\"ws\",status=\"error\"}"
        ),
        Some(errors as f64),
        "{m}"
    );
    assert!(
        metric(&m, "avavla_errors_total{kind=\"decode\"}").unwrap() > 0.0,
        "{m}"
    );
    assert!(
        metric(&m, "avavla_errors_total{kind=\"observation\"}").unwrap() > 0.0,
        "{m}"
    );
    srv.stop().await;
}
