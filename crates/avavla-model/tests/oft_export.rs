//! `avavla export`, checked by loading what it wrote back.
//!
//! The OFT fixture (`tests/fixtures/oft-tiny`, written by the reference code) exported in
//! f32 (in several shards) and bf16 (one file) must give back every tensor bit for bit and
//! the same actions; an avavla-layout checkpoint whose weights are not bf16 values (the
//! fixture's, moved as a training run moves them) exported in f32 must give back its own
//! tensors and config. The other direction, the reference PyTorch code running an exported
//! directory, is `tools/fixtures/check_export.py`; its recorded actions on the same three
//! exports (`tests/fixtures/oft-export-check.json`; the exports are deterministic, so
//! they are made again here) are compared with ours here.

mod oft_fixture;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use avavla_model::checkpoint::{init_model, save_checkpoint, varmap_tensors};
use avavla_model::hf::export::{export, ExportOptions};
use avavla_model::hf::weights::Step;
use avavla_model::hf::{HfCheckpoint, HfOptions};
use avavla_model::vit::unused_checkpoint_prefixes;
use avavla_model::{EpisodeState, Observation, PromptTokenizer, StepOptions, VlaConfig, VlaModel};
use candle_core::{DType, Device, Tensor};
use oft_fixture::{fixture, png};
use serde::Deserialize;

fn tensors(dir: &Path) -> (VlaConfig, HashMap<String, Tensor>) {
    let ckpt = HfCheckpoint::open(dir, &HfOptions::default()).unwrap();
    let t = ckpt.tensors(&Device::Cpu).unwrap();
    (ckpt.cfg, t)
}

/// Names of the tensors that differ in value (or are missing) between `a` and `b`.
fn differing(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> Vec<String> {
    let mut names: Vec<String> = a.keys().chain(b.keys()).cloned().collect();
    names.sort();
    names.dedup();
    names
        .into_iter()
        .filter(|n| match (a.get(n), b.get(n)) {
            (Some(x), Some(y)) => {
                x.dims() != y.dims()
                    || x.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                        != y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            }
            _ => true,
        })
        .collect()
}

#[derive(Deserialize)]
struct Reference {
    observations: Vec<RefObservation>,
}

#[derive(Deserialize)]
struct RefObservation {
    instruction: String,
    center_crop: bool,
    proprio_normalized: Vec<f32>,
}

/// The normalised action chunks of `dir` for the fixture's observations (each with its
/// own center-crop setting, as the reference ran them).
fn actions(dir: &Path) -> Vec<Vec<Vec<f32>>> {
    let text = std::fs::read_to_string(fixture().join("reference.json")).unwrap();
    let r: Reference = serde_json::from_str(&text).unwrap();
    r.observations
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let opts = HfOptions {
                center_crop: o.center_crop,
                ..HfOptions::default()
            };
            let model = VlaModel::load_with(dir, &Device::Cpu, &opts).unwrap();
            let obs = Observation {
                images: vec![
                    png(&format!("obs{i}_image.png")),
                    png(&format!("obs{i}_wrist_image.png")),
                ],
                proprio: o.proprio_normalized.clone(),
                instruction: o.instruction.clone(),
            };
            model
                .step_batch(
                    &[obs],
                    &mut [EpisodeState::default()],
                    &StepOptions::default(),
                )
                .unwrap()
                .remove(0)
                .actions
        })
        .collect()
}

#[derive(Deserialize)]
struct Check {
    exports: HashMap<String, CheckedExport>,
}

#[derive(Deserialize)]
struct CheckedExport {
    observations: Vec<CheckedActions>,
}

#[derive(Deserialize)]
struct CheckedActions {
    actions_normalized: Vec<Vec<f32>>,
}

/// The reference's normalised actions on the export `name`, as check_export.py recorded them.
fn reference_on_export(name: &str) -> Vec<Vec<Vec<f32>>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/oft-export-check.json");
    let check: Check = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let export = check
        .exports
        .get(name)
        .unwrap_or_else(|| panic!("no export {name} recorded"));
    export
        .observations
        .iter()
        .map(|o| o.actions_normalized.clone())
        .collect()
}

/// Ours and the reference's float32 actions on one export: the fixture's tolerance of
/// tests/oft_checkpoint.rs (measured there 2.9e-6 against the reference).
const TOLERANCE: f32 = 2e-5;

fn assert_matches_reference(dir: &Path, name: &str) {
    let d = max_diff(&actions(dir), &reference_on_export(name));
    eprintln!("{name}: max |a_avavla - a_reference| on the export = {d:e}");
    assert!(
        d < TOLERANCE,
        "{name}: ours and the reference's differ by {d}"
    );
}

fn max_diff(a: &[Vec<Vec<f32>>], b: &[Vec<Vec<f32>>]) -> f32 {
    assert_eq!(a.len(), b.len());
    let rows = |x: &[Vec<Vec<f32>>]| x.iter().flatten().flatten().copied().collect::<Vec<_>>();
    let (a, b) = (rows(a), rows(b));
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(&b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_exported_fixture_loads_back_bit_for_bit() {
    let (cfg, want) = tensors(&fixture());
    let ours = actions(&fixture());
    for (dtype, max_shard_bytes, shards) in [(DType::F32, 1_000_000, 5), (DType::BF16, u64::MAX, 1)]
    {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("exported");
        let opts = ExportOptions {
            dtype,
            max_shard_bytes,
            ..ExportOptions::default()
        };
        let report = export(&fixture(), &out, &opts).unwrap();
        assert_eq!(
            (report.step, report.shards),
            (Step::Number(100), shards),
            "{dtype:?}"
        );
        assert_eq!(report.platform, "LIBERO");
        assert!(report.missing.is_empty(), "{:?}", report.missing);
        assert!(report.zero_filled.is_empty(), "{:?}", report.zero_filled);
        assert_eq!(
            out.join("model.safetensors.index.json").is_file(),
            shards > 1
        );
        let (got_cfg, got) = tensors(&out);
        assert_eq!(
            VlaConfig {
                name: cfg.name.clone(),
                ..got_cfg
            },
            cfg,
            "{dtype:?}: config"
        );
        // The fixture's weights are bf16 values: f32 and bf16 both hold them exactly.
        assert_eq!(differing(&want, &got), Vec::<String>::new(), "{dtype:?}");
        let d = max_diff(&actions(&out), &ours);
        eprintln!("{dtype:?}: max |a_exported - a_fixture| = {d:e}");
        assert_eq!(d, 0.0, "{dtype:?}: actions differ");
        let name = if dtype == DType::F32 {
            "oft-tiny-f32"
        } else {
            "oft-tiny-bf16"
        };
        assert_matches_reference(&out, name);
    }
}

/// The fixture as an avavla training run leaves it: avavla's layout (`config.toml`,
/// `model.safetensors`, `tokenizer.json`), without the tensors the model never runs (the
/// trainer drops them), every weight moved off the bf16 grid.
fn trained_here(dir: &Path) -> (VlaConfig, HashMap<String, Tensor>) {
    let ckpt = HfCheckpoint::open(&fixture(), &HfOptions::default()).unwrap();
    let unused = unused_checkpoint_prefixes(&ckpt.cfg);
    let moved: HashMap<String, Tensor> = ckpt
        .tensors(&Device::Cpu)
        .unwrap()
        .into_iter()
        .filter(|(k, _)| !unused.iter().any(|p| k.starts_with(p)))
        .map(|(k, t)| {
            let step = (t.abs().unwrap() * 1e-3).unwrap() + 1e-7;
            (k, (t + step.unwrap()).unwrap())
        })
        .collect();
    save_checkpoint(dir, &ckpt.cfg, &moved, &ckpt.tokenizer).unwrap();
    std::fs::copy(
        fixture().join("dataset_statistics.json"),
        dir.join("dataset_statistics.json"),
    )
    .unwrap();
    (ckpt.cfg, moved)
}

const TRAINED_HERE: &str = "trained-here-f32";

#[test]
fn a_checkpoint_trained_here_exports_in_f32_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("trained");
    let (cfg, want) = trained_here(&src);
    // `AVAVLA_EXPORT_OUT` keeps the export for tools/fixtures/check_export.py.
    let out = match std::env::var_os("AVAVLA_EXPORT_OUT") {
        Some(dir) => PathBuf::from(dir).join(TRAINED_HERE),
        None => tmp.path().join(TRAINED_HERE),
    };
    let report = export(&src, &out, &ExportOptions::default()).unwrap();
    assert_eq!((report.step, report.shards), (Step::Number(0), 1));
    assert!(out.join("tokenizer_config.json").is_file());
    let (got_cfg, mut got) = tensors(&out);
    // What the trainer dropped is back, as zeros, and nothing else was added.
    let (_, all) = tensors(&fixture());
    let mut dropped: Vec<String> = all
        .keys()
        .filter(|k| !want.contains_key(*k))
        .cloned()
        .collect();
    dropped.sort();
    assert_eq!(report.zero_filled, dropped);
    assert!(
        dropped.iter().any(|n| n.contains("attn_pool"))
            && dropped.iter().any(|n| n.contains("lm_head"))
    );
    for name in &dropped {
        let t = got.remove(name).unwrap();
        assert_eq!(t.dims(), all[name].dims(), "{name}");
        assert_eq!(
            t.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
    }
    assert_eq!(
        VlaConfig {
            name: cfg.name.clone(),
            ..got_cfg
        },
        cfg
    );
    assert_eq!(differing(&want, &got), Vec::<String>::new());
    assert_matches_reference(&out, TRAINED_HERE);
    // In bf16 the same weights are rounded: the tensors differ (the export says so in its
    // documentation; this keeps the f32 check above able to fail).
    let bf16 = tmp.path().join("bf16");
    let opts = ExportOptions {
        dtype: DType::BF16,
        ..ExportOptions::default()
    };
    export(&src, &bf16, &opts).unwrap();
    assert!(!differing(&want, &tensors(&bf16).1).is_empty());
}

#[test]
fn models_the_reference_cannot_rebuild_are_refused_before_writing() {
    let mut cfg = VlaConfig::preset("tiny").unwrap();
    cfg.use_ava = true;
    cfg.ava.gate = true;
    let tokenizer = PromptTokenizer::word_level(["pick", "up", "the", "block"]).unwrap();
    let (_, varmap) = init_model(&cfg, &tokenizer, 0, &Device::Cpu).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("ava");
    save_checkpoint(&src, &cfg, &varmap_tensors(&varmap), &tokenizer).unwrap();
    let out = tmp.path().join("exported");
    let e = export(&src, &out, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    eprintln!("{e}");
    assert!(
        e.contains("the OpenVLA-OFT reference cannot rebuild"),
        "{e}"
    );
    assert!(
        e.contains("ava: dim 32, 2 heads") && e.contains("heads of 128"),
        "{e}"
    );
    assert!(e.contains("Llama-2 tokenizer"), "{e}");
    assert!(e.contains("ava: gate = true"), "{e}");
    assert!(!out.exists(), "nothing is written");
    // The source cannot be its own output.
    let e = export(&fixture(), &fixture(), &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("replace its own source"), "{e}");
}

#[test]
fn an_older_step_is_exported_with_its_own_components() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("step50");
    let opts = ExportOptions {
        step: Some(50),
        ..ExportOptions::default()
    };
    let report = export(&fixture(), &out, &opts).unwrap();
    assert_eq!(report.step, Step::Number(50));
    assert!(out.join("action_head--50_checkpoint.pt").is_file());
    assert!(!out.join("action_head--100_checkpoint.pt").exists());
    let older = HfOptions {
        step: Some(50),
        ..HfOptions::default()
    };
    let want = HfCheckpoint::open(&fixture(), &older)
        .unwrap()
        .tensors(&Device::Cpu)
        .unwrap();
    assert_eq!(differing(&want, &tensors(&out).1), Vec::<String>::new());
}

/// Purpose: an AVA-VLA checkpoint exports to the release's layout: the generator file
/// comes back with the same keys as the release's (buffers included), its parameters bit
/// for bit, its buffers the release's, the export loads back to the same tensors, and the
/// reference's episode on this export (recorded) is ours.
#[test]
fn an_ava_checkpoint_exports_the_release_generator_file() {
    use avavla_model::hf::pickle::read_state_dict;
    use oft_fixture::{ava_checkpoint, ava_fixture, ava_options, AVA_GENERATOR};
    let src = ava_checkpoint();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("exported");
    let report = export(src.path(), &out, &ExportOptions::default()).unwrap();
    assert!(report.ava.is_some());
    let read = |dir: &Path| -> HashMap<String, Tensor> {
        read_state_dict(&dir.join(AVA_GENERATOR))
            .unwrap()
            .into_iter()
            .collect()
    };
    let (want, got) = (read(&ava_fixture()), read(&out));
    let mut keys: Vec<&String> = want.keys().collect();
    keys.sort();
    let mut got_keys: Vec<&String> = got.keys().collect();
    got_keys.sort();
    assert_eq!(keys, got_keys);
    for key in keys {
        let (w, g) = (&want[key], &got[key]);
        assert_eq!((w.dtype(), w.dims()), (g.dtype(), g.dims()), "{key}");
        let f = |t: &Tensor| {
            t.flatten_all()
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap()
                .to_vec1::<f64>()
                .unwrap()
        };
        let d = f(w)
            .iter()
            .zip(f(g))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // The rotary tables are computed here as torch does, in f32; its cos / sin may differ
        // in the last bits. Everything else is exact.
        let tol = if key.ends_with("_cache") { 1e-6 } else { 0.0 };
        assert!(d <= tol, "{key}: differs by {d}");
    }
    let open = |dir: &Path| {
        let ckpt = HfCheckpoint::open(dir, &ava_options()).unwrap();
        let t = ckpt.tensors(&Device::Cpu).unwrap();
        (ckpt.cfg, t)
    };
    let ((cfg, a), (got_cfg, b)) = (open(src.path()), open(&out));
    assert_eq!(differing(&a, &b), Vec::<String>::new());
    assert_eq!(
        VlaConfig {
            name: cfg.name.clone(),
            ..got_cfg
        },
        cfg
    );
    // The reference ran this export (make_ava_fixture.py --check-export): its episode there
    // is ours here.
    #[derive(Deserialize)]
    struct Check {
        episode: Vec<oft_fixture::AvaStep>,
    }
    let text = std::fs::read_to_string(ava_fixture().join("export-check.json")).unwrap();
    let check: Check = serde_json::from_str(&text).unwrap();
    let model = VlaModel::load_with(&out, &Device::Cpu, &ava_options()).unwrap();
    let worst = oft_fixture::assert_plays_episode(&model, &check.episode, 1e-4);
    eprintln!("the reference's episode on the export vs ours: {worst:.2e}");
}
