//! Reader of LeRobot v3.0 datasets with image (PNG) features.
//!
//! [`Dataset::open`] reads `meta/info.json`, `meta/tasks.parquet`, every
//! `meta/episodes/chunk-*/file-*.parquet` and the data files those rows point to, and keeps
//! only the features the [`FeatureMap`] names. States, actions, timestamps and task indices
//! are held decoded (`f32`, frame-major); images are held as the PNG bytes found in the
//! parquet and decoded to HWC `u8` RGB on access ([`EpisodeData::image`]), so memory is
//! about the size of the image columns on disk rather than of raw pixels. Every PNG header
//! is checked at open time (signature and size against `info.json`), so a bad image is
//! reported up front with its episode and frame. [`ReadOptions::images`] = false skips the
//! image columns entirely, for statistics over datasets too large to hold.
//!
//! Not supported yet (each a clear error): codebase versions other than v3.0, `video`
//! (MP4) features among the mapped cameras, images stored by `path` instead of bytes.
//!
//! This module assembles episodes from the tables; decoding the Arrow columns of the
//! parquet files is the job of the private `columns` module beside it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::Cursor;
use std::path::{Path, PathBuf};

use arrow::datatypes::DataType;

use super::columns::{check_vector_type, is_string, open_parquet, read_parquet, Batch};
use super::{arrow_type_name, Feature, FeatureMap, Info, EPISODES_DIR, INFO_PATH, TASKS_PATH};
use crate::error::{DataError, Result};

/// What [`Dataset::open_with`] loads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadOptions {
    /// Load the camera columns (PNG bytes). False leaves [`EpisodeData::images`] empty.
    pub images: bool,
    /// Refuse a dataset whose `info.json` totals disagree with what the files hold
    /// (`lerobot::inspect::check` reports them itself and reads on).
    pub totals: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            images: true,
            totals: true,
        }
    }
}

/// A decoded image, height x width x 3 (RGB), row-major, `u8`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` bytes, HWC.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// This image resized to `size` x `size` (itself when it already is), with a triangle
    /// (bilinear) filter: the one resize of the project, shared by training (frames of
    /// any size train a model of any image size) and serving (requests of any size).
    /// `None` when `data` does not hold `height * width * 3` bytes.
    pub fn resized(self, size: usize) -> Option<RgbImage> {
        if (self.height, self.width) == (size, size) {
            return (self.data.len() == size * size * 3).then_some(self);
        }
        let (w, h, s) = (
            u32::try_from(self.width).ok()?,
            u32::try_from(self.height).ok()?,
            u32::try_from(size).ok()?,
        );
        let img = image::RgbImage::from_raw(w, h, self.data)?;
        let data = image::imageops::resize(&img, s, s, image::imageops::FilterType::Triangle);
        Some(RgbImage {
            height: size,
            width: size,
            data: data.into_raw(),
        })
    }
}

/// A LeRobot v3.0 dataset, reduced to the features of its [`FeatureMap`].
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: Info,
    pub feature_map: FeatureMap,
    /// Task strings, indexed by `task_index`.
    pub tasks: Vec<String>,
    /// Episodes in ascending `episode_index` order.
    pub episodes: Vec<EpisodeData>,
    pub state_dim: usize,
    pub action_dim: usize,
    /// `(height, width)` per camera, in feature-map order.
    pub image_shapes: Vec<(usize, usize)>,
}

/// One episode: per-frame state, action, task and timestamp, and per-camera PNG bytes.
#[derive(Debug, Clone)]
pub struct EpisodeData {
    /// The dataset's `episode_index`.
    pub index: u64,
    /// The episode's instruction (first entry of its `tasks` in `meta/episodes`).
    pub task: String,
    /// Number of frames.
    pub frames: usize,
    /// `task_index` of every frame (an index into [`Dataset::tasks`]).
    pub task_indices: Vec<usize>,
    pub timestamps: Vec<f32>,
    pub state_dim: usize,
    pub action_dim: usize,
    /// `frames * state_dim` values, frame-major.
    pub states: Vec<f32>,
    /// `frames * action_dim` values, frame-major.
    pub actions: Vec<f32>,
    /// `images[camera][frame]`: PNG bytes; empty when images were not loaded.
    pub images: Vec<Vec<Vec<u8>>>,
    data_file: PathBuf,
    camera_keys: Vec<String>,
    image_shapes: Vec<(usize, usize)>,
}

impl EpisodeData {
    pub fn len(&self) -> usize {
        self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// The data file this episode was read from (for error messages).
    pub fn data_file(&self) -> &Path {
        &self.data_file
    }

    /// State of frame `frame` (panics if `frame >= len()`, a caller bug, not a data error).
    pub fn state(&self, frame: usize) -> &[f32] {
        &self.states[frame * self.state_dim..(frame + 1) * self.state_dim]
    }

    /// Action of frame `frame` (panics if `frame >= len()`).
    pub fn action(&self, frame: usize) -> &[f32] {
        &self.actions[frame * self.action_dim..(frame + 1) * self.action_dim]
    }

    /// The PNG bytes of `camera` at `frame`, if images were loaded.
    pub fn png(&self, camera: usize, frame: usize) -> Option<&[u8]> {
        self.images.get(camera)?.get(frame).map(Vec::as_slice)
    }

    /// Decodes the image of `camera` at `frame` to HWC RGB.
    pub fn image(&self, camera: usize, frame: usize) -> Result<RgbImage> {
        let column = self
            .camera_keys
            .get(camera)
            .cloned()
            .unwrap_or_else(|| format!("camera {camera}"));
        let bytes = self.png(camera, frame).ok_or_else(|| DataError::Image {
            path: self.data_file.clone(),
            column: column.clone(),
            episode: self.index,
            frame,
            message: "no such image (images not loaded, or camera/frame out of range)".into(),
        })?;
        let err = |message: String| DataError::Image {
            path: self.data_file.clone(),
            column: column.clone(),
            episode: self.index,
            frame,
            message,
        };
        let decoded = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .map_err(|e| err(format!("PNG does not decode: {e}")))?
            .to_rgb8();
        let (w, h) = (decoded.width() as usize, decoded.height() as usize);
        let (eh, ew) = self.image_shapes[camera];
        if (h, w) != (eh, ew) {
            return Err(err(format!(
                "expected a {eh}x{ew} image (meta/info.json shape), found {h}x{w}"
            )));
        }
        Ok(RgbImage {
            height: h,
            width: w,
            data: decoded.into_raw(),
        })
    }

    /// All cameras' images at `frame`, in feature-map order.
    pub fn images_at(&self, frame: usize) -> Result<Vec<RgbImage>> {
        (0..self.camera_keys.len())
            .map(|c| self.image(c, frame))
            .collect()
    }
}

/// One row of `meta/episodes/.../file-*.parquet`.
pub(crate) struct EpisodeMeta {
    index: i64,
    tasks: Vec<String>,
    pub(crate) length: i64,
    data_chunk: i64,
    data_file: i64,
}

/// The rows of one episode, gathered from its data file in file order.
#[derive(Default)]
struct EpisodeBuilder {
    frame_index: Vec<i64>,
    task_index: Vec<i64>,
    timestamps: Vec<f32>,
    states: Vec<f32>,
    actions: Vec<f32>,
    images: Vec<Vec<Vec<u8>>>,
}

/// What is read of every episode: the feature map, the cameras whose images are loaded and
/// the sizes of the mapped features.
struct Layout<'a> {
    map: &'a FeatureMap,
    /// The mapped cameras, or none when images are not loaded.
    cameras: &'a [String],
    shapes: MappedShapes,
}

impl Dataset {
    /// Opens the dataset at `root` with default options (images loaded).
    pub fn open(root: impl AsRef<Path>, map: &FeatureMap) -> Result<Dataset> {
        Dataset::open_with(root, map, &ReadOptions::default())
    }

    /// Opens the dataset at `root`.
    pub fn open_with(
        root: impl AsRef<Path>,
        map: &FeatureMap,
        options: &ReadOptions,
    ) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join(INFO_PATH);
        let info = Info::load(&info_path)?;
        let layout = Layout {
            map,
            cameras: if options.images { &map.cameras } else { &[] },
            shapes: check_feature_map(&info_path, &info, map)?,
        };
        let tasks = read_tasks(&root.join(TASKS_PATH))?;
        let metas = read_episode_metas(&root)?;
        let (builders, files) = read_data_files(&root, &info_path, &info, &metas, &layout)?;
        let episodes = metas
            .iter()
            .zip(builders)
            .zip(files)
            .map(|((meta, b), data_file)| finish_episode(meta, b, data_file, &tasks, &layout))
            .collect::<Result<Vec<_>>>()?;
        if options.totals {
            check_totals(&info_path, &info, &episodes)?;
        }
        let MappedShapes {
            state_dim,
            action_dim,
            images: image_shapes,
        } = layout.shapes;
        Ok(Dataset {
            root,
            info,
            feature_map: map.clone(),
            tasks,
            episodes,
            state_dim,
            action_dim,
            image_shapes,
        })
    }

    /// Total number of frames over all episodes.
    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.frames).sum()
    }

    pub fn num_cameras(&self) -> usize {
        self.feature_map.cameras.len()
    }
}

/// Checks `info.json`'s totals, where it gives them, against the episodes read.
fn check_totals(info_path: &Path, info: &Info, episodes: &[EpisodeData]) -> Result<()> {
    let total_frames: u64 = episodes.iter().map(|e| e.frames as u64).sum();
    if info.total_episodes != 0 && info.total_episodes != episodes.len() as u64 {
        return Err(DataError::invalid(
            info_path,
            "total_episodes",
            format!("{} (rows of {EPISODES_DIR})", episodes.len()),
            info.total_episodes.to_string(),
        ));
    }
    if info.total_frames != 0 && info.total_frames != total_frames {
        return Err(DataError::invalid(
            info_path,
            "total_frames",
            format!("{total_frames} (frames found in the data files)"),
            info.total_frames.to_string(),
        ));
    }
    Ok(())
}

/// The sizes of the mapped features, from `info.json`.
struct MappedShapes {
    state_dim: usize,
    action_dim: usize,
    /// `(H, W)` per camera.
    images: Vec<(usize, usize)>,
}

/// Checks that every feature-map key is a usable feature and returns its size.
fn check_feature_map(info_path: &Path, info: &Info, map: &FeatureMap) -> Result<MappedShapes> {
    let available = || info.features.keys().cloned().collect::<Vec<_>>().join(", ");
    let lookup = |role: &str, key: &str| {
        info.features
            .get(key)
            .ok_or_else(|| DataError::FeatureMapKey {
                path: info_path.to_path_buf(),
                role: role.to_string(),
                key: key.to_string(),
                available: available(),
            })
    };
    let mut images = Vec::new();
    for (i, key) in map.cameras.iter().enumerate() {
        let f = lookup(&format!("camera {i}"), key)?;
        images.push(image_shape(info_path, key, f)?);
    }
    let state_dim = vector_dim(info_path, &map.state, lookup("state", &map.state)?)?;
    let action_dim = vector_dim(info_path, &map.action, lookup("action", &map.action)?)?;
    Ok(MappedShapes {
        state_dim,
        action_dim,
        images,
    })
}

/// `(H, W)` of the camera feature `key`, which must be an image (not a video).
fn image_shape(info_path: &Path, key: &str, f: &Feature) -> Result<(usize, usize)> {
    if f.dtype == "video" {
        return Err(DataError::Unsupported {
            path: info_path.to_path_buf(),
            feature: key.to_string(),
            what: "dtype \"video\" (MP4-encoded frames; re-encode the dataset with image features)"
                .into(),
        });
    }
    if f.dtype != "image" {
        return Err(DataError::invalid(
            info_path,
            format!("features.\"{key}\".dtype"),
            "\"image\"",
            format!("\"{}\"", f.dtype),
        ));
    }
    f.image_hw().ok_or_else(|| {
        DataError::invalid(
            info_path,
            format!("features.\"{key}\".shape"),
            "[height, width, 3]",
            format!("{:?}", f.shape),
        )
    })
}

/// The length of the vector feature `key`, which must be `float32` of shape `[N]`, `N > 0`.
fn vector_dim(info_path: &Path, key: &str, f: &Feature) -> Result<usize> {
    if f.dtype != "float32" {
        return Err(DataError::invalid(
            info_path,
            format!("features.\"{key}\".dtype"),
            "\"float32\"",
            format!("\"{}\"", f.dtype),
        ));
    }
    match f.shape.as_slice() {
        [n] if *n > 0 => Ok(*n),
        other => Err(DataError::invalid(
            info_path,
            format!("features.\"{key}\".shape"),
            "[N] with N > 0",
            format!("{other:?}"),
        )),
    }
}

/// `meta/tasks.parquet`: `task_index` plus the task string, either as a `task` column
/// (lerobot 0.6) or as the pandas index (`__index_level_0__`, older writers).
pub(crate) fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let task_col = task_column(path)?;
    let (_, batches) = read_parquet(path, &["task_index", &task_col], &[], |_| Ok(()))?;
    let mut pairs = Vec::new();
    for b in &batches {
        let b = Batch::new(path, b);
        let idx = b.ints("task_index")?;
        let names = b.strings(&task_col)?;
        pairs.extend(idx.into_iter().zip(names));
    }
    tasks_by_index(path, pairs)
}

/// The column of the task table that holds the task strings: `task`, else
/// `__index_level_0__`, else the only string column there is.
fn task_column(path: &Path) -> Result<String> {
    let schema = open_parquet(path, "the task table")?.schema().clone();
    let string_cols: Vec<&str> = schema
        .fields()
        .iter()
        .filter(|f| is_string(f.data_type()))
        .map(|f| f.name().as_str())
        .collect();
    let task_col = ["task", "__index_level_0__"]
        .into_iter()
        .find(|c| string_cols.contains(c))
        .or(if string_cols.len() == 1 {
            Some(string_cols[0])
        } else {
            None
        })
        .ok_or_else(|| DataError::MissingColumn {
            path: path.to_path_buf(),
            column: "task".into(),
            present: schema
                .fields()
                .iter()
                .map(|f| format!("{}: {}", f.name(), arrow_type_name(f.data_type())))
                .collect::<Vec<_>>()
                .join(", "),
        })?;
    Ok(task_col.to_string())
}

/// The task strings in `task_index` order, from `(task_index, task)` rows whose indices
/// must be `0..n`, each once.
fn tasks_by_index(path: &Path, pairs: Vec<(i64, String)>) -> Result<Vec<String>> {
    let mut tasks = vec![None; pairs.len()];
    for (i, name) in pairs {
        let slot = usize::try_from(i)
            .ok()
            .filter(|&i| i < tasks.len())
            .ok_or_else(|| {
                DataError::invalid(
                    path,
                    "column \"task_index\"",
                    format!("values 0..{} (one per row)", tasks.len()),
                    i.to_string(),
                )
            })?;
        if tasks[slot].replace(name).is_some() {
            return Err(DataError::invalid(
                path,
                "column \"task_index\"",
                "unique values",
                format!("{i} twice"),
            ));
        }
    }
    // Every slot is filled: n distinct values in 0..n.
    Ok(tasks.into_iter().map(Option::unwrap_or_default).collect())
}

/// All rows of `meta/episodes/chunk-*/file-*.parquet`, sorted by `episode_index`.
pub(crate) fn read_episode_metas(root: &Path) -> Result<Vec<EpisodeMeta>> {
    let dir = root.join(EPISODES_DIR);
    let files = chunk_files(&dir)?;
    if files.is_empty() {
        return Err(DataError::MissingFile {
            path: dir.join("chunk-000/file-000.parquet"),
            what: "the episode table (no meta/episodes/chunk-*/file-*.parquet)".into(),
        });
    }
    let mut metas = Vec::new();
    for path in files {
        metas.extend(read_episode_file(&path)?);
    }
    metas.sort_by_key(|m| m.index);
    let mut seen = BTreeSet::new();
    for m in &metas {
        if !seen.insert(m.index) {
            return Err(DataError::invalid(
                &dir,
                "episode_index",
                "unique episode indices",
                format!("{} twice", m.index),
            ));
        }
    }
    Ok(metas)
}

/// The rows of one file of the episode table.
fn read_episode_file(path: &Path) -> Result<Vec<EpisodeMeta>> {
    let (schema, batches) = read_parquet(
        path,
        &[
            "episode_index",
            "length",
            "data/chunk_index",
            "data/file_index",
        ],
        &["tasks", "dataset_from_index", "dataset_to_index"],
        |_| Ok(()),
    )?;
    let has = |c: &str| schema.index_of(c).is_ok();
    let has_tasks = has("tasks");
    let has_range = has("dataset_from_index") && has("dataset_to_index");
    let mut metas = Vec::new();
    for b in &batches {
        metas.extend(episode_rows(Batch::new(path, b), has_tasks, has_range)?);
    }
    Ok(metas)
}

/// The episode rows of one batch, checked: non-negative indices and length, and where the
/// table has the range columns, `dataset_to_index - dataset_from_index = length`.
fn episode_rows(b: Batch, has_tasks: bool, has_range: bool) -> Result<Vec<EpisodeMeta>> {
    let idx = b.ints("episode_index")?;
    let length = b.ints("length")?;
    let chunk = b.ints("data/chunk_index")?;
    let file = b.ints("data/file_index")?;
    let tasks = if has_tasks {
        b.string_lists("tasks")?
    } else {
        vec![Vec::new(); idx.len()]
    };
    if has_range {
        check_episode_ranges(b, &idx, &length)?;
    }
    let mut metas = Vec::with_capacity(idx.len());
    for (r, row_tasks) in tasks.into_iter().enumerate() {
        if idx[r] < 0 || length[r] < 0 || chunk[r] < 0 || file[r] < 0 {
            return Err(DataError::invalid(
                b.path(),
                format!("episode row {r}"),
                "non-negative indices and length",
                format!(
                    "episode_index {}, length {}, data/chunk_index {}, data/file_index {}",
                    idx[r], length[r], chunk[r], file[r]
                ),
            ));
        }
        metas.push(EpisodeMeta {
            index: idx[r],
            tasks: row_tasks,
            length: length[r],
            data_chunk: chunk[r],
            data_file: file[r],
        });
    }
    Ok(metas)
}

/// Checks `dataset_to_index - dataset_from_index` against each row's `length`.
fn check_episode_ranges(b: Batch, idx: &[i64], length: &[i64]) -> Result<()> {
    let from = b.ints("dataset_from_index")?;
    let to = b.ints("dataset_to_index")?;
    for r in 0..idx.len() {
        if to[r] - from[r] != length[r] {
            return Err(DataError::invalid(
                b.path(),
                format!("episode {}: dataset_to_index - dataset_from_index", idx[r]),
                format!("length = {}", length[r]),
                format!("{} - {} = {}", to[r], from[r], to[r] - from[r]),
            ));
        }
    }
    Ok(())
}

/// `dir/chunk-*/file-*.parquet`, sorted.
fn chunk_files(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let list = |d: &Path| -> Result<Vec<PathBuf>> {
        let mut v = Vec::new();
        for entry in std::fs::read_dir(d).map_err(|e| DataError::io(d, e))? {
            v.push(entry.map_err(|e| DataError::io(d, e))?.path());
        }
        v.sort();
        Ok(v)
    };
    let mut out = Vec::new();
    for chunk in list(dir)? {
        let is_chunk = chunk.is_dir()
            && chunk
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("chunk-"));
        if !is_chunk {
            continue;
        }
        for f in list(&chunk)? {
            let name = f.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if name.starts_with("file-") && name.ends_with(".parquet") {
                out.push(f);
            }
        }
    }
    Ok(out)
}

/// Reads every data file that `metas` point to, each once, into one builder per episode;
/// returns the builders and each episode's data file, both in `metas` order.
fn read_data_files(
    root: &Path,
    info_path: &Path,
    info: &Info,
    metas: &[EpisodeMeta],
    layout: &Layout,
) -> Result<(Vec<EpisodeBuilder>, Vec<PathBuf>)> {
    let mut by_file: BTreeMap<(i64, i64), Vec<usize>> = BTreeMap::new();
    for (i, m) in metas.iter().enumerate() {
        by_file
            .entry((m.data_chunk, m.data_file))
            .or_default()
            .push(i);
    }
    let mut builders: Vec<EpisodeBuilder> = (0..metas.len())
        .map(|_| EpisodeBuilder::default())
        .collect();
    let mut files: Vec<PathBuf> = vec![PathBuf::new(); metas.len()];
    for ((chunk, file), eps) in &by_file {
        let rel = info
            .data_file(*chunk as u64, *file as u64)
            .map_err(|found| {
                DataError::invalid(
                    info_path,
                    "data_path",
                    "a template with {chunk_index:03d} and {file_index:03d}",
                    found,
                )
            })?;
        let path = root.join(rel);
        for &e in eps {
            files[e] = path.clone();
        }
        let slots: HashMap<i64, usize> = eps.iter().map(|&e| (metas[e].index, e)).collect();
        read_data_file(&path, layout, &slots, &mut builders)?;
    }
    Ok((builders, files))
}

/// Reads one data file and appends each row to the builder of its episode (`slots` maps
/// an `episode_index` to its builder).
fn read_data_file(
    path: &Path,
    layout: &Layout,
    slots: &HashMap<i64, usize>,
    builders: &mut [EpisodeBuilder],
) -> Result<()> {
    let (map, shapes) = (layout.map, &layout.shapes);
    let mut wanted: Vec<&str> = vec![
        "episode_index",
        "frame_index",
        "task_index",
        "timestamp",
        &map.state,
        &map.action,
    ];
    wanted.extend(layout.cameras.iter().map(String::as_str));
    let (_, batches) = read_parquet(path, &wanted, &[], |schema| {
        let check = |name: &str, dim: usize| {
            let dt = schema
                .field_with_name(name)
                .map(|f| f.data_type().clone())
                .unwrap_or(DataType::Null);
            check_vector_type(path, name, &dt, dim)
        };
        check(&map.state, shapes.state_dim)?;
        check(&map.action, shapes.action_dim)
    })?;
    for b in &batches {
        let mut rows = FrameRows::decode(Batch::new(path, b), layout)?;
        for r in 0..rows.episode.len() {
            let slot = *slots.get(&rows.episode[r]).ok_or_else(|| {
                DataError::invalid(
                    path,
                    format!("column \"episode_index\" row {r}"),
                    "an episode that meta/episodes places in this file",
                    rows.episode[r].to_string(),
                )
            })?;
            rows.move_row(r, path, layout, &mut builders[slot])?;
        }
    }
    Ok(())
}

/// The decoded columns of one batch of a data file.
struct FrameRows {
    episode: Vec<i64>,
    frame: Vec<i64>,
    task: Vec<i64>,
    timestamp: Vec<f32>,
    /// `rows * state_dim` values, frame-major.
    states: Vec<f32>,
    /// `rows * action_dim` values, frame-major.
    actions: Vec<f32>,
    /// `images[camera][row]`: PNG bytes (`None` where null), for the loaded cameras.
    images: Vec<Vec<Option<Vec<u8>>>>,
}

impl FrameRows {
    fn decode(b: Batch, layout: &Layout) -> Result<FrameRows> {
        let (map, shapes) = (layout.map, &layout.shapes);
        Ok(FrameRows {
            episode: b.ints("episode_index")?,
            frame: b.ints("frame_index")?,
            task: b.ints("task_index")?,
            timestamp: b.floats("timestamp")?,
            states: b.vectors(&map.state, shapes.state_dim)?,
            actions: b.vectors(&map.action, shapes.action_dim)?,
            images: layout
                .cameras
                .iter()
                .map(|cam| b.image_bytes(cam))
                .collect::<Result<_>>()?,
        })
    }

    /// Appends row `r` to `bld`, moving its image bytes out.
    fn move_row(
        &mut self,
        r: usize,
        path: &Path,
        layout: &Layout,
        bld: &mut EpisodeBuilder,
    ) -> Result<()> {
        let (sd, ad) = (layout.shapes.state_dim, layout.shapes.action_dim);
        let cameras = layout.cameras;
        bld.frame_index.push(self.frame[r]);
        bld.task_index.push(self.task[r]);
        bld.timestamps.push(self.timestamp[r]);
        bld.states
            .extend_from_slice(&self.states[r * sd..(r + 1) * sd]);
        bld.actions
            .extend_from_slice(&self.actions[r * ad..(r + 1) * ad]);
        if bld.images.len() < cameras.len() {
            bld.images.resize_with(cameras.len(), Vec::new);
        }
        let (episode, frame) = (self.episode[r], self.frame[r]);
        for (c, col) in self.images.iter_mut().enumerate() {
            let bytes = col[r].take().ok_or_else(|| DataError::Image {
                path: path.to_path_buf(),
                column: cameras[c].clone(),
                episode: episode as u64,
                frame: frame.max(0) as usize,
                message: "image bytes are null (images stored as separate files by `path` are not supported yet)".into(),
            })?;
            bld.images[c].push(bytes);
        }
        Ok(())
    }
}

impl EpisodeBuilder {
    /// Puts the rows in `frame_index` order (rows read out of order, e.g. after a rewrite).
    fn sort_by_frame(&mut self, state_dim: usize, action_dim: usize) {
        if self.frame_index.windows(2).all(|w| w[0] <= w[1]) {
            return;
        }
        let mut order: Vec<usize> = (0..self.frame_index.len()).collect();
        order.sort_by_key(|&i| self.frame_index[i]);
        let permute_rows = |v: &[f32], d: usize| -> Vec<f32> {
            order
                .iter()
                .flat_map(|&i| v[i * d..(i + 1) * d].iter().copied())
                .collect()
        };
        self.states = permute_rows(&self.states, state_dim);
        self.actions = permute_rows(&self.actions, action_dim);
        self.timestamps = permute_rows(&self.timestamps, 1);
        self.task_index = order.iter().map(|&i| self.task_index[i]).collect();
        for cam in &mut self.images {
            let mut taken: Vec<Option<Vec<u8>>> = cam.drain(..).map(Some).collect();
            *cam = order
                .iter()
                .map(|&i| taken[i].take().unwrap_or_default())
                .collect();
        }
        self.frame_index = order.iter().map(|&i| self.frame_index[i]).collect();
    }
}

/// Orders an episode's rows by `frame_index`, checks them against its `meta/episodes` row
/// and checks every PNG header.
fn finish_episode(
    meta: &EpisodeMeta,
    mut b: EpisodeBuilder,
    data_file: PathBuf,
    tasks: &[String],
    layout: &Layout,
) -> Result<EpisodeData> {
    let n = b.frame_index.len();
    if n as i64 != meta.length {
        return Err(DataError::invalid(
            &data_file,
            format!("episode {}: rows with this episode_index", meta.index),
            format!("{} (its length in meta/episodes)", meta.length),
            n.to_string(),
        ));
    }
    let shapes = &layout.shapes;
    b.sort_by_frame(shapes.state_dim, shapes.action_dim);
    check_frame_indices(&data_file, meta, &b.frame_index)?;
    let task_indices = check_task_indices(&data_file, meta, &b.task_index, tasks)?;
    let task = match meta.tasks.first() {
        Some(t) => t.clone(),
        None => task_indices
            .first()
            .map(|&t| tasks[t].clone())
            .unwrap_or_default(),
    };
    check_png_headers(&data_file, meta, &b.images, layout)?;
    // An episode without rows never got its per-camera lists; give it empty ones so that
    // `images[camera]` exists whenever images were loaded.
    let mut images = b.images;
    images.resize_with(layout.cameras.len(), Vec::new);
    Ok(EpisodeData {
        index: meta.index as u64,
        task,
        frames: n,
        task_indices,
        timestamps: b.timestamps,
        state_dim: shapes.state_dim,
        action_dim: shapes.action_dim,
        states: b.states,
        actions: b.actions,
        images,
        data_file,
        camera_keys: layout.map.cameras.clone(),
        image_shapes: shapes.images.clone(),
    })
}

/// Checks that the sorted `frame_index` of an episode is `0..n`, each frame once.
fn check_frame_indices(data_file: &Path, meta: &EpisodeMeta, frame_index: &[i64]) -> Result<()> {
    if let Some((k, &f)) = frame_index
        .iter()
        .enumerate()
        .find(|(k, &f)| f != *k as i64)
    {
        return Err(DataError::invalid(
            data_file,
            format!("episode {}: column \"frame_index\"", meta.index),
            format!("frames 0..{} each once (frame {k})", frame_index.len()),
            format!("frame_index {f}"),
        ));
    }
    Ok(())
}

/// Each frame's `task_index` as an index into `tasks`, which it must be.
fn check_task_indices(
    data_file: &Path,
    meta: &EpisodeMeta,
    task_index: &[i64],
    tasks: &[String],
) -> Result<Vec<usize>> {
    task_index
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            usize::try_from(t)
                .ok()
                .filter(|&t| t < tasks.len())
                .ok_or_else(|| {
                    DataError::invalid(
                        data_file,
                        format!("episode {} frame {k}: column \"task_index\"", meta.index),
                        format!("a task index below {}", tasks.len()),
                        t.to_string(),
                    )
                })
        })
        .collect()
}

/// Checks the PNG header of every image of an episode against its camera's size.
fn check_png_headers(
    data_file: &Path,
    meta: &EpisodeMeta,
    images: &[Vec<Vec<u8>>],
    layout: &Layout,
) -> Result<()> {
    for (c, cam) in images.iter().enumerate() {
        for (frame, bytes) in cam.iter().enumerate() {
            check_png_header(bytes, layout.shapes.images[c]).map_err(|message| {
                DataError::Image {
                    path: data_file.to_path_buf(),
                    column: layout.cameras[c].clone(),
                    episode: meta.index as u64,
                    frame,
                    message,
                }
            })?;
        }
    }
    Ok(())
}

/// Reads only the PNG signature and header: cheap enough for every frame at open time.
fn check_png_header(bytes: &[u8], (h, w): (usize, usize)) -> std::result::Result<(), String> {
    let reader = image::ImageReader::with_format(Cursor::new(bytes), image::ImageFormat::Png);
    let (fw, fh) = reader
        .into_dimensions()
        .map_err(|e| format!("not a PNG image: {e}"))?;
    if (fh as usize, fw as usize) != (h, w) {
        return Err(format!(
            "expected a {h}x{w} image (meta/info.json shape), found {fh}x{fw}"
        ));
    }
    Ok(())
}
