//! Writer of LeRobot v3.0 datasets with PNG image features, the layout lerobot 0.6 writes
//! for `dtype: "image"` features (no videos).
//!
//! [`LeRobotWriter::add_episode`] encodes the frames' images to PNG and buffers the rows of
//! the current data file; every [`WriterConfig::episodes_per_file`] episodes the buffer is
//! written as `data/chunk-CCC/file-FFF.parquet` (chunks of [`WriterConfig::chunks_size`]
//! files). [`LeRobotWriter::finish`] writes the last data file, then `meta/tasks.parquet`,
//! `meta/episodes/chunk-000/file-000.parquet` (with per-episode `stats/<feature>/...`
//! columns for state and action), `meta/stats.json`, and `meta/info.json` LAST. Every file
//! goes through a temporary sibling and a rename, so a dataset whose writer died has no
//! `meta/info.json` and the reader refuses it as unfinished instead of reading half of it.
//!
//! Memory: the PNG bytes of one data file, plus every frame's state, action and index
//! columns (needed for the dataset-wide quantiles in `meta/stats.json`).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Builder, Int64Array,
    Int64Builder, ListBuilder, RecordBatch, StringArray, StringBuilder, StructArray,
};
use arrow::datatypes::{DataType, Field, Fields, Schema};
use image::ImageEncoder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Map, Value};

use super::{
    format_template, Feature, Info, CODEBASE_VERSION, DEFAULT_CHUNKS_SIZE, DEFAULT_DATA_PATH,
    DEFAULT_EPISODES_PATH, INFO_PATH, STATS_PATH, TASKS_PATH,
};
use crate::error::{DataError, Result};
use crate::fsutil::{create_parent, rename, temp_path, write_atomic};
use crate::stats::quantile_sorted;

/// One camera of the dataset: its feature key and image size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraSpec {
    /// Full feature key, e.g. `observation.images.image`.
    pub key: String,
    pub height: usize,
    pub width: usize,
}

impl CameraSpec {
    pub fn new(key: impl Into<String>, height: usize, width: usize) -> Self {
        CameraSpec {
            key: key.into(),
            height,
            width,
        }
    }
}

/// One frame to write: one HWC RGB image per camera (in [`WriterConfig::cameras`] order),
/// the proprio state and the action taken at this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub images: Vec<Vec<u8>>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
}

/// Everything [`LeRobotWriter::create_with`] needs; [`WriterConfig::new`] fills defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct WriterConfig {
    pub fps: f64,
    pub cameras: Vec<CameraSpec>,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Default `observation.state`.
    pub state_key: String,
    /// Default `action`.
    pub action_key: String,
    /// Per-dimension names written to `info.json` (null when `None`, as lerobot allows).
    pub state_names: Option<Vec<String>>,
    pub action_names: Option<Vec<String>>,
    pub robot_type: Option<String>,
    /// A new data file starts after this many episodes (default 1000).
    pub episodes_per_file: usize,
    /// Files per `chunk-XXX` folder (default 1000, lerobot's).
    pub chunks_size: u64,
}

impl WriterConfig {
    pub fn new(fps: f64, cameras: Vec<CameraSpec>, state_dim: usize, action_dim: usize) -> Self {
        WriterConfig {
            fps,
            cameras,
            state_dim,
            action_dim,
            state_key: "observation.state".into(),
            action_key: "action".into(),
            state_names: None,
            action_names: None,
            robot_type: None,
            episodes_per_file: 1000,
            chunks_size: DEFAULT_CHUNKS_SIZE,
        }
    }
}

/// Per-episode bookkeeping for `meta/episodes`.
struct EpisodeRow {
    index: i64,
    task: String,
    length: i64,
    chunk: i64,
    file: i64,
    from: i64,
    state_stats: VectorStats,
    action_stats: VectorStats,
}

/// The rows of the data file being filled.
#[derive(Default)]
struct PendingFile {
    episodes: usize,
    images: Vec<Vec<Vec<u8>>>,
    states: Vec<f32>,
    actions: Vec<f32>,
    timestamps: Vec<f32>,
    frame_index: Vec<i64>,
    episode_index: Vec<i64>,
    index: Vec<i64>,
    task_index: Vec<i64>,
}

/// Per-channel pixel statistics of one camera; u8 values make exact quantiles cheap
/// through a 256-bin histogram.
#[derive(Clone)]
struct PixelStats {
    hist: [[u64; 256]; 3],
    sum: [f64; 3],
    sum_sq: [f64; 3],
}

impl Default for PixelStats {
    fn default() -> Self {
        PixelStats {
            hist: [[0; 256]; 3],
            sum: [0.0; 3],
            sum_sq: [0.0; 3],
        }
    }
}

impl PixelStats {
    fn add(&mut self, hwc: &[u8]) {
        for px in hwc.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                self.hist[c][v as usize] += 1;
                let f = v as f64 / 255.0;
                self.sum[c] += f;
                self.sum_sq[c] += f * f;
            }
        }
    }

    /// The k-th smallest value (0-based) of channel `c`, scaled to [0, 1].
    fn order_stat(&self, c: usize, k: u64) -> f64 {
        let mut seen = 0;
        for (v, &n) in self.hist[c].iter().enumerate() {
            seen += n;
            if seen > k {
                return v as f64 / 255.0;
            }
        }
        1.0
    }

    fn quantile(&self, c: usize, q: f64) -> f64 {
        let n: u64 = self.hist[c].iter().sum();
        if n == 0 {
            return f64::NAN;
        }
        let h = (n - 1) as f64 * q;
        let lo = h.floor() as u64;
        let (a, b) = (
            self.order_stat(c, lo),
            self.order_stat(c, (lo + 1).min(n - 1)),
        );
        a + (b - a) * (h - lo as f64)
    }

    /// lerobot's image stats layout: each statistic has shape (3, 1, 1), values in [0, 1].
    fn to_json(&self) -> Value {
        let n: u64 = self.hist[0].iter().sum();
        let per_channel = |f: &dyn Fn(usize) -> f64| {
            Value::from((0..3).map(|c| json!([[f(c)]])).collect::<Vec<_>>())
        };
        let nf = n.max(1) as f64;
        let mut obj = Map::new();
        obj.insert("min".into(), per_channel(&|c| self.quantile(c, 0.0)));
        obj.insert("max".into(), per_channel(&|c| self.quantile(c, 1.0)));
        obj.insert("mean".into(), per_channel(&|c| self.sum[c] / nf));
        obj.insert(
            "std".into(),
            per_channel(&|c| {
                let m = self.sum[c] / nf;
                (self.sum_sq[c] / nf - m * m).max(0.0).sqrt()
            }),
        );
        obj.insert("count".into(), json!([n]));
        for (name, q) in QUANTILES {
            obj.insert(name.into(), per_channel(&|c| self.quantile(c, q)));
        }
        Value::Object(obj)
    }
}

/// The quantiles lerobot 0.6 records per feature.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// min/max/mean/std/count/quantiles of a vector feature, per dimension.
#[derive(Clone)]
struct VectorStats {
    count: u64,
    stats: Vec<(&'static str, Vec<f64>)>,
}

impl VectorStats {
    fn compute(values: &[f64], dim: usize) -> VectorStats {
        let rows = values.len().checked_div(dim).unwrap_or(0);
        let mut out: Vec<(&'static str, Vec<f64>)> = ["min", "max", "mean", "std"]
            .iter()
            .map(|n| (*n, Vec::new()))
            .collect();
        out.extend(QUANTILES.iter().map(|(n, _)| (*n, Vec::new())));
        let mut col = Vec::with_capacity(rows);
        for d in 0..dim {
            col.clear();
            col.extend(values.iter().skip(d).step_by(dim).copied());
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let std = (col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
            col.sort_by(f64::total_cmp);
            out[0].1.push(col.first().copied().unwrap_or(f64::NAN));
            out[1].1.push(col.last().copied().unwrap_or(f64::NAN));
            out[2].1.push(mean);
            out[3].1.push(std);
            for (i, (_, q)) in QUANTILES.iter().enumerate() {
                out[4 + i].1.push(quantile_sorted(&col, *q));
            }
        }
        VectorStats {
            count: rows as u64,
            stats: out,
        }
    }

    fn to_json(&self) -> Value {
        let mut obj: Map<String, Value> = self
            .stats
            .iter()
            .map(|(n, v)| (n.to_string(), json!(v)))
            .collect();
        obj.insert("count".into(), json!([self.count]));
        Value::Object(obj)
    }
}

/// Selects one feature's statistics of an episode row.
type PickStats = fn(&EpisodeRow) -> &VectorStats;

/// Writes one LeRobot v3.0 dataset; see the module documentation for the layout.
pub struct LeRobotWriter {
    root: PathBuf,
    config: WriterConfig,
    tasks: Vec<String>,
    task_ids: HashMap<String, i64>,
    episodes: Vec<EpisodeRow>,
    pending: PendingFile,
    chunk: u64,
    file: u64,
    total_frames: i64,
    all_states: Vec<f64>,
    all_actions: Vec<f64>,
    /// timestamp, frame_index, episode_index, index, task_index of every frame.
    all_index: Vec<[f64; 5]>,
    pixels: Vec<PixelStats>,
}

impl LeRobotWriter {
    /// Starts a dataset at `dir` with default options (see [`WriterConfig::new`]).
    pub fn create(
        dir: impl AsRef<Path>,
        fps: f64,
        cameras: &[CameraSpec],
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        LeRobotWriter::create_with(
            dir,
            WriterConfig::new(fps, cameras.to_vec(), state_dim, action_dim),
        )
    }

    /// Starts a dataset at `dir`, which must not hold a dataset already.
    pub fn create_with(dir: impl AsRef<Path>, config: WriterConfig) -> Result<Self> {
        let root = dir.as_ref().to_path_buf();
        let ctx = format!("{}: create dataset", root.display());
        if !(config.fps > 0.0 && config.fps.is_finite()) {
            return Err(DataError::input(
                ctx,
                format!("fps must be positive, got {}", config.fps),
            ));
        }
        if config.state_dim == 0 || config.action_dim == 0 {
            return Err(DataError::input(
                ctx,
                "state_dim and action_dim must be positive",
            ));
        }
        if config.episodes_per_file == 0 || config.chunks_size == 0 {
            return Err(DataError::input(
                ctx,
                "episodes_per_file and chunks_size must be positive",
            ));
        }
        let mut keys: Vec<&str> = config.cameras.iter().map(|c| c.key.as_str()).collect();
        keys.extend([config.state_key.as_str(), config.action_key.as_str()]);
        keys.extend(super::INDEX_COLUMNS);
        let mut sorted = keys.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(DataError::input(
                ctx,
                format!("feature key \"{}\" used twice", w[0]),
            ));
        }
        if let Some(k) = keys.iter().find(|k| k.contains('/') || k.is_empty()) {
            return Err(DataError::input(
                ctx,
                format!("feature key \"{k}\" is empty or contains '/'"),
            ));
        }
        for (names, dim, what) in [
            (&config.state_names, config.state_dim, "state_names"),
            (&config.action_names, config.action_dim, "action_names"),
        ] {
            if let Some(n) = names {
                if n.len() != dim {
                    return Err(DataError::input(
                        ctx,
                        format!("{what} has {} entries, expected {dim}", n.len()),
                    ));
                }
            }
        }
        if let Some(c) = config
            .cameras
            .iter()
            .find(|c| c.height == 0 || c.width == 0)
        {
            return Err(DataError::input(
                ctx,
                format!(
                    "camera \"{}\" has an empty size {}x{}",
                    c.key, c.height, c.width
                ),
            ));
        }
        for existing in [INFO_PATH, "data", "meta/episodes"] {
            if root.join(existing).exists() {
                return Err(DataError::input(
                    ctx,
                    format!("{existing} already exists: refusing to overwrite a dataset"),
                ));
            }
        }
        std::fs::create_dir_all(&root).map_err(|e| DataError::io(&root, e))?;
        let pixels = vec![PixelStats::default(); config.cameras.len()];
        Ok(LeRobotWriter {
            root,
            config,
            tasks: Vec::new(),
            task_ids: HashMap::new(),
            episodes: Vec::new(),
            pending: PendingFile::default(),
            chunk: 0,
            file: 0,
            total_frames: 0,
            all_states: Vec::new(),
            all_actions: Vec::new(),
            all_index: Vec::new(),
            pixels,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Episodes added so far.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Appends one episode performing `task`. Checks every frame before changing anything,
    /// so a rejected episode leaves the writer as it was.
    pub fn add_episode(&mut self, task: &str, frames: &[FrameRecord]) -> Result<()> {
        let ep = self.episodes.len() as i64;
        let ctx = format!("{}: episode {ep}", self.root.display());
        if frames.is_empty() {
            return Err(DataError::input(ctx, "an episode needs at least one frame"));
        }
        let cfg = &self.config;
        for (k, f) in frames.iter().enumerate() {
            if f.images.len() != cfg.cameras.len() {
                return Err(DataError::input(
                    &ctx,
                    format!(
                        "frame {k}: {} images, expected {} (one per camera)",
                        f.images.len(),
                        cfg.cameras.len()
                    ),
                ));
            }
            for (img, cam) in f.images.iter().zip(&cfg.cameras) {
                if img.len() != cam.height * cam.width * 3 {
                    return Err(DataError::input(
                        &ctx,
                        format!(
                            "frame {k}: image \"{}\" has {} bytes, expected {}x{}x3 = {}",
                            cam.key,
                            img.len(),
                            cam.height,
                            cam.width,
                            cam.height * cam.width * 3
                        ),
                    ));
                }
            }
            if f.state.len() != cfg.state_dim {
                return Err(DataError::input(
                    &ctx,
                    format!(
                        "frame {k}: state has {} values, expected {}",
                        f.state.len(),
                        cfg.state_dim
                    ),
                ));
            }
            if f.action.len() != cfg.action_dim {
                return Err(DataError::input(
                    &ctx,
                    format!(
                        "frame {k}: action has {} values, expected {}",
                        f.action.len(),
                        cfg.action_dim
                    ),
                ));
            }
        }
        let mut pngs: Vec<Vec<Vec<u8>>> = vec![Vec::with_capacity(frames.len()); cfg.cameras.len()];
        for (k, f) in frames.iter().enumerate() {
            for (c, (img, cam)) in f.images.iter().zip(&cfg.cameras).enumerate() {
                let mut buf = Vec::new();
                image::codecs::png::PngEncoder::new(&mut buf)
                    .write_image(
                        img,
                        cam.width as u32,
                        cam.height as u32,
                        image::ExtendedColorType::Rgb8,
                    )
                    .map_err(|e| {
                        DataError::input(
                            &ctx,
                            format!("frame {k}: PNG encoding of \"{}\" failed: {e}", cam.key),
                        )
                    })?;
                pngs[c].push(buf);
            }
        }

        if self.pending.episodes >= self.config.episodes_per_file {
            self.flush_data_file()?;
        }
        let task_index = match self.task_ids.get(task) {
            Some(&i) => i,
            None => {
                let i = self.tasks.len() as i64;
                self.tasks.push(task.to_string());
                self.task_ids.insert(task.to_string(), i);
                i
            }
        };
        let fps = self.config.fps;
        let p = &mut self.pending;
        if p.images.len() < pngs.len() {
            p.images.resize_with(pngs.len(), Vec::new);
        }
        for (c, cam) in pngs.into_iter().enumerate() {
            p.images[c].extend(cam);
        }
        let from = self.total_frames;
        let (mut ep_states, mut ep_actions) = (Vec::new(), Vec::new());
        for (k, f) in frames.iter().enumerate() {
            let ts = (k as f64 / fps) as f32;
            p.states.extend_from_slice(&f.state);
            p.actions.extend_from_slice(&f.action);
            p.timestamps.push(ts);
            p.frame_index.push(k as i64);
            p.episode_index.push(ep);
            p.index.push(from + k as i64);
            p.task_index.push(task_index);
            ep_states.extend(f.state.iter().map(|&v| v as f64));
            ep_actions.extend(f.action.iter().map(|&v| v as f64));
            self.all_index.push([
                ts as f64,
                k as f64,
                ep as f64,
                (from + k as i64) as f64,
                task_index as f64,
            ]);
            for (c, img) in f.images.iter().enumerate() {
                self.pixels[c].add(img);
            }
        }
        p.episodes += 1;
        self.total_frames += frames.len() as i64;
        self.episodes.push(EpisodeRow {
            index: ep,
            task: task.to_string(),
            length: frames.len() as i64,
            chunk: self.chunk as i64,
            file: self.file as i64,
            from,
            state_stats: VectorStats::compute(&ep_states, self.config.state_dim),
            action_stats: VectorStats::compute(&ep_actions, self.config.action_dim),
        });
        self.all_states.extend(ep_states);
        self.all_actions.extend(ep_actions);
        Ok(())
    }

    /// Writes the buffered rows as the current data file and moves to the next file index.
    fn flush_data_file(&mut self) -> Result<()> {
        if self.pending.episodes == 0 {
            return Ok(());
        }
        let p = std::mem::take(&mut self.pending);
        let rel = format_template(DEFAULT_DATA_PATH, self.chunk, self.file)
            .map_err(|t| DataError::input("data_path", t))?;
        let path = self.root.join(rel);
        let cfg = &self.config;
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let image_fields = Fields::from(vec![
            Field::new("bytes", DataType::Binary, true),
            Field::new("path", DataType::Utf8, true),
        ]);
        for (cam, pngs) in cfg.cameras.iter().zip(p.images) {
            let n = pngs.len();
            let bytes = BinaryArray::from_iter_values(pngs.iter());
            let paths = StringArray::new_null(n);
            let st = StructArray::try_new(
                image_fields.clone(),
                vec![Arc::new(bytes), Arc::new(paths)],
                None,
            )
            .map_err(|source| DataError::Arrow {
                path: path.clone(),
                source,
            })?;
            fields.push(Field::new(
                &cam.key,
                DataType::Struct(image_fields.clone()),
                true,
            ));
            columns.push(Arc::new(st));
        }
        for (key, dim, values) in [
            (&cfg.state_key, cfg.state_dim, p.states),
            (&cfg.action_key, cfg.action_dim, p.actions),
        ] {
            let item = Arc::new(Field::new("item", DataType::Float32, true));
            let list = FixedSizeListArray::try_new(
                item.clone(),
                dim as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )
            .map_err(|source| DataError::Arrow {
                path: path.clone(),
                source,
            })?;
            fields.push(Field::new(
                key,
                DataType::FixedSizeList(item, dim as i32),
                true,
            ));
            columns.push(Arc::new(list));
        }
        fields.push(Field::new("timestamp", DataType::Float32, true));
        columns.push(Arc::new(Float32Array::from(p.timestamps)));
        for (name, values) in [
            ("frame_index", p.frame_index),
            ("episode_index", p.episode_index),
            ("index", p.index),
            ("task_index", p.task_index),
        ] {
            fields.push(Field::new(name, DataType::Int64, true));
            columns.push(Arc::new(Int64Array::from(values)));
        }
        write_parquet(&path, Schema::new(fields), columns)?;
        if self.file + 1 == self.config.chunks_size {
            self.chunk += 1;
            self.file = 0;
        } else {
            self.file += 1;
        }
        Ok(())
    }

    /// Writes the last data file and every meta file, `meta/info.json` last.
    pub fn finish(mut self) -> Result<Info> {
        if self.episodes.is_empty() {
            return Err(DataError::input(
                format!("{}: finish", self.root.display()),
                "no episodes were added",
            ));
        }
        self.flush_data_file()?;
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_stats()?;
        let info = self.info();
        let text =
            serde_json::to_string_pretty(&info.to_json()).map_err(|source| DataError::Json {
                path: self.root.join(INFO_PATH),
                source,
            })?;
        write_atomic(&self.root.join(INFO_PATH), text.as_bytes())?;
        Ok(info)
    }

    fn info(&self) -> Info {
        let cfg = &self.config;
        let mut features = BTreeMap::new();
        for cam in &cfg.cameras {
            features.insert(
                cam.key.clone(),
                Feature::new(
                    "image",
                    vec![cam.height, cam.width, 3],
                    json!(["height", "width", "channels"]),
                ),
            );
        }
        let names = |n: &Option<Vec<String>>| n.as_ref().map_or(Value::Null, |n| json!(n));
        features.insert(
            cfg.state_key.clone(),
            Feature::new("float32", vec![cfg.state_dim], names(&cfg.state_names)),
        );
        features.insert(
            cfg.action_key.clone(),
            Feature::new("float32", vec![cfg.action_dim], names(&cfg.action_names)),
        );
        features.insert(
            "timestamp".into(),
            Feature::new("float32", vec![1], Value::Null),
        );
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), Feature::new("int64", vec![1], Value::Null));
        }
        let mut extra = Map::new();
        extra.insert("data_files_size_in_mb".into(), json!(100));
        extra.insert("video_files_size_in_mb".into(), json!(500));
        Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: cfg.robot_type.clone(),
            fps: cfg.fps,
            features,
            data_path: DEFAULT_DATA_PATH.into(),
            video_path: None,
            chunks_size: cfg.chunks_size,
            total_episodes: self.episodes.len() as u64,
            total_frames: self.total_frames as u64,
            total_tasks: self.tasks.len() as u64,
            splits: BTreeMap::from([("train".to_string(), format!("0:{}", self.episodes.len()))]),
            extra,
        }
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.root.join(TASKS_PATH);
        let fields = vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ];
        let columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(self.tasks.iter())),
        ];
        // lerobot reads this table with pandas and looks tasks up by the DataFrame index
        // (`tasks.loc[task]`, `tasks.iloc[i].name`); this metadata is what makes pandas
        // restore the `task` column as that index, as lerobot's own files do.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "avavla-data", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let schema = Schema::new(fields)
            .with_metadata(HashMap::from([("pandas".to_string(), pandas.to_string())]));
        write_parquet(&path, schema, columns)
    }

    fn write_episodes(&self) -> Result<()> {
        let rel = format_template(DEFAULT_EPISODES_PATH, 0, 0)
            .map_err(|t| DataError::input("episodes path", t))?;
        let path = self.root.join(rel);
        let eps = &self.episodes;
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let push_i64 =
            |name: &str, values: Vec<i64>, fields: &mut Vec<Field>, columns: &mut Vec<ArrayRef>| {
                fields.push(Field::new(name, DataType::Int64, true));
                columns.push(Arc::new(Int64Array::from(values)));
            };
        push_i64(
            "episode_index",
            eps.iter().map(|e| e.index).collect(),
            &mut fields,
            &mut columns,
        );
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in eps {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        let tasks = tasks.finish();
        fields.push(Field::new("tasks", tasks.data_type().clone(), true));
        columns.push(Arc::new(tasks));
        push_i64(
            "length",
            eps.iter().map(|e| e.length).collect(),
            &mut fields,
            &mut columns,
        );
        push_i64(
            "data/chunk_index",
            eps.iter().map(|e| e.chunk).collect(),
            &mut fields,
            &mut columns,
        );
        push_i64(
            "data/file_index",
            eps.iter().map(|e| e.file).collect(),
            &mut fields,
            &mut columns,
        );
        push_i64(
            "dataset_from_index",
            eps.iter().map(|e| e.from).collect(),
            &mut fields,
            &mut columns,
        );
        push_i64(
            "dataset_to_index",
            eps.iter().map(|e| e.from + e.length).collect(),
            &mut fields,
            &mut columns,
        );
        let by_feature: [(&String, PickStats); 2] = [
            (&self.config.state_key, |e| &e.state_stats),
            (&self.config.action_key, |e| &e.action_stats),
        ];
        for (key, stat) in by_feature {
            let names: Vec<&'static str> = stat(&eps[0]).stats.iter().map(|(n, _)| *n).collect();
            for (s, name) in names.iter().enumerate() {
                let mut b = ListBuilder::new(Float64Builder::new());
                for e in eps {
                    b.values().append_slice(&stat(e).stats[s].1);
                    b.append(true);
                }
                let arr = b.finish();
                fields.push(Field::new(
                    format!("stats/{key}/{name}"),
                    arr.data_type().clone(),
                    true,
                ));
                columns.push(Arc::new(arr));
            }
            let mut b = ListBuilder::new(Int64Builder::new());
            for e in eps {
                b.values().append_value(stat(e).count as i64);
                b.append(true);
            }
            let arr = b.finish();
            fields.push(Field::new(
                format!("stats/{key}/count"),
                arr.data_type().clone(),
                true,
            ));
            columns.push(Arc::new(arr));
        }
        push_i64(
            "meta/episodes/chunk_index",
            vec![0; eps.len()],
            &mut fields,
            &mut columns,
        );
        push_i64(
            "meta/episodes/file_index",
            vec![0; eps.len()],
            &mut fields,
            &mut columns,
        );
        write_parquet(&path, Schema::new(fields), columns)
    }

    fn write_stats(&self) -> Result<()> {
        let cfg = &self.config;
        let mut obj = Map::new();
        for (cam, px) in cfg.cameras.iter().zip(&self.pixels) {
            obj.insert(cam.key.clone(), px.to_json());
        }
        obj.insert(
            cfg.state_key.clone(),
            VectorStats::compute(&self.all_states, cfg.state_dim).to_json(),
        );
        obj.insert(
            cfg.action_key.clone(),
            VectorStats::compute(&self.all_actions, cfg.action_dim).to_json(),
        );
        for (i, name) in super::INDEX_COLUMNS.iter().enumerate() {
            let col: Vec<f64> = self.all_index.iter().map(|r| r[i]).collect();
            obj.insert(name.to_string(), VectorStats::compute(&col, 1).to_json());
        }
        let path = self.root.join(STATS_PATH);
        let text = serde_json::to_string_pretty(&Value::Object(obj)).map_err(|source| {
            DataError::Json {
                path: path.clone(),
                source,
            }
        })?;
        write_atomic(&path, text.as_bytes())
    }
}

/// Writes one record batch as a snappy-compressed parquet file, through a temporary
/// sibling and a rename.
fn write_parquet(path: &Path, schema: Schema, columns: Vec<ArrayRef>) -> Result<()> {
    create_parent(path)?;
    let arrow_err = |source| DataError::Arrow {
        path: path.to_path_buf(),
        source,
    };
    let parquet_err = |source| DataError::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let batch = RecordBatch::try_new(Arc::new(schema), columns).map_err(arrow_err)?;
    let tmp = temp_path(path);
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    // Row groups of 100 rows like Hugging Face `datasets` for image data, so a reader can
    // skip to an episode without decoding a whole file's images.
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(100))
        .build();
    let mut writer =
        ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(parquet_err)?;
    writer.write(&batch).map_err(parquet_err)?;
    let file = writer.into_inner().map_err(parquet_err)?;
    file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    rename(&tmp, path)
}
