//! Server settings. [`ServeOptions`] is what `avavla serve` takes on the command line
//! (a `clap::Args` to flatten into the CLI): where the checkpoint is and where to listen,
//! plus the [`ServerConfig`] that everything past loading needs. [`ServerConfig`] is also
//! what tests and embedders pass with an in-memory model. Defaults live in one place, the
//! clap attributes, and `ServerConfig::default()` is derived from them, so the library and
//! the CLI can never disagree.

use std::path::PathBuf;
use std::time::Duration;

use avavla_model::hf::{AvaOptions, HfOptions};
use avavla_model::vla::Pruning;
use avavla_model::StepOptions;
use clap::Parser;

use crate::batcher::BatcherConfig;
use crate::error::ServeError;
use crate::observation::ObservationMapping;

/// `avavla serve --checkpoint DIR [--host H] [--port P] [...]`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeOptions {
    /// Checkpoint directory: avavla's (config.toml, model.safetensors, tokenizer.json) or
    /// OpenVLA-OFT's as its fine-tuning script writes it (config.json, shards, .pt files),
    /// and optionally dataset_statistics.json (without it actions are served un-normalised).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Entry of dataset_statistics.json to use; needed only when it has several.
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// Observation mapping file (.json, else TOML) with `images`, `state`, `prompt`,
    /// `rotate_180`; the default is openpi's LIBERO keys.
    #[arg(long)]
    pub observation_map: Option<PathBuf>,
    /// Rotate every camera image by 180 degrees (raw LIBERO renders are upside down).
    #[arg(long)]
    pub rotate_180: bool,
    #[command(flatten)]
    pub oft: OftArgs,
    #[command(flatten)]
    pub server: ServerConfig,
}

/// What an OpenVLA-OFT checkpoint directory does not record (ignored for avavla's own):
/// the defaults are OFT's LIBERO evaluation's ([`HfOptions::default`]).
#[derive(Debug, Clone, clap::Args)]
pub struct OftArgs {
    /// Training step of the `action_head--{step}_checkpoint.pt` / `proprio_projector--...`
    /// files to load (default: the newest).
    #[arg(long)]
    pub step: Option<u64>,
    /// The model's cameras, in the order of its images (OFT's `num_images_in_input`).
    #[arg(long, value_delimiter = ',', default_values_t = HfOptions::default().cameras)]
    pub oft_cameras: Vec<String>,
    /// Actions per chunk (OFT's `NUM_ACTIONS_CHUNK`).
    #[arg(long, default_value_t = HfOptions::default().chunk_len)]
    pub oft_chunk: usize,
    /// Leave out the 90 % center crop (OFT's `center_crop = False`).
    #[arg(long)]
    pub no_center_crop: bool,
    /// AVA-VLA: the generator's `score_config`, s_pos,s_neg,bias (LIBERO 1.9,0.1,0;
    /// CALVIN 1,-1,1).
    #[arg(long, default_value = "1.9,0.1,0", value_parser = parse_score_config, allow_hyphen_values = true)]
    pub ava_score_config: (f64, f64, f64),
    /// AVA-VLA: the visual tokens clamped to omega >= 1 (the release's `sink_ids`;
    /// default: its LIBERO ones, 68,75,180,187,324,331,436,443).
    #[arg(long, value_delimiter = ',')]
    pub ava_sink_tokens: Option<Vec<usize>>,
}

impl Default for OftArgs {
    /// The flags' defaults: [`HfOptions::default`].
    fn default() -> Self {
        let d = HfOptions::default();
        Self {
            step: d.step,
            oft_cameras: d.cameras,
            oft_chunk: d.chunk_len,
            no_center_crop: !d.center_crop,
            ava_score_config: d.ava.score,
            ava_sink_tokens: d.ava.sink_tokens,
        }
    }
}

/// `s_pos,s_neg,bias`, three numbers.
fn parse_score_config(text: &str) -> Result<(f64, f64, f64), String> {
    let values = text
        .split(',')
        .map(|v| v.trim().parse::<f64>().map_err(|e| format!("{v:?}: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    match values[..] {
        [p, n, b] => Ok((p, n, b)),
        _ => Err(format!(
            "expected three numbers s_pos,s_neg,bias, found {}",
            values.len()
        )),
    }
}

impl OftArgs {
    pub fn options(&self) -> HfOptions {
        HfOptions {
            step: self.step,
            cameras: self.oft_cameras.clone(),
            chunk_len: self.oft_chunk,
            center_crop: !self.no_center_crop,
            ava: AvaOptions {
                score: self.ava_score_config,
                sink_tokens: self.ava_sink_tokens.clone(),
            },
        }
    }
}

impl ServeOptions {
    /// The server settings with the mapping file and `--rotate-180` applied.
    pub fn server_config(&self) -> Result<ServerConfig, ServeError> {
        let mut cfg = self.server.clone();
        if let Some(path) = &self.observation_map {
            cfg.mapping = ObservationMapping::from_file(path)?;
        }
        if self.rotate_180 {
            cfg.mapping.rotate_180 = true;
        }
        Ok(cfg)
    }
}

/// Everything the running server needs besides the model and the statistics.
#[derive(Debug, Clone, clap::Args)]
pub struct ServerConfig {
    /// Fraction of visual tokens pruned from the LLM sequence, in [0, 1).
    #[arg(long = "prune", default_value_t = 0.0)]
    pub prune_ratio: f64,
    /// Which tokens pruning takes: `avavla` (the highest by omega stay, the others leave
    /// the sequence) or `released` (the AVA-VLA release's rule: the lowest before the sink
    /// clamp get omega 0 and stay in the sequence).
    #[arg(long, default_value = "avavla")]
    pub prune_rule: avavla_model::vla::PruneRule,
    /// Websocket sessions served at once; further connections get HTTP 503.
    #[arg(long, default_value_t = 64)]
    pub max_sessions: usize,
    /// How long a request may wait for others to batch with, in milliseconds.
    #[arg(long, default_value_t = 3.0)]
    pub batch_window_ms: f64,
    /// Most episodes stepped in one model call (1 disables batching).
    #[arg(long, default_value_t = 32)]
    pub max_batch: usize,
    /// Requests that may wait for the model worker.
    #[arg(long, default_value_t = 256)]
    pub queue_capacity: usize,
    /// How long a request waits for a queue slot before "server busy", in milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub queue_timeout_ms: u64,
    /// Largest websocket frame or /act body accepted, in bytes.
    #[arg(long, default_value_t = 16 * 1024 * 1024)]
    pub max_frame_bytes: usize,
    /// /act episodes (requests with an `episode_id`) kept at once; least recently used go.
    #[arg(long, default_value_t = 1024)]
    pub act_max_episodes: usize,
    /// /act episodes unused for this many seconds are forgotten.
    #[arg(long, default_value_t = 600)]
    pub act_episode_ttl_s: u64,
    /// Set from `--observation-map` / `--rotate-180` by [`ServeOptions::server_config`].
    #[arg(skip)]
    pub mapping: ObservationMapping,
}

/// Lets `ServerConfig::default()` reuse the clap defaults.
#[derive(Parser)]
struct DefaultsOnly {
    #[command(flatten)]
    cfg: ServerConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        DefaultsOnly::parse_from(["avavla-serve"]).cfg
    }
}

impl ServerConfig {
    pub fn validate(&self) -> Result<(), ServeError> {
        let bad = |m: String| Err(ServeError::Config(m));
        self.pruning()?;
        if self.max_sessions == 0 || self.max_sessions > u32::MAX as usize >> 4 {
            return bad(format!(
                "--max-sessions must be in 1..={}, found {}",
                u32::MAX >> 4,
                self.max_sessions
            ));
        }
        if !(self.batch_window_ms.is_finite()
            && self.batch_window_ms >= 0.0
            && self.batch_window_ms <= 10_000.0)
        {
            return bad(format!(
                "--batch-window-ms must be in [0, 10000], found {}",
                self.batch_window_ms
            ));
        }
        if self.max_batch == 0 || self.queue_capacity == 0 || self.act_max_episodes == 0 {
            return bad(
                "--max-batch, --queue-capacity and --act-max-episodes must be at least 1".into(),
            );
        }
        if self.max_frame_bytes < 1024 {
            return bad(format!(
                "--max-frame-bytes must be at least 1024, found {}",
                self.max_frame_bytes
            ));
        }
        Ok(())
    }

    /// `--prune` and `--prune-rule`; the error names the flag.
    pub fn pruning(&self) -> Result<Pruning, ServeError> {
        Pruning::new(self.prune_ratio, self.prune_rule)
            .map_err(|e| ServeError::Config(format!("--prune: {e}")))
    }

    pub fn batcher(&self) -> Result<BatcherConfig, ServeError> {
        Ok(BatcherConfig {
            window: Duration::from_secs_f64(self.batch_window_ms / 1e3),
            max_batch: self.max_batch,
            queue_capacity: self.queue_capacity,
            enqueue_timeout: Duration::from_millis(self.queue_timeout_ms),
            step: StepOptions {
                pruning: self.pruning()?,
                ..StepOptions::default()
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeOptions,
    }

    #[test]
    fn cli_flags_and_defaults() {
        let cli = Cli::parse_from([
            "x",
            "--checkpoint",
            "ck",
            "--port",
            "9000",
            "--prune",
            "0.5",
            "--max-sessions",
            "3",
        ]);
        assert_eq!(cli.serve.port, 9000);
        assert_eq!(cli.serve.host, "127.0.0.1");
        assert_eq!(cli.serve.server.prune_ratio, 0.5);
        assert_eq!(cli.serve.server.max_sessions, 3);
        let d = ServerConfig::default();
        assert_eq!(
            (d.max_batch, d.batch_window_ms, d.max_frame_bytes),
            (32, 3.0, 16 << 20)
        );
        assert_eq!(d.mapping, ObservationMapping::default());
        d.validate().unwrap();
        assert!(ServerConfig {
            prune_ratio: 1.0,
            ..d
        }
        .validate()
        .is_err());
    }
}
