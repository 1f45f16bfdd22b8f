//! Serving from a checkpoint directory: config, weights, tokenizer and
//! dataset_statistics.json are loaded, the unnorm_key is chosen, and the loaded model
//! answers exactly like the in-memory one it was saved from.

mod common;

use std::collections::BTreeMap;

use avavla_data::{DatasetStatistics, STATISTICS_FILE};
use avavla_model::checkpoint::{init_model, save_checkpoint, varmap_tensors};
use avavla_model::{PromptTokenizer, VlaConfig};
use avavla_serve::{load_checkpoint, serve_until, ServeError, ServeOptions, ServerConfig};
use candle_core::{DType, Device};
use common::*;

fn write_checkpoint(dir: &std::path::Path, keys: &[&str]) {
    let cfg = VlaConfig::preset("tiny").unwrap();
    let tok = PromptTokenizer::word_level(WORDS.iter().copied()).unwrap();
    // Seed 0, as tiny_model(): the saved weights are the in-memory model's.
    let (_, varmap) = init_model(&cfg, &tok, 0, &Device::Cpu).unwrap();
    save_checkpoint(dir, &cfg, &varmap_tensors(&varmap), &tok).unwrap();
    if !keys.is_empty() {
        let stats = DatasetStatistics(
            keys.iter()
                .map(|k| (k.to_string(), test_stats()))
                .collect::<BTreeMap<_, _>>(),
        );
        stats.save(dir.join(STATISTICS_FILE)).unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_a_checkpoint_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ck");
    write_checkpoint(&dir, &["libero_spatial"]);
    let (model, stats) = load_checkpoint(&dir, None, &Device::Cpu).unwrap();
    let stats = stats.expect("statistics loaded");
    assert_eq!(stats, test_stats());
    assert_eq!(model.config().name, "tiny");

    let srv = TestServer::start(model, Some(stats.clone()), ServerConfig::default()).await;
    let seq = episode(41, 2, 32, "put the red block in the bowl");
    let want = reference(&tiny_model(), Some(&stats), &seq, &[]);
    let (mut ws, _) = connect(&srv.url()).await;
    for (t, o) in seq.iter().enumerate() {
        let got = step_ok(&mut ws, obs_frame(o, vec![])).await;
        assert_close(&got, &want[t], 1e-5, &format!("loaded checkpoint step {t}"));
    }
    ws.close(None).await.unwrap();
    srv.stop().await;

    // The CLI path: load, bind, stop on request.
    let opts = ServeOptions {
        checkpoint: dir.clone(),
        host: "127.0.0.1".into(),
        port: 0,
        unnorm_key: None,
        observation_map: None,
        rotate_180: false,
        oft: Default::default(),
        server: ServerConfig::default(),
    };
    let stop = tokio::time::sleep(std::time::Duration::from_millis(200));
    tokio::time::timeout(TIMEOUT, serve_until(opts, Device::Cpu, DType::F32, stop))
        .await
        .unwrap()
        .unwrap();
}

#[test]
fn unnorm_key_selection() {
    let tmp = tempfile::tempdir().unwrap();
    let two = tmp.path().join("two");
    write_checkpoint(&two, &["a", "b"]);
    let e = load_checkpoint(&two, None, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("has 2 entries (a, b); choose one with --unnorm-key"),
        "{e}"
    );
    assert!(load_checkpoint(&two, Some("b"), &Device::Cpu)
        .unwrap()
        .1
        .is_some());
    let e = load_checkpoint(&two, Some("c"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("\"c\" is not in dataset_statistics.json (keys: a, b)"),
        "{e}"
    );

    // Without statistics the model is served normalised (a warning, not an error).
    let none = tmp.path().join("none");
    write_checkpoint(&none, &[]);
    assert!(load_checkpoint(&none, None, &Device::Cpu)
        .unwrap()
        .1
        .is_none());
    assert!(matches!(
        load_checkpoint(&none, Some("a"), &Device::Cpu),
        Err(ServeError::Config(_))
    ));
    assert!(matches!(
        load_checkpoint(&tmp.path().join("missing"), None, &Device::Cpu),
        Err(ServeError::Checkpoint { .. })
    ));
}
