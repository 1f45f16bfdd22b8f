//! The frames training reads, decoded to the model's size: per frame, every camera's
//! `3 x S x S` bytes (CHW), cameras side by side.
//!
//! A [`FrameStore`] holds them in an LRU cache bounded by `data.frame_cache_mb`. When the
//! whole dataset fits, every frame is decoded up front on all cores and nothing is ever
//! evicted (the tiny and quickstart datasets: decoding per step would cost more than their
//! steps). Otherwise the store *streams*: `data.decode_workers` threads decode ahead of the
//! trainer the frames of the next `data.prefetch_batches` micro-batches (known in advance:
//! the window order is a pure function of the seed), the trainer decodes itself whatever
//! is not there yet, and the least recently used frames make room. Memory then stays near
//! the budget whatever the dataset's size. Which frames a step sees, and their bytes, do not
//! depend on the mode.

use std::collections::HashSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

use avavla_data::{Dataset, RgbImage};
use lru::LruCache;

use crate::error::{Result, TrainError};

/// One decoded frame: every camera's CHW bytes at the model's size.
pub type Frame = Arc<Vec<u8>>;

/// What the store did: decode work against what training consumed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameStats {
    /// False: every frame was decoded up front.
    pub streaming: bool,
    /// Frames decoded (by the workers and by the trainer itself).
    pub decoded: u64,
    /// Seconds spent decoding, summed over threads.
    pub decode_seconds: f64,
    /// Frames handed to training steps.
    pub served: u64,
    /// Frames the trainer had to decode itself or wait for (not prefetched in time).
    pub misses: u64,
    /// Seconds the trainer spent decoding or waiting for frames.
    pub stall_seconds: f64,
    /// Most bytes the cache held at once.
    pub peak_bytes: usize,
}

type Key = (usize, usize);

struct State {
    cache: LruCache<Key, Frame>,
    bytes: usize,
    /// Frames a thread is decoding right now.
    pending: HashSet<Key>,
    stats: FrameStats,
}

struct Shared {
    /// The dataset with its cameras when streaming ([`without_cameras`] otherwise).
    dataset: Dataset,
    size: usize,
    budget: usize,
    state: Mutex<State>,
    ready: Condvar,
    /// The micro-batch the trainer is loading: workers drop the jobs of earlier ones (a
    /// queue behind the trainer would only decode frames no step will ask for again).
    now: AtomicU64,
}

/// The micro-batch, episode and frames of one window, for a worker to decode.
type Job = (u64, usize, Vec<usize>);

/// Decoded frames (or why not), and the seconds the decoding took.
type DecodeResult = (Result<Vec<Vec<u8>>>, f64);

/// `dataset` without its cameras' frames (PNG bytes, video places): what training keeps of
/// it once the frames are decoded.
pub(crate) fn without_cameras(dataset: &Dataset) -> Dataset {
    let episodes = dataset
        .episodes
        .iter()
        .map(|e| {
            let mut e = e.clone();
            e.cameras = Vec::new();
            e
        })
        .collect();
    Dataset {
        root: dataset.root.clone(),
        info: dataset.info.clone(),
        feature_map: dataset.feature_map.clone(),
        tasks: dataset.tasks.clone(),
        episodes,
        state_dim: dataset.state_dim,
        action_dim: dataset.action_dim,
        image_shapes: dataset.image_shapes.clone(),
    }
}

/// See the module docs.
pub struct FrameStore {
    shared: Arc<Shared>,
    jobs: Option<Mutex<mpsc::Sender<Job>>>,
    workers: Vec<JoinHandle<()>>,
}

impl FrameStore {
    /// Decodes everything now when `dataset`'s frames fit `budget_bytes`, else starts
    /// `workers` decoding threads (0: one per core but one).
    pub fn new(
        dataset: &Dataset,
        size: usize,
        budget_bytes: usize,
        workers: usize,
    ) -> Result<Self> {
        let per_frame = dataset.num_cameras() * 3 * size * size;
        let total = dataset.num_frames() * per_frame;
        let streaming = total > budget_bytes;
        let shared = Arc::new(Shared {
            dataset: if streaming {
                dataset.clone()
            } else {
                without_cameras(dataset)
            },
            size,
            budget: if streaming { budget_bytes } else { usize::MAX },
            state: Mutex::new(State {
                cache: LruCache::unbounded(),
                bytes: 0,
                pending: HashSet::new(),
                stats: FrameStats {
                    streaming,
                    ..FrameStats::default()
                },
            }),
            ready: Condvar::new(),
            now: AtomicU64::new(0),
        });
        let mut store = FrameStore {
            shared,
            jobs: None,
            workers: Vec::new(),
        };
        if streaming {
            // Frames are decoded only when training reaches them: read every video file's
            // packets now, so that a file cut short stops the run before its first step.
            let mut ends = std::collections::HashMap::new();
            for ep in &dataset.episodes {
                ep.check_video_packets(&mut ends)?;
            }
            store.start_workers(workers);
        } else {
            store.decode_everything(dataset)?;
        }
        Ok(store)
    }

    pub fn stats(&self) -> FrameStats {
        self.shared.lock().stats.clone()
    }

    /// Asks the workers for the frames of a window of micro-batch `batch` (no-op when
    /// everything is resident).
    pub fn prefetch(&self, batch: u64, episode: usize, frames: Vec<usize>) {
        if let Some(jobs) = &self.jobs {
            // A send fails only once the workers are gone; the trainer then decodes itself.
            let _ = jobs
                .lock()
                .expect("job queue")
                .send((batch, episode, frames));
        }
    }

    /// Tells the workers that the trainer is loading micro-batch `batch`.
    pub fn now_at(&self, batch: u64) {
        self.shared.now.store(batch, Ordering::Relaxed);
    }

    /// The frames of `episode` at `frames`, decoding (or waiting for) any not cached.
    pub fn get(&self, episode: usize, frames: &[usize]) -> Result<Vec<Frame>> {
        let shared = &self.shared;
        let started = Instant::now();
        let mut out: Vec<Option<Frame>> = vec![None; frames.len()];
        let mut state = shared.lock();
        // Frames not cached when asked for (decoded here or waited for).
        let mut missed: Option<usize> = None;
        loop {
            for (slot, &f) in out.iter_mut().zip(frames) {
                if slot.is_none() {
                    *slot = state.cache.get(&(episode, f)).cloned();
                }
            }
            let missing: Vec<usize> = (0..frames.len()).filter(|&i| out[i].is_none()).collect();
            if missing.is_empty() {
                break;
            }
            missed.get_or_insert(missing.len());
            let wanted: Vec<usize> = missing.iter().map(|&i| frames[i]).collect();
            let mine = claim(&mut state, episode, &wanted);
            if mine.is_empty() {
                // Another thread is decoding them: wait for it to finish.
                state = shared.ready.wait(state).expect("frame cache");
                continue;
            }
            drop(state);
            let decoded = shared.decode(&shared.dataset, episode, &mine);
            state = shared.lock();
            // Kept from the decode itself, so that a budget smaller than one request
            // (evicting them at once) still makes progress.
            for (f, frame) in mine
                .iter()
                .zip(shared.finish(&mut state, episode, &mine, decoded)?)
            {
                for (slot, _) in out.iter_mut().zip(frames).filter(|(_, g)| *g == f) {
                    *slot = Some(frame.clone());
                }
            }
        }
        state.stats.served += frames.len() as u64;
        if let Some(n) = missed {
            state.stats.misses += n as u64;
            state.stats.stall_seconds += started.elapsed().as_secs_f64();
        }
        Ok(out.into_iter().map(|f| f.expect("filled above")).collect())
    }

    fn start_workers(&mut self, workers: usize) {
        let n = match workers {
            0 => {
                std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(1).max(1))
            }
            n => n,
        };
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        for _ in 0..n {
            let (shared, rx) = (self.shared.clone(), rx.clone());
            self.workers.push(std::thread::spawn(move || loop {
                let job = rx.lock().expect("job queue").recv();
                let Ok((batch, episode, frames)) = job else {
                    return;
                };
                if batch >= shared.now.load(Ordering::Relaxed) {
                    shared.prefetch(episode, &frames);
                }
            }));
        }
        self.jobs = Some(Mutex::new(tx));
    }

    /// Every frame of every episode of `dataset`, episodes spread over the cores.
    fn decode_everything(&self, dataset: &Dataset) -> Result<()> {
        let shared = &self.shared;
        let n = dataset.episodes.len();
        let threads = std::thread::available_parallelism()
            .map_or(1, |t| t.get())
            .min(n.max(1));
        std::thread::scope(|scope| -> Result<()> {
            let handles: Vec<_> = (0..threads)
                .map(|k| {
                    scope.spawn(move || -> Result<()> {
                        for e in (k..n).step_by(threads) {
                            let all: Vec<usize> = (0..dataset.episodes[e].frames).collect();
                            let decoded = shared.decode(dataset, e, &all);
                            shared.finish(&mut shared.lock(), e, &all, decoded)?;
                        }
                        Ok(())
                    })
                })
                .collect();
            for h in handles {
                h.join().expect("decoder thread panicked")?;
            }
            Ok(())
        })
    }
}

impl Drop for FrameStore {
    fn drop(&mut self) {
        self.jobs = None; // closes the queue: the workers return
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// Marks those of `missing` that no thread is decoding as this thread's, and returns them.
fn claim(state: &mut State, episode: usize, missing: &[usize]) -> Vec<usize> {
    missing
        .iter()
        .copied()
        .filter(|&f| state.pending.insert((episode, f)))
        .collect()
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().expect("frame cache")
    }

    /// A worker's job: the window's frames that are neither cached nor being decoded.
    fn prefetch(&self, episode: usize, frames: &[usize]) {
        let mine = {
            let mut state = self.lock();
            let missing: Vec<usize> = frames
                .iter()
                .copied()
                .filter(|&f| !state.cache.contains(&(episode, f)))
                .collect();
            claim(&mut state, episode, &missing)
        };
        if mine.is_empty() {
            return;
        }
        let decoded = self.decode(&self.dataset, episode, &mine);
        // A failure is left to the trainer, which decodes the frame itself and reports it.
        let _ = self.finish(&mut self.lock(), episode, &mine, decoded);
    }

    /// Decodes `frames` of `episode` of `dataset` (no lock held), with the seconds it took.
    fn decode(&self, dataset: &Dataset, episode: usize, frames: &[usize]) -> DecodeResult {
        let started = Instant::now();
        let out = decode_frames(dataset, episode, frames, self.size);
        (out, started.elapsed().as_secs_f64())
    }

    /// Caches what a decode gave, evicting the least recently used frames over the budget,
    /// releases the claim on `frames` and wakes the threads waiting for them; returns the
    /// decoded frames.
    fn finish(
        &self,
        state: &mut State,
        episode: usize,
        frames: &[usize],
        (decoded, seconds): DecodeResult,
    ) -> Result<Vec<Frame>> {
        for &f in frames {
            state.pending.remove(&(episode, f));
        }
        self.ready.notify_all();
        let decoded: Vec<Frame> = decoded?.into_iter().map(Arc::new).collect();
        state.stats.decoded += frames.len() as u64;
        state.stats.decode_seconds += seconds;
        for (&f, frame) in frames.iter().zip(&decoded) {
            state.bytes += frame.len();
            if let Some((_, old)) = state.cache.push((episode, f), frame.clone()) {
                state.bytes -= old.len();
            }
        }
        state.stats.peak_bytes = state.stats.peak_bytes.max(state.bytes);
        while state.bytes > self.budget {
            match state.cache.pop_lru() {
                Some((_, old)) => state.bytes -= old.len(),
                None => break,
            }
        }
        Ok(decoded)
    }
}

/// The budget in bytes of `megabytes`, refusing one too small to hold `needed` bytes (the
/// frames of the micro-batches prefetched ahead plus the one in use).
pub(crate) fn budget_bytes(megabytes: usize, needed: usize) -> Result<usize> {
    let bytes = megabytes.saturating_mul(1 << 20);
    if bytes < needed {
        return Err(TrainError::mismatch(
            "data.frame_cache_mb",
            format!(
                "{megabytes} MB cannot hold the frames of the micro-batches prefetched ahead \
                 ({} MB at least)",
                needed.div_ceil(1 << 20)
            ),
        ));
    }
    Ok(bytes)
}

/// Episode `e`'s `frames`, each as every camera's CHW bytes of `size` x `size` (resized
/// when the dataset's images have another size).
pub(crate) fn decode_frames(
    ds: &Dataset,
    e: usize,
    frames: &[usize],
    size: usize,
) -> Result<Vec<Vec<u8>>> {
    let ep = &ds.episodes[e];
    let hw = size * size;
    let mut out = Vec::with_capacity(frames.len());
    for (&f, images) in frames.iter().zip(ep.images_of(frames)?) {
        let mut buf = Vec::with_capacity(images.len() * 3 * hw);
        for img in images {
            let img = resized(img, size).map_err(|found| {
                TrainError::mismatch(
                    format!("dataset {} episode {}", ds.root.display(), ep.index),
                    format!("frame {f}: {found}"),
                )
            })?;
            img.push_chw(&mut buf);
        }
        out.push(buf);
    }
    Ok(out)
}

/// `img` resized to `size`, or what it was when its bytes do not make an image.
fn resized(img: RgbImage, size: usize) -> std::result::Result<RgbImage, String> {
    let (h, w, n) = (img.height, img.width, img.data.len());
    img.resized(size)
        .ok_or_else(|| format!("{h}x{w} image of {n} bytes"))
}
