//! `avavla_serve`: the AVA-VLA policy server.
//!
//! One process serves a checkpoint to two kinds of clients on one port: the openpi
//! websocket protocol at `/` (wire-compatible with the `openpi-client` package: metadata
//! frame first, then msgpack-numpy request / response) and OpenVLA-OFT's `POST /act`
//! (json-numpy). Requests from all connections are stepped together by one model worker
//! with dynamic batching, each episode with its own recurrent state; see [`episodes`] for
//! when an episode starts. Modules: [`protocol`] (msgpack-numpy, json-numpy), [`observation`]
//! (key mapping, image and proprio preprocessing, action un-normalisation), [`batcher`]
//! (worker thread and queue), [`episodes`] (the episode convention), [`metrics`]
//! (Prometheus), [`server`] (routes, sessions, shutdown), [`options`] (CLI and config),
//! [`error`].
//!
//! Embedding: [`Server::bind`] takes an in-memory model and optional statistics, so tests
//! run a server on port 0 and stop it with its [`ShutdownHandle`]; [`serve`] is the CLI path
//! (load a checkpoint directory, listen, stop on SIGINT / SIGTERM).

pub mod batcher;
pub mod episodes;
pub mod error;
pub mod metrics;
pub mod observation;
pub mod options;
pub mod protocol;
pub mod server;

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use avavla_data::{DatasetStatistics, UnnormStatistics, STATISTICS_FILE};
use avavla_model::hf::HfOptions;
use avavla_model::VlaModel;
use candle_core::{DType, Device};

pub use error::{RequestError, ServeError};
pub use observation::ObservationMapping;
pub use options::{OftArgs, ServeOptions, ServerConfig};
pub use server::{Server, ShutdownHandle};

/// Loads a checkpoint directory onto `device` in f32 and its statistics when present (see
/// [`DatasetStatistics::for_checkpoint`]; none is logged as a warning: actions are then
/// served normalised).
pub fn load_checkpoint(
    dir: &Path,
    unnorm_key: Option<&str>,
    device: &Device,
) -> Result<(Arc<VlaModel>, Option<UnnormStatistics>), ServeError> {
    load_checkpoint_with(dir, unnorm_key, device, DType::F32, &HfOptions::default())
}

/// [`load_checkpoint`], the model in `dtype` ([`VlaModel::load_as`]); `hf` applies to an
/// OpenVLA-OFT directory.
pub fn load_checkpoint_with(
    dir: &Path,
    unnorm_key: Option<&str>,
    device: &Device,
    dtype: DType,
    hf: &HfOptions,
) -> Result<(Arc<VlaModel>, Option<UnnormStatistics>), ServeError> {
    let model =
        VlaModel::load_as(dir, device, dtype, hf).map_err(|source| ServeError::Checkpoint {
            dir: dir.to_path_buf(),
            source: Box::new(source),
        })?;
    let found =
        DatasetStatistics::for_checkpoint(dir).map_err(|source| ServeError::Statistics {
            path: dir.join(STATISTICS_FILE),
            source: Box::new(source),
        })?;
    let stats = if let Some((all, path)) = found {
        let chosen = all
            .select(unnorm_key)
            .map_err(|e| ServeError::Config(format!("{}: {e}", path.display())))?;
        Some(chosen.clone())
    } else {
        let path = dir.join(STATISTICS_FILE);
        if unnorm_key.is_some() {
            return Err(ServeError::Config(format!(
                "--unnorm-key given but {} does not exist",
                path.display()
            )));
        }
        tracing::warn!(
            path = %path.display(),
            "no dataset statistics: proprio is taken as already normalised and actions are served in the normalised [-1, 1] space"
        );
        None
    };
    Ok((Arc::new(model), stats))
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received, shutting down"),
        _ = term => tracing::info!("SIGTERM received, shutting down"),
    }
}

/// `avavla serve`: loads `opts.checkpoint` onto `device` in `dtype`, listens on
/// `opts.host:opts.port` and serves until SIGINT / SIGTERM, finishing the requests in
/// flight.
pub async fn serve(opts: ServeOptions, device: Device, dtype: DType) -> anyhow::Result<()> {
    serve_until(opts, device, dtype, shutdown_signal()).await
}

/// [`serve`] with the stop condition given by the caller instead of the signals.
pub async fn serve_until(
    opts: ServeOptions,
    device: Device,
    dtype: DType,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let config = opts.server_config()?;
    config.validate()?;
    let dir = opts.checkpoint.clone();
    let key = opts.unnorm_key.clone();
    let hf = opts.oft.options();
    let (model, stats) = tokio::task::spawn_blocking(move || {
        load_checkpoint_with(&dir, key.as_deref(), &device, dtype, &hf)
    })
    .await
    .context("checkpoint loading task failed")??;
    tracing::info!(
        checkpoint = %opts.checkpoint.display(),
        model = %model.config().name,
        statistics = stats.is_some(),
        "checkpoint loaded"
    );
    let server = Server::bind(model, stats, config, (opts.host.as_str(), opts.port)).await?;
    let handle = server.shutdown_handle();
    tokio::spawn(async move {
        stop.await;
        handle.shutdown();
    });
    server.run().await?;
    Ok(())
}
