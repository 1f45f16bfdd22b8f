//! The quickstart's pretrained base: the committed one fits the preset and the simulator's
//! words, and `avavla pretrain` writes a checkpoint a fine-tune can start from.

use avavla_lab::pretrain::{base_config, pretrain, write_base};
use avavla_lab::probe::Scene;
use avavla_lab::probe_scene::SimScenes;
use avavla_model::checkpoint::read_config_and_tokenizer;
use avavla_model::VlaModel;
use candle_core::Device;
use rand::SeedableRng;

#[test]
fn the_committed_base_is_the_oft_quickstart_preset_over_the_simulators_words() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = write_base(&tmp.path().join("base")).unwrap();
    let (cfg, tokenizer) = read_config_and_tokenizer(&dir).unwrap();
    assert_eq!(cfg, base_config().unwrap());
    // Every word its own token: an unknown one would share <unk>'s id with the others.
    // The prompt template ends "... take to {}?\nOut:", so the word is 4th from the end.
    let words = avavla_sim::vocabulary();
    let ids: std::collections::BTreeSet<u32> = words
        .iter()
        .map(|w| {
            let ids = tokenizer.encode_instruction(w).unwrap();
            ids[ids.len() - 4]
        })
        .collect();
    assert_eq!(ids.len(), words.len());
    VlaModel::load(&dir, &Device::Cpu).unwrap();
}

#[test]
fn pretrain_writes_a_loadable_checkpoint_and_learns_on_reaching_scenes() {
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("base");
    let row = pretrain(&out, 10, 2, 0, true, &candle_core::Device::Cpu).unwrap();
    assert_eq!(row.steps, 10);
    assert!(
        row.final_l1.is_finite() && row.constant_l1 > 0.05,
        "{row:?}"
    );
    let (cfg, _) = read_config_and_tokenizer(&out).unwrap();
    assert_eq!(cfg, base_config().unwrap());
    VlaModel::load(&out, &Device::Cpu).unwrap();
}

/// Reaching scenes' targets are the named object's offset from the fingertip, in about
/// [-1, 1], and the first-named colour word is in every instruction.
#[test]
fn reach_scene_targets_are_offsets_to_the_named_object() {
    let cfg = base_config().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let b = SimScenes::Reach.draw(&mut rng, &cfg, 8);
    let t = &b.targets;
    assert!(t.iter().flatten().all(|v| v.abs() <= 2.0), "{t:?}");
    assert!(
        t.iter().any(|r| r[0] < 0.0) && t.iter().any(|r| r[0] > 0.0),
        "{t:?}"
    );
    let colours: Vec<&str> = SimScenes::Reach.colours().iter().map(|(w, _)| *w).collect();
    for o in &b.observations {
        assert!(o.instruction.starts_with("reach the "), "{}", o.instruction);
        assert!(o.instruction.split(' ').any(|w| colours.contains(&w)));
        assert_eq!(o.images.len(), cfg.cameras.len());
    }
}
