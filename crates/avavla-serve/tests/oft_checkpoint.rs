//! Serving an OpenVLA-OFT checkpoint directory as its fine-tuning script wrote it: raw
//! 224 x 224 frames, raw state and the instruction in (openpi websocket), actions in robot
//! units out, equal to the published reference's (`get_vla_action` in float32, recorded by
//! `tools/fixtures/make_oft_fixture.py` in the model crate's fixture).

mod common;

use std::path::PathBuf;

use avavla_model::hf::HfOptions;
use avavla_serve::{load_checkpoint_with, ServerConfig};
use candle_core::{DType, Device};
use common::*;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../avavla-model/tests/fixtures/oft-tiny")
}

/// The fixture's observation `i` (its two 224 x 224 camera frames) with `state` and `prompt`.
fn fixture_obs(i: impl std::fmt::Display, state: &serde_json::Value, prompt: String) -> RawObs {
    let frame = |camera: &str| {
        let name = format!("obs{i}_{camera}.png");
        let img = image::open(fixture().join("observations").join(name)).unwrap();
        img.to_rgb8().into_raw()
    };
    RawObs {
        images: vec![frame("image"), frame("wrist_image")],
        size: 224,
        state: serde_json::from_value(state.clone()).unwrap(),
        prompt,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_the_reference_actions_of_an_oft_checkpoint() {
    let text = std::fs::read_to_string(fixture().join("reference.json")).unwrap();
    let reference: serde_json::Value = serde_json::from_str(&text).unwrap();
    let step = reference["newest_step"].to_string();
    for center_crop in [true, false] {
        let opts = HfOptions {
            center_crop,
            ..HfOptions::default()
        };
        let (model, stats) =
            load_checkpoint_with(&fixture(), None, &Device::Cpu, DType::F32, &opts).unwrap();
        assert!(stats.is_some(), "dataset_statistics.json is read");
        let srv = TestServer::start(model, stats, ServerConfig::default()).await;
        let (mut ws, _) = connect(&srv.url()).await;
        let observations = reference["observations"].as_array().unwrap();
        for (i, o) in observations.iter().enumerate() {
            if o["center_crop"].as_bool() != Some(center_crop) {
                continue;
            }
            let prompt = o["instruction"].as_str().unwrap().to_string();
            let obs = fixture_obs(i, &o["state"], prompt);
            let got = step_ok(&mut ws, obs_frame(&obs, vec![])).await;
            let want: Vec<Vec<f32>> =
                serde_json::from_value(o["steps"][&step]["actions"].clone()).unwrap();
            let d = max_diff(&got, &want.concat());
            eprintln!("obs {i}: served actions within {d:.2e} of the reference");
            assert_close(&got, &want.concat(), 2e-5, &format!("obs {i}"));
        }
        srv.stop().await;
    }
}

/// An AVA-VLA checkpoint served over one websocket session: oft-tiny plus the AVA
/// release's generator file (`tools/fixtures/make_ava_fixture.py`), the fixture's sink and
/// score settings as the `--ava-*` flags give them, and the reference's 3-step episode in
/// robot units. The session carries the recurrent state from step to step.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_the_reference_episode_of_an_ava_checkpoint() {
    use avavla_model::hf::AvaOptions;
    let ava = fixture().join("../ava-tiny");
    let text = std::fs::read_to_string(ava.join("reference.json")).unwrap();
    let reference: serde_json::Value = serde_json::from_str(&text).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture()).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
        }
    }
    let generator = "vision_attn_weight_generator--100_checkpoint.pt";
    std::fs::copy(ava.join(generator), dir.path().join(generator)).unwrap();
    let score: Vec<f64> = serde_json::from_value(reference["score_config"].clone()).unwrap();
    let opts = HfOptions {
        ava: AvaOptions {
            score: (score[0], score[1], score[2]),
            sink_tokens: serde_json::from_value(reference["sink_tokens"].clone()).unwrap(),
        },
        ..HfOptions::default()
    };
    let (model, stats) =
        load_checkpoint_with(dir.path(), None, &Device::Cpu, DType::F32, &opts).unwrap();
    assert!(model.config().use_ava && model.config().state_init);
    let srv = TestServer::start(model, stats, ServerConfig::default()).await;
    let (mut ws, _) = connect(&srv.url()).await;
    let prompt = reference["instruction"].as_str().unwrap().to_string();
    for (t, s) in reference["episode"].as_array().unwrap().iter().enumerate() {
        let i = s["observation"].as_u64().unwrap();
        let obs = fixture_obs(i, &s["state"], prompt.clone());
        let got = step_ok(&mut ws, obs_frame(&obs, vec![])).await;
        let want: Vec<Vec<f32>> = serde_json::from_value(s["actions"].clone()).unwrap();
        eprintln!(
            "step {t}: served actions within {:.2e} of the reference",
            max_diff(&got, &want.concat())
        );
        assert_close(&got, &want.concat(), 1e-4, &format!("step {t}"));
    }
    srv.stop().await;
}
