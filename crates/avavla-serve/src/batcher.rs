//! Dynamic batching: one model worker thread and the bounded queue in front of it.
//!
//! Candle's forward pass is blocking, CPU-heavy code, so it runs on a dedicated OS thread,
//! never on the tokio runtime's threads (which must keep serving sockets while the model
//! works). Sessions send a [`Job`] (the observation plus the episode's [`EpisodeState`],
//! handed over by value) and await a oneshot reply carrying the actions and the advanced
//! state back. The worker takes the first queued job, then gathers more until `window`
//! after the first job was *enqueued* (jobs that piled up while the model was busy are
//! taken at once, without waiting) or `max_batch` is reached, and steps them together
//! through [`VlaModel::step_batch`], each with its own state. If a batch fails, its jobs
//! are retried one by one so that a single bad observation fails only its own request.
//! Back-pressure: the queue holds `queue_capacity` jobs; a full queue makes `step` wait up
//! to `enqueue_timeout` for a slot and then fail with [`RequestError::Busy`]. Jobs whose
//! client went away before the worker reached them are skipped.

use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avavla_model::{EpisodeState, Observation, StepOptions, StepOutput, VlaModel};
use tokio::sync::{mpsc, oneshot};

use crate::error::{RequestError, ServeError};
use crate::metrics::Metrics;

#[derive(Debug, Clone)]
pub struct BatcherConfig {
    /// How long the first job of a batch may wait for company.
    pub window: Duration,
    pub max_batch: usize,
    pub queue_capacity: usize,
    /// How long `step` waits for a free queue slot before answering "server busy".
    pub enqueue_timeout: Duration,
    pub step: StepOptions,
}

/// What one episode gets back from the worker.
#[derive(Debug)]
pub struct StepResult {
    /// L_c x D actions in the normalised space.
    pub actions: Vec<Vec<f32>>,
    /// The episode's state after this step.
    pub state: EpisodeState,
    /// Duration of the model call this step was part of.
    pub infer_ms: f64,
    /// Time the job spent in the queue before the model call started.
    pub queue_ms: f64,
    pub batch_size: usize,
}

type Reply = oneshot::Sender<Result<StepResult, RequestError>>;

struct Job {
    obs: Observation,
    state: EpisodeState,
    enqueued: Instant,
    reply: Reply,
}

/// Handle to the model worker; shared by every session.
pub struct Batcher {
    tx: Mutex<Option<mpsc::Sender<Job>>>,
    worker: Mutex<Option<JoinHandle<()>>>,
    cfg: BatcherConfig,
}

impl std::fmt::Debug for Batcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher")
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl Batcher {
    pub fn start(
        model: Arc<VlaModel>,
        cfg: BatcherConfig,
        metrics: Arc<Metrics>,
    ) -> Result<Self, ServeError> {
        if cfg.max_batch == 0 || cfg.queue_capacity == 0 {
            return Err(ServeError::Config(
                "max batch and queue capacity must be at least 1".into(),
            ));
        }
        let (tx, rx) = mpsc::channel(cfg.queue_capacity);
        let worker_cfg = cfg.clone();
        let worker = std::thread::Builder::new()
            .name("avavla-model".into())
            .spawn(move || worker_loop(model, rx, worker_cfg, metrics))?;
        Ok(Self {
            tx: Mutex::new(Some(tx)),
            worker: Mutex::new(Some(worker)),
            cfg,
        })
    }

    pub fn config(&self) -> &BatcherConfig {
        &self.cfg
    }

    /// Steps one episode; resolves once the batch holding it has run.
    pub async fn step(
        &self,
        obs: Observation,
        state: EpisodeState,
    ) -> Result<StepResult, RequestError> {
        let tx = self
            .tx
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .ok_or(RequestError::ShuttingDown)?;
        let (reply, rx) = oneshot::channel();
        let job = Job {
            obs,
            state,
            enqueued: Instant::now(),
            reply,
        };
        // `timeout` polls the send once before looking at the clock, so a zero timeout
        // still enqueues whenever there is room.
        match tokio::time::timeout(self.cfg.enqueue_timeout, tx.send(job)).await {
            Err(_) => {
                return Err(RequestError::Busy {
                    waited_ms: self.cfg.enqueue_timeout.as_millis() as u64,
                })
            }
            Ok(Err(_)) => return Err(RequestError::ShuttingDown),
            Ok(Ok(())) => {}
        }
        drop(tx);
        rx.await
            .map_err(|_| RequestError::Model("the model worker stopped".into()))?
    }

    /// Stops accepting jobs; the worker finishes what is queued and exits.
    pub fn close(&self) {
        self.tx.lock().unwrap_or_else(|p| p.into_inner()).take();
    }

    /// Blocks until the worker thread has exited (after [`Batcher::close`]).
    pub fn join(&self) {
        let handle = self.worker.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(h) = handle {
            if h.join().is_err() {
                tracing::error!("the model worker thread panicked");
            }
        }
    }
}

fn worker_loop(
    model: Arc<VlaModel>,
    mut rx: mpsc::Receiver<Job>,
    cfg: BatcherConfig,
    metrics: Arc<Metrics>,
) {
    // A tiny runtime of this thread's own, only to wait on the channel with a deadline;
    // the model call itself runs outside `block_on`.
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            tracing::error!(error = %e, "cannot start the model worker's timer runtime");
            return;
        }
    };
    tracing::debug!(?cfg, "model worker started");
    while let Some(first) = rt.block_on(rx.recv()) {
        let deadline = first.enqueued + cfg.window;
        let mut batch = vec![first];
        while batch.len() < cfg.max_batch {
            match rx.try_recv() {
                Ok(job) => {
                    batch.push(job);
                    continue;
                }
                Err(mpsc::error::TryRecvError::Disconnected) => break,
                Err(mpsc::error::TryRecvError::Empty) => {}
            }
            if Instant::now() >= deadline {
                break;
            }
            // The timer must be created inside the runtime, hence the async block.
            match rt.block_on(async { tokio::time::timeout_at(deadline.into(), rx.recv()).await }) {
                Ok(Some(job)) => batch.push(job),
                Ok(None) | Err(_) => break,
            }
        }
        run_batch(&model, batch, &cfg.step, &metrics);
    }
    tracing::debug!("model worker stopped");
}

/// One model call; a panic inside candle becomes an error instead of killing the worker.
fn step_group(
    model: &VlaModel,
    obs: &[Observation],
    states: &mut [EpisodeState],
    opts: &StepOptions,
) -> Result<Vec<StepOutput>, String> {
    match std::panic::catch_unwind(AssertUnwindSafe(|| model.step_batch(obs, states, opts))) {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(e)) => Err(e.to_string()),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!(panic = %msg, "model step panicked");
            Err(format!("the model step panicked: {msg}"))
        }
    }
}

/// Where a job's result goes, and when the job was enqueued.
type Waiting = (Reply, Instant);

/// Steps a gathered batch and answers its jobs; if the batch fails, its episodes are
/// retried one by one.
fn run_batch(model: &VlaModel, batch: Vec<Job>, opts: &StepOptions, metrics: &Metrics) {
    let (obs, states, mut replies) = live_jobs(batch);
    if obs.is_empty() {
        return;
    }
    let n = obs.len();
    let started = Instant::now();
    // step_batch advances states in place; keep the inputs for the one-by-one retry.
    let mut next = states.clone();
    let result = step_group(model, &obs, &mut next, opts);
    let secs = started.elapsed().as_secs_f64();
    match result {
        Ok(outs) => {
            metrics.batch(n, secs);
            for ((out, state), (reply, enqueued)) in outs.into_iter().zip(next).zip(replies) {
                let _ = reply.send(Ok(StepResult {
                    actions: out.actions,
                    state,
                    infer_ms: secs * 1e3,
                    queue_ms: started.saturating_duration_since(enqueued).as_secs_f64() * 1e3,
                    batch_size: n,
                }));
            }
        }
        Err(e) if n == 1 => {
            let (reply, _) = replies.pop().expect("one reply");
            let _ = reply.send(Err(RequestError::Model(e)));
        }
        Err(e) => {
            tracing::warn!(batch = n, error = %e, "batched step failed; retrying its episodes one by one");
            retry_one_by_one(model, obs, states, replies, opts, metrics);
        }
    }
}

/// The jobs whose client is still waiting, split into the model's inputs and the replies.
fn live_jobs(batch: Vec<Job>) -> (Vec<Observation>, Vec<EpisodeState>, Vec<Waiting>) {
    let mut obs = Vec::with_capacity(batch.len());
    let mut states = Vec::with_capacity(batch.len());
    let mut replies = Vec::with_capacity(batch.len());
    for job in batch {
        if job.reply.is_closed() {
            continue;
        }
        obs.push(job.obs);
        states.push(job.state);
        replies.push((job.reply, job.enqueued));
    }
    (obs, states, replies)
}

/// Steps each episode of a failed batch on its own, so that only a bad observation
/// fails its request.
fn retry_one_by_one(
    model: &VlaModel,
    obs: Vec<Observation>,
    states: Vec<EpisodeState>,
    replies: Vec<Waiting>,
    opts: &StepOptions,
    metrics: &Metrics,
) {
    for ((o, mut state), (reply, enqueued)) in obs.into_iter().zip(states).zip(replies) {
        let t = Instant::now();
        let res = step_group(
            model,
            std::slice::from_ref(&o),
            std::slice::from_mut(&mut state),
            opts,
        );
        let secs = t.elapsed().as_secs_f64();
        let msg = match res {
            Ok(mut out) => {
                metrics.batch(1, secs);
                Ok(StepResult {
                    actions: out.remove(0).actions,
                    state,
                    infer_ms: secs * 1e3,
                    queue_ms: t.saturating_duration_since(enqueued).as_secs_f64() * 1e3,
                    batch_size: 1,
                })
            }
            Err(e) => Err(RequestError::Model(e)),
        };
        let _ = reply.send(msg);
    }
}
