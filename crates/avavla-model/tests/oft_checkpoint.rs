//! OpenVLA-OFT checkpoints as the fine-tuning script writes them, against the reference.
//!
//! `tests/fixtures/oft-tiny` was written and run by the published reference code
//! (`tools/fixtures/make_oft_fixture.py`): a tiny random OFT model saved as
//! `vla-scripts/finetune.py` saves it, and the reference's float32 actions for three
//! observations (pre-processed by `openvla_utils.py` and the checkpoint's processor).
//! Here avavla loads the directory as it is and must reproduce every stage: the prompt's
//! token ids, the pixels after the center crop and the bicubic resize, the normalised
//! proprio, and the actions (normalised and in robot units) within 1e-4.
//! `tests/fixtures/oft-corrupt` holds state dicts the loader must refuse.

mod oft_fixture;

use std::path::{Path, PathBuf};

use avavla_data::DatasetStatistics;
use avavla_model::hf::preprocess::{center_crop, ImagePipeline, CROP_AREA, CROP_OUTPUT};
use avavla_model::hf::weights::Step;
use avavla_model::hf::{HfCheckpoint, HfOptions};
use avavla_model::vit::pixel_mean_std;
use avavla_model::{EpisodeState, Observation, PolicyProcessor, RgbImage, StepOptions, VlaModel};
use candle_core::{DType, Device, Tensor};
use oft_fixture::{copy_fixture, fixture, png, test_device};
use serde::Deserialize;

/// The issue asks for 1e-4; measured here 2.9e-6. A tighter bound keeps the test able to
/// fail on small mistakes: with SigLIP's GELU in its tanh form the actions differ by 8.8e-5.
const TOLERANCE: f32 = 2e-5;

/// The model in bf16 (weights and activations) against the reference's f32 actions, whose
/// values reach 2.9 (bf16's spacing there: 2^-6 = 1.6e-2): measured here 6.1e-2.
const BF16_TOLERANCE: f32 = 0.1;

fn corrupt(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/oft-corrupt")
        .join(name)
}

#[derive(Deserialize)]
struct Reference {
    unnorm_key: String,
    newest_step: u64,
    observations: Vec<RefObservation>,
}

#[derive(Deserialize)]
struct RefObservation {
    instruction: String,
    center_crop: bool,
    state: Vec<f64>,
    input_ids: Vec<u32>,
    proprio_normalized: Vec<f32>,
    steps: std::collections::BTreeMap<String, RefActions>,
}

#[derive(Deserialize)]
struct RefActions {
    actions: Vec<Vec<f32>>,
    actions_normalized: Vec<Vec<f32>>,
}

fn reference() -> Reference {
    let text = std::fs::read_to_string(fixture().join("reference.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            assert_eq!(x.len(), y.len());
            x.iter().zip(y).map(|(p, q)| (p - q).abs())
        })
        .fold(0.0, f32::max)
}

fn load(center_crop: bool, step: Option<u64>) -> VlaModel {
    load_as(center_crop, step, DType::F32)
}

fn load_as(center_crop: bool, step: Option<u64>, dtype: DType) -> VlaModel {
    let opts = HfOptions {
        center_crop,
        step,
        ..HfOptions::default()
    };
    VlaModel::load_as(&fixture(), &test_device(), dtype, &opts).unwrap()
}

/// The reference's `pixel_values` (12 channels: DINOv2 then SigLIP normalisation, per
/// camera) from frames already at the model's size (HWC bytes).
fn normalised_pixels(model: &VlaModel, frames: &[Vec<u8>]) -> Vec<f32> {
    let mut out = Vec::new();
    for f in frames {
        for vit in &model.config().vision {
            let (mean, std) = pixel_mean_std(vit.kind);
            for c in 0..3 {
                out.extend(
                    f[c..]
                        .iter()
                        .step_by(3)
                        .map(|&p| (p as f32 / 255.0 - mean[c]) / std[c]),
                );
            }
        }
    }
    out
}

fn observation(i: usize, state: Vec<f32>, instruction: &str) -> Observation {
    Observation {
        images: vec![
            png(&format!("obs{i}_image.png")),
            png(&format!("obs{i}_wrist_image.png")),
        ],
        proprio: state,
        instruction: instruction.to_string(),
    }
}

#[test]
fn oft_checkpoint_reproduces_the_reference_actions() {
    reproduces_the_reference_actions(DType::F32, TOLERANCE);
}

#[test]
fn oft_checkpoint_in_bf16_reproduces_the_reference_actions() {
    reproduces_the_reference_actions(DType::BF16, BF16_TOLERANCE);
}

fn reproduces_the_reference_actions(dtype: DType, tolerance: f32) {
    let r = reference();
    let stats = DatasetStatistics::load(fixture().join("dataset_statistics.json")).unwrap();
    let stats = stats.get(&r.unnorm_key).unwrap();
    let reference_pixels =
        candle_core::safetensors::load(fixture().join("reference.safetensors"), &Device::Cpu)
            .unwrap();
    let models = [load_as(false, None, dtype), load_as(true, None, dtype)];
    let step = r.newest_step.to_string();
    let mut worst = 0.0f32;
    for (i, o) in r.observations.iter().enumerate() {
        let model = &models[o.center_crop as usize];
        // The prompt: the processor's ids after BOS, plus the "▁" predict_action appends.
        let ids = model
            .tokenizer()
            .encode_instruction(&o.instruction)
            .unwrap();
        let mut want = o.input_ids[1..].to_vec();
        want.push(29871);
        assert_eq!(ids, want, "obs {i}: prompt token ids");
        assert_eq!(o.input_ids[0], model.tokenizer().bos);

        // Pixels: crop and resize bit for bit, then the per-branch normalisation.
        let pipeline = ImagePipeline {
            center_crop: o.center_crop,
            size: model.config().image_size,
        };
        let raw = observation(i, Vec::new(), "").images;
        let cropped = if o.center_crop {
            center_crop(&raw[0].data, 224, 224, CROP_AREA, CROP_OUTPUT)
        } else {
            raw[0].data.clone()
        };
        assert!(
            cropped == png(&format!("obs{i}_image_processed.png")).data,
            "obs {i}: the center crop differs from TensorFlow's"
        );
        let frames: Vec<Vec<u8>> = raw
            .iter()
            .map(|f| pipeline.apply(&f.data, f.width, f.height).unwrap())
            .collect();
        let pixels = normalised_pixels(model, &frames);
        let want = reference_pixels[&format!("obs{i}.pixel_values")]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let d = pixels
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d < 1e-5, "obs {i}: pixel values differ by {d}");

        // Proprio, actions: through the policy's processor, as eval and serve run them.
        let processor = PolicyProcessor::new(model.config(), Some(stats.clone())).unwrap();
        let mut proprio: Vec<f32> = o.state.iter().map(|&v| v as f32).collect();
        processor.state(&mut proprio).unwrap();
        let d = max_diff(
            std::slice::from_ref(&proprio),
            std::slice::from_ref(&o.proprio_normalized),
        );
        assert!(d < 1e-6, "obs {i}: normalised proprio differs by {d}");
        let obs = observation(i, proprio, &o.instruction);
        let out = model
            .step_batch(
                &[obs],
                &mut [EpisodeState::default()],
                &StepOptions::default(),
            )
            .unwrap()
            .remove(0);
        let want = &o.steps[&step];
        let d = max_diff(&out.actions, &want.actions_normalized);
        let mut actions = out.actions.clone();
        processor.actions(&mut actions).unwrap();
        let du = max_diff(&actions, &want.actions);
        eprintln!("obs {i}: max |a - a_ref| normalised {d:.2e}, robot units {du:.2e}");
        assert!(
            d < tolerance && du < tolerance,
            "obs {i}: actions differ from the reference by {d} (normalised), {du} (robot units)"
        );
        worst = worst.max(d).max(du);
    }
    eprintln!("worst difference over the observations: {worst:.2e}");
}

#[test]
fn candle_ops_reproduce_the_reference_actions() {
    // The forms every device but the CPU runs (`ops::with_candle_ops`), on the CPU.
    avavla_model::ops::with_candle_ops(oft_checkpoint_reproduces_the_reference_actions);
}

#[test]
fn the_config_comes_from_config_json_and_the_tensors() {
    let cfg = load(true, None).config().clone();
    // The timm ids name ViT-L and so400m; the tensors say how they were shrunk.
    let dims: Vec<_> = cfg
        .vision
        .iter()
        .map(|v| (v.hidden, v.heads, v.layers, v.mlp_hidden, v.registers))
        .collect();
    assert_eq!(dims, [(128, 2, 2, 128, 4), (72, 1, 2, 144, 0)]);
    assert_eq!((cfg.image_size, cfg.patch_size), (56, 14));
    let l = &cfg.llm;
    assert_eq!(
        (
            l.vocab_size,
            l.hidden,
            l.layers,
            l.heads,
            l.kv_heads,
            l.mlp_hidden
        ),
        (32064, 16, 2, 2, 2, 32)
    );
    // Not in text_config: LlamaConfig's defaults.
    assert_eq!(
        (l.rms_eps, l.rope_theta, l.qkv_bias),
        (1e-6, 10000.0, false)
    );
    assert_eq!((cfg.action_dim, cfg.proprio_dim, cfg.chunk_len), (7, 8, 8));
    assert_eq!((cfg.action_head.hidden, cfg.action_head.blocks), (16, 2));
    assert_eq!(cfg.projector_hidden, 4 * (128 + 72));
    assert_eq!(cfg.cameras, ["image", "wrist_image"]);
    assert!(!cfg.use_ava && !cfg.state_init && !cfg.film);
}

#[test]
fn frames_of_any_size_are_taken_and_empty_ones_refused() {
    let model = load(true, None);
    let step = |w: usize, h: usize| {
        let frame = RgbImage {
            width: w,
            height: h,
            data: vec![90; w * h * 3],
        };
        let obs = Observation {
            images: vec![frame.clone(), frame],
            proprio: vec![0.0; 8],
            instruction: "open the drawer".to_string(),
        };
        model.step_batch(
            &[obs],
            &mut [EpisodeState::default()],
            &StepOptions::default(),
        )
    };
    assert!(step(640, 480).is_ok());
    assert!(step(1, 1).is_ok());
    let e = step(0, 5).unwrap_err().to_string();
    assert!(e.contains("empty"), "{e}");
}

#[test]
fn an_older_step_loads_its_own_components() {
    let r = reference();
    let o = &r.observations[0];
    let older = load(o.center_crop, Some(50));
    let out = older
        .step_batch(
            &[observation(0, o.proprio_normalized.clone(), &o.instruction)],
            &mut [EpisodeState::default()],
            &StepOptions::default(),
        )
        .unwrap()
        .remove(0);
    let d = max_diff(&out.actions, &o.steps["50"].actions_normalized);
    assert!(d < TOLERANCE, "step 50: actions differ by {d}");
    let newest = max_diff(&out.actions, &o.steps["100"].actions_normalized);
    assert!(newest > 0.1, "steps 50 and 100 should differ ({newest})");
}

fn load_error(dir: &Path) -> String {
    let e = VlaModel::load(dir, &Device::Cpu).unwrap_err().to_string();
    eprintln!("{e}");
    e
}

#[test]
fn a_missing_shard_is_named() {
    let tmp = copy_fixture();
    std::fs::remove_file(tmp.path().join("model-00002-of-00005.safetensors")).unwrap();
    let e = load_error(tmp.path());
    assert!(
        e.contains("missing shard model-00002-of-00005.safetensors"),
        "{e}"
    );
}

/// Rewrites one shard with `edit` applied to its tensors.
fn edit_shard(
    dir: &Path,
    shard: &str,
    edit: impl FnOnce(&mut std::collections::HashMap<String, Tensor>),
) {
    let path = dir.join(shard);
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, &path).unwrap();
}

#[test]
fn a_misshapen_tensor_is_named_with_its_file() {
    let tmp = copy_fixture();
    let name = "language_model.model.layers.0.mlp.up_proj.weight";
    edit_shard(tmp.path(), "model-00004-of-00005.safetensors", |t| {
        let w = t[name].narrow(0, 0, 31).unwrap();
        t.insert(name.to_string(), w);
    });
    let e = load_error(tmp.path());
    assert!(
        e.contains(&format!(
            "model-00004-of-00005.safetensors: tensor {name}: expected shape [32, 16], found [31, 16]"
        )),
        "{e}"
    );
}

#[test]
fn a_tensor_the_index_does_not_list_is_refused() {
    let tmp = copy_fixture();
    edit_shard(tmp.path(), "model-00004-of-00005.safetensors", |t| {
        t.insert(
            "vision_backbone.featurizer.bogus".to_string(),
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = load_error(tmp.path());
    assert!(
        e.contains("model-00004-of-00005.safetensors: tensor vision_backbone.featurizer.bogus is not listed there"),
        "{e}"
    );
    // Listed in the index too, it is still an unknown parameter.
    let index = tmp.path().join("model.safetensors.index.json");
    let text = std::fs::read_to_string(&index).unwrap().replace(
        "\"weight_map\": {",
        "\"weight_map\": {\n    \"vision_backbone.featurizer.bogus\": \"model-00004-of-00005.safetensors\",",
    );
    std::fs::write(&index, text).unwrap();
    let e = load_error(tmp.path());
    assert!(
        e.contains(
            "model-00004-of-00005.safetensors: unexpected tensor vision_backbone.featurizer.bogus"
        ),
        "{e}"
    );
}

/// The fixture with its newest action head replaced by `file` of `oft-corrupt`.
fn with_action_head(file: &str) -> tempfile::TempDir {
    let tmp = copy_fixture();
    std::fs::copy(
        corrupt(file),
        tmp.path().join("action_head--100_checkpoint.pt"),
    )
    .unwrap();
    tmp
}

#[test]
fn an_unknown_key_in_a_component_is_named_with_its_file() {
    let tmp = with_action_head("unknown_key.pt");
    let e = load_error(tmp.path());
    assert!(
        e.contains(
            "action_head--100_checkpoint.pt: unexpected tensor action_head.model.extra.weight"
        ),
        "{e}"
    );
}

#[test]
fn a_misshapen_component_tensor_is_named() {
    let tmp = with_action_head("wrong_shape.pt");
    let e = load_error(tmp.path());
    assert!(e.contains("action_head--100_checkpoint.pt"), "{e}");
    assert!(e.contains("action_head.model.fc2.weight"), "{e}");
}

#[test]
fn a_pickle_that_imports_anything_is_refused_and_nothing_runs() {
    let marker = Path::new("/tmp/avavla-pickle-executed");
    let _ = std::fs::remove_file(marker);
    let tmp = with_action_head("imports_os_system.pt");
    let e = load_error(tmp.path());
    assert!(e.contains("action_head--100_checkpoint.pt"), "{e}");
    assert!(e.contains("imports posix.system"), "{e}");
    assert!(!marker.exists(), "the pickle's command ran");
}

#[test]
fn a_storage_shorter_than_its_tensor_is_refused_before_reading() {
    let tmp = with_action_head("truncated_storage.pt");
    let e = load_error(tmp.path());
    assert!(e.contains("action_head--100_checkpoint.pt"), "{e}");
    assert!(
        e.contains("needs") && e.contains("bytes, its storage"),
        "{e}"
    );
}

#[test]
fn steps_and_components_are_checked() {
    let e = VlaModel::load_with(
        &fixture(),
        &Device::Cpu,
        &HfOptions {
            step: Some(70),
            ..HfOptions::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("no files of step 70 (saved steps: 50, 100)"),
        "{e}"
    );
    let tmp = copy_fixture();
    std::fs::remove_file(tmp.path().join("proprio_projector--100_checkpoint.pt")).unwrap();
    let e = load_error(tmp.path());
    assert!(
        e.contains("missing proprio_projector--100_checkpoint.pt"),
        "{e}"
    );
}

#[test]
fn latest_only_checkpoints_load() {
    // finetune.py with save_latest_checkpoint_only names the files `--latest_checkpoint.pt`.
    let tmp = copy_fixture();
    for stem in ["action_head", "proprio_projector"] {
        let dir = tmp.path();
        std::fs::rename(
            dir.join(format!("{stem}--100_checkpoint.pt")),
            dir.join(format!("{stem}--latest_checkpoint.pt")),
        )
        .unwrap();
        std::fs::remove_file(dir.join(format!("{stem}--50_checkpoint.pt"))).unwrap();
    }
    let ckpt = HfCheckpoint::open(tmp.path(), &HfOptions::default()).unwrap();
    assert_eq!(ckpt.step, Step::Latest);
}

#[test]
fn variants_whose_weights_would_be_left_out_are_refused() {
    for (file, what) in [
        ("vision_backbone--100_checkpoint.pt", "FiLM"),
        ("noisy_action_projector--100_checkpoint.pt", "diffusion"),
    ] {
        let tmp = copy_fixture();
        std::fs::write(tmp.path().join(file), b"").unwrap();
        let e = load_error(tmp.path());
        assert!(e.contains(file) && e.contains(what), "{e}");
    }
}

/// Purpose: statistics of other widths than the model's are refused by the processor,
/// naming both; without statistics, states and actions pass unchanged.
#[test]
fn the_processor_checks_the_statistics_against_the_model() {
    let r = reference();
    let stats = DatasetStatistics::load(fixture().join("dataset_statistics.json")).unwrap();
    let stats = stats.get(&r.unnorm_key).unwrap().clone();
    let model = load(false, None);
    let mut swapped = stats.clone();
    std::mem::swap(&mut swapped.action, &mut swapped.proprio);
    let err = PolicyProcessor::new(model.config(), Some(swapped))
        .unwrap_err()
        .to_string();
    let want = format!(
        "{} proprio dimensions, the model {}",
        stats.action.dim(),
        model.config().proprio_dim
    );
    assert!(err.contains(&want), "{err}");
    let none = PolicyProcessor::new(model.config(), None).unwrap();
    let (mut state, mut chunk) = (vec![0.25f32; 8], vec![vec![0.5f32; 7]; 2]);
    none.state(&mut state).unwrap();
    none.actions(&mut chunk).unwrap();
    assert_eq!((state, chunk), (vec![0.25f32; 8], vec![vec![0.5f32; 7]; 2]));
}

/// Purpose: frames that are not 224 x 224 go through OpenVLA-OFT's `resize_image_for_policy`
/// (JPEG round trip + TensorFlow's Lanczos-3): the fixture's frames, resized by the reference
/// function itself (`tools/fixtures/make_resize_fixture.py`), are reproduced bit for bit.
#[test]
fn frames_of_other_sizes_are_resized_as_the_reference_does() {
    use avavla_model::hf::preprocess::resize_for_policy;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/oft-resize");
    let read = |name: &str| {
        let img = image::open(dir.join(name)).unwrap().to_rgb8();
        (img.width() as usize, img.height() as usize, img.into_raw())
    };
    for name in ["libero_256", "wide_200x150", "small_160", "noise_256"] {
        let (w, h, frame) = read(&format!("{name}.png"));
        let (_, _, want) = read(&format!("{name}_resized.png"));
        let got = resize_for_policy(&frame, w, h, CROP_OUTPUT).unwrap();
        let diffs = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        let worst = got
            .iter()
            .zip(&want)
            .map(|(&a, &b)| (a as i32 - b as i32).abs())
            .max()
            .unwrap();
        eprintln!(
            "{name} ({w} x {h}): {diffs} of {} values differ, by at most {worst}",
            want.len()
        );
        assert_eq!(got.len(), want.len());
        assert_eq!(
            diffs, 0,
            "{name}: {diffs} values differ, by at most {worst}"
        );
    }
}
