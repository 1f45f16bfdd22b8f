//! Numerics and behaviour of the model against naive references on random inputs.

mod common;

use std::collections::BTreeMap;
use std::sync::Arc;

use avavla_model::ava::{sincos_2d, SinCos};
use avavla_model::checkpoint::{
    init_model, parameter_shapes, save_checkpoint, special_tokens, varmap_tensors,
};
use avavla_model::config::AvaConfig;
use avavla_model::vla::{
    attention_bias, kept_count, ForwardOptions, PruneRule, Pruning, SequenceLayout, StepInputs,
    Vla, AVA_PREFIX, STATE_MLP_PREFIX,
};
use avavla_model::{
    ops, EpisodeState, ModelError, Policy, PromptTokenizer, StepOptions, VlaConfig, VlaModel,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::*;
use rand::{Rng, SeedableRng};

/// Tolerance for comparing f32 attention outputs with the f64 loop reference.
const ATTN_TOL: f32 = 1e-5;

/// The paper's formula as a plain loop:
/// A_ij = exp(C_ij) U_ij / sum_l exp(C_il) U_il with U_ii = 1, U_ij = omega_j for visual
/// j != i, 1 otherwise; masked keys take no weight. Returns A V for one head.
fn naive_modulated_attention(
    q: &[Vec<f64>],
    k: &[Vec<f64>],
    v: &[Vec<f64>],
    weight_of: impl Fn(usize) -> Option<f64>,
    masked: impl Fn(usize) -> bool,
) -> Vec<Vec<f64>> {
    let l = q.len();
    let scale = 1.0 / (q[0].len() as f64).sqrt();
    (0..l)
        .map(|i| {
            let c: Vec<f64> = (0..l)
                .map(|j| q[i].iter().zip(&k[j]).map(|(a, b)| a * b).sum::<f64>() * scale)
                .collect();
            let u: Vec<f64> = (0..l)
                .map(|j| {
                    if masked(j) {
                        0.0
                    } else if i == j {
                        1.0
                    } else {
                        weight_of(j).unwrap_or(1.0)
                    }
                })
                .collect();
            let cmax = c.iter().cloned().fold(f64::MIN, f64::max);
            let num: Vec<f64> = (0..l).map(|j| (c[j] - cmax).exp() * u[j]).collect();
            let den: f64 = num.iter().sum();
            (0..v[0].len())
                .map(|d| (0..l).map(|j| num[j] / den * v[j][d]).sum())
                .collect()
        })
        .collect()
}

fn random_matrix(rng: &mut impl Rng, rows: usize, cols: usize) -> Vec<Vec<f64>> {
    (0..rows)
        .map(|_| (0..cols).map(|_| rng.random_range(-2.0..2.0)).collect())
        .collect()
}

fn to_tensor(m: &[Vec<f64>]) -> Tensor {
    let rows = m.len();
    let cols = m[0].len();
    let flat: Vec<f32> = m.iter().flatten().map(|&x| x as f32).collect();
    Tensor::from_vec(flat, (1, 1, rows, cols), &Device::Cpu).unwrap()
}

/// The (rows, cols) matrix of a (1, 1, rows, cols) tensor, the inverse of [`to_tensor`].
fn first_head(t: &Tensor) -> Vec<Vec<f32>> {
    t.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2().unwrap()
}

/// The layout of a sequence of `l` tokens with `keep` visual tokens and `ls` prompt slots:
/// [BOS][keep visual][proprio][ls prompt][placeholders][EOS].
fn layout(keep: usize, ls: usize, l: usize) -> SequenceLayout {
    let layout = SequenceLayout::new(keep, ls, l - keep - ls - 3);
    assert_eq!(layout.seq_len(), l);
    layout
}

/// Purpose: the layout's ranges are the sequence the model assembles, written out by hand
/// for 3 visual tokens, 4 prompt slots and 2 placeholders: BOS 0, visual 1-3, proprio 4,
/// prompt 5-8 (a 1-token prompt is padded at 5-7), placeholders 9-10, EOS 11, and the
/// action head reads rows 8-9.
#[test]
fn sequence_layout_ranges() {
    let l = layout(3, 4, 12);
    assert_eq!(l.visual(), 1..4);
    assert_eq!(l.proprio(), 4);
    assert_eq!(l.prompt(), 5..9);
    assert_eq!(l.padding(1), 5..8);
    assert_eq!(l.padding(4), 5..5);
    assert_eq!(l.placeholders(), 9..11);
    assert_eq!(l.eos(), 11);
    assert_eq!(l.action_rows(), 8..10);
}

/// Layout used below: [BOS][keep visual][proprio][ls prompt][rest]; prompt of `n` real
/// tokens left-padded to `ls`.
fn check_modulated_attention(keep: usize, ls: usize, n: usize, rest: usize, seed: u64) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let l = 1 + keep + 1 + ls + rest;
    let hd = 8;
    let (q, k, v) = (
        random_matrix(&mut rng, l, hd),
        random_matrix(&mut rng, l, hd),
        random_matrix(&mut rng, l, hd),
    );
    let omega: Vec<f64> = (0..keep).map(|_| rng.random_range(0.1..1.9)).collect();
    let omega_t = Tensor::from_vec(
        omega.iter().map(|&x| x as f32).collect::<Vec<_>>(),
        (1, keep),
        &Device::Cpu,
    )
    .unwrap();
    let bias = attention_bias(Some(&omega_t), &[n], &layout(keep, ls, l), &Device::Cpu)
        .unwrap()
        .unwrap();
    let got = first_head(
        &ops::attention(&to_tensor(&q), &to_tensor(&k), &to_tensor(&v), Some(&bias)).unwrap(),
    );
    let pad = 2 + keep..2 + keep + (ls - n);
    let want = naive_modulated_attention(
        &q,
        &k,
        &v,
        |j| (1..1 + keep).contains(&j).then(|| omega[j - 1]),
        |j| pad.contains(&j),
    );
    for i in 0..l {
        if pad.contains(&i) {
            continue; // padded queries are never read
        }
        for d in 0..hd {
            let diff = (got[i][d] as f64 - want[i][d]).abs() as f32;
            assert!(
                diff < ATTN_TOL,
                "row {i} dim {d}: {} vs {}",
                got[i][d],
                want[i][d]
            );
        }
    }
}

#[test]
fn modulated_attention_matches_the_paper_formula_loop() {
    for seed in 0..5 {
        check_modulated_attention(12, 5, 5, 9, seed);
    }
}

#[test]
fn modulated_attention_with_padding_matches_the_loop() {
    for seed in 0..5 {
        check_modulated_attention(10, 7, 3, 6, 100 + seed);
    }
}

#[test]
fn diagonal_rule_matters() {
    // The diagonal exception changes the result: a bias without it (U_ii = omega_i) gives
    // different rows for visual queries. Guards against an implementation that drops it.
    let keep = 6;
    let l = 1 + keep + 1 + 3 + 2;
    let omega = Tensor::from_vec(
        vec![0.1f32, 1.9, 0.5, 1.2, 0.3, 1.7],
        (1, keep),
        &Device::Cpu,
    )
    .unwrap();
    let bias = attention_bias(Some(&omega), &[3], &layout(keep, 3, l), &Device::Cpu)
        .unwrap()
        .unwrap();
    let bias = first_head(&bias);
    for (i, row) in bias.iter().enumerate() {
        assert_eq!(row[i], 0.0, "diagonal of row {i} must stay unmodulated");
    }
    assert!((bias[0][1] - 0.1f32.ln()).abs() < 1e-6);
    assert!((bias[2][1] - 0.1f32.ln()).abs() < 1e-6);
}

#[test]
fn omega_one_everywhere_is_plain_attention() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (keep, ls) = (16, 4);
    let l = 1 + keep + 1 + ls + 5;
    let q = to_tensor(&random_matrix(&mut rng, l, 16));
    let k = to_tensor(&random_matrix(&mut rng, l, 16));
    let v = to_tensor(&random_matrix(&mut rng, l, 16));
    let ones = Tensor::ones((1, keep), candle_core::DType::F32, &Device::Cpu).unwrap();
    let bias = attention_bias(Some(&ones), &[ls], &layout(keep, ls, l), &Device::Cpu)
        .unwrap()
        .unwrap();
    let modulated = ops::attention(&q, &k, &v, Some(&bias)).unwrap();
    let plain = ops::attention(&q, &k, &v, None).unwrap();
    let diff = (modulated - plain)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-6, "max diff {diff}");
}

#[test]
fn omega_stays_in_the_score_range_and_sinks_are_clamped() {
    // LIBERO scores (1.9, 0.1, 0) and CALVIN scores (1, -1, 1).
    for (s_pos, s_neg, bias) in [(1.9, 0.1, 0.0), (1.0, -1.0, 1.0)] {
        let mut cfg = tiny_config(true, true);
        cfg.ava.s_pos = s_pos;
        cfg.ava.s_neg = s_neg;
        cfg.ava.bias = bias;
        cfg.ava.tau = 0.05;
        let model = build(&cfg, 3);
        let (lo, hi) = cfg.ava.omega_range();
        let mut policy = Policy::new(model);
        for step in 0..3 {
            let out = policy
                .step(&observation(&cfg, step, "put the red block in the bowl"))
                .unwrap();
            let omega: Vec<f32> = out
                .omega
                .unwrap()
                .iter()
                .flat_map(|g| g.values.clone())
                .collect();
            assert_eq!(omega.len(), cfg.visual_tokens());
            for (i, &w) in omega.iter().enumerate() {
                assert!(
                    w >= lo as f32 - 1e-6 && w <= hi as f32 + 1e-6,
                    "omega[{i}] = {w} outside [{lo}, {hi}]"
                );
                if cfg.ava.sink_tokens.contains(&i) {
                    assert!(w >= 1.0 - 1e-6, "sink token {i} has omega {w} < 1");
                }
            }
        }
    }
}

#[test]
fn prune_ratio_zero_changes_nothing_and_pruning_keeps_the_top_k() {
    let cfg = tiny_config(true, true);
    let model = build(&cfg, 11);
    let obs = observation(&cfg, 1, "press the green button");
    let mut state = vec![EpisodeState::default()];
    let full = model
        .step_batch(
            std::slice::from_ref(&obs),
            &mut state,
            &StepOptions::default(),
        )
        .unwrap();

    let inputs = model.inputs(std::slice::from_ref(&obs)).unwrap();
    let zero = Tensor::zeros(
        (1, cfg.action_tokens(), cfg.llm.hidden),
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let run = |ratio: f64| {
        model
            .vla()
            .forward(
                &inputs,
                &zero,
                &ForwardOptions {
                    tau: cfg.ava.tau,
                    pruning: Pruning::new(ratio, PruneRule::Avavla).unwrap(),
                    visual_hidden: false,
                    visual_attention: false,
                    omega_off: false,
                },
            )
            .unwrap()
    };
    let base = run(0.0);
    assert_eq!(
        base.kept_tokens[0],
        (0..cfg.visual_tokens()).collect::<Vec<_>>()
    );
    assert_eq!(base.actions.to_vec3::<f32>().unwrap()[0], full[0].actions);

    let omega = base
        .omega
        .as_ref()
        .unwrap()
        .to_vec2::<f32>()
        .unwrap()
        .remove(0);
    for ratio in [0.5, 0.7, 0.9] {
        let pruned = run(ratio);
        let k = kept_count(cfg.visual_tokens(), ratio);
        let kept = &pruned.kept_tokens[0];
        assert_eq!(kept.len(), k);
        assert_eq!(pruned.seq_len, base.seq_len - (cfg.visual_tokens() - k));
        // Every kept token has omega >= every removed token.
        let min_kept = kept.iter().map(|&i| omega[i]).fold(f32::MAX, f32::min);
        let max_removed = (0..cfg.visual_tokens())
            .filter(|i| !kept.contains(i))
            .map(|i| omega[i])
            .fold(f32::MIN, f32::max);
        assert!(
            min_kept >= max_removed,
            "ratio {ratio}: kept min {min_kept} < removed max {max_removed}"
        );
        let actions = pruned.actions.to_vec3::<f32>().unwrap().remove(0);
        assert!(actions.iter().flatten().all(|a| a.is_finite()));
    }
}

#[test]
fn baseline_is_memoryless_and_the_recurrent_model_is_not() {
    let obs = observation(&tiny_config(false, false), 5, "open the drawer");
    // OFT baseline: identical actions on repeated observations.
    let model = build(&tiny_config(false, false), 1);
    let mut policy = Policy::new(model);
    let a = policy.step(&obs).unwrap();
    let b = policy.step(&obs).unwrap();
    assert_eq!(a.actions, b.actions);
    assert!(a.omega.is_none());

    for (ava, init) in [(true, true), (true, false), (false, true)] {
        let model = build(&tiny_config(ava, init), 1);
        let mut policy = Policy::new(model);
        let first = policy.step(&obs).unwrap();
        let second = policy.step(&obs).unwrap();
        assert_ne!(
            first.actions, second.actions,
            "ava={ava} state_init={init}: the recurrent state had no effect"
        );
        if ava {
            // The state reaches the scores directly (the step is deterministic, so any
            // difference comes from r^0 != r^-1).
            assert_ne!(
                first.omega, second.omega,
                "ava={ava} state_init={init}: omega ignored the state"
            );
        }
        policy.reset();
        let again = policy.step(&obs).unwrap();
        assert_eq!(
            first.actions, again.actions,
            "reset() must restore r^-1 = 0"
        );
    }
}

#[test]
fn batched_step_equals_per_episode_steps() {
    let cfg = tiny_config(true, true);
    let model = build(&cfg, 21);
    let instructions = [
        "put the red block in the blue bowl",
        "press the button",
        "open the drawer",
    ];
    let seqs: Vec<Vec<_>> = (0..3)
        .map(|e| {
            (0..3)
                .map(|t| observation(&cfg, 100 * e + t, instructions[e as usize]))
                .collect()
        })
        .collect();
    for ratio in [0.0, 0.5] {
        let opts = StepOptions {
            pruning: Pruning::new(ratio, PruneRule::Avavla).unwrap(),
            ..StepOptions::default()
        };
        let mut single: Vec<Vec<Vec<Vec<f32>>>> = Vec::new();
        for seq in &seqs {
            let mut p = Policy::new(model.clone());
            p.options = opts;
            single.push(seq.iter().map(|o| p.step(o).unwrap().actions).collect());
        }
        let mut states = vec![EpisodeState::default(); 3];
        for t in 0..3 {
            let batch: Vec<_> = seqs.iter().map(|s| s[t].clone()).collect();
            let out = model.step_batch(&batch, &mut states, &opts).unwrap();
            for e in 0..3 {
                let diff = max_abs_diff(&out[e].actions, &single[e][t]);
                assert!(
                    diff < 1e-4,
                    "ratio {ratio} episode {e} step {t}: batched differs by {diff}"
                );
            }
        }
    }
}

/// The tiny full model's initial weights (seed 9) in a VarMap, and an inference model of
/// them built the way `VlaModel::load` builds (weights packed where this CPU packs them).
/// An inference copy of the parameters a `VarMap` holds: plain tensors that autodiff
/// does not track, so the model runs the fused inference kernels.
fn frozen_model(cfg: &VlaConfig, varmap: &VarMap, tok: &PromptTokenizer) -> Vla {
    let tensors = varmap_tensors(varmap)
        .into_iter()
        .map(|(k, t)| (k, t.detach()))
        .collect();
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    Vla::new(vb, cfg, special_tokens(tok)).unwrap()
}

fn initialised_model() -> (VarMap, Arc<VlaModel>) {
    let (cfg, tok) = (tiny_config(true, true), tokenizer());
    let (_, varmap) = init_model(&cfg, &tok, 9, &Device::Cpu).unwrap();
    let vla = ops::with_packed_weights(|| frozen_model(&cfg, &varmap, &tok));
    (varmap, Arc::new(VlaModel::new(cfg, vla, tok, Device::Cpu)))
}

#[test]
fn checkpoint_round_trip_is_bit_exact() {
    let (varmap, original) = initialised_model();
    let (cfg, tok) = (original.config().clone(), original.tokenizer().clone());
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    let tensors = varmap_tensors(&varmap);
    save_checkpoint(&ckpt, &cfg, &tensors, &tok).unwrap();
    let loaded = VlaModel::load(&ckpt, &Device::Cpu).unwrap();
    assert_eq!(loaded.config(), &cfg);
    let reread =
        candle_core::safetensors::load(ckpt.join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(reread.len(), tensors.len());
    for (name, t) in &tensors {
        let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = reread[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} changed"
        );
    }
    let obs = observation(&cfg, 2, "pick the yellow cup");
    let mut p1 = Policy::new(original);
    let mut p2 = Policy::new(Arc::new(loaded));
    for _ in 0..2 {
        assert_eq!(p1.step(&obs).unwrap(), p2.step(&obs).unwrap());
    }
}

#[test]
fn a_random_model_has_the_initialised_weights_without_a_varmap() {
    // `VlaModel::random` draws each weight as the model asks for it, held by nothing but
    // the model; the values are `init_model`'s, the ViTs' sin-cos position tables among
    // them.
    let (varmap, from_varmap) = initialised_model();
    let cfg = from_varmap.config().clone();
    let obs = observation(&cfg, 2, "pick the yellow cup");
    let (mut p1, mut p2) = (Policy::new(from_varmap), Policy::new(build(&cfg, 9)));
    for _ in 0..2 {
        assert_eq!(p1.step(&obs).unwrap(), p2.step(&obs).unwrap());
    }
    let tensors = varmap_tensors(&varmap);
    let tables: Vec<_> = tensors
        .iter()
        .filter(|(name, _)| name.ends_with(".pos_embed"))
        .collect();
    assert_eq!(tables.len(), cfg.vision.len(), "one table per ViT branch");
    for (name, t) in tables {
        let (_, n, d) = t.dims3().unwrap();
        let grid = (n as f64).sqrt() as usize;
        let table = sincos_2d(grid, 1, d, SinCos::Halves, &Device::Cpu).unwrap();
        let diff = max_tensor_diff(&t.squeeze(0).unwrap(), &table);
        assert_eq!(diff, 0.0, "{name} is not the sin-cos table");
    }
}

#[test]
fn loading_names_every_bad_tensor() {
    let cfg = tiny_config(true, true);
    let tok = tokenizer();
    let (_, varmap) = init_model(&cfg, &tok, 9, &Device::Cpu).unwrap();
    let mut tensors = varmap_tensors(&varmap);
    tensors.remove("projector.fc1.weight");
    tensors.insert(
        "projector.fc2.bias".into(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    tensors.insert(
        "something.else".into(),
        Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("bad");
    save_checkpoint(&ckpt, &cfg, &tensors, &tok).unwrap();
    let err = VlaModel::load(&ckpt, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("missing tensor projector.fc1.weight"), "{err}");
    assert!(
        err.contains("tensor projector.fc2.bias: expected shape [64], found [3]"),
        "{err}"
    );
    assert!(err.contains("unexpected tensor something.else"), "{err}");

    std::fs::write(ckpt.join("model.safetensors"), b"not a safetensors file").unwrap();
    let err = VlaModel::load(&ckpt, &Device::Cpu).unwrap_err().to_string();
    assert!(
        err.contains("model.safetensors is not a readable safetensors file"),
        "{err}"
    );
    std::fs::write(ckpt.join("config.toml"), "name = \"x\"\nbogus_key = 1\n").unwrap();
    let err = VlaModel::load(&ckpt, &Device::Cpu).unwrap_err().to_string();
    assert!(
        err.contains("config.toml") && err.contains("bogus_key"),
        "{err}"
    );
}

#[test]
fn bad_observations_get_named_errors() {
    let cfg = tiny_config(true, true);
    let model = build(&cfg, 1);
    let mut policy = Policy::new(model);
    let good = observation(&cfg, 0, "put the red block in the bowl");
    let check = |mutate: &dyn Fn(&mut avavla_model::Observation), expect: &str| {
        let mut obs = good.clone();
        mutate(&mut obs);
        let mut p = policy.clone();
        match p.step(&obs) {
            Err(ModelError::Observation(m)) => {
                assert!(m.contains(expect), "{m:?} lacks {expect:?}")
            }
            other => panic!("expected an observation error containing {expect:?}, got {other:?}"),
        }
    };
    check(
        &|o| {
            o.images[1].width = 0;
            o.images[1].data.clear()
        },
        "camera \"wrist_image\": the image is empty",
    );
    check(
        &|o| {
            o.images[0].data.pop();
        },
        "needs 3072 bytes, found 3071",
    );
    check(
        &|o| {
            o.images.pop();
        },
        "expected 2 camera images",
    );
    check(
        &|o| {
            o.proprio.push(0.0);
        },
        "proprio: expected 8 values, found 9",
    );
    check(
        &|o| {
            o.proprio[3] = f32::NAN;
        },
        "proprio[3] is not finite",
    );
    check(
        &|o| {
            o.instruction = "  ".into();
        },
        "instruction is empty",
    );
    // The policy still works after rejecting inputs.
    assert!(policy.step(&good).is_ok());
    assert!(Pruning::new(1.0, PruneRule::Avavla).is_err());
}

/// FiLM (OFT+): zero projections leave the vision backbone exactly as without FiLM (the
/// same weights read by a backbone built without it: `x * (1 + 0) + 0`), random ones make
/// its features depend on the language embedding, deterministically.
#[test]
fn film_modulates_the_visual_features_by_the_language_embedding() {
    use avavla_model::vit::VisionBackbone;
    use candle_nn::VarBuilder;
    let dev = Device::Cpu;
    let mut cfg = tiny_config(false, false);
    cfg.film = true;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &dev);
    let with_film = VisionBackbone::new(vb.clone(), &cfg).unwrap();
    let plain = VisionBackbone::new(
        vb,
        &VlaConfig {
            film: false,
            ..cfg.clone()
        },
    )
    .unwrap();
    let n = 2;
    let pixels = Tensor::rand(0f32, 1.0, (n, 3, cfg.image_size, cfg.image_size), &dev).unwrap();
    let lang = |seed: f32| {
        (Tensor::ones((n, cfg.llm.hidden), candle_core::DType::F32, &dev).unwrap() * seed as f64)
            .unwrap()
    };
    let film_vars: Vec<Var> = {
        let data = varmap.data().lock().unwrap();
        data.iter()
            .filter(|(name, _)| avavla_model::vit::is_film_parameter(name))
            .map(|(_, v)| v.clone())
            .collect()
    };
    assert_eq!(
        film_vars.len(),
        4 * (cfg.vision.iter().map(|v| v.layers - 1).sum::<usize>())
    );
    for v in &film_vars {
        v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
    }
    let base = plain.forward(&pixels, None).unwrap();
    let zero = with_film.forward(&pixels, Some(&lang(0.7))).unwrap();
    assert!(
        max_tensor_diff(&base, &zero) == 0.0,
        "zero FiLM changed the features"
    );
    for v in &film_vars {
        let t = v.as_tensor();
        v.set(&Tensor::randn(0f32, 0.3, t.shape(), &dev).unwrap())
            .unwrap();
    }
    let a = with_film.forward(&pixels, Some(&lang(0.7))).unwrap();
    let b = with_film.forward(&pixels, Some(&lang(-0.4))).unwrap();
    assert!(
        max_tensor_diff(&a, &b) > 1e-3,
        "the language embedding did not reach the features"
    );
    assert!(max_tensor_diff(&a, &with_film.forward(&pixels, Some(&lang(0.7))).unwrap()) == 0.0);
}

/// The tiny full model with FiLM on and `ava` (the AVA module's departures; with its
/// modulation gate, at g = tanh(0.3)), its parameters variables (the training path), the
/// inputs of two observations (seeds `obs_seed`, `obs_seed + 1`) and r^{-1} = 0 for them.
fn trainable_model(
    seed: u64,
    obs_seed: u64,
    ava: AvaConfig,
) -> (VlaModel, VarMap, StepInputs, Tensor) {
    let mut cfg = tiny_config(true, true);
    cfg.film = true;
    cfg.ava = ava;
    let tok = tokenizer();
    let (vla, varmap) = init_model(&cfg, &tok, seed, &Device::Cpu).unwrap();
    if cfg.ava.gate {
        set_gate(&varmap, 0.3);
    }
    let model = VlaModel::new(cfg.clone(), vla, tok, Device::Cpu);
    let obs: Vec<_> = (0..2)
        .map(|i| observation(&cfg, obs_seed + i, "put the red block in the bowl"))
        .collect();
    let inputs = model.inputs(&obs).unwrap();
    let shape = (2, cfg.action_tokens(), cfg.llm.hidden);
    let zeros = Tensor::zeros(shape, candle_core::DType::F32, &Device::Cpu).unwrap();
    (model, varmap, inputs, zeros)
}

#[test]
fn every_trainable_parameter_gets_a_gradient() {
    // Two recurrent steps so that B and the AVA state path are exercised: at t = 0 the
    // state is r^-1 = 0, at t = 1 it is B(h^0).
    // FiLM and the AVA modulation gate on too, so that their parameters are checked.
    let ava = AvaConfig {
        gate: true,
        ..tiny_config(true, true).ava
    };
    let (model, varmap, inputs, mut state) = trainable_model(4, 0, ava);
    let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
    for _ in 0..2 {
        let out = model
            .vla()
            .forward(
                &inputs,
                &state,
                &ForwardOptions {
                    tau: 1.0,
                    pruning: Pruning::NONE,
                    visual_hidden: false,
                    visual_attention: false,
                    omega_off: false,
                },
            )
            .unwrap();
        loss = (loss + out.actions.abs().unwrap().mean_all().unwrap()).unwrap();
        loss = (loss + out.omega.unwrap().mean_all().unwrap()).unwrap();
        state = out.r.unwrap();
    }
    let missing: Vec<_> = gradient_norms(&varmap, &loss)
        .into_iter()
        .filter(|(_, norm)| norm.is_nan() || *norm <= 0.0)
        .map(|(name, _)| name)
        .collect();
    assert!(missing.is_empty(), "no gradient for: {missing:?}");
}

/// The squared gradient norm of `loss` for every variable of `varmap`, by name (0 where it
/// gets none).
fn gradient_norms(varmap: &VarMap, loss: &Tensor) -> BTreeMap<String, f32> {
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    vars.iter()
        .map(|(name, var)| {
            let v: &Var = var;
            let norm = grads.get(v.as_tensor()).map_or(0.0, |g| {
                g.sqr().unwrap().sum_all().unwrap().to_vec0().unwrap()
            });
            (name.clone(), norm)
        })
        .collect()
}

/// Purpose: with `ava.detach_inputs` the AVA module's losses train the module only. The
/// mean omega of two recurrent steps (the second reads r^0 = B(h^0)) gives a gradient to
/// AVA's parameters and to no other; without it, also to the vision tower, the LLM and B
/// that it reads. The forward values are the same either way.
#[test]
fn detached_inputs_keep_the_omega_losses_in_the_ava_module() {
    let omega_loss = |detach_inputs| {
        let ava = AvaConfig {
            detach_inputs,
            ..tiny_config(true, true).ava
        };
        let (model, varmap, inputs, mut state) = trainable_model(6, 40, ava);
        let opts = ForwardOptions {
            tau: 1.0,
            pruning: Pruning::NONE,
            visual_hidden: false,
            visual_attention: false,
            omega_off: false,
        };
        let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
        for _ in 0..2 {
            let out = model.vla().forward(&inputs, &state, &opts).unwrap();
            loss = (loss + out.omega.unwrap().mean_all().unwrap()).unwrap();
            state = out.r.unwrap();
        }
        let value: f32 = loss.to_vec0().unwrap();
        (value, gradient_norms(&varmap, &loss))
    };
    let ((attached, end_to_end), (detached, module_only)) = (omega_loss(false), omega_loss(true));
    assert_eq!(attached, detached, "the forward values");
    let outside = |norms: &BTreeMap<String, f32>| -> Vec<String> {
        norms
            .iter()
            .filter(|(name, norm)| !name.starts_with(&format!("{AVA_PREFIX}.")) && **norm > 0.0)
            .map(|(name, _)| name.clone())
            .collect()
    };
    assert!(
        outside(&module_only).is_empty(),
        "{:?}",
        outside(&module_only)
    );
    let reached = outside(&end_to_end);
    for part in ["vision_backbone", "language_model", STATE_MLP_PREFIX] {
        assert!(
            reached.iter().any(|n| n.starts_with(part)),
            "{part}: {reached:?}"
        );
    }
    let ava_params = |norms: &BTreeMap<String, f32>| {
        norms
            .iter()
            .filter(|(name, norm)| name.starts_with(&format!("{AVA_PREFIX}.")) && **norm > 0.0)
            .count()
    };
    assert_eq!(ava_params(&module_only), ava_params(&end_to_end));
}

#[test]
fn training_forms_equal_the_inference_kernels_on_the_whole_model() {
    // The same weights as variables (the training path: `ops::kernels`) and as plain
    // tensors (the inference path: candle's fused kernels), two recurrent steps of the
    // full model: actions, omega and the next state r agree to float rounding.
    let (model, varmap, inputs, zeros) = trainable_model(5, 30, tiny_config(true, true).ava);
    let frozen = frozen_model(model.config(), &varmap, model.tokenizer());
    let opts = forward_options(Pruning::NONE);
    let (mut r_train, mut r_infer) = (zeros.clone(), zeros);
    for step in 0..2 {
        let a = model.vla().forward(&inputs, &r_train, &opts).unwrap();
        let b = frozen.forward(&inputs, &r_infer, &opts).unwrap();
        assert!(a.actions.track_op() && !b.actions.track_op());
        let (ra, rb) = (a.r.unwrap(), b.r.unwrap());
        for (what, x, y) in [
            ("actions", &a.actions, &b.actions),
            (
                "omega",
                a.omega.as_ref().unwrap(),
                b.omega.as_ref().unwrap(),
            ),
            ("r", &ra, &rb),
        ] {
            let d = max_tensor_diff(x, y);
            assert!(d < 1e-4, "step {step}: {what} differ by {d}");
        }
        (r_train, r_infer) = (ra, rb);
    }
}

#[test]
fn the_last_layer_computing_only_the_rows_read_changes_no_output() {
    // Without `visual_hidden`, the LLM's last layer computes only the action head's and
    // B's rows. Against the pass that computes every row (`visual_hidden` on): the same
    // actions and next state (equal bits here), on the training path (variables)
    // and the inference path, with a padded prompt and pruning (both shape the attention
    // bias), with B tapping an earlier layer and the last one.
    for state_layer in [0, 1] {
        let mut cfg = tiny_config(true, true);
        cfg.ava.state_layer = state_layer;
        assert_eq!(cfg.llm.layers, 2);
        let (vla, varmap) = init_model(&cfg, &tokenizer(), 6, &Device::Cpu).unwrap();
        let model = VlaModel::new(cfg.clone(), vla, tokenizer(), Device::Cpu);
        let frozen = frozen_model(&cfg, &varmap, &tokenizer());
        let obs = [
            observation(&cfg, 40, "put the red block in the bowl"),
            observation(&cfg, 41, "open the drawer"),
        ];
        let inputs = model.inputs(&obs).unwrap();
        assert_ne!(inputs.prompt_lens[0], inputs.prompt_lens[1]);
        let shape = (2, cfg.action_tokens(), cfg.llm.hidden);
        let r_prev = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap();
        for vla in [model.vla(), &frozen] {
            let run = |visual_hidden| {
                let opts = ForwardOptions {
                    tau: 0.5,
                    pruning: Pruning::new(0.5, PruneRule::Avavla).unwrap(),
                    visual_hidden,
                    visual_attention: false,
                    omega_off: false,
                };
                vla.forward(&inputs, &r_prev, &opts).unwrap()
            };
            let (rows_read, every_row) = (run(false), run(true));
            assert!(rows_read.visual_hidden.is_none());
            let hidden = every_row.visual_hidden.as_ref().unwrap();
            let keep = every_row.kept_tokens[0].len();
            assert_eq!(hidden.dims3().unwrap(), (2, keep, cfg.llm.hidden));
            for (what, x, y) in [
                ("actions", &rows_read.actions, &every_row.actions),
                (
                    "r",
                    rows_read.r.as_ref().unwrap(),
                    every_row.r.as_ref().unwrap(),
                ),
            ] {
                let d = max_tensor_diff(x, y);
                assert!(d < 1e-6, "state layer {state_layer}: {what} differ by {d}");
            }
        }
    }
}

/// One `Vla::forward` at tau 0.5 with `pruning` (ratio, rule), the visual tokens'
/// outputs when `visual_hidden`.
fn forward_at_tau_half(
    model: &VlaModel,
    inputs: &StepInputs,
    r_prev: &Tensor,
    (ratio, rule): (f64, PruneRule),
    visual_hidden: bool,
) -> avavla_model::vla::StepForward {
    let opts = ForwardOptions {
        tau: 0.5,
        pruning: Pruning::new(ratio, rule).unwrap(),
        visual_hidden,
        visual_attention: false,
        omega_off: false,
    };
    model.vla().forward(inputs, r_prev, &opts).unwrap()
}

/// Pruning as the policy step runs it (`Vla::forward`: the removed visual tokens leave
/// the sequence, the kept ones keep their RoPE positions, the prompts of the batch
/// left-padded) equals the unpruned sequence with omega = 0 for the removed tokens
/// (`PruneRule::Released` keeps every token and zeroes the pruned ones): by the diagonal
/// rule a zeroed token still attends to itself, but every other token gives it weight 0,
/// so the kept tokens' outputs, the actions and the next state agree up to float
/// rounding. Without sinks and at an even split both rules take the same tokens.
#[test]
fn pruned_step_equals_omega_zero_for_the_removed_tokens() {
    let mut cfg = tiny_config(true, true);
    cfg.ava.sink_tokens.clear();
    let model = build(&cfg, 12);
    let obs = [
        observation(&cfg, 50, "put the red block in the bowl"),
        observation(&cfg, 51, "open the drawer"),
    ];
    let inputs = model.inputs(&obs).unwrap();
    assert_ne!(inputs.prompt_lens[0], inputs.prompt_lens[1]);
    let shape = (2, cfg.action_tokens(), cfg.llm.hidden);
    let r_prev = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap();
    let run = |ratio, rule| forward_at_tau_half(&model, &inputs, &r_prev, (ratio, rule), true);
    let n = cfg.visual_tokens();
    assert!(n.is_multiple_of(2));
    let removed = run(0.5, PruneRule::Avavla);
    let zeroed = run(0.5, PruneRule::Released);
    assert_eq!(zeroed.kept_tokens, vec![(0..n).collect::<Vec<_>>(); 2]);
    let omega = zeroed.omega.as_ref().unwrap().to_vec2::<f32>().unwrap();
    for (item, kept) in removed.kept_tokens.iter().enumerate() {
        assert_eq!(kept.len(), n / 2);
        let nonzero: Vec<usize> = (0..n).filter(|&j| omega[item][j] > 0.0).collect();
        assert_eq!(&nonzero, kept, "item {item}: the rules took other tokens");
    }
    assert_eq!(removed.seq_len + n / 2, zeroed.seq_len);
    let kept_hidden = avavla_model::vla::gather_tokens(
        zeroed.visual_hidden.as_ref().unwrap(),
        &removed.kept_tokens,
    )
    .unwrap();
    for (what, x, y) in [
        ("actions", &removed.actions, &zeroed.actions),
        ("r", removed.r.as_ref().unwrap(), zeroed.r.as_ref().unwrap()),
        (
            "kept tokens' outputs",
            removed.visual_hidden.as_ref().unwrap(),
            &kept_hidden,
        ),
    ] {
        let d = max_tensor_diff(x, y);
        assert!(d < 1e-4, "{what} differ by {d}");
    }
    // The removed tokens did matter where omega was not zeroed.
    let unpruned = run(0.0, PruneRule::Avavla);
    assert!(max_tensor_diff(&unpruned.actions, &removed.actions) > 1e-4);
}

/// The release's pruning, against its formula: the lowest `int(N * (1 - kept))` tokens by
/// omega before the sink clamp get omega 0, pruned sinks come back at 1, the others keep
/// their omega.
#[test]
fn released_pruning_zeroes_the_lowest_before_the_sink_clamp() {
    use avavla_model::vla::released_pruned_count;
    // The issue's example, N = 512: the release keeps 103 and 52 tokens at 80 / 90 %
    // pruned, avavla's rule 102 and 51.
    assert_eq!(512 - released_pruned_count(512, 0.8), 103);
    assert_eq!(512 - released_pruned_count(512, 0.9), 52);
    assert_eq!((kept_count(512, 0.8), kept_count(512, 0.9)), (102, 51));
    assert_eq!(released_pruned_count(32, 0.5), 16);
    let cfg = tiny_config(true, true);
    assert!(!cfg.ava.sink_tokens.is_empty());
    assert!(cfg.ava.s_pos > cfg.ava.s_neg, "the logit must rank omega");
    let model = build(&cfg, 13);
    let inputs = model
        .inputs(&[observation(&cfg, 60, "press the green button")])
        .unwrap();
    let r_prev = Tensor::zeros(
        (1, cfg.action_tokens(), cfg.llm.hidden),
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let run = |prune_ratio| {
        let opts = forward_options(Pruning::new(prune_ratio, PruneRule::Released).unwrap());
        model.vla().forward(&inputs, &r_prev, &opts).unwrap()
    };
    let base = run(0.0);
    let base_omega = base.omega.unwrap().to_vec2::<f32>().unwrap().remove(0);
    // omega before the clamp rises with the enhance logit (s_pos > s_neg).
    let logit = base
        .omega_logit
        .unwrap()
        .to_vec2::<f32>()
        .unwrap()
        .remove(0);
    let n = cfg.visual_tokens();
    for ratio in [0.3, 0.7, 0.9] {
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| logit[a].total_cmp(&logit[b]));
        let pruned = &order[..released_pruned_count(n, ratio)];
        let omega = run(ratio)
            .omega
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
            .remove(0);
        for j in 0..n {
            let sink = cfg.ava.sink_tokens.contains(&j);
            let want = match (pruned.contains(&j), sink) {
                (true, true) => 1.0,
                (true, false) => 0.0,
                (false, _) => base_omega[j],
            };
            assert!(
                (omega[j] - want).abs() < 1e-6,
                "ratio {ratio}, token {j} (sink {sink}): omega {} want {want}",
                omega[j]
            );
        }
    }
}

#[test]
fn presets_parse_and_the_7b_dry_run_counts_parameters() {
    for (name, _) in avavla_model::config::PRESETS {
        VlaConfig::preset(name).unwrap();
    }
    let count = |cfg: &VlaConfig, pred: &dyn Fn(&str) -> bool| -> usize {
        parameter_shapes(cfg)
            .unwrap()
            .iter()
            .filter(|(n, _)| pred(n))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    };
    let tiny = VlaConfig::preset("tiny").unwrap();
    assert!(count(&tiny, &|_| true) < 3_000_000);
    let small = VlaConfig::preset("small").unwrap();
    let n = count(&small, &|_| true);
    assert!((20_000_000..=60_000_000).contains(&n), "small has {n}");
    let big = VlaConfig::preset("openvla-oft-7b").unwrap();
    let total = count(&big, &|_| true);
    let ava = count(&big, &|n| {
        n.starts_with("ava.") || n.starts_with("recurrent_state_mlp.")
    });
    assert!(
        (7_300_000_000..7_800_000_000).contains(&total),
        "7b total {total}"
    );
    assert!(ava < 50_000_000, "AVA adds {ava}");
}

/// Purpose: a model config keeps the processor's settings in `[processor]` through a TOML
/// round trip, reads a checkpoint's config that has them at the top level (as configs
/// written before `[processor]` had them) into the same config, and refuses one that sets
/// a key in both places, naming it.
#[test]
fn processor_settings_live_in_their_table_and_old_configs_still_load() {
    let mut cfg = VlaConfig::preset("tiny").unwrap();
    cfg.processor.center_crop_area = Some(0.9);
    cfg.processor.prompt_suffix_token = Some(7);
    let text = cfg.to_toml();
    assert!(text.contains("[processor]"), "{text}");
    assert_eq!(VlaConfig::from_toml(&text, "new").unwrap(), cfg);

    let plain = VlaConfig::preset("tiny").unwrap().to_toml();
    assert!(
        !plain.contains("processor"),
        "an empty table is not written"
    );
    let old = format!("center_crop_area = 0.9\nprompt_suffix_token = 7\n{plain}");
    assert_eq!(VlaConfig::from_toml(&old, "old").unwrap(), cfg);

    let both = format!("center_crop_area = 0.8\n{text}");
    let msg = match VlaConfig::from_toml(&both, "both.toml") {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a key set twice was accepted"),
    };
    for part in ["both.toml", "center_crop_area is set both"] {
        assert!(msg.contains(part), "{msg}");
    }
}

/// Purpose: with `ava.neutral_start`, an item whose r^{t-1} is the start state (zeros)
/// gets omega = 1 on every token, so its step is the model without AVA's modulation (the
/// same weights with `use_ava = false` give the same actions), while an item with history
/// in the same batch is modulated as without the switch; pruning ranks a start-state item
/// by its scores all the same (the kept tokens of both switches agree), and the released
/// rule leaves its pruned tokens at 0.
#[test]
fn neutral_start_leaves_the_first_step_unmodulated_and_ranked() {
    let mut on = tiny_config(true, true);
    on.ava.neutral_start = true;
    let off = tiny_config(true, true);
    let plain = tiny_config(false, true);
    let (m_on, m_off, m_plain) = (build(&on, 12), build(&off, 12), build(&plain, 12));
    let obs = [
        observation(&on, 60, "put the red block in the bowl"),
        observation(&on, 61, "open the drawer"),
    ];
    let inputs = m_on.inputs(&obs).unwrap();
    let (l_a, d, n) = (on.action_tokens(), on.llm.hidden, on.visual_tokens());
    let history = Tensor::randn(0f32, 1.0, (1, l_a, d), &Device::Cpu).unwrap();
    let start = Tensor::zeros((1, l_a, d), candle_core::DType::F32, &Device::Cpu).unwrap();
    let r_prev = Tensor::cat(&[&start, &history], 0).unwrap();
    let run =
        |m: &VlaModel, ratio, rule| forward_at_tau_half(m, &inputs, &r_prev, (ratio, rule), false);
    let omega = |out: &avavla_model::vla::StepForward| {
        out.omega.as_ref().unwrap().to_vec2::<f32>().unwrap()
    };

    let (a, b, p) = (
        run(&m_on, 0.0, PruneRule::Avavla),
        run(&m_off, 0.0, PruneRule::Avavla),
        run(&m_plain, 0.0, PruneRule::Avavla),
    );
    let (wa, wb) = (omega(&a), omega(&b));
    assert!(wa[0].iter().all(|&w| w == 1.0), "start item: {:?}", wa[0]);
    assert!(
        wb[0].iter().any(|&w| (w - 1.0).abs() > 1e-3),
        "off: modulated"
    );
    assert_eq!(wa[1], wb[1], "the item with history is modulated as before");
    let first = |t: &Tensor| t.narrow(0, 0, 1).unwrap();
    let second = |t: &Tensor| t.narrow(0, 1, 1).unwrap();
    let diff = max_tensor_diff(&first(&a.actions), &first(&p.actions));
    assert!(diff < 1e-5, "start item vs no AVA: {diff}");
    let diff = max_tensor_diff(&second(&a.actions), &second(&b.actions));
    assert!(diff < 1e-5, "item with history vs the switch off: {diff}");

    let (a, b) = (
        run(&m_on, 0.5, PruneRule::Avavla),
        run(&m_off, 0.5, PruneRule::Avavla),
    );
    assert_eq!(a.kept_tokens, b.kept_tokens);
    assert_eq!(a.kept_tokens[0].len(), n / 2);
    assert!(omega(&a)[0].iter().all(|&w| w == 1.0));

    let (wa, wb) = (
        omega(&run(&m_on, 0.5, PruneRule::Released)),
        omega(&run(&m_off, 0.5, PruneRule::Released)),
    );
    let survived: Vec<f32> = wb[0].iter().map(|&w| f32::from(w > 0.0)).collect();
    assert_eq!(wa[0], survived);
    assert!(wa[0].contains(&0.0));
}

/// Sets the AVA modulation gate's parameter a (`ava.gate`) of a model's variables.
fn set_gate(varmap: &VarMap, a: f32) {
    let vars = varmap.data().lock().unwrap();
    let gate = Tensor::new(&[a], &Device::Cpu).unwrap();
    vars["ava.gate"].set(&gate).unwrap();
}

/// Purpose: with `ava.gate`, the LLM's attention uses U = 1 + g (omega - 1), g = tanh(a).
/// At a = 0 (a fresh module) the step is the model without modulation (`omega_off`) while
/// omega still ranks and is reported; at g = 0.5 the step equals the ungated model of the
/// same weights whose score config is the gate folded in (U = bias' + rho_0 s_pos' +
/// rho_1 s_neg' with s' = 1 + g (bias + s - 1), bias' = 0), unpruned and pruned by both
/// rules, with the same kept tokens.
#[test]
fn the_gate_scales_the_modulation_from_neutral() {
    let mut cfg = tiny_config(true, true);
    cfg.ava.gate = true;
    let tok = tokenizer();
    let (vla, varmap) = init_model(&cfg, &tok, 21, &Device::Cpu).unwrap();
    let gated = VlaModel::new(cfg.clone(), vla, tok.clone(), Device::Cpu);
    let obs = [
        observation(&cfg, 80, "put the red block in the bowl"),
        observation(&cfg, 81, "open the drawer"),
    ];
    let inputs = gated.inputs(&obs).unwrap();
    let shape = (2, cfg.action_tokens(), cfg.llm.hidden);
    let r_prev = Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap();
    let opts = |ratio, rule, omega_off| ForwardOptions {
        tau: 0.5,
        pruning: Pruning::new(ratio, rule).unwrap(),
        visual_hidden: false,
        visual_attention: false,
        omega_off,
    };
    let run = |m: &VlaModel, o: &ForwardOptions| m.vla().forward(&inputs, &r_prev, o).unwrap();

    let neutral = run(&gated, &opts(0.0, PruneRule::Avavla, false));
    let off = run(&gated, &opts(0.0, PruneRule::Avavla, true));
    let diff = max_tensor_diff(&neutral.actions, &off.actions);
    assert!(diff < 1e-5, "g = 0 against omega off: {diff}");
    let omega = neutral.omega.unwrap().to_vec2::<f32>().unwrap();
    assert!(omega.iter().flatten().any(|&w| (w - 1.0).abs() > 1e-3));

    let g = 0.5f64;
    set_gate(&varmap, g.atanh() as f32);
    let mut folded_cfg = cfg.clone();
    folded_cfg.ava.gate = false;
    let a = &cfg.ava;
    folded_cfg.ava.s_pos = 1.0 + g * (a.bias + a.s_pos - 1.0);
    folded_cfg.ava.s_neg = 1.0 + g * (a.bias + a.s_neg - 1.0);
    folded_cfg.ava.bias = 0.0;
    let folded = VlaModel::new(
        folded_cfg.clone(),
        init_model(&folded_cfg, &tok, 21, &Device::Cpu).unwrap().0,
        tok,
        Device::Cpu,
    );
    for (ratio, rule) in [
        (0.0, PruneRule::Avavla),
        (0.5, PruneRule::Avavla),
        (0.5, PruneRule::Released),
    ] {
        let (x, y) = (
            run(&gated, &opts(ratio, rule, false)),
            run(&folded, &opts(ratio, rule, false)),
        );
        let diff = max_tensor_diff(&x.actions, &y.actions);
        assert!(
            diff < 1e-5,
            "{ratio} {rule:?}: gated against folded: {diff}"
        );
        assert_eq!(x.kept_tokens, y.kept_tokens, "{ratio} {rule:?}");
        let diff = max_tensor_diff(&x.actions, &neutral.actions);
        assert!(diff > 1e-4, "{ratio} {rule:?}: g = 0.5 modulates");
    }
}

/// Purpose: frames of another size are resized by the model's processor, the same resize
/// as training's decoded frames (`RgbImage::resized`): a step on 64 x 48 frames equals the
/// step on the frames resized beforehand, bit for bit, and a constant frame stays constant.
#[test]
fn the_processor_resizes_frames_of_any_size() {
    let cfg = tiny_config(true, true);
    let model = build(&cfg, 3);
    let mut big = observation(&cfg, 70, "open the drawer");
    let mut rng = rand::rngs::StdRng::seed_from_u64(70);
    for img in &mut big.images {
        *img = avavla_model::RgbImage {
            width: 64,
            height: 48,
            data: (0..64 * 48 * 3).map(|_| rng.random()).collect(),
        };
    }
    let mut small = big.clone();
    for img in &mut small.images {
        *img = img.clone().resized(cfg.image_size).unwrap();
    }
    let (a, b) = (
        model.inputs(&[big]).unwrap(),
        model.inputs(&[small]).unwrap(),
    );
    assert_eq!(max_tensor_diff(&a.pixels, &b.pixels), 0.0);

    let flat = avavla_model::RgbImage {
        width: 224,
        height: 224,
        data: [10u8, 20, 30].repeat(224 * 224),
    };
    let out = avavla_model::processor::model_frame(&cfg, None, &flat).unwrap();
    assert_eq!((out.width, out.height), (cfg.image_size, cfg.image_size));
    assert!(out.data.chunks(3).all(|p| p == [10, 20, 30]));
}
