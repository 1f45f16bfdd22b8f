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
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, ListBuilder,
    PrimitiveBuilder, RecordBatch, StringArray, StringBuilder, StructArray,
};
use arrow::datatypes::{
    ArrowPrimitiveType, DataType, Field, Fields, Float64Type, Int64Type, Schema,
};
use image::ImageEncoder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Map, Value};

use super::{
    chunk_file, format_template, Feature, Info, CODEBASE_VERSION, DEFAULT_CHUNKS_SIZE,
    DEFAULT_DATA_PATH, DEFAULT_EPISODES_PATH, INDEX_COLUMNS, INFO_PATH, STATS_PATH, TASKS_PATH,
};
use crate::error::{arrow_error, parquet_error, DataError, Result};
use crate::summary::{PixelStats, VectorStats};
use avavla_fs::{create_parent, rename, temp_path};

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

    /// Checks that the config can work: positive sizes, distinct usable feature keys,
    /// dimension names that match the dimensions. `ctx` leads the error message.
    fn check(&self, ctx: &str) -> Result<()> {
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(DataError::input(
                ctx,
                format!("fps must be positive, got {}", self.fps),
            ));
        }
        if self.state_dim == 0 || self.action_dim == 0 {
            return Err(DataError::input(
                ctx,
                "state_dim and action_dim must be positive",
            ));
        }
        if self.episodes_per_file == 0 || self.chunks_size == 0 {
            return Err(DataError::input(
                ctx,
                "episodes_per_file and chunks_size must be positive",
            ));
        }
        self.check_keys(ctx)?;
        self.check_names_and_cameras(ctx)
    }

    /// Every feature key (cameras, state, action, the index columns) once, none empty or
    /// with a '/' (the episode table's `stats/<feature>/...` columns split on it).
    fn check_keys(&self, ctx: &str) -> Result<()> {
        let mut keys: Vec<&str> = self.cameras.iter().map(|c| c.key.as_str()).collect();
        keys.extend([self.state_key.as_str(), self.action_key.as_str()]);
        keys.extend(INDEX_COLUMNS);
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
        Ok(())
    }

    /// One name per dimension where names are given, and no camera of size zero.
    fn check_names_and_cameras(&self, ctx: &str) -> Result<()> {
        for (names, dim, what) in [
            (&self.state_names, self.state_dim, "state_names"),
            (&self.action_names, self.action_dim, "action_names"),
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
        if let Some(c) = self.cameras.iter().find(|c| c.height == 0 || c.width == 0) {
            return Err(DataError::input(
                ctx,
                format!(
                    "camera \"{}\" has an empty size {}x{}",
                    c.key, c.height, c.width
                ),
            ));
        }
        Ok(())
    }

    /// Checks frame `k` of an episode against the config: one image of the right size per
    /// camera, and a state and an action of the right lengths.
    fn check_frame(&self, ctx: &str, k: usize, f: &FrameRecord) -> Result<()> {
        if f.images.len() != self.cameras.len() {
            return Err(DataError::input(
                ctx,
                format!(
                    "frame {k}: {} images, expected {} (one per camera)",
                    f.images.len(),
                    self.cameras.len()
                ),
            ));
        }
        for (img, cam) in f.images.iter().zip(&self.cameras) {
            if img.len() != cam.height * cam.width * 3 {
                return Err(DataError::input(
                    ctx,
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
        for (what, len, dim) in [
            ("state", f.state.len(), self.state_dim),
            ("action", f.action.len(), self.action_dim),
        ] {
            if len != dim {
                return Err(DataError::input(
                    ctx,
                    format!("frame {k}: {what} has {len} values, expected {dim}"),
                ));
            }
        }
        Ok(())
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

impl PendingFile {
    /// Appends an episode's PNGs (`pngs[camera][frame]`) to the image columns.
    fn add_images(&mut self, pngs: Vec<Vec<Vec<u8>>>) {
        if self.images.len() < pngs.len() {
            self.images.resize_with(pngs.len(), Vec::new);
        }
        for (c, cam) in pngs.into_iter().enumerate() {
            self.images[c].extend(cam);
        }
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
        config.check(&ctx)?;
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

    /// Appends one episode performing `task`. Checks every frame before changing anything,
    /// so a rejected episode leaves the writer as it was.
    pub fn add_episode(&mut self, task: &str, frames: &[FrameRecord]) -> Result<()> {
        let ep = self.episodes.len() as i64;
        let ctx = format!("{}: episode {ep}", self.root.display());
        if frames.is_empty() {
            return Err(DataError::input(ctx, "an episode needs at least one frame"));
        }
        for (k, f) in frames.iter().enumerate() {
            self.config.check_frame(&ctx, k, f)?;
        }
        let pngs = encode_pngs(&ctx, &self.config.cameras, frames)?;

        if self.pending.episodes >= self.config.episodes_per_file {
            self.flush_data_file()?;
        }
        let task_index = self.task_index(task);
        self.pending.add_images(pngs);
        let from = self.total_frames;
        let (ep_states, ep_actions) = self.buffer_frames(ep, from, task_index, frames);
        self.pending.episodes += 1;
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

    /// The `task_index` of `task`, a new one if the task is new.
    fn task_index(&mut self, task: &str) -> i64 {
        match self.task_ids.get(task) {
            Some(&i) => i,
            None => {
                let i = self.tasks.len() as i64;
                self.tasks.push(task.to_string());
                self.task_ids.insert(task.to_string(), i);
                i
            }
        }
    }

    /// Buffers the rows of episode `ep`, whose first frame has the dataset-wide `index`
    /// `from` (all but the images), and adds its frames to the dataset-wide statistics;
    /// returns the episode's states and actions as `f64`.
    fn buffer_frames(
        &mut self,
        ep: i64,
        from: i64,
        task_index: i64,
        frames: &[FrameRecord],
    ) -> (Vec<f64>, Vec<f64>) {
        let fps = self.config.fps;
        let p = &mut self.pending;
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
        (ep_states, ep_actions)
    }

    /// Writes the buffered rows as the current data file and moves to the next file index.
    fn flush_data_file(&mut self) -> Result<()> {
        if self.pending.episodes == 0 {
            return Ok(());
        }
        let p = std::mem::take(&mut self.pending);
        let rel = format_template(DEFAULT_DATA_PATH, &chunk_file(self.chunk, self.file))
            .map_err(|t| DataError::input("data_path", t))?;
        let path = self.root.join(rel);
        let cfg = &self.config;
        let mut cols = Columns::default();
        for (cam, pngs) in cfg.cameras.iter().zip(p.images) {
            cols.push(&cam.key, image_column(&path, &pngs)?);
        }
        for (key, dim, values) in [
            (&cfg.state_key, cfg.state_dim, p.states),
            (&cfg.action_key, cfg.action_dim, p.actions),
        ] {
            cols.push(key, vector_column(&path, dim, values)?);
        }
        cols.push("timestamp", Arc::new(Float32Array::from(p.timestamps)));
        for (name, values) in [
            ("frame_index", p.frame_index),
            ("episode_index", p.episode_index),
            ("index", p.index),
            ("task_index", p.task_index),
        ] {
            cols.push_i64(name, values);
        }
        cols.write(&path)?;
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
        avavla_fs::write_json(&self.root.join(INFO_PATH), &info.to_json())?;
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
        let mut cols = Columns::default();
        cols.push(
            "task_index",
            Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
        );
        cols.push(
            "task",
            Arc::new(StringArray::from_iter_values(self.tasks.iter())),
        );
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
        cols.metadata
            .insert("pandas".to_string(), pandas.to_string());
        cols.write(&self.root.join(TASKS_PATH))
    }

    fn write_episodes(&self) -> Result<()> {
        let rel = format_template(DEFAULT_EPISODES_PATH, &chunk_file(0, 0))
            .map_err(|t| DataError::input("episodes path", t))?;
        let eps = &self.episodes;
        let mut cols = Columns::default();
        cols.push_i64("episode_index", eps.iter().map(|e| e.index).collect());
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in eps {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        cols.push("tasks", Arc::new(tasks.finish()));
        cols.push_i64("length", eps.iter().map(|e| e.length).collect());
        cols.push_i64("data/chunk_index", eps.iter().map(|e| e.chunk).collect());
        cols.push_i64("data/file_index", eps.iter().map(|e| e.file).collect());
        cols.push_i64("dataset_from_index", eps.iter().map(|e| e.from).collect());
        cols.push_i64(
            "dataset_to_index",
            eps.iter().map(|e| e.from + e.length).collect(),
        );
        let by_feature: [(&String, PickStats); 2] = [
            (&self.config.state_key, |e| &e.state_stats),
            (&self.config.action_key, |e| &e.action_stats),
        ];
        for (key, stat) in by_feature {
            for (s, (name, _)) in stat(&eps[0]).stats.iter().enumerate() {
                cols.push_lists::<Float64Type, _>(
                    format!("stats/{key}/{name}"),
                    eps.iter().map(|e| &stat(e).stats[s].1),
                );
            }
            cols.push_lists::<Int64Type, _>(
                format!("stats/{key}/count"),
                eps.iter().map(|e| [stat(e).count as i64]),
            );
        }
        cols.push_i64("meta/episodes/chunk_index", vec![0; eps.len()]);
        cols.push_i64("meta/episodes/file_index", vec![0; eps.len()]);
        cols.write(&self.root.join(rel))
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
        for (i, name) in INDEX_COLUMNS.iter().enumerate() {
            let col: Vec<f64> = self.all_index.iter().map(|r| r[i]).collect();
            obj.insert(name.to_string(), VectorStats::compute(&col, 1).to_json());
        }
        Ok(avavla_fs::write_json(
            &self.root.join(STATS_PATH),
            &Value::Object(obj),
        )?)
    }
}

/// Encodes every frame's images to PNG, `[camera][frame]`; `ctx` leads the error message.
fn encode_pngs(
    ctx: &str,
    cameras: &[CameraSpec],
    frames: &[FrameRecord],
) -> Result<Vec<Vec<Vec<u8>>>> {
    let mut pngs: Vec<Vec<Vec<u8>>> = vec![Vec::with_capacity(frames.len()); cameras.len()];
    for (k, f) in frames.iter().enumerate() {
        for (c, (img, cam)) in f.images.iter().zip(cameras).enumerate() {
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
                        ctx,
                        format!("frame {k}: PNG encoding of \"{}\" failed: {e}", cam.key),
                    )
                })?;
            pngs[c].push(buf);
        }
    }
    Ok(pngs)
}

/// An image column as lerobot writes it: `struct<bytes: binary, path: string>` holding
/// the PNG bytes, with null paths.
fn image_column(path: &Path, pngs: &[Vec<u8>]) -> Result<ArrayRef> {
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let bytes = BinaryArray::from_iter_values(pngs.iter());
    let paths = StringArray::new_null(pngs.len());
    let st = StructArray::try_new(fields, vec![Arc::new(bytes), Arc::new(paths)], None)
        .map_err(arrow_error(path))?;
    Ok(Arc::new(st))
}

/// A vector feature column, `fixed_size_list<float>[dim]`, from frame-major `values`.
fn vector_column(path: &Path, dim: usize, values: Vec<f32>) -> Result<ArrayRef> {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    let list =
        FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values)), None)
            .map_err(arrow_error(path))?;
    Ok(Arc::new(list))
}

/// The columns of one parquet file being assembled, every one nullable as in lerobot's
/// files, and the schema's key-value metadata.
#[derive(Default)]
struct Columns {
    fields: Vec<Field>,
    arrays: Vec<ArrayRef>,
    metadata: HashMap<String, String>,
}

impl Columns {
    fn push(&mut self, name: impl Into<String>, array: ArrayRef) {
        self.fields
            .push(Field::new(name, array.data_type().clone(), true));
        self.arrays.push(array);
    }

    fn push_i64(&mut self, name: &str, values: Vec<i64>) {
        self.push(name, Arc::new(Int64Array::from(values)));
    }

    /// A `list<T>` column with one list per item of `rows`.
    fn push_lists<T: ArrowPrimitiveType, R: AsRef<[T::Native]>>(
        &mut self,
        name: String,
        rows: impl IntoIterator<Item = R>,
    ) {
        let mut b = ListBuilder::new(PrimitiveBuilder::<T>::new());
        for row in rows {
            b.values().append_slice(row.as_ref());
            b.append(true);
        }
        self.push(name, Arc::new(b.finish()));
    }

    /// Writes the columns as one record batch; see [`write_parquet`].
    fn write(self, path: &Path) -> Result<()> {
        let schema = Schema::new(self.fields).with_metadata(self.metadata);
        write_parquet(path, schema, self.arrays)
    }
}

/// Writes one record batch as a snappy-compressed parquet file, through a temporary
/// sibling and a rename.
fn write_parquet(path: &Path, schema: Schema, columns: Vec<ArrayRef>) -> Result<()> {
    create_parent(path)?;
    let parquet_err = parquet_error(path);
    let batch = RecordBatch::try_new(Arc::new(schema), columns).map_err(arrow_error(path))?;
    let tmp = temp_path(path);
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    // Row groups of 100 rows like Hugging Face `datasets` for image data, so a reader can
    // skip to an episode without decoding a whole file's images.
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(100))
        .build();
    let mut writer =
        ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(&parquet_err)?;
    writer.write(&batch).map_err(&parquet_err)?;
    let file = writer.into_inner().map_err(&parquet_err)?;
    file.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    Ok(rename(&tmp, path)?)
}
