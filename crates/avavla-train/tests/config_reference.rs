//! `docs/config.md` documents every key of the training config (`TrainConfig`) and of the
//! model config (`VlaConfig`), and documents no key that does not exist.
//!
//! Both configs are built field by field, every optional key filled (no `..` anywhere), so
//! a field added to any of their structs fails to compile here until it is given a value
//! here (an optional one a `Some` / non-default value, so that it is serialised), and then
//! fails the test until docs/config.md names it. The keys are read from the configs'
//! serialisation, so they are the names a TOML file uses.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use avavla_data::FeatureMap;
use avavla_model::config::{
    ActionHeadConfig, AvaConfig, LlmConfig, ProcessorConfig, VitConfig, VlaConfig,
};
use avavla_train::config::{OptimizerKind, TauSchedule};
use avavla_train::grounding::GroundingConfig;
use avavla_train::{DataConfig, LoraConfig, LoraGroup, ModelSource, TrainConfig};

/// Keys whose value is a table of user-chosen names (documented as the key itself).
const FREE_FORM: [&str; 1] = ["grounding.colours"];

fn doc() -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/config.md");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A training config with every key present: the defaults of `for_preset`, plus every
/// optional key set (the combination need not pass validation: it is only serialised).
fn full_train_config() -> TrainConfig {
    let d = TrainConfig::for_preset("tiny", 1, 1);
    let features = FeatureMap::default();
    TrainConfig {
        model: ModelSource {
            preset: Some("tiny".to_string()),
            init_checkpoint: Some(PathBuf::from("runs/oft")),
            init_checkpoint_step: Some(1000),
            use_ava: Some(true),
            state_init: Some(true),
            film: Some(false),
            image_size: Some(64),
            proprio_dim: Some(4),
            action_dim: Some(4),
            ava_score_config: Some([1.0, -1.0, 1.0]),
            ava_neutral_start: Some(true),
            ava_gate: Some(true),
            ava_detach_inputs: Some(true),
        },
        data: DataConfig {
            features: FeatureMap {
                cameras: features.cameras,
                state: features.state,
                action: features.action,
            },
            unnorm_key: Some("libero_spatial_no_noops".to_string()),
            action_mask: Some(vec![true; 6].into_iter().chain([false]).collect()),
            start_stride: d.data.start_stride,
            allow_partial: d.data.allow_partial,
            max_start: Some(100),
            random_crop: true,
            crop_area: d.data.crop_area,
            frame_cache_mb: d.data.frame_cache_mb,
            decode_workers: d.data.decode_workers,
            prefetch_batches: d.data.prefetch_batches,
        },
        steps: d.steps,
        batch_size: d.batch_size,
        grad_accum: d.grad_accum,
        lr: d.lr,
        weight_decay: d.weight_decay,
        warmup_frac: d.warmup_frac,
        warmup_start: d.warmup_start,
        lr_floor: d.lr_floor,
        optimizer: Some(OptimizerKind::Adamw),
        muon_lr: d.muon_lr,
        muon_momentum: d.muon_momentum,
        adam_betas: d.adam_betas,
        adam_eps: d.adam_eps,
        max_grad_norm: d.max_grad_norm,
        window: d.window,
        detach_after: d.detach_after,
        lambda_omega: d.lambda_omega,
        omega_target: d.omega_target,
        tau_start: d.tau_start,
        tau_end: d.tau_end,
        tau_anneal_frac: d.tau_anneal_frac,
        tau_schedule: TauSchedule::Exponential,
        omega_follow: 1.0,
        train_prune_ratios: vec![0.0, 0.5],
        train_prune_from: 0.5,
        train_prune_paired: true,
        ava_from: 0.25,
        lora: LoraConfig {
            enabled: true,
            rank: d.lora.rank,
            alpha: d.lora.alpha,
            groups: vec![LoraGroup::Llm, LoraGroup::Vision],
        },
        grounding: Some(GroundingConfig {
            weight: 1.0,
            colours: BTreeMap::from([("red".to_string(), [200, 30, 30])]),
        }),
        checkpoint_every: d.checkpoint_every,
        keep_last: d.keep_last,
        seed: d.seed,
        log_every: d.log_every,
    }
}

/// A model config with every key present: `tiny` plus every optional key set.
fn full_model_config() -> VlaConfig {
    let d = VlaConfig::preset("tiny").unwrap();
    let vision = d
        .vision
        .iter()
        .map(|v| VitConfig {
            kind: v.kind,
            hidden: v.hidden,
            layers: v.layers,
            heads: v.heads,
            mlp_hidden: v.mlp_hidden,
            registers: v.registers,
            layer_scale_init: v.layer_scale_init,
            norm_eps: v.norm_eps,
            gelu: Some(v.gelu()),
        })
        .collect();
    let l = d.llm;
    let a = d.ava;
    VlaConfig {
        name: d.name,
        cameras: d.cameras,
        image_size: d.image_size,
        patch_size: d.patch_size,
        chunk_len: d.chunk_len,
        action_dim: d.action_dim,
        proprio_dim: d.proprio_dim,
        projector_hidden: d.projector_hidden,
        vision,
        llm: LlmConfig {
            vocab_size: l.vocab_size,
            hidden: l.hidden,
            layers: l.layers,
            heads: l.heads,
            kv_heads: l.kv_heads,
            mlp_hidden: l.mlp_hidden,
            rope_theta: l.rope_theta,
            rms_eps: l.rms_eps,
            qkv_bias: l.qkv_bias,
        },
        ava: AvaConfig {
            dim: a.dim,
            encoder_hidden: a.encoder_hidden,
            heads: a.heads,
            state_mlp_hidden: a.state_mlp_hidden,
            s_pos: a.s_pos,
            s_neg: a.s_neg,
            bias: a.bias,
            tau: a.tau,
            sink_tokens: vec![5, 21],
            state_layer: a.state_layer,
            rope_theta: a.rope_theta,
            key_position_offset: a.key_position_offset,
            neutral_start: true,
            gate: true,
            detach_inputs: true,
        },
        action_head: ActionHeadConfig {
            hidden: d.action_head.hidden,
            blocks: d.action_head.blocks,
        },
        use_ava: d.use_ava,
        state_init: d.state_init,
        film: true,
        processor: ProcessorConfig {
            prompt_suffix_token: Some(29871),
            center_crop_area: Some(0.9),
        },
    }
}

/// What a serialised config is made of: its tables (`[data]`, `[[vision]]`, as a TOML file
/// writes their headers) and its keys, dotted from the top (`data.random_crop`).
#[derive(Default)]
struct Keys {
    tables: BTreeSet<String>,
    keys: BTreeSet<String>,
}

impl Keys {
    fn of<T: serde::Serialize>(cfg: &T) -> Self {
        let value = toml::Value::try_from(cfg).expect("a config serialises to TOML");
        let mut keys = Keys::default();
        keys.walk("", &value);
        keys
    }

    fn walk(&mut self, path: &str, value: &toml::Value) {
        match value {
            toml::Value::Table(t) if !FREE_FORM.contains(&path) => {
                if !path.is_empty() {
                    self.tables.insert(format!("[{path}]"));
                }
                for (k, v) in t {
                    let child = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    self.walk(&child, v);
                }
            }
            toml::Value::Array(items)
                if !items.is_empty() && items.iter().all(|v| v.is_table()) =>
            {
                self.tables.insert(format!("[[{path}]]"));
                for item in items {
                    for (k, v) in item.as_table().expect("checked above") {
                        self.walk(&format!("{path}.{k}"), v);
                    }
                }
            }
            _ => {
                self.keys.insert(path.to_string());
            }
        }
    }

    /// The tables and keys `doc` does not name in backticks (`` `data.random_crop` ``).
    fn missing_from(&self, doc: &str) -> Vec<String> {
        self.tables
            .iter()
            .chain(&self.keys)
            .filter(|k| !doc.contains(&format!("`{k}`")))
            .cloned()
            .collect()
    }
}

/// The first cell of every table row of `doc` whose first cell is one backticked name:
/// the keys the page documents.
fn documented_keys(doc: &str) -> Vec<String> {
    doc.lines()
        .filter_map(|line| {
            let cell = line.strip_prefix('|')?.split('|').next()?.trim();
            let name = cell.strip_prefix('`')?.strip_suffix('`')?;
            (!name.contains('`')).then(|| name.to_string())
        })
        .collect()
}

/// Purpose: docs/config.md names every table and key of a training config and of a model
/// config with every optional key set, and its table rows name no key that neither has; a
/// page lacking a key's name is reported with that key.
#[test]
fn config_reference_names_every_key() {
    let doc = doc();
    let train = Keys::of(&full_train_config());
    let model = Keys::of(&full_model_config());

    // The walk sees the optional keys and the nested tables.
    for key in [
        "model.init_checkpoint_step",
        "data.features.cameras",
        "grounding.colours",
    ] {
        assert!(
            train.keys.contains(key),
            "{key} not walked: {:?}",
            train.keys
        );
    }
    for key in ["vision.gelu", "ava.s_pos", "processor.center_crop_area"] {
        assert!(
            model.keys.contains(key),
            "{key} not walked: {:?}",
            model.keys
        );
    }
    assert!(model.tables.contains("[[vision]]"));

    // Every key of both configs is named, and every key a table row documents exists in
    // one of them (a renamed or removed key leaves no stale row).
    let missing_train = train.missing_from(&doc);
    let missing_model = model.missing_from(&doc);
    let known: BTreeSet<&String> = train.keys.iter().chain(&model.keys).collect();
    let stale: Vec<String> = documented_keys(&doc)
        .into_iter()
        .filter(|k| !known.contains(k))
        .collect();
    assert!(
        missing_train.is_empty() && missing_model.is_empty() && stale.is_empty(),
        "docs/config.md is out of date (write each key as `key` in the first cell of its table's row):\n  \
         training-config keys missing: {missing_train:?}\n  \
         model-config keys missing: {missing_model:?}\n  \
         documented keys no config has: {stale:?}"
    );

    // The check can fail: a page without one key's name is caught, naming that key.
    let without = doc.replace("`data.random_crop`", "");
    assert_eq!(train.missing_from(&without), vec!["data.random_crop"]);
}
