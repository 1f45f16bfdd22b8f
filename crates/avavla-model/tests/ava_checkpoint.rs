//! AVA-VLA checkpoints as released, against the reference.
//!
//! `tests/fixtures/ava-tiny` was written and run by the released AVA-VLA module
//! (`tools/fixtures/make_ava_fixture.py`): a random `AttentionWeightGenerator` for the
//! OpenVLA-OFT fixture's model, saved as `vision_attn_weight_generator--100_checkpoint.pt`
//! (DDP keys, the release's buffers included), and the reference's outputs over one
//! 3-step episode: actions, omega and the recurrent state handed to the next step. Here
//! the generator file is put next to a copy of `oft-tiny` and avavla loads the directory
//! as it is and must reproduce each step within 1e-4.

mod oft_fixture;

use avavla_model::VlaModel;
use candle_core::{DType, Device};
use oft_fixture::{
    assert_plays_episode, ava_checkpoint, ava_fixture, ava_options, test_device, AvaStep,
};
use serde::Deserialize;

/// The issue asks for 1e-4.
const TOLERANCE: f32 = 1e-4;

/// The model in bf16, the generator included (as the release evaluates it), against the
/// reference's f32 episode, whose actions reach 2.9 (bf16's spacing there: 1.6e-2):
/// measured here 5.8e-2 at the first step, 0.23 at the third (the recurrent state carries
/// the rounding forward; f16 stays within 8.9e-3 over the episode).
const BF16_TOLERANCE: f32 = 0.3;

#[derive(Deserialize)]
struct Reference {
    sink_tokens: Vec<usize>,
    key_position_offset: usize,
    embed_dim: usize,
    episode: Vec<AvaStep>,
}

fn reference() -> Reference {
    let text = std::fs::read_to_string(ava_fixture().join("reference.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn ava_checkpoint_reproduces_the_reference_episode() {
    reproduces_the_reference_episode(DType::F32, TOLERANCE);
}

#[test]
fn ava_checkpoint_in_bf16_reproduces_the_reference_episode() {
    reproduces_the_reference_episode(DType::BF16, BF16_TOLERANCE);
}

fn reproduces_the_reference_episode(dtype: DType, tolerance: f32) {
    let r = reference();
    let dir = ava_checkpoint();
    let model = VlaModel::load_as(dir.path(), &test_device(), dtype, &ava_options()).unwrap();
    assert_eq!(model.dtype(), dtype);
    let cfg = model.config();
    assert!(cfg.use_ava && cfg.state_init);
    assert_eq!(
        (cfg.ava.dim, cfg.ava.heads, cfg.ava.key_position_offset),
        (r.embed_dim, r.embed_dim / 128, r.key_position_offset)
    );
    assert_eq!(cfg.ava.sink_tokens, r.sink_tokens);
    let worst = assert_plays_episode(&model, &r.episode, tolerance);
    eprintln!("worst difference over the episode: {worst:.2e}");
}

#[test]
fn candle_ops_reproduce_the_reference_episode() {
    // The forms every device but the CPU runs (`ops::with_candle_ops`), on the CPU.
    avavla_model::ops::with_candle_ops(ava_checkpoint_reproduces_the_reference_episode);
}

fn load_error(dir: &std::path::Path, opts: &avavla_model::hf::HfOptions) -> String {
    let e = VlaModel::load_with(dir, &Device::Cpu, opts)
        .unwrap_err()
        .to_string();
    eprintln!("{e}");
    e
}

/// The fixture's generator state dict, changed by `edit`, written back in its place.
fn damaged(edit: impl FnOnce(&mut Vec<(String, candle_core::Tensor)>)) -> tempfile::TempDir {
    use avavla_model::hf::pickle::{read_state_dict, write_state_dict};
    let tmp = ava_checkpoint();
    let path = tmp.path().join(oft_fixture::AVA_GENERATOR);
    let mut state = read_state_dict(&path).unwrap();
    edit(&mut state);
    write_state_dict(&path, &state).unwrap();
    tmp
}

/// Purpose: the release's LIBERO sinks are the default and are refused, naming the option,
/// for a model with fewer visual tokens; a generator file of another step than the other
/// components' is refused; the release's buffers are checked.
#[test]
fn mismatched_ava_files_are_refused_naming_file_and_tensor() {
    let tmp = ava_checkpoint();
    let e = load_error(tmp.path(), &avavla_model::hf::HfOptions::default());
    assert!(
        e.contains("AVA sink token 68 is out of range for the model's 32 visual tokens")
            && e.contains("--ava-sink-tokens"),
        "{e}"
    );
    let opts = ava_options();
    let older = avavla_model::hf::HfOptions {
        step: Some(50),
        ..opts.clone()
    };
    let e = load_error(tmp.path(), &older);
    assert!(
        e.contains("missing vision_attn_weight_generator--50_checkpoint.pt")
            && e.contains("other steps only (100)"),
        "{e}"
    );
    let query_ids = "module.block.inject_action.query_position_ids";
    let tmp = damaged(|s| {
        let t = s.iter_mut().find(|(k, _)| k == query_ids).unwrap();
        t.1 = (&t.1 + 1.0).unwrap();
    });
    let e = load_error(tmp.path(), &opts);
    assert!(
        e.contains(oft_fixture::AVA_GENERATOR)
            && e.contains(
                "buffer block.inject_action.query_position_ids: expected positions 0..31"
            ),
        "{e}"
    );
    let tmp = damaged(|s| {
        let t = s
            .iter_mut()
            .find(|(k, _)| k == "module.block.self_attn.self_attn.cos_cache")
            .unwrap();
        t.1 = (&t.1 * 0.5).unwrap();
    });
    let e = load_error(tmp.path(), &opts);
    assert!(
        e.contains("buffer block.self_attn.self_attn.cos_cache: not the release's rotary table"),
        "{e}"
    );
    let tmp = damaged(|s| {
        let t = s
            .iter()
            .find(|(k, _)| k == "module.head.proj.weight")
            .unwrap()
            .1
            .clone();
        s.push(("module.head.extra.weight".into(), t));
    });
    let e = load_error(tmp.path(), &opts);
    assert!(
        e.contains("ava.head.extra.weight") && e.contains(oft_fixture::AVA_GENERATOR),
        "{e}"
    );
    let tmp = damaged(|s| {
        let t = s
            .iter_mut()
            .find(|(k, _)| k == "module.block.ffn.proj.3.weight")
            .unwrap();
        t.1 = t.1.narrow(0, 0, 100).unwrap();
    });
    let e = load_error(tmp.path(), &opts);
    assert!(
        e.contains("ava.block.ffn.proj.3.weight") && e.contains(oft_fixture::AVA_GENERATOR),
        "{e}"
    );
}
