//! The openpi websocket endpoint on the `tiny` preset: metadata first, reply format,
//! batched episodes equal to single-episode `Policy` runs, the reset / episode_id
//! convention, session limits, health and metrics, graceful shutdown.

mod common;

use std::time::Duration;

use avavla_serve::ServerConfig;
use common::*;
use futures_util::{SinkExt, StreamExt};
use rmpv::Value as Mp;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_first_then_action_chunks() {
    let srv = TestServer::start(tiny_model(), Some(test_stats()), ServerConfig::default()).await;
    let (mut ws, meta) = connect(&srv.url()).await;
    assert_eq!(
        field(&meta, &["action_chunk"]).and_then(Mp::as_u64),
        Some(8)
    );
    assert_eq!(field(&meta, &["action_dim"]).and_then(Mp::as_u64), Some(7));
    assert_eq!(field(&meta, &["image_size"]).and_then(Mp::as_u64), Some(32));
    assert_eq!(field(&meta, &["model"]).and_then(Mp::as_str), Some("tiny"));
    assert_eq!(
        field(&meta, &["episode", "reset_key"]).and_then(Mp::as_str),
        Some("reset")
    );
    assert!(field(&meta, &["episode", "convention"])
        .and_then(Mp::as_str)
        .unwrap()
        .contains("one websocket connection is one episode"));

    // LIBERO-sized images: the server resizes 224 -> 32.
    let seq = episode(11, 2, 224, "put the red block in the bowl");
    for (t, o) in seq.iter().enumerate() {
        ws.send(Message::binary(obs_frame(o, vec![])))
            .await
            .unwrap();
        let Some(Ok(Message::Binary(b))) = ws.next().await else {
            panic!("expected a binary reply")
        };
        let (shape, values, reply) = decode_reply(&b);
        assert_eq!(shape, vec![8, 7]);
        assert!(values.iter().all(|v| v.is_finite()));
        assert!(
            field(&reply, &["policy_timing", "infer_ms"])
                .and_then(Mp::as_f64)
                .unwrap()
                >= 0.0
        );
        assert!(
            field(&reply, &["server_timing", "infer_ms"])
                .and_then(Mp::as_f64)
                .unwrap()
                >= 0.0
        );
        // As openpi: no previous total on the first request of a connection.
        assert_eq!(
            field(&reply, &["server_timing", "prev_total_ms"]).is_some(),
            t > 0
        );
    }
    ws.close(None).await.unwrap();
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_episodes_match_single_episode_policies() {
    // A long window so that the lock-stepped clients really share model calls.
    let cfg = ServerConfig {
        batch_window_ms: 40.0,
        ..ServerConfig::default()
    };
    let (model, stats, srv) = start_with_stats(cfg).await;
    let seqs = [
        episode(1, 5, 32, "put the red block in the bowl"),
        episode(2, 5, 32, "open the top drawer"),
        episode(3, 5, 32, "pick up the block"),
    ];
    let mut tasks = Vec::new();
    for seq in seqs.clone() {
        let url = srv.url();
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect(&url).await;
            let mut out = Vec::new();
            for o in &seq {
                out.push(step_ok(&mut ws, obs_frame(o, vec![])).await);
            }
            ws.close(None).await.unwrap();
            out
        }));
    }
    let mut results = Vec::new();
    for t in tasks {
        results.push(t.await.unwrap());
    }
    for (i, (seq, got)) in seqs.iter().zip(&results).enumerate() {
        let want = reference(&model, Some(&stats), seq, &[]);
        for t in 0..seq.len() {
            assert_close(&got[t], &want[t], 1e-4, &format!("client {i} step {t}"));
        }
    }
    // The episodes differ, so equal answers cannot come from mixing them up.
    assert!(max_diff(&results[0][4], &results[1][4]) > 1e-3);
    let (_, text) = http(srv.addr, "GET", "/metrics", None).await;
    let batches = metric(&text, "avavla_batch_size_count").unwrap();
    let stepped = metric(&text, "avavla_batch_size_sum").unwrap();
    assert_eq!(stepped, 15.0, "{text}");
    assert!(
        batches < 15.0,
        "no batching happened: {batches} model calls for 15 steps"
    );
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reset_and_episode_id_start_fresh_episodes() {
    let (model, stats, srv) = start_with_stats(ServerConfig::default()).await;
    let seq = episode(5, 3, 32, "put the red block in the bowl");
    let want = reference(&model, Some(&stats), &seq, &[]);

    let (mut ws, _) = connect(&srv.url()).await;
    let mut got = Vec::new();
    for o in &seq {
        got.push(step_ok(&mut ws, obs_frame(o, vec![])).await);
    }
    for t in 0..3 {
        assert_close(&got[t], &want[t], 1e-4, &format!("step {t}"));
    }
    // The model is recurrent: the first observation again, without reset, answers differently.
    let cont = step_ok(&mut ws, obs_frame(&seq[0], vec![])).await;
    assert!(max_diff(&cont, &want[0]) > 1e-4, "state had no effect");
    let fresh = step_ok(
        &mut ws,
        obs_frame(&seq[0], vec![("reset", Mp::Boolean(true))]),
    )
    .await;
    assert_close(&fresh, &want[0], 1e-4, "after reset");
    let second = step_ok(&mut ws, obs_frame(&seq[1], vec![])).await;
    assert_close(&second, &want[1], 1e-4, "step after reset");
    // A numpy bool scalar (np.bool_(True)) works as the reset flag too.
    let npbool = Mp::Map(vec![
        (bin("__npgeneric__"), Mp::Boolean(true)),
        (bin("data"), Mp::Boolean(true)),
        (bin("dtype"), Mp::from("|b1")),
    ]);
    let fresh = step_ok(&mut ws, obs_frame(&seq[0], vec![("reset", npbool)])).await;
    assert_close(&fresh, &want[0], 1e-4, "after numpy-bool reset");
    ws.close(None).await.unwrap();

    // episode_id: the same id continues, a changed one (str or int) starts over.
    let (mut ws, _) = connect(&srv.url()).await;
    let a0 = step_ok(
        &mut ws,
        obs_frame(&seq[0], vec![("episode_id", Mp::from("a"))]),
    )
    .await;
    let a1 = step_ok(
        &mut ws,
        obs_frame(&seq[1], vec![("episode_id", Mp::from("a"))]),
    )
    .await;
    let b0 = step_ok(
        &mut ws,
        obs_frame(&seq[0], vec![("episode_id", Mp::from("b"))]),
    )
    .await;
    let b1 = step_ok(&mut ws, obs_frame(&seq[1], vec![])).await;
    let c0 = step_ok(
        &mut ws,
        obs_frame(&seq[0], vec![("episode_id", Mp::from(7))]),
    )
    .await;
    assert_close(&a0, &want[0], 1e-4, "episode a step 0");
    assert_close(&a1, &want[1], 1e-4, "episode a step 1");
    assert_close(&b0, &want[0], 1e-4, "episode b step 0");
    assert_close(&b1, &want[1], 1e-4, "episode b step 1 (no id = continue)");
    assert_close(&c0, &want[0], 1e-4, "episode 7 step 0");
    ws.close(None).await.unwrap();

    // No state leaks between connections.
    let (mut ws, _) = connect(&srv.url()).await;
    let first = step_ok(&mut ws, obs_frame(&seq[0], vec![])).await;
    assert_close(&first, &want[0], 1e-4, "new connection");
    ws.close(None).await.unwrap();
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_beyond_the_limit_are_refused() {
    let (srv, mut ws) = start_and_connect(|c| c.max_sessions = 1).await;
    match tokio_tungstenite::connect_async(srv.url()).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
            assert_eq!(resp.status().as_u16(), 503);
            let body =
                String::from_utf8_lossy(resp.body().as_deref().unwrap_or_default()).to_string();
            assert!(
                body.contains("server full") && body.contains("--max-sessions 1"),
                "{body}"
            );
        }
        other => panic!("second session should be refused, got {other:?}"),
    }
    // The first session is unaffected, and its slot is free again once it closes.
    let seq = episode(9, 1, 32, "pick up the block");
    step_ok(&mut ws, obs_frame(&seq[0], vec![])).await;
    ws.close(None).await.unwrap();
    drop(ws);
    let mut ok = false;
    for _ in 0..100 {
        if tokio_tungstenite::connect_async(srv.url()).await.is_ok() {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(ok, "slot not released after close");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_metrics_and_metadata_endpoints() {
    let srv_model = tiny_model();
    let srv = TestServer::start(srv_model.clone(), None, ServerConfig::default()).await;
    assert_eq!(
        http(srv.addr, "GET", "/healthz", None).await,
        (200, "OK".to_string())
    );
    let (mut ws, _) = connect(&srv.url()).await;
    let seq = episode(4, 1, 32, "open the drawer");
    let v = step_ok(&mut ws, obs_frame(&seq[0], vec![])).await;
    // Without statistics the actions stay in the normalised space.
    let want = reference(&srv_model, None, &seq, &[]);
    assert_close(&v, &want[0], 1e-4, "normalised actions");
    let (status, text) = http(srv.addr, "GET", "/metrics", None).await;
    assert_eq!(status, 200);
    assert_eq!(
        metric(
            &text,
            "avavla_requests_total{endpoint=\"ws\",status=\"ok\"}"
        ),
        Some(1.0),
        "{text}"
    );
    assert_eq!(metric(&text, "avavla_active_sessions"), Some(1.0), "{text}");
    assert_eq!(
        metric(
            &text,
            "avavla_request_duration_seconds_count{endpoint=\"ws\"}"
        ),
        Some(1.0),
        "{text}"
    );
    assert!(
        text.contains("# TYPE avavla_batch_size histogram"),
        "{text}"
    );
    let (status, meta) = http(srv.addr, "GET", "/metadata", None).await;
    assert_eq!(status, 200);
    let meta: serde_json::Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(
        meta["action_space"].as_str().unwrap(),
        "normalized [-1, 1] (no dataset statistics)"
    );
    // A plain GET / explains itself instead of hanging.
    let (status, body) = http(srv.addr, "GET", "/", None).await;
    assert!(
        status >= 400 && body.contains("websocket"),
        "{status} {body}"
    );
    ws.close(None).await.unwrap();
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_the_request_in_flight() {
    // A long window keeps the request inside the batcher while shutdown starts.
    let (srv, mut ws) = start_and_connect(|c| c.batch_window_ms = 400.0).await;
    let seq = episode(8, 1, 32, "pick up the block");
    ws.send(Message::binary(obs_frame(&seq[0], vec![])))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    srv.handle.shutdown();
    match answer(&mut ws).await {
        Outcome::Actions(shape, _) => assert_eq!(shape, vec![8, 7]),
        other => panic!("in-flight request lost: {other:?}"),
    }
    match tokio::time::timeout(TIMEOUT, ws.next()).await.unwrap() {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("expected close 1001, got {other:?}"),
    }
    srv.stop().await;
}
