//! The CPU's kernels (`ops::kernels`, packed weights) against the forms every other
//! device runs (`ops::with_candle_ops`: candle's fused and composite ops), on the whole
//! tiny model: actions, omega, the next state and every parameter's gradient. And the
//! model in bf16 and f16 (candle's forms, chosen by the dtype) against the f32 one.

mod common;

use avavla_model::checkpoint::init_model;
use avavla_model::vla::{ForwardOptions, PruneRule, Pruning, StepInputs};
use avavla_model::{ops, EpisodeState, StepOptions, StepOutput, VlaModel};
use candle_core::{DType, Device, Tensor, Var};
use common::*;

/// Outputs of two recurrent steps (actions, omega, r of each) and the gradient of every
/// parameter (by name) of the loss `sum_t mean|actions_t| + mean omega_t`.
struct Run {
    outputs: Vec<(String, Tensor)>,
    grads: Vec<(String, Tensor)>,
}

fn two_steps(model: &VlaModel, inputs: &StepInputs, opts: &ForwardOptions) -> Vec<Tensor> {
    let shape = (2, model.config().action_tokens(), model.config().llm.hidden);
    let mut r = Tensor::zeros(shape, candle_core::DType::F32, &Device::Cpu).unwrap();
    let mut outputs = Vec::new();
    for _ in 0..2 {
        let out = model.vla().forward(inputs, &r, opts).unwrap();
        r = out.r.unwrap();
        outputs.extend([out.actions, out.omega.unwrap(), r.clone()]);
    }
    outputs
}

fn named(outputs: Vec<Tensor>) -> Vec<(String, Tensor)> {
    let names = ["actions", "omega", "r"];
    outputs
        .into_iter()
        .enumerate()
        .map(|(i, t)| (format!("step {} {}", i / 3, names[i % 3]), t))
        .collect()
}

/// Largest |a - b| over all pairs, and whether any pair differs at all.
fn compare(what: &str, a: &[(String, Tensor)], b: &[(String, Tensor)], tol: f32) -> bool {
    assert_eq!(a.len(), b.len());
    let mut any_differs = false;
    for ((name, x), (name_b, y)) in a.iter().zip(b) {
        assert_eq!(name, name_b);
        let scale = max_tensor_diff(x, &x.zeros_like().unwrap());
        let d = max_tensor_diff(x, y);
        assert!(
            d <= tol * scale.max(1.0),
            "{what} {name}: the kernels and candle's forms differ by {d} (largest |value| {scale})"
        );
        any_differs |= d > 0.0;
    }
    any_differs
}

fn tiny_with_film() -> avavla_model::VlaConfig {
    let mut cfg = tiny_config(true, true);
    cfg.film = true;
    cfg
}

fn inputs(model: &VlaModel) -> StepInputs {
    let obs: Vec<_> = (0..2)
        .map(|i| observation(model.config(), 30 + i, "put the red block in the bowl"))
        .collect();
    model.inputs(&obs).unwrap()
}

#[test]
fn candle_forms_give_the_kernels_actions_omega_and_gradients_in_training() {
    let cfg = tiny_with_film();
    let (vla, varmap) = init_model(&cfg, &tokenizer(), 5, &Device::Cpu).unwrap();
    let model = VlaModel::new(cfg, vla, tokenizer(), Device::Cpu);
    let inputs = inputs(&model);
    let opts = forward_options(Pruning::NONE);
    let run = || {
        let outputs = two_steps(&model, &inputs, &opts);
        assert!(outputs[0].track_op(), "the training path builds a graph");
        let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
        for step in outputs.chunks(3) {
            loss = (loss + step[0].abs().unwrap().mean_all().unwrap()).unwrap();
            loss = (loss + step[1].mean_all().unwrap()).unwrap();
        }
        let store = loss.backward().unwrap();
        let vars = varmap.data().lock().unwrap();
        let mut grads: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(name, var): (&String, &Var)| {
                let g = store.get(var.as_tensor());
                let g = g.unwrap_or_else(|| panic!("no gradient for {name}"));
                (name.clone(), g.clone())
            })
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        Run {
            outputs: named(outputs),
            grads,
        }
    };
    let kernels = run();
    let candle = ops::with_candle_ops(run);
    let outputs_differ = compare("", &kernels.outputs, &candle.outputs, 1e-4);
    let grads_differ = compare("gradient of", &kernels.grads, &candle.grads, 1e-3);
    // Bit-equal everywhere would mean both runs took the same path.
    assert!(
        outputs_differ || grads_differ,
        "with_candle_ops changed no op"
    );
}

#[test]
fn candle_forms_give_the_packed_kernels_actions_and_omega_in_inference() {
    // Inference models keep their linear weights packed where this CPU runs that product;
    // built inside `with_candle_ops` they keep plain tensors, as on a GPU. Pruning on, so
    // that the pruned sequence's bias takes both paths too.
    let (cfg, tok) = (tiny_with_film(), tokenizer());
    let opts = forward_options(Pruning::new(0.5, PruneRule::Avavla).unwrap());
    let run = || {
        let model = VlaModel::random(&cfg, tok.clone(), 7, &Device::Cpu).unwrap();
        let outputs = two_steps(&model, &inputs(&model), &opts);
        assert!(!outputs[0].track_op(), "the inference path builds no graph");
        named(outputs)
    };
    let kernels = run();
    let candle = ops::with_candle_ops(run);
    assert!(
        compare("", &kernels, &candle, 1e-4),
        "with_candle_ops changed no op"
    );
}

/// The actions and omega (one row per camera) of a step, for [`max_abs_diff`].
fn rows(o: &StepOutput) -> Vec<Vec<f32>> {
    let omega = o.omega.iter().flatten().map(|g| g.values.clone());
    o.actions.iter().cloned().chain(omega).collect()
}

/// Largest |x - y| over the steps' actions and omega, and the largest |x| of the first.
fn step_differences(a: &[Vec<StepOutput>], b: &[Vec<StepOutput>]) -> (f32, f32) {
    let (mut worst, mut scale) = (0f32, 0f32);
    for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
        let (x, y) = (rows(x), rows(y));
        assert_eq!(x.concat().len(), y.concat().len());
        assert!(
            y.concat().iter().all(|v| v.is_finite()),
            "a value is not finite"
        );
        worst = worst.max(max_abs_diff(&x, &y));
        scale = x.concat().iter().fold(scale, |m, v| m.max(v.abs()));
    }
    (worst, scale)
}

/// Three recurrent steps of two episodes through the policy step (what eval and serve
/// run), unpruned: pruning keeps the tokens of highest omega, which rounding can reorder.
fn policy_steps(model: &VlaModel) -> Vec<Vec<StepOutput>> {
    let obs: Vec<_> = (0..2)
        .map(|i| observation(model.config(), 40 + i, "put the red block in the bowl"))
        .collect();
    let mut states = vec![EpisodeState::default(); 2];
    (0..3)
        .map(|_| {
            model
                .step_batch(&obs, &mut states, &StepOptions::default())
                .unwrap()
        })
        .collect()
}

/// The model in `dtype` (its f32 random weights rounded to it) against the same model in
/// f32: actions and omega within `tolerance` times max(1, their largest |value|).
fn follows_f32(dtype: DType, tolerance: f32) {
    let (cfg, tok) = (tiny_with_film(), tokenizer());
    let f32_model = build(&cfg, 11);
    let model = VlaModel::random_as(&cfg, tok, 11, &Device::Cpu, dtype).unwrap();
    assert_eq!(model.dtype(), dtype);
    let (d, scale) = step_differences(&policy_steps(&f32_model), &policy_steps(&model));
    eprintln!("{dtype:?}: worst difference from f32 {d:.2e} (largest |value| {scale:.2})");
    assert!(
        d <= tolerance * scale.max(1.0),
        "{dtype:?}: actions or omega differ from f32 by {d} (largest |value| {scale})"
    );
    assert!(
        d > 0.0,
        "{dtype:?} gave f32's values to the bit: it did not run in {dtype:?}"
    );
}

#[test]
fn a_bf16_model_steps_as_the_f32_one_within_bf16_rounding() {
    // bf16 keeps 8 significant bits (relative rounding 2^-9 = 2.0e-3): measured 2.8e-2
    // at a largest |value| of 1.8 (the tiny model's random weights, three steps).
    follows_f32(DType::BF16, 3e-2);
}

#[test]
fn an_f16_model_steps_as_the_f32_one_within_f16_rounding() {
    // f16 keeps 11 (2^-12 = 2.4e-4): measured 4.3e-3 there.
    follows_f32(DType::F16, 5e-3);
}

#[test]
fn other_dtypes_are_refused_by_name() {
    let err = VlaModel::random_as(&tiny_with_film(), tokenizer(), 0, &Device::Cpu, DType::F64)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("a model runs in f32, bf16 or f16, not F64"),
        "{err}"
    );
}
