//! The OpenVLA-OFT fixture made by the reference code (`tools/fixtures/make_oft_fixture.py`),
//! and the AVA-VLA generator file made for it (`tools/fixtures/make_ava_fixture.py`), shared
//! by the loading and the export tests (each test binary uses a part of this).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use avavla_model::RgbImage;

/// The device the reference tests run the model on: `AVAVLA_TEST_DEVICE` (`cpu`, the
/// default, or `cuda:N` in a build with the `cuda` feature; `benches/gpu.sh` sets it).
pub fn test_device() -> candle_core::Device {
    let name = std::env::var("AVAVLA_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    let ordinal = match name.as_str() {
        "cpu" => return candle_core::Device::Cpu,
        "cuda" => Some(0),
        other => other.strip_prefix("cuda:").and_then(|n| n.parse().ok()),
    };
    let ordinal = ordinal
        .unwrap_or_else(|| panic!("AVAVLA_TEST_DEVICE={name:?}: expected cpu, cuda or cuda:N"));
    candle_core::Device::new_cuda(ordinal)
        .unwrap_or_else(|e| panic!("AVAVLA_TEST_DEVICE={name:?}: {e}"))
}

/// The fixture's checkpoint directory.
pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/oft-tiny")
}

/// One of the fixture's observation frames (`observations/NAME`) as a camera image.
pub fn png(name: &str) -> RgbImage {
    let img = image::open(fixture().join("observations").join(name))
        .unwrap()
        .to_rgb8();
    RgbImage {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    }
}

/// The fixture copied into a temporary directory (for damaging, or adding to).
pub fn copy_fixture() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture()).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
        }
    }
    tmp
}

/// The AVA fixture's directory: the release's generator file for oft-tiny's model and the
/// reference's outputs.
pub fn ava_fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ava-tiny")
}

pub const AVA_GENERATOR: &str = "vision_attn_weight_generator--100_checkpoint.pt";

/// oft-tiny plus the AVA release's generator file: an AVA-VLA fine-tuning directory.
pub fn ava_checkpoint() -> tempfile::TempDir {
    let tmp = copy_fixture();
    std::fs::copy(
        ava_fixture().join(AVA_GENERATOR),
        tmp.path().join(AVA_GENERATOR),
    )
    .unwrap();
    tmp
}

/// What the AVA fixture's evaluation sets (`reference.json`'s `sink_tokens` and
/// `score_config`), as loading options.
pub fn ava_options() -> avavla_model::hf::HfOptions {
    #[derive(serde::Deserialize)]
    struct Settings {
        sink_tokens: Vec<usize>,
        score_config: (f64, f64, f64),
    }
    let text = std::fs::read_to_string(ava_fixture().join("reference.json")).unwrap();
    let s: Settings = serde_json::from_str(&text).unwrap();
    avavla_model::hf::HfOptions {
        ava: avavla_model::hf::AvaOptions {
            score: s.score_config,
            sink_tokens: Some(s.sink_tokens),
        },
        ..Default::default()
    }
}

/// One step of a recorded AVA-VLA episode (`reference.json` / `export-check.json` of the
/// AVA fixture).
#[derive(serde::Deserialize)]
pub struct AvaStep {
    pub observation: usize,
    pub state: Vec<f64>,
    pub actions: Vec<Vec<f32>>,
    pub actions_normalized: Vec<Vec<f32>>,
    pub omega: Vec<f32>,
    /// B(h^t): the placeholder embeddings (and state-token input) of the next step.
    pub next_state: Vec<Vec<f32>>,
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max)
}

/// Plays the recorded episode with `model` (statistics of oft-tiny, its observations, one
/// recurrent state) and asserts that omega, the actions (normalised and in robot units) and
/// the next recurrent state stay within `tolerance` of the record at every step; returns
/// the largest difference.
pub fn assert_plays_episode(
    model: &avavla_model::VlaModel,
    steps: &[AvaStep],
    tolerance: f32,
) -> f32 {
    use avavla_model::{EpisodeState, Observation, PolicyProcessor, StepOptions};
    #[derive(serde::Deserialize)]
    struct Episode {
        unnorm_key: String,
        instruction: String,
    }
    let text = std::fs::read_to_string(ava_fixture().join("reference.json")).unwrap();
    let Episode {
        unnorm_key,
        instruction,
    } = serde_json::from_str(&text).unwrap();
    let stats =
        avavla_data::DatasetStatistics::load(fixture().join("dataset_statistics.json")).unwrap();
    let processor = PolicyProcessor::new(
        model.config(),
        Some(stats.get(&unnorm_key).unwrap().clone()),
    )
    .unwrap();
    let mut state = EpisodeState::default();
    let mut worst = 0.0f32;
    for (t, s) in steps.iter().enumerate() {
        let mut proprio: Vec<f32> = s.state.iter().map(|&v| v as f32).collect();
        processor.state(&mut proprio).unwrap();
        let i = s.observation;
        let obs = Observation {
            images: vec![
                png(&format!("obs{i}_image.png")),
                png(&format!("obs{i}_wrist_image.png")),
            ],
            proprio,
            instruction: instruction.clone(),
        };
        let out = model
            .step_batch(
                &[obs],
                std::slice::from_mut(&mut state),
                &StepOptions::default(),
            )
            .unwrap()
            .remove(0);
        let omega: Vec<f32> = out
            .omega
            .unwrap()
            .iter()
            .flat_map(|g| g.values.clone())
            .collect();
        let mut actions = out.actions.clone();
        processor.actions(&mut actions).unwrap();
        let next = state.recurrent_state().unwrap();
        let next = next.to_dtype(candle_core::DType::F32).unwrap();
        let next = next.to_vec2::<f32>().unwrap();
        let diffs = [
            ("omega", max_diff(&omega, &s.omega)),
            (
                "normalised actions",
                max_diff(&out.actions.concat(), &s.actions_normalized.concat()),
            ),
            ("actions", max_diff(&actions.concat(), &s.actions.concat())),
            (
                "next recurrent state",
                max_diff(&next.concat(), &s.next_state.concat()),
            ),
        ];
        eprintln!("step {t}: max differences {diffs:?}");
        for (what, d) in diffs {
            assert!(
                d < tolerance,
                "step {t}: {what} differ from the record by {d}"
            );
            worst = worst.max(d);
        }
    }
    worst
}
