//! OpenVLA-OFT's `POST /act`: json-numpy and plain-list bodies, the `encoded` variant,
//! stateless requests versus `episode_id` episodes, and HTTP 400 JSON errors.

mod common;

use base64::Engine;
use common::*;
use serde_json::{json, Value as Json};

fn np(dtype: &str, shape: &[usize], data: &[u8]) -> Json {
    json!({
        "__numpy__": base64::engine::general_purpose::STANDARD.encode(data),
        "dtype": dtype,
        "shape": shape,
    })
}

fn body(o: &RawObs, extra: &[(&str, Json)]) -> Json {
    let s = o.size;
    let mut b = json!({
        "full_image": np("|u1", &[s, s, 3], &o.images[0]),
        "wrist_image": np("|u1", &[s, s, 3], &o.images[1]),
        "state": np("<f8", &[8], &f64_bytes(&o.state)),
        "instruction": o.prompt,
    });
    for (k, v) in extra {
        b[*k] = v.clone();
    }
    b
}

async fn act(addr: std::net::SocketAddr, b: &Json) -> (u16, Json) {
    let (status, text) = http(
        addr,
        "POST",
        "/act",
        Some(("application/json", b.to_string().as_bytes())),
    )
    .await;
    (
        status,
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}")),
    )
}

/// Posts `b` to `/act`, expects HTTP 400, and returns the JSON body and its error message.
async fn act_rejected(addr: std::net::SocketAddr, b: &Json) -> (Json, String) {
    let (status, e) = act(addr, b).await;
    assert_eq!(status, 400);
    let msg = e["error"].as_str().unwrap().to_string();
    (e, msg)
}

fn flat(v: &Json) -> Vec<f32> {
    let rows = v.as_array().expect("a list of actions");
    assert_eq!(rows.len(), 8);
    rows.iter()
        .flat_map(|r| {
            let r = r.as_array().expect("an action is a list");
            assert_eq!(r.len(), 7);
            r.iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect::<Vec<_>>()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_endpoint() {
    let (model, stats, srv) = start_with_stats(Default::default()).await;
    let seq = episode(21, 2, 32, "put the red block in the bowl");
    let want = reference(&model, Some(&stats), &seq, &[]);

    // Stateless: the same request twice gives the fresh-episode answer twice.
    for _ in 0..2 {
        let (status, v) = act(srv.addr, &body(&seq[0], &[])).await;
        assert_eq!(status, 200, "{v}");
        assert_close(&flat(&v), &want[0], 1e-4, "stateless");
    }

    // episode_id keeps a state per id; reset restarts it.
    let id = [("episode_id", json!("rollout-1"))];
    let (_, v0) = act(srv.addr, &body(&seq[0], &id)).await;
    let (_, v1) = act(srv.addr, &body(&seq[1], &id)).await;
    assert_close(&flat(&v0), &want[0], 1e-4, "episode step 0");
    assert_close(&flat(&v1), &want[1], 1e-4, "episode step 1");
    let (_, r) = act(
        srv.addr,
        &body(
            &seq[0],
            &[("episode_id", json!("rollout-1")), ("reset", json!(true))],
        ),
    )
    .await;
    assert_close(&flat(&r), &want[0], 1e-4, "episode reset");

    // Plain nested lists instead of json-numpy.
    let o = &seq[0];
    let nested = |img: &[u8]| -> Json {
        Json::Array(
            img.chunks(32 * 3)
                .map(|row| Json::Array(row.chunks(3).map(|p| json!(p)).collect()))
                .collect(),
        )
    };
    let plain = json!({
        "full_image": nested(&o.images[0]),
        "wrist_image": nested(&o.images[1]),
        "state": o.state,
        "instruction": o.prompt,
    });
    let (status, v) = act(srv.addr, &plain).await;
    assert_eq!(status, 200, "{v}");
    assert_close(&flat(&v), &want[0], 1e-4, "plain lists");

    // Double-encoded request, double-encoded answer (as OFT).
    let enc = json!({ "encoded": body(o, &[]).to_string() });
    let (status, v) = act(srv.addr, &enc).await;
    assert_eq!(status, 200, "{v}");
    let inner: Json = serde_json::from_str(v.as_str().expect("a JSON string")).unwrap();
    assert_close(&flat(&inner), &want[0], 1e-4, "encoded");

    // Errors: HTTP 400 with a message naming the field.
    let mut missing = body(o, &[]);
    missing.as_object_mut().unwrap().remove("instruction");
    let (e, msg) = act_rejected(srv.addr, &missing).await;
    assert!(msg.starts_with("instruction: missing"), "{e}");
    let short = body(o, &[("state", np("<f8", &[7], &f64_bytes(&o.state[..7])))]);
    let (e, msg) = act_rejected(srv.addr, &short).await;
    assert!(msg.contains("state: expected 8 values, found 7"), "{e}");
    let (status, text) = http(
        srv.addr,
        "POST",
        "/act",
        Some(("application/json", b"{not json")),
    )
    .await;
    assert_eq!(status, 400);
    assert!(text.contains("malformed JSON"), "{text}");

    let (_, m) = http(srv.addr, "GET", "/metrics", None).await;
    assert_eq!(
        metric(&m, "avavla_requests_total{endpoint=\"act\",status=\"ok\"}"),
        Some(7.0),
        "{m}"
    );
    assert_eq!(
        metric(
            &m,
            "avavla_requests_total{endpoint=\"act\",status=\"error\"}"
        ),
        Some(3.0),
        "{m}"
    );
    srv.stop().await;
}
