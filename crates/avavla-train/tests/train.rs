//! End-to-end tests of the trainer on `tiny` with datasets recorded from the simulator.

mod common;

use std::collections::HashMap;
use std::path::Path;

use avavla_data::DatasetStatistics;
use avavla_model::checkpoint::{init_model, save_checkpoint, varmap_tensors};
use avavla_model::vla::{ForwardOptions, Pruning, StepInputs};
use avavla_model::{PromptTokenizer, VlaConfig, VlaModel};
use avavla_train::batch::PreparedData;
use avavla_train::checkpoint::{step_dir, FINAL_DIR, LATEST_FILE};
use avavla_train::grounding::{self, GroundingConfig};
use avavla_train::loss::{run_window, step_loss, LossOptions, StepLoss};
use avavla_train::params::{initial_parameters, ParamStore};
use avavla_train::{merge, train, train_dataset, DataConfig, TrainConfig, TrainOptions};
use candle_core::{DType, Device, Tensor, Var};
use common::{open, sim_dataset, tiny_config, tiny_parts};

fn quiet() -> TrainOptions {
    TrainOptions {
        quiet: true,
        ..TrainOptions::default()
    }
}

/// Sum of squares of the gradient of `loss` w.r.t. `x`; 0 when there is no path.
/// Windows every `start_stride` frames, past the episode end too when `allow_partial`.
fn stride(start_stride: usize, allow_partial: bool) -> DataConfig {
    DataConfig {
        start_stride,
        allow_partial,
        ..Default::default()
    }
}

fn grad_sq(loss: &Tensor, x: &Var) -> f32 {
    let grads = loss.backward().unwrap();
    grads
        .get(x.as_tensor())
        .map(|g| {
            g.sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .unwrap_or(0.0)
}

/// A one-episode simulator dataset of `frames` frames and everything a test needs to
/// unroll `tiny` over it by hand (the temp dir must outlive the test).
#[allow(clippy::type_complexity)]
fn one_episode(
    frames: usize,
    batch: usize,
) -> (
    tempfile::TempDir,
    avavla_data::Dataset,
    TrainConfig,
    VlaConfig,
    PromptTokenizer,
    HashMap<String, Tensor>,
    PreparedData,
) {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 1, frames, 32));
    let cfg = tiny_config(1, batch);
    let (model_cfg, tok, params) = initial_parameters(&cfg, &ds.tasks, &Device::Cpu).unwrap();
    let stats = DatasetStatistics::from_dataset(&ds, "ds", None).unwrap();
    let prepared = PreparedData::new(
        &ds,
        &model_cfg,
        &tok,
        stats.get("ds").unwrap().clone(),
        None,
        &cfg.data,
        &Device::Cpu,
    )
    .unwrap();
    (tmp, ds, cfg, model_cfg, tok, params, prepared)
}

#[test]
fn detach_stops_the_gradient_between_segments_and_the_state_carries_it_within() {
    // T = 4, detach_after = 2 (0-based steps: segments [0, 1] and [2, 3]). Step t's pixels
    // are a Var, so grad(L^s, pixels_t) != 0 exactly when step s's loss reaches step t's
    // computation (for s > t only through the recurrent state).
    let (_tmp, ds, cfg, model_cfg, tok, params, prepared) = one_episode(33, 2);
    let dev = Device::Cpu;
    let mut batcher = prepared.batcher(4, &stride(8, false), 0).unwrap();
    let refs = batcher.micro_batch(0, 2);
    let mut batch = batcher.load(0, &refs).unwrap();
    let pixel_vars: Vec<Var> = batch
        .steps
        .iter_mut()
        .map(|s| {
            let v = Var::from_tensor(&s.inputs.pixels.copy().unwrap()).unwrap();
            s.inputs.pixels = v.as_tensor().clone();
            v
        })
        .collect();

    let unroll = |model_cfg: &VlaConfig, detach_after: usize| -> Vec<StepLoss> {
        let store = ParamStore::new(
            model_cfg.clone(),
            tok.clone(),
            params.clone(),
            &cfg.lora,
            None,
            0,
            &dev,
        )
        .unwrap();
        let vla = store.build_vla().unwrap();
        let opts = LossOptions {
            tau: 1.0,
            detach_after,
            lambda_omega: 1.0,
            omega_target: 0.6,
            grounding_weight: 0.0,
            omega_follow: 0.0,
            pruning: Pruning::NONE,
            omega_off: false,
        };
        let mut losses = Vec::new();
        run_window(&vla, &batch, &opts, None, |seg| {
            losses.extend_from_slice(seg);
            Ok(())
        })
        .unwrap();
        losses
    };

    let l = unroll(&model_cfg, 2);
    assert_eq!(l.len(), 4);
    // Within a segment the later step's loss reaches the earlier step through r.
    assert!(
        grad_sq(&l[1].total, &pixel_vars[0]) > 0.0,
        "L^1 must reach step 0 through r^0"
    );
    assert!(
        grad_sq(&l[3].total, &pixel_vars[2]) > 0.0,
        "L^3 must reach step 2 through r^2"
    );
    // Nothing crosses the detach between step 1 and step 2.
    for s in [2, 3] {
        for t in [0, 1] {
            assert_eq!(
                grad_sq(&l[s].total, &pixel_vars[t]),
                0.0,
                "L^{s} reached step {t} across the detach"
            );
        }
    }
    // The omega term alone also respects the detach and also reaches back within one.
    assert!(grad_sq(l[1].l_omega.as_ref().unwrap(), &pixel_vars[0]) > 0.0);
    assert_eq!(grad_sq(l[2].l_omega.as_ref().unwrap(), &pixel_vars[1]), 0.0);

    // Control: without the detach the same links carry gradient.
    let full = unroll(&model_cfg, 0);
    assert!(grad_sq(&full[2].total, &pixel_vars[1]) > 0.0);
    assert!(grad_sq(&full[3].total, &pixel_vars[0]) > 0.0);

    // The OFT baseline is memoryless: no step reaches an earlier one.
    let mut oft = model_cfg.clone();
    oft.use_ava = false;
    oft.state_init = false;
    let (_, _, oft_params) = {
        let mut c = cfg.clone();
        c.model.use_ava = Some(false);
        c.model.state_init = Some(false);
        initial_parameters(&c, &ds.tasks, &dev).unwrap()
    };
    let store = ParamStore::new(
        oft.clone(),
        tok.clone(),
        oft_params,
        &cfg.lora,
        None,
        0,
        &dev,
    )
    .unwrap();
    let vla = store.build_vla().unwrap();
    let mut losses = Vec::new();
    let opts = LossOptions {
        tau: 1.0,
        detach_after: 0,
        lambda_omega: 1.0,
        omega_target: 0.6,
        grounding_weight: 0.0,
        omega_follow: 0.0,
        pruning: Pruning::NONE,
        omega_off: false,
    };
    run_window(&vla, &batch, &opts, None, |seg| {
        losses.extend_from_slice(seg);
        Ok(())
    })
    .unwrap();
    assert!(losses[1].l_omega.is_none());
    assert_eq!(grad_sq(&losses[1].total, &pixel_vars[0]), 0.0);
    assert!(grad_sq(&losses[1].total, &pixel_vars[1]) > 0.0);
}

#[test]
fn steps_past_every_window_end_are_skipped_because_their_loss_is_exactly_zero() {
    // One episode of 17 frames, a window of T = 5 from frame 0: steps 0-2 (frames 0, 8, 16)
    // are real, steps 3 and 4 are padding for the whole batch.
    let (_tmp, _, cfg, model_cfg, tok, params, prepared) = one_episode(17, 1);
    let dev = Device::Cpu;
    let mut batcher = prepared.batcher(5, &stride(usize::MAX, true), 0).unwrap();
    let refs = batcher.micro_batch(0, 1);
    let batch = batcher.load(0, &refs).unwrap();
    let valid: Vec<usize> = batch.steps.iter().map(|s| s.valid_count).collect();
    assert_eq!(valid, vec![1, 1, 1, 0, 0]);
    let store = ParamStore::new(model_cfg.clone(), tok, params, &cfg.lora, None, 0, &dev).unwrap();
    let vla = store.build_vla().unwrap();
    let opts = LossOptions {
        tau: 1.0,
        detach_after: 2,
        lambda_omega: 1.0,
        omega_target: 0.6,
        grounding_weight: 0.0,
        omega_follow: 0.0,
        pruning: Pruning::NONE,
        omega_off: false,
    };
    // The premise: a padding step's loss (L1 and L_omega) is exactly 0 whatever the state.
    let state = Tensor::ones(
        (1, model_cfg.action_tokens(), model_cfg.llm.hidden),
        DType::F32,
        &dev,
    )
    .unwrap();
    let fwd = ForwardOptions {
        tau: 1.0,
        pruning: Pruning::NONE,
        visual_hidden: false,
        visual_attention: false,
        omega_off: false,
    };
    for step in &batch.steps[3..] {
        let out = vla.forward(&step.inputs, &state, &fwd).unwrap();
        let loss = step_loss(&out, step, &opts, None).unwrap();
        assert_eq!(loss.total.to_scalar::<f32>().unwrap(), 0.0);
    }
    let mut run = 0;
    let values = run_window(&vla, &batch, &opts, None, |seg| {
        run += seg.len();
        Ok(())
    })
    .unwrap();
    assert_eq!((values.len(), run), (3, 3));
    assert!(values.iter().all(|v| v.l1 > 0.0), "{values:?}");
}

#[test]
fn tiny_overfits_a_few_episodes() {
    // 3 episodes of 25 frames: one window of T = 4 each, all three in every batch.
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 3, 25, 32));
    let mut cfg = tiny_config(250, 3);
    cfg.lr = 1e-3;
    cfg.log_every = 10;
    let mut first = None;
    let mut cb = |m: &avavla_train::Metrics| {
        first.get_or_insert(m.loss);
    };
    let summary =
        train_dataset(&cfg, &ds, &tmp.path().join("out"), &quiet(), Some(&mut cb)).unwrap();
    let first = first.unwrap();
    let records = avavla_train::metrics::read_metrics(&summary.metrics).unwrap();
    let last = records.last().unwrap();
    eprintln!(
        "overfit: first loss {first:.4}, last logged {:.4} (L1 {:.4}), {:.1}s",
        last.loss,
        last.l1,
        summary.wall_time.as_secs_f64()
    );
    assert!(
        first / last.loss >= 10.0,
        "loss fell only {:.1}x: {first} -> {}",
        first / last.loss,
        last.loss
    );
    assert_eq!(summary.steps, 250);
    assert_eq!(records.len(), 25);
    // The final model loads as an ordinary checkpoint.
    let model = VlaModel::load(&tmp.path().join("out").join(FINAL_DIR), &Device::Cpu).unwrap();
    assert_eq!(model.config().name, "tiny");
    assert!(tmp
        .path()
        .join("out/final/dataset_statistics.json")
        .is_file());
    assert!(tmp.path().join("out/training_curves.png").is_file());
}

/// L_follow and pruned training steps (with the grounding loss reading the kept
/// tokens' outputs) train end to end: L_follow is logged and falls, and the final model
/// keeps the temperature the training annealed to.
#[test]
fn follow_loss_and_pruned_steps_train_and_the_final_tau_is_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 3, 25, 32));
    let mut cfg = tiny_config(40, 3);
    cfg.omega_follow = 1.0;
    cfg.train_prune_ratios = vec![0.0, 0.5];
    cfg.tau_end = 0.5;
    cfg.log_every = 4;
    cfg.grounding = Some(colour_grounding());
    let summary = train_dataset(&cfg, &ds, &tmp.path().join("out"), &quiet(), None).unwrap();
    let records = avavla_train::metrics::read_metrics(&summary.metrics).unwrap();
    let follow: Vec<f64> = records.iter().map(|m| m.l_follow.unwrap()).collect();
    assert!(
        follow.iter().all(|f| f.is_finite() && *f >= 0.0),
        "{follow:?}"
    );
    assert!(
        follow.last().unwrap() < follow.first().unwrap(),
        "L_follow did not fall: {follow:?}"
    );
    assert!(records.iter().all(|m| m.loss.is_finite()));
    let model = VlaModel::load(&tmp.path().join("out").join(FINAL_DIR), &Device::Cpu).unwrap();
    assert_eq!(model.config().ava.tau, 0.5);
    let bad = TrainConfig::from_toml(
        "steps = 1\nbatch_size = 1\ntrain_prune_ratios = [0.5, 1.0]\n[model]\npreset = \"tiny\"\n",
        "t.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(
        bad.contains("train_prune_ratios") && bad.contains("t.toml"),
        "{bad}"
    );
}

/// `model.ava_score_config` sets the score head's `[s_pos, s_neg, bias]` of the model a
/// run trains, `model.ava_neutral_start` its `ava.neutral_start`, `model.ava_gate` its
/// `ava.gate` and `model.ava_detach_inputs` its `ava.detach_inputs`.
#[test]
fn the_ava_overrides_reach_the_model() {
    let cfg = TrainConfig::from_toml(
        "steps = 1\nbatch_size = 1\n[model]\npreset = \"tiny\"\nava_score_config = [1.0, -1.0, 1.0]\nava_neutral_start = true\nava_gate = true\nava_detach_inputs = true\n",
        "t.toml",
    )
    .unwrap();
    let (model, _, _) =
        initial_parameters(&cfg, &["pick up the red cup".to_string()], &Device::Cpu).unwrap();
    assert_eq!(
        (model.ava.s_pos, model.ava.s_neg, model.ava.bias),
        (1.0, -1.0, 1.0)
    );
    assert!(model.ava.neutral_start && model.ava.gate && model.ava.detach_inputs);
    let preset = VlaConfig::preset("tiny").unwrap();
    assert!(!preset.ava.neutral_start && !preset.ava.gate && !preset.ava.detach_inputs);
    assert!(preset.ava.s_neg != -1.0);
}

/// `train_prune_from` holds the pruned steps back until its share of the run.
#[test]
fn pruned_steps_start_where_train_prune_from_says() {
    let mut cfg = tiny_config(10, 1);
    cfg.train_prune_ratios = vec![0.0, 0.5];
    let all: Vec<f64> = (0..10).map(|s| cfg.prune_ratio_at(s)).collect();
    assert_eq!(all, [0.0, 0.5, 0.0, 0.5, 0.0, 0.5, 0.0, 0.5, 0.0, 0.5]);
    cfg.train_prune_from = 0.75;
    let late: Vec<f64> = (0..10).map(|s| cfg.prune_ratio_at(s)).collect();
    assert_eq!(late, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5]);
    let bad = TrainConfig::from_toml(
        "steps = 1\nbatch_size = 1\ntrain_prune_from = 1.5\n[model]\npreset = \"tiny\"\n",
        "t.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(bad.contains("train_prune_from"), "{bad}");
}

/// A paired pruned step (`train_prune_paired`) runs its batch unpruned and pruned and
/// averages the two: its first step's loss is the mean of an unpruned-only and a
/// pruned-only run's first step from the same init and batch.
#[test]
fn a_paired_pruned_step_averages_the_unpruned_and_pruned_losses() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 25, 32));
    let first_loss = |ratios: Vec<f64>, paired: bool, name: &str| {
        let mut cfg = tiny_config(1, 2);
        cfg.train_prune_ratios = ratios;
        cfg.train_prune_paired = paired;
        let summary = train_dataset(&cfg, &ds, &tmp.path().join(name), &quiet(), None).unwrap();
        avavla_train::metrics::read_metrics(&summary.metrics).unwrap()[0].loss
    };
    let unpruned = first_loss(vec![0.0], false, "unpruned");
    let pruned = first_loss(vec![0.5], false, "pruned");
    let paired = first_loss(vec![0.5], true, "paired");
    assert!((unpruned - pruned).abs() > 1e-4, "{unpruned} {pruned}");
    let mean = (unpruned + pruned) / 2.0;
    assert!(
        (paired - mean).abs() < 1e-5 * mean.abs().max(1.0),
        "{paired} vs {mean}"
    );
}

/// Purpose: before `ava_from` of the steps, AVA's modulation is off (omega = 1 on every
/// token, so the logged mean is exactly 1), after it on; a share outside [0, 1) is refused.
#[test]
fn ava_modulates_only_from_ava_from_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 25, 32));
    let mut cfg = tiny_config(4, 2);
    cfg.ava_from = 0.5;
    cfg.omega_follow = 1.0;
    assert_eq!(
        (0..4).map(|s| cfg.ava_on_at(s)).collect::<Vec<_>>(),
        [false, false, true, true]
    );
    let summary = train_dataset(&cfg, &ds, &tmp.path().join("out"), &quiet(), None).unwrap();
    let records = avavla_train::metrics::read_metrics(&summary.metrics).unwrap();
    let means: Vec<f64> = records.iter().map(|m| m.omega_mean.unwrap()).collect();
    assert_eq!(&means[..2], &[1.0, 1.0], "{means:?}");
    assert!(
        means[2..].iter().all(|&m| (m - 1.0).abs() > 1e-4),
        "{means:?}"
    );
    assert!(records.iter().all(|m| m.l_follow.unwrap() > 0.0));
    let bad = TrainConfig::from_toml(
        "steps = 1\nbatch_size = 1\nava_from = 1.0\n[model]\npreset = \"tiny\"\n",
        "t.toml",
    );
    assert!(bad
        .unwrap_err()
        .to_string()
        .contains("ava_from must be in [0, 1)"));
}

fn file_bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn resumed_runs_end_bit_identical_to_uninterrupted_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 33, 32));
    for (name, lora) in [("full", false), ("lora", true)] {
        let mut cfg = tiny_config(6, 3);
        cfg.grad_accum = 2;
        cfg.checkpoint_every = 2;
        cfg.keep_last = 2;
        cfg.lora.enabled = lora;
        cfg.lora.rank = 4;
        cfg.lora.alpha = 8.0;
        // The full run also trains the grounding loss: its head resumes too.
        cfg.grounding = (!lora).then(colour_grounding);
        let straight = tmp.path().join(format!("{name}-straight"));
        let resumed = tmp.path().join(format!("{name}-resumed"));
        train_dataset(&cfg, &ds, &straight, &quiet(), None).unwrap();
        let stop = TrainOptions {
            stop_at: Some(3),
            ..quiet()
        };
        let half = train_dataset(&cfg, &ds, &resumed, &stop, None).unwrap();
        assert_eq!(half.steps, 3);
        assert!(half.final_dir.is_none());
        let again = TrainOptions {
            resume: true,
            ..quiet()
        };
        let rest = train_dataset(&cfg, &ds, &resumed, &again, None).unwrap();
        assert_eq!((rest.steps, rest.steps_run), (6, 3));
        let head_file = cfg.grounding.as_ref().map(|_| grounding::HEAD_FILE);
        for file in [
            "model.safetensors",
            "optimizer.safetensors",
            "trainer_state.json",
        ]
        .into_iter()
        .chain(head_file)
        {
            let a = file_bytes(&step_dir(&straight, 6).join(file));
            let b = file_bytes(&step_dir(&resumed, 6).join(file));
            assert!(
                a == b,
                "{name}: {file} differs between the straight and the resumed run"
            );
        }
        assert_eq!(
            file_bytes(&straight.join("final/model.safetensors")),
            file_bytes(&resumed.join("final/model.safetensors"))
        );
        // keep_last = 2 and `latest` names the newest.
        let mut kept: Vec<String> = std::fs::read_dir(resumed.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with("step-"))
            .collect();
        kept.sort();
        assert_eq!(kept, ["step-000004", "step-000006"]);
        let latest =
            std::fs::read_to_string(resumed.join("checkpoints").join(LATEST_FILE)).unwrap();
        assert_eq!(latest.trim(), "step-000006");
        // The metrics of the two runs line up step for step (the resumed run dropped
        // nothing and duplicated nothing).
        let m1 = avavla_train::metrics::read_metrics(&straight.join("metrics.jsonl")).unwrap();
        let m2 = avavla_train::metrics::read_metrics(&resumed.join("metrics.jsonl")).unwrap();
        let steps: Vec<usize> = m2.iter().map(|m| m.step).collect();
        assert_eq!(steps, [1, 2, 3, 4, 5, 6]);
        assert!(m2.iter().all(|m| m.grounding.is_some() != lora), "{m2:?}");
        // The head is not part of the model: final/ is a plain checkpoint.
        assert!(!straight.join("final").join(grounding::HEAD_FILE).exists());
        VlaModel::load(&straight.join("final"), &Device::Cpu).unwrap();
        for (a, b) in m1.iter().zip(&m2) {
            assert_eq!(
                a.loss.to_bits(),
                b.loss.to_bits(),
                "{name}: loss at step {}",
                a.step
            );
        }
    }
}

/// The grounding loss over the simulator's four colour words.
fn colour_grounding() -> GroundingConfig {
    let colours = avavla_sim::tasks::PALETTE
        .iter()
        .map(|(w, c)| (w.to_string(), c.map(|v| (v * 255.0) as u8)))
        .collect();
    GroundingConfig {
        weight: 1.0,
        colours,
    }
}

/// Tensors of a safetensors file.
fn tensors(p: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn lora_trains_only_adapters_and_full_groups_and_merge_reproduces_it() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 33, 32));
    let dev = Device::Cpu;
    // A "pretrained" starting checkpoint.
    let model_cfg = VlaConfig::preset("tiny").unwrap();
    let tok = PromptTokenizer::word_level(avavla_sim::vocabulary()).unwrap();
    let (_, varmap) = init_model(&model_cfg, &tok, 11, &dev).unwrap();
    let init_dir = tmp.path().join("init");
    save_checkpoint(&init_dir, &model_cfg, &varmap_tensors(&varmap), &tok).unwrap();

    let text = format!(
        "steps = 4\nbatch_size = 2\nlr = 1e-2\ncheckpoint_every = 0\nseed = 5\n\
         [model]\ninit_checkpoint = \"{}\"\n[data]\nstart_stride = 8\n\
         [lora]\nenabled = true\nrank = 4\nalpha = 8.0\n",
        init_dir.display()
    );
    let cfg = TrainConfig::from_toml(&text, "lora test").unwrap();
    let out = tmp.path().join("out");
    let summary = train_dataset(&cfg, &ds, &out, &quiet(), None).unwrap();
    assert!(summary.trained_parameters < summary.total_parameters);

    let before = tensors(&init_dir.join("model.safetensors"));
    let ckpt = step_dir(&out, 4);
    let after = tensors(&ckpt.join("model.safetensors"));
    let mut frozen = 0;
    let mut trained = 0;
    for (name, w0) in &before {
        let w1 = &after[name];
        if name.starts_with("language_model.") || name.starts_with("vision_backbone.") {
            assert!(same(w0, w1), "{name} is frozen but changed");
            frozen += 1;
        } else {
            assert!(!same(w0, w1), "{name} is trained fully but did not change");
            trained += 1;
        }
    }
    assert!(frozen > 0 && trained > 0);
    // Adapters: one A/B pair per adapted weight, B moved off zero, A moved off its init.
    let fresh = ParamStore::new(
        model_cfg.clone(),
        tok.clone(),
        before.clone(),
        &cfg.lora,
        None,
        cfg.seed,
        &dev,
    )
    .unwrap();
    let init_adapters: HashMap<&String, &Var> = fresh
        .trainable()
        .iter()
        .filter(|(k, _)| k.contains(".lora_"))
        .collect();
    let adapters: Vec<&String> = after.keys().filter(|k| k.contains(".lora_")).collect();
    assert_eq!(adapters.len(), init_adapters.len());
    let targets = before
        .keys()
        .filter(|k| avavla_train::lora::is_target(k))
        .count();
    assert_eq!(adapters.len(), 2 * targets);
    for name in adapters {
        assert!(
            !same(&after[name], init_adapters[name].as_tensor()),
            "{name} did not train"
        );
    }
    // A LoRA training checkpoint does not load as a plain model...
    let err = VlaModel::load(&ckpt, &dev).unwrap_err().to_string();
    eprintln!("{err}");
    assert!(err.contains("lora_A"), "{err}");

    // ... merge makes one whose outputs equal the LoRA model's (two recurrent steps).
    let merged_dir = tmp.path().join("merged");
    merge(&ckpt, &merged_dir).unwrap();
    let merged = VlaModel::load(&merged_dir, &dev).unwrap();
    let lora_model = ParamStore::from_checkpoint_dir(&ckpt, &dev)
        .unwrap()
        .build_vla()
        .unwrap();
    let inputs = StepInputs {
        pixels: Tensor::rand(0f32, 1f32, (2, 2, 3, 32, 32), &dev).unwrap(),
        proprio: Tensor::rand(-1f32, 1f32, (2, 8), &dev).unwrap(),
        prompt_ids: Tensor::new(&[[5u32, 6, 7, 8], [0, 9, 10, 11]], &dev).unwrap(),
        prompt_lens: vec![4, 3],
    };
    let opts = ForwardOptions {
        tau: 0.1,
        pruning: Pruning::NONE,
        visual_hidden: false,
        visual_attention: false,
        omega_off: false,
    };
    let mut r_lora = Tensor::zeros((2, 56, 64), DType::F32, &dev).unwrap();
    let mut r_merged = r_lora.clone();
    for _ in 0..2 {
        let a = lora_model.forward(&inputs, &r_lora, &opts).unwrap();
        let b = merged.vla().forward(&inputs, &r_merged, &opts).unwrap();
        let d_act = max_diff(&a.actions, &b.actions);
        let d_omega = max_diff(a.omega.as_ref().unwrap(), b.omega.as_ref().unwrap());
        assert!(
            d_act < 1e-5 && d_omega < 1e-5,
            "actions {d_act}, omega {d_omega}"
        );
        r_lora = a.r.unwrap();
        r_merged = b.r.unwrap();
        assert!(max_diff(&r_lora, &r_merged) < 1e-5);
    }
    // OUT/final is that same merged checkpoint.
    assert_eq!(
        file_bytes(&out.join("final/model.safetensors")),
        file_bytes(&merged_dir.join("model.safetensors"))
    );
    assert!(merged_dir.join("dataset_statistics.json").is_file());
}

#[test]
fn config_errors_name_the_file_and_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("bad.toml");
    for (text, key) in [
        (
            "steps = 1\nbatch_size = 1\nlerning_rate = 1e-3\n[model]\npreset = \"tiny\"\n",
            "lerning_rate",
        ),
        (
            "steps = 1\nbatch_size = 1\n[model]\npreset = \"tiny\"\n[lora]\nrnk = 4\n",
            "rnk",
        ),
        (
            "steps = 1\nbatch_size = 1\n[model]\npreset = \"tiny\"\n[data.features]\ncamera = []\n",
            "camera",
        ),
    ] {
        std::fs::write(&path, text).unwrap();
        let err = TrainConfig::load(&path).unwrap_err().to_string();
        eprintln!("{err}");
        assert!(err.contains("bad.toml") && err.contains(key), "{err}");
    }
    std::fs::write(
        &path,
        "steps = 0\nbatch_size = 1\n[model]\npreset = \"tiny\"\n",
    )
    .unwrap();
    let err = TrainConfig::load(&path).unwrap_err().to_string();
    eprintln!("{err}");
    assert!(err.contains("bad.toml") && err.contains("steps"), "{err}");
    // The example configs parse, and a config survives its own TOML round trip (the
    // copy a run writes next to its outputs).
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/train");
    for entry in std::fs::read_dir(configs).unwrap() {
        let p = entry.unwrap().path();
        let cfg = TrainConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            TrainConfig::from_toml(&cfg.to_toml(), "round trip").unwrap(),
            cfg
        );
    }
}

#[test]
fn dataset_errors_name_the_file_and_mismatches_name_both_sides() {
    common::single_threaded();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tiny_config(1, 1);
    let out = tmp.path().join("out");
    let err = train(
        &cfg,
        &tmp.path().join("nowhere"),
        &out,
        &TrainOptions::default(),
    )
    .unwrap_err()
    .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("nowhere") && err.contains("info.json"),
        "{err}"
    );

    let ds_dir = sim_dataset(&tmp.path().join("ds"), 1, 33, 32);
    std::fs::remove_file(ds_dir.join("meta/tasks.parquet")).unwrap();
    let err = train(&cfg, &ds_dir, &out, &TrainOptions::default())
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(err.contains("tasks.parquet"), "{err}");

    // An image size that is not a multiple of the patch size.
    let big = sim_dataset(&tmp.path().join("big"), 1, 33, 64);
    let mut odd = cfg.clone();
    odd.model.image_size = Some(60);
    let err = train(&odd, &big, &out, &TrainOptions::default())
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("model.image_size") && err.contains("60"),
        "{err}"
    );

    // Episodes too short for a window of T = 4.
    let short = sim_dataset(&tmp.path().join("short"), 1, 20, 32);
    let err = train(&cfg, &short, &out, &TrainOptions::default())
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(err.contains("25 frames"), "{err}");
}

#[test]
fn frames_of_any_size_train_a_model_of_any_image_size() {
    // 64 px frames train the 32 px tiny preset (resized in the data pipeline) and, with
    // `model.image_size = 64`, the same preset at 64 px.
    common::single_threaded();
    let tmp = tempfile::tempdir().unwrap();
    let big = sim_dataset(&tmp.path().join("big"), 2, 33, 64);
    for (size, name) in [(None, "at32"), (Some(64), "at64")] {
        let mut cfg = tiny_config(2, 1);
        cfg.model.image_size = size;
        let out = tmp.path().join(name);
        let summary = train(&cfg, &big, &out, &quiet()).unwrap();
        assert!(summary.final_loss.is_finite());
        let model = VlaModel::load(&out.join(FINAL_DIR), &Device::Cpu).unwrap();
        assert_eq!(model.config().image_size, size.unwrap_or(32));
    }
}

#[test]
fn broken_or_interrupted_checkpoints_never_load_wrong() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 1, 33, 32));
    let out = tmp.path().join("out");
    let mut cfg = tiny_config(4, 2);
    cfg.checkpoint_every = 2;
    let stop = TrainOptions {
        stop_at: Some(2),
        ..quiet()
    };
    train_dataset(&cfg, &ds, &out, &stop, None).unwrap();

    // A fresh (non-resume) run refuses to overwrite the checkpoints.
    let err = train_dataset(&cfg, &ds, &out, &quiet(), None)
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(err.contains("already holds checkpoints"), "{err}");

    // A changed setting is named.
    let mut other = cfg.clone();
    other.lr = 1e-3;
    let resume = TrainOptions {
        resume: true,
        ..quiet()
    };
    let err = train_dataset(&other, &ds, &out, &resume, None)
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(err.contains("changed: lr"), "{err}");

    // A killed writer's hidden leftover (as avavla_fs::write_dir names them) is ignored
    // and removed; the run resumes from step 2.
    let leftover = out.join("checkpoints/.step-000004.partial-4242");
    std::fs::create_dir_all(&leftover).unwrap();
    std::fs::write(leftover.join("model.safetensors"), b"truncated").unwrap();
    let mut run_copy = tmp.path().join("copy");
    copy_dir(&out, &run_copy);
    let done = train_dataset(&cfg, &ds, &out, &resume, None).unwrap();
    assert_eq!((done.steps, done.steps_run), (4, 2));
    assert!(!leftover.exists());

    // A corrupted weights file in the newest checkpoint is an error naming the file.
    run_copy = run_copy.join("checkpoints/step-000002/model.safetensors");
    let bytes = std::fs::read(&run_copy).unwrap();
    std::fs::write(&run_copy, &bytes[..bytes.len() / 2]).unwrap();
    let copy_out = tmp.path().join("copy");
    let err = train_dataset(&cfg, &ds, &copy_out, &resume, None)
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(err.contains("model.safetensors"), "{err}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// OFT+'s recipe: FiLM switched on for a run that starts from a checkpoint without it.
/// Its projections are freshly initialised, every other tensor is the checkpoint's.
#[test]
fn film_switched_on_over_an_init_checkpoint_starts_its_projections_fresh() {
    let tmp = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let model_cfg = VlaConfig::preset("tiny").unwrap();
    let tok = PromptTokenizer::word_level(avavla_sim::vocabulary()).unwrap();
    let (_, varmap) = init_model(&model_cfg, &tok, 11, &dev).unwrap();
    let init_dir = tmp.path().join("init");
    let saved = varmap_tensors(&varmap);
    save_checkpoint(&init_dir, &model_cfg, &saved, &tok).unwrap();
    let text = format!(
        "steps = 1\nbatch_size = 1\n[model]\ninit_checkpoint = \"{}\"\nfilm = true\n",
        init_dir.display()
    );
    let cfg = TrainConfig::from_toml(&text, "film test").unwrap();
    let (run_cfg, _, params) = initial_parameters(&cfg, &[], &dev).unwrap();
    assert!(run_cfg.film);
    let film: Vec<&String> = params
        .keys()
        .filter(|k| avavla_model::vit::is_film_parameter(k))
        .collect();
    assert!(!film.is_empty(), "no FiLM parameters in the run");
    for (name, t) in &params {
        match saved.get(name) {
            Some(s) => assert_eq!(max_diff(s, t), 0.0, "{name} differs from the checkpoint"),
            None => assert!(film.contains(&name), "{name} is neither loaded nor FiLM's"),
        }
    }
}

/// AVA-VLA's recipe from a published OFT run: `init_checkpoint` is an OpenVLA-OFT
/// directory as its fine-tuning script writes it (the model crate's reference fixture),
/// AVA switched on. Every tensor the model uses is the checkpoint's, the AVA additions
/// start fresh, and the run keeps OFT's prompt convention.
#[test]
fn an_openvla_oft_directory_starts_an_ava_run() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../avavla-model/tests/fixtures/oft-tiny");
    let dev = Device::Cpu;
    let text = format!(
        "steps = 1\nbatch_size = 1\n[model]\ninit_checkpoint = \"{}\"\nuse_ava = true\nstate_init = true\n",
        dir.display()
    );
    let cfg = TrainConfig::from_toml(&text, "oft init test").unwrap();
    let (run_cfg, tok, params) = initial_parameters(&cfg, &[], &dev).unwrap();
    assert!(run_cfg.use_ava && run_cfg.state_init);
    assert_eq!(run_cfg.processor.prompt_suffix_token, Some(29871));
    let ids = tok.encode_instruction("open the drawer").unwrap();
    assert_eq!(ids.last(), Some(&29871));
    let oft = avavla_model::hf::HfCheckpoint::open(&dir, &Default::default())
        .unwrap()
        .tensors(&dev)
        .unwrap();
    for (name, t) in &params {
        match oft.get(name) {
            Some(s) => assert_eq!(max_diff(s, t), 0.0, "{name} differs from the checkpoint"),
            None => assert!(
                avavla_model::vla::is_ava_addition(name),
                "{name} is neither the checkpoint's nor AVA's"
            ),
        }
    }
    assert!(params.keys().any(|k| avavla_model::vla::is_ava_addition(k)));
}

/// `init_checkpoint_step` picks the OFT directory's `.pt` components of that step (the
/// fixture saved steps 50 and 100, with different action heads); an unknown step and a
/// step for avavla's own layout are refused, naming what is wrong.
#[test]
fn init_checkpoint_step_picks_the_oft_components_of_that_step() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../avavla-model/tests/fixtures/oft-tiny");
    let dev = Device::Cpu;
    let config = |step: &str, dir: &Path| {
        let text = format!(
            "steps = 1\nbatch_size = 1\n[model]\ninit_checkpoint = \"{}\"\n{step}",
            dir.display()
        );
        TrainConfig::from_toml(&text, "step test").unwrap()
    };
    let head = "action_head.model.fc2.weight";
    let at = |step: u64| {
        let opts = avavla_model::hf::HfOptions {
            step: Some(step),
            ..Default::default()
        };
        avavla_model::hf::HfCheckpoint::open(&dir, &opts)
            .unwrap()
            .tensors(&dev)
            .unwrap()[head]
            .clone()
    };
    let (early, late) = (at(50), at(100));
    assert!(max_diff(&early, &late) > 0.0, "the fixture's steps differ");
    let (_, _, params) =
        initial_parameters(&config("init_checkpoint_step = 50", &dir), &[], &dev).unwrap();
    assert_eq!(max_diff(&params[head], &early), 0.0);
    let (_, _, params) = initial_parameters(&config("", &dir), &[], &dev).unwrap();
    assert_eq!(
        max_diff(&params[head], &late),
        0.0,
        "the newest step by default"
    );

    let e = initial_parameters(&config("init_checkpoint_step = 77", &dir), &[], &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("77") && e.contains("50") && e.contains("100"),
        "{e}"
    );

    let tmp = tempfile::tempdir().unwrap();
    let ours = tmp.path().join("ours");
    let cfg = tiny_config(1, 1);
    let (model_cfg, tok, params) = initial_parameters(&cfg, &[], &dev).unwrap();
    save_checkpoint(&ours, &model_cfg, &params, &tok).unwrap();
    let e = initial_parameters(&config("init_checkpoint_step = 50", &ours), &[], &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("init_checkpoint_step = 50") && e.contains("OpenVLA-OFT"),
        "{e}"
    );

    let e = TrainConfig::from_toml(
        "steps = 1\nbatch_size = 1\n[model]\npreset = \"tiny\"\ninit_checkpoint_step = 5\n",
        "step test",
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("init_checkpoint_step needs an init_checkpoint"),
        "{e}"
    );
}

/// On the simulator's own frames the grounding targets mark the named objects: every
/// first frame shows the instruction's first colour (the scene starts with every object
/// in view of the third-person camera), a second channel is live exactly for the
/// instructions naming two colours (pick and place), and the loss is a finite positive
/// number (ln 2 from the zero-initialised head) whose gradient reaches the head.
#[test]
fn grounding_targets_mark_the_named_colour_in_sim_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 3, 9, 32));
    let dev = Device::Cpu;
    let common::TinyParts {
        cfg,
        model: model_cfg,
        tokenizer: tok,
        params,
        stats,
    } = tiny_parts(&ds, 3);
    let g = colour_grounding();
    let prepared =
        PreparedData::new(&ds, &model_cfg, &tok, stats, Some(&g), &cfg.data, &dev).unwrap();
    let mut batcher = prepared.batcher(1, &stride(usize::MAX, true), 0).unwrap();
    let refs = batcher.micro_batch(0, 3);
    let batch = batcher.load(0, &refs).unwrap();
    let step = &batch.steps[0];
    let targets = step.grounding.as_ref().unwrap();
    let labels = targets.labels.to_vec3::<f32>().unwrap();
    let mask = targets.mask.to_vec3::<f32>().unwrap();
    assert_eq!(labels[0].len(), model_cfg.visual_tokens());
    for (i, r) in refs.iter().enumerate() {
        let task = &ds.tasks[ds.episodes[r.episode].task_indices[0]];
        let colours = task
            .split(' ')
            .filter(|w| g.colours.contains_key(*w))
            .count();
        assert_eq!(
            mask[i][0],
            [1.0, if colours == 2 { 1.0 } else { 0.0 }],
            "{task}"
        );
        let named: f32 = labels[i].iter().map(|l| l[0]).sum();
        assert!(named > 0.05, "{task}: {named}");
        assert!(labels[i]
            .iter()
            .flatten()
            .all(|&v| (0.0..=1.0).contains(&v)));
    }
    let store = ParamStore::new(model_cfg, tok, params, &cfg.lora, None, 0, &dev).unwrap();
    let vla = store.build_vla().unwrap();
    let head = grounding::GroundingHead::zeros(store.config().llm.hidden, &dev).unwrap();
    let opts = LossOptions {
        tau: 1.0,
        detach_after: 0,
        lambda_omega: 1.0,
        omega_target: 0.6,
        grounding_weight: 1.0,
        omega_follow: 0.0,
        pruning: Pruning::NONE,
        omega_off: false,
    };
    let fwd = ForwardOptions {
        tau: 1.0,
        pruning: Pruning::NONE,
        visual_hidden: true,
        visual_attention: false,
        omega_off: false,
    };
    let state = Tensor::zeros(
        (3, store.config().action_tokens(), store.config().llm.hidden),
        DType::F32,
        &dev,
    )
    .unwrap();
    let out = vla.forward(&step.inputs, &state, &fwd).unwrap();
    let loss = step_loss(&out, step, &opts, Some(&head)).unwrap();
    // Without the visual tokens' outputs the loss cannot run, and says so.
    let no_hidden = ForwardOptions {
        visual_hidden: false,
        visual_attention: false,
        ..fwd
    };
    let without = vla.forward(&step.inputs, &state, &no_hidden).unwrap();
    let err = step_loss(&without, step, &opts, Some(&head)).unwrap_err();
    assert!(err.to_string().contains("visual_hidden"), "{err}");
    let l = loss.grounding.as_ref().unwrap().to_scalar::<f32>().unwrap();
    // A zero head predicts 0.5 everywhere: the BCE is ln 2 whatever the targets.
    assert!((l - std::f32::consts::LN_2).abs() < 1e-5, "{l}");
    let grads = loss.grounding.unwrap().backward().unwrap();
    let w = &head.vars()["grounding_head.weight"];
    assert!(grads.get(w.as_tensor()).is_some());
}

/// The lerobot-written AV1 dataset of avavla-data's fixtures (64x48 frames, episodes of 5
/// to 7 frames).
fn lerobot_video_fixture() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../avavla-data/tests/fixtures/lerobot_v30_av1")
}

#[test]
fn a_lerobot_video_dataset_trains_and_a_broken_one_does_not_start() {
    // Frames decoded from AV1, resized from 64x48 to the tiny preset's 32 px; windows past
    // the episodes' ends are masked (the episodes are shorter than T = 4 chunks).
    common::single_threaded();
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config(2, 2);
    cfg.data.allow_partial = true;
    cfg.data.start_stride = 1;
    let summary = train(
        &cfg,
        &lerobot_video_fixture(),
        &tmp.path().join("ok"),
        &quiet(),
    )
    .unwrap();
    assert!(summary.final_loss.is_finite());

    // The same dataset with its wrist video cut short: refused before the first step,
    // naming the file, the episode and the frame; no checkpoint is written.
    let broken = tmp.path().join("broken");
    copy_dir(&lerobot_video_fixture(), &broken);
    let video = broken.join("videos/observation.images.wrist_image/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&video).unwrap();
    std::fs::write(&video, &bytes[..bytes.len() * 9 / 10]).unwrap();
    let out = tmp.path().join("out");
    let err = train(&cfg, &broken, &out, &quiet())
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("file-000.mp4") && err.contains("episode 2 frame"),
        "{err}"
    );
    assert!(!out.join(FINAL_DIR).exists());
}

/// The pixels of every step of micro-batch `index` (4 windows of T = 4) of a
/// `PreparedData` built with `data` over `ds`.
fn batch_pixels(ds: &avavla_data::Dataset, data: &DataConfig, index: u64) -> Vec<Vec<f32>> {
    let cfg = tiny_config(1, 4);
    let (model_cfg, tok, _) = initial_parameters(&cfg, &ds.tasks, &Device::Cpu).unwrap();
    let stats = DatasetStatistics::from_dataset(ds, "ds", None).unwrap();
    let prepared = PreparedData::new(
        ds,
        &model_cfg,
        &tok,
        stats.get("ds").unwrap().clone(),
        None,
        data,
        &Device::Cpu,
    )
    .unwrap();
    let mut batcher = prepared.batcher(4, data, 0).unwrap();
    let refs = batcher.micro_batch(index, 4);
    let batch = batcher.load(index, &refs).unwrap();
    assert_eq!(prepared.frame_stats().streaming, data.frame_cache_mb == 0);
    batch
        .steps
        .iter()
        .map(|s| s.inputs.pixels.flatten_all().unwrap().to_vec1().unwrap())
        .collect()
}

#[test]
fn streamed_frames_equal_frames_decoded_up_front() {
    // A cache of 0 MB streams every frame (decoded on demand, nothing kept); the batches
    // must not change.
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 3, 33, 48));
    let resident = stride(1, false);
    let streamed = DataConfig {
        frame_cache_mb: 0,
        decode_workers: 1,
        ..resident.clone()
    };
    for index in [0, 5] {
        assert_eq!(
            batch_pixels(&ds, &resident, index),
            batch_pixels(&ds, &streamed, index)
        );
    }
}

#[test]
fn frame_store_streams_within_its_budget_and_prefetches() {
    use avavla_train::frames::FrameStore;
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 33, 32));
    let per_frame = 2 * 3 * 32 * 32;
    let everything = FrameStore::new(&ds, 32, usize::MAX, 0).unwrap();
    let budget = 10 * per_frame;
    let store = FrameStore::new(&ds, 32, budget, 2).unwrap();
    assert!(store.stats().streaming && !everything.stats().streaming);
    store.prefetch(0, 1, vec![0, 8, 16]);
    for (e, frames) in [
        (1, vec![0, 8, 16]),
        (0, (0..33).collect()),
        (1, vec![32, 0]),
    ] {
        let got = store.get(e, &frames).unwrap();
        assert_eq!(got, everything.get(e, &frames).unwrap(), "episode {e}");
    }
    let stats = store.stats();
    assert_eq!(stats.served, 3 + 33 + 2);
    // The cache never held more than its budget plus the frames of one request.
    assert!(stats.peak_bytes <= budget + 33 * per_frame, "{stats:?}");
    assert!(stats.decoded >= 33 + 3, "{stats:?}");
}

/// Waits (at most 20 s) until `store` has decoded `n` frames; the workers run on their own.
fn wait_for_decoded(store: &avavla_train::frames::FrameStore, n: u64) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while store.stats().decoded < n {
        assert!(std::time::Instant::now() < deadline, "{:?}", store.stats());
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

#[test]
fn an_av1_dataset_streams_the_frames_it_decodes_up_front_prefetched_ahead() {
    // The lerobot-written AV1 fixture (2 cameras, episodes of 7, 5 and 7 frames), streamed
    // through a cache of 4 frames by one worker, against every frame decoded up front.
    use avavla_train::frames::FrameStore;
    let ds = open(&lerobot_video_fixture());
    let per_frame = 2 * 3 * 32 * 32;
    let everything = FrameStore::new(&ds, 32, usize::MAX, 0).unwrap();
    let store = FrameStore::new(&ds, 32, 4 * per_frame, 1).unwrap();
    assert!(store.stats().streaming && !everything.stats().streaming);

    // Micro-batch 1's window, prefetched while the trainer is at micro-batch 0: the worker
    // decodes it before the step asks, so the step misses nothing.
    store.now_at(0);
    store.prefetch(1, 2, vec![1, 3, 5]);
    wait_for_decoded(&store, 3);
    store.now_at(1);
    let got = store.get(2, &[1, 3, 5]).unwrap();
    assert_eq!(got, everything.get(2, &[1, 3, 5]).unwrap());
    assert_eq!(store.stats().misses, 0, "{:?}", store.stats());

    // A job for micro-batch 0, which the trainer has passed, is dropped unread: the job
    // queued behind it (micro-batch 2) is decoded, the stale one never is, and asking for
    // its frames is a miss for each.
    store.prefetch(0, 0, vec![0, 2]);
    store.prefetch(2, 1, vec![4]);
    wait_for_decoded(&store, 4);
    assert_eq!(store.stats().decoded, 4, "{:?}", store.stats());
    store.now_at(2);
    assert_eq!(
        store.get(1, &[4]).unwrap(),
        everything.get(1, &[4]).unwrap()
    );
    assert_eq!(store.stats().misses, 0);
    let stale = store.get(0, &[0, 2]).unwrap();
    assert_eq!(stale, everything.get(0, &[0, 2]).unwrap());
    assert_eq!(store.stats().misses, 2, "{:?}", store.stats());

    // Every frame of every episode, streamed, equals the frame decoded up front.
    for (e, ep) in ds.episodes.iter().enumerate() {
        let all: Vec<usize> = (0..ep.len()).collect();
        assert_eq!(
            store.get(e, &all).unwrap(),
            everything.get(e, &all).unwrap()
        );
    }
    let stats = store.stats();
    assert!(
        stats.peak_bytes <= 4 * per_frame + 7 * per_frame,
        "{stats:?}"
    );
}

#[test]
fn random_crop_is_drawn_per_micro_batch_and_full_area_is_the_identity() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = open(&sim_dataset(&tmp.path().join("ds"), 2, 33, 32));
    let plain = stride(1, false);
    let crop = DataConfig {
        random_crop: true,
        ..plain.clone()
    };
    let whole = DataConfig {
        crop_area: 1.0,
        ..crop.clone()
    };
    assert_eq!(batch_pixels(&ds, &whole, 3), batch_pixels(&ds, &plain, 3));
    let (a, b) = (batch_pixels(&ds, &crop, 3), batch_pixels(&ds, &crop, 3));
    assert_eq!(a, b, "the same micro-batch gets the same crops (resume)");
    assert_ne!(a, batch_pixels(&ds, &plain, 3));
    // A 90 % crop of the 32 px frame is a 30 px square: resized back, the values stay
    // pixel values in [0, 1].
    assert!(a.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn a_model_trained_with_random_crops_is_run_center_cropped() {
    // OFT's convention: random crops in training, the centred crop of the same area at
    // inference. The run records the area in the model config; the loaded model applies it.
    common::single_threaded();
    let tmp = tempfile::tempdir().unwrap();
    let ds_dir = sim_dataset(&tmp.path().join("ds"), 1, 33, 32);
    let mut cfg = tiny_config(1, 1);
    cfg.data.random_crop = true;
    train(&cfg, &ds_dir, &tmp.path().join("out"), &quiet()).unwrap();
    let model = VlaModel::load(&tmp.path().join("out").join(FINAL_DIR), &Device::Cpu).unwrap();
    assert_eq!(model.config().processor.center_crop_area, Some(0.9));
    let ds = open(&ds_dir);
    let frames = ds.episodes[0].images_at(5).unwrap();
    let obs = avavla_model::Observation {
        images: frames.to_vec(),
        proprio: vec![0.0; model.config().proprio_dim],
        instruction: ds.tasks[0].clone(),
    };
    let pixels: Vec<f32> = model
        .inputs(&[obs])
        .unwrap()
        .pixels
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let mut want = Vec::new();
    for f in frames {
        let c = f.center_cropped(0.9).unwrap();
        for ch in 0..3 {
            want.extend(c.data[ch..].iter().step_by(3).map(|&p| p as f32 / 255.0));
        }
    }
    assert_eq!(pixels, want);
}

#[test]
fn a_video_cut_short_stops_a_streamed_run_before_it_starts() {
    // Streamed, frames are decoded only when the steps reach them: the store reads every
    // file's packets first, so a truncated MP4 is named before training begins.
    use avavla_train::frames::FrameStore;
    let tmp = tempfile::tempdir().unwrap();
    let broken = tmp.path().join("broken");
    copy_dir(&lerobot_video_fixture(), &broken);
    let video = broken.join("videos/observation.images.wrist_image/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&video).unwrap();
    std::fs::write(&video, &bytes[..bytes.len() * 9 / 10]).unwrap();
    let ds = open(&broken);
    let err = FrameStore::new(&ds, 32, 0, 1).err().unwrap().to_string();
    eprintln!("{err}");
    assert!(
        err.contains("file-000.mp4")
            && err.contains("episode 2 frame 6")
            && err.contains("cut short"),
        "{err}"
    );
    assert!(FrameStore::new(&open(&lerobot_video_fixture()), 32, 0, 1).is_ok());
}

/// Purpose: `model.proprio_dim` and `model.action_dim` fit a preset to a robot whose state
/// and action have other widths (here 4 and 4, as Meta-World's): training runs on such a
/// dataset, the saved model has those widths and steps with them; 0 is refused by name.
#[test]
fn a_preset_trains_on_state_and_action_of_other_widths() {
    use avavla_data::lerobot::writer::{CameraSpec, FrameRecord, LeRobotWriter};
    use rand::{Rng, SeedableRng};
    let tmp = tempfile::tempdir().unwrap();
    let cams: Vec<CameraSpec> = ["image", "wrist_image"]
        .iter()
        .map(|c| CameraSpec {
            key: format!("observation.images.{c}"),
            height: 32,
            width: 32,
        })
        .collect();
    let data = tmp.path().join("ds");
    let mut w = LeRobotWriter::create(&data, 10.0, &cams, 4, 4).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    for _ in 0..2 {
        let frames: Vec<FrameRecord> = (0..25)
            .map(|_| FrameRecord {
                images: (0..2)
                    .map(|_| (0..32 * 32 * 3).map(|_| rng.random::<u8>()).collect())
                    .collect(),
                state: (0..4).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                action: (0..4).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
            })
            .collect();
        w.add_episode("press the button", &frames).unwrap();
    }
    w.finish().unwrap();
    let mut cfg = tiny_config(2, 2);
    (cfg.model.proprio_dim, cfg.model.action_dim) = (Some(4), Some(4));
    let summary =
        train_dataset(&cfg, &open(&data), &tmp.path().join("out"), &quiet(), None).unwrap();
    let model = std::sync::Arc::new(
        VlaModel::load(summary.final_dir.as_ref().unwrap(), &Device::Cpu).unwrap(),
    );
    assert_eq!(
        (model.config().proprio_dim, model.config().action_dim),
        (4, 4)
    );
    let obs = avavla_model::bench::random_observation(model.config(), 1);
    assert_eq!(obs.proprio.len(), 4);
    let out = avavla_model::Policy::new(model).step(&obs).unwrap();
    assert!(out.actions.iter().all(|a| a.len() == 4));

    cfg.model.action_dim = Some(0);
    let err = train_dataset(&cfg, &open(&data), &tmp.path().join("bad"), &quiet(), None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.action_dim") && err.contains("> 0"),
        "{err}"
    );
}
