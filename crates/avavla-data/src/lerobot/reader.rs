//! Reader of LeRobot v3.0 (and v2.1) datasets with image (PNG) or video (MP4) camera
//! features.
//!
//! [`Dataset::open`] reads `meta/info.json`, `meta/tasks.parquet`, every
//! `meta/episodes/chunk-*/file-*.parquet` and the data files those rows point to, and keeps
//! only the features the [`FeatureMap`] names. States, actions, timestamps and task indices
//! are held decoded (`f32`, frame-major). A camera's frames ([`CameraFrames`]) are either
//! the PNG bytes found in the parquet, or the episode's segment of a video file (its
//! `from_timestamp` in `meta/episodes`); both are decoded to HWC `u8` RGB on access
//! ([`EpisodeData::image`], [`EpisodeData::images_of`]), so memory is about the size of
//! the image columns on disk (nothing, for video) rather than of raw pixels. Every PNG
//! header is checked at open time (signature and size against `info.json`), and so is
//! every video file's header (stream size, fps, and that each episode's frames lie within
//! its duration), so a bad file is reported up front with its episode and frame.
//! [`ReadOptions::images`] = false skips the cameras entirely, for statistics over
//! datasets too large to hold.
//!
//! A v2.1 dataset's JSON-lines metadata is read by the `v21` module beside this one; its
//! per-episode files then read as v3.0's (their templates take the episode instead of a
//! file index).
//!
//! Not supported yet (each a clear error): codebase versions other than v3.0 and v2.1, videos
//! in codecs other than AV1 in a build without the `ffmpeg` feature, images stored by `path`
//! instead of bytes.
//!
//! This module assembles episodes from the tables; decoding the Arrow columns of the
//! parquet files is the job of the private `columns` module beside it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::Cursor;
use std::path::{Path, PathBuf};

use arrow::datatypes::DataType;

use super::columns::{check_vector_type, is_string, open_parquet, read_parquet, Batch};
use super::v21;
use super::video::{self, FrameError, VideoSegment};
use super::{arrow_type_name, Feature, FeatureMap, Info, EPISODES_DIR, INFO_PATH, TASKS_PATH};
use super::{EPISODES_JSONL_PATH, TASKS_JSONL_PATH, TOLERANCE_S};
use crate::error::{DataError, Result};
pub use crate::rgb::RgbImage;

/// What [`Dataset::open_with`] loads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadOptions {
    /// Load the cameras (PNG bytes, video segments). False leaves
    /// [`EpisodeData::cameras`] empty.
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

/// Where one camera's frames of an episode are.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraFrames {
    /// The PNG bytes of every frame, from the data file's image column.
    Png(Vec<Vec<u8>>),
    /// The episode's part of a video file, decoded on access.
    Video(VideoSegment),
}

/// One episode: per-frame state, action, task and timestamp, and where each camera's
/// frames are.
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
    /// Per camera, in feature-map order; empty when images were not loaded.
    pub cameras: Vec<CameraFrames>,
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

    /// Whether the cameras were loaded ([`ReadOptions::images`]).
    pub fn has_images(&self) -> bool {
        !self.cameras.is_empty()
    }

    /// The PNG bytes of `camera` at `frame`, if that camera holds PNG images.
    pub fn png(&self, camera: usize, frame: usize) -> Option<&[u8]> {
        match self.cameras.get(camera)? {
            CameraFrames::Png(frames) => frames.get(frame).map(Vec::as_slice),
            CameraFrames::Video(_) => None,
        }
    }

    /// Decodes the image of `camera` at `frame` to HWC RGB.
    pub fn image(&self, camera: usize, frame: usize) -> Result<RgbImage> {
        let mut one = self.camera_images(camera, &[frame])?;
        Ok(one.pop().expect("one frame asked, one decoded"))
    }

    /// All cameras' images at `frame`, in feature-map order.
    pub fn images_at(&self, frame: usize) -> Result<Vec<RgbImage>> {
        (0..self.camera_keys.len())
            .map(|c| self.image(c, frame))
            .collect()
    }

    /// The images of every camera at each of `frames`: `[frame][camera]`, decoding each
    /// camera's video once for all of them.
    pub fn images_of(&self, frames: &[usize]) -> Result<Vec<Vec<RgbImage>>> {
        let mut by_frame: Vec<Vec<RgbImage>> = frames.iter().map(|_| Vec::new()).collect();
        for c in 0..self.camera_keys.len() {
            for (slot, img) in by_frame.iter_mut().zip(self.camera_images(c, frames)?) {
                slot.push(img);
            }
        }
        Ok(by_frame)
    }

    /// Checks, by reading the packets of its video cameras' files (no decoding), that the
    /// episode's last frame is in each; cheap enough to run before streaming a dataset
    /// whose frames are decoded only when training reaches them. `ends` keeps each file's
    /// last frame time across calls (a v3.0 file holds many episodes).
    pub fn check_video_packets(&self, ends: &mut HashMap<PathBuf, f64>) -> Result<()> {
        let Some(last) = self.frames.checked_sub(1) else {
            return Ok(());
        };
        for (c, cam) in self.cameras.iter().enumerate() {
            let CameraFrames::Video(seg) = cam else {
                continue;
            };
            let err = |message: String| DataError::Image {
                path: seg.path.clone(),
                column: self.camera_keys[c].clone(),
                episode: self.index,
                frame: last,
                message,
            };
            let end = match ends.get(&seg.path) {
                Some(&end) => end,
                None => {
                    let end = video::last_frame_time(&seg.path).map_err(|e| err(e.message))?;
                    *ends.entry(seg.path.clone()).or_insert(end)
                }
            };
            let t = seg.from_timestamp + f64::from(self.timestamps[last]);
            if t > end + TOLERANCE_S {
                return Err(err(format!(
                    "frame at t = {t:.6} s in the file, but its last frame is at {end:.6} s \
                     (the file is cut short)"
                )));
            }
        }
        Ok(())
    }

    /// The images of `camera` at each of `frames`, checked against the camera's size.
    pub fn camera_images(&self, camera: usize, frames: &[usize]) -> Result<Vec<RgbImage>> {
        let column = self
            .camera_keys
            .get(camera)
            .cloned()
            .unwrap_or_else(|| format!("camera {camera}"));
        let err = |path: &Path, frame: usize, message: String| DataError::Image {
            path: path.to_path_buf(),
            column: column.clone(),
            episode: self.index,
            frame,
            message,
        };
        let source = self.cameras.get(camera);
        if let Some(&f) = frames.iter().find(|&&f| f >= self.frames) {
            return Err(err(
                &self.data_file,
                f,
                format!("no such frame ({} frames)", self.frames),
            ));
        }
        let images = match source {
            None => {
                let f = frames.first().copied().unwrap_or(0);
                let message = "no such image (images not loaded, or camera out of range)";
                return Err(err(&self.data_file, f, message.into()));
            }
            Some(CameraFrames::Png(pngs)) => frames
                .iter()
                .map(|&f| decode_png(&pngs[f]).map_err(|m| err(&self.data_file, f, m)))
                .collect::<Result<Vec<_>>>()?,
            Some(CameraFrames::Video(seg)) => {
                let times: Vec<f64> = frames
                    .iter()
                    .map(|&f| seg.from_timestamp + f64::from(self.timestamps[f]))
                    .collect();
                video::decode_frames(&seg.path, &times, TOLERANCE_S).map_err(
                    |FrameError { query, message }| {
                        let f = frames[query.unwrap_or(0)];
                        err(&seg.path, f, message)
                    },
                )?
            }
        };
        let path = match source {
            Some(CameraFrames::Video(seg)) => &seg.path,
            _ => &self.data_file,
        };
        let (eh, ew) = self.image_shapes[camera];
        for (img, &f) in images.iter().zip(frames) {
            if (img.height, img.width) != (eh, ew) {
                let (h, w) = (img.height, img.width);
                let message =
                    format!("expected a {eh}x{ew} image (meta/info.json shape), found {h}x{w}");
                return Err(err(path, f, message));
            }
        }
        Ok(images)
    }
}

/// A PNG image as HWC RGB.
fn decode_png(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let decoded = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| format!("PNG does not decode: {e}"))?
        .to_rgb8();
    Ok(RgbImage {
        height: decoded.height() as usize,
        width: decoded.width() as usize,
        data: decoded.into_raw(),
    })
}

/// One row of `meta/episodes/.../file-*.parquet`.
pub(crate) struct EpisodeMeta {
    index: i64,
    tasks: Vec<String>,
    pub(crate) length: i64,
    data_chunk: i64,
    /// v3.0: the data file's index in its chunk; v2.1: the episode index.
    data_file: i64,
    /// Where the episode lies in each video camera's files, in the order asked for.
    videos: Vec<VideoPlace>,
}

impl EpisodeMeta {
    /// A v2.1 episode: its data file and its `videos` video files are its own, in chunk
    /// `episode_index / chunks_size`.
    fn v21(e: v21::Episode, chunks_size: u64, videos: usize) -> Self {
        let chunk = e.index / i64::try_from(chunks_size.max(1)).unwrap_or(i64::MAX);
        let place = VideoPlace {
            chunk,
            file: e.index,
            from_timestamp: 0.0,
            to_timestamp: None,
        };
        EpisodeMeta {
            index: e.index,
            tasks: e.tasks,
            length: e.length,
            data_chunk: chunk,
            data_file: e.index,
            videos: vec![place; videos],
        }
    }
}

/// An episode's `videos/<key>/...` columns of `meta/episodes` (v2.1: its own file, from 0).
#[derive(Debug, Clone, Copy)]
struct VideoPlace {
    chunk: i64,
    file: i64,
    from_timestamp: f64,
    /// v3.0's `to_timestamp`; v2.1 has none.
    to_timestamp: Option<f64>,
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
    root: &'a Path,
    info: &'a Info,
    map: &'a FeatureMap,
    /// The mapped cameras, or none when images are not loaded.
    cameras: &'a [String],
    shapes: MappedShapes,
}

impl Layout<'_> {
    /// Whether loaded camera `c` is a video feature.
    fn is_video(&self, c: usize) -> bool {
        self.shapes.video[c]
    }

    /// The loaded cameras that are video features, in camera order.
    fn video_keys(&self) -> Vec<&str> {
        (0..self.cameras.len())
            .filter(|&c| self.is_video(c))
            .map(|c| self.cameras[c].as_str())
            .collect()
    }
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
            root: &root,
            info: &info,
            map,
            cameras: if options.images { &map.cameras } else { &[] },
            shapes: check_feature_map(&info_path, &info, map)?,
        };
        let tasks = read_tasks(&root, &info)?;
        let metas = read_episode_metas(&root, &info, &layout.video_keys())?;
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
        check_videos(&info, &episodes, &layout)?;
        let MappedShapes {
            state_dim,
            action_dim,
            images: image_shapes,
            ..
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
    /// Per camera: a video feature (else PNG images).
    video: Vec<bool>,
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
    let mut video = Vec::new();
    for (i, key) in map.cameras.iter().enumerate() {
        let f = lookup(&format!("camera {i}"), key)?;
        images.push(image_shape(info_path, key, f)?);
        video.push(f.dtype == "video");
    }
    let state_dim = vector_dim(info_path, &map.state, lookup("state", &map.state)?)?;
    let action_dim = vector_dim(info_path, &map.action, lookup("action", &map.action)?)?;
    Ok(MappedShapes {
        state_dim,
        action_dim,
        images,
        video,
    })
}

/// `(H, W)` of the camera feature `key`, which must be an image or a video.
fn image_shape(info_path: &Path, key: &str, f: &Feature) -> Result<(usize, usize)> {
    if f.dtype != "image" && f.dtype != "video" {
        return Err(DataError::invalid(
            info_path,
            format!("features.\"{key}\".dtype"),
            "\"image\" or \"video\"",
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

/// The task strings in `task_index` order, from `meta/tasks.parquet` (v2.1:
/// `meta/tasks.jsonl`).
pub(crate) fn read_tasks(root: &Path, info: &Info) -> Result<Vec<String>> {
    if info.is_v21() {
        let path = root.join(TASKS_JSONL_PATH);
        tasks_by_index(&path, v21::read_tasks(&path)?)
    } else {
        read_task_table(&root.join(TASKS_PATH))
    }
}

/// `meta/tasks.parquet`: `task_index` plus the task string, either as a `task` column
/// (lerobot 0.6) or as the pandas index (`__index_level_0__`, older writers).
fn read_task_table(path: &Path) -> Result<Vec<String>> {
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

/// All rows of `meta/episodes/chunk-*/file-*.parquet`, sorted by `episode_index`, with
/// where each lies in the videos of the cameras `video_keys`.
/// (v2.1: the rows of `meta/episodes.jsonl`, each episode in files of its own).
pub(crate) fn read_episode_metas(
    root: &Path,
    info: &Info,
    video_keys: &[&str],
) -> Result<Vec<EpisodeMeta>> {
    let (dir, mut metas) = if info.is_v21() {
        let path = root.join(EPISODES_JSONL_PATH);
        let metas = v21::read_episodes(&path)?
            .into_iter()
            .map(|e| EpisodeMeta::v21(e, info.chunks_size, video_keys.len()))
            .collect();
        (path, metas)
    } else {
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
            metas.extend(read_episode_file(&path, video_keys)?);
        }
        (dir, metas)
    };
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

/// The `videos/<key>/...` columns of the episode table for camera `key`.
fn video_columns(key: &str) -> [String; 4] {
    [
        "chunk_index",
        "file_index",
        "from_timestamp",
        "to_timestamp",
    ]
    .map(|c| format!("videos/{key}/{c}"))
}

/// The rows of one file of the episode table.
fn read_episode_file(path: &Path, video_keys: &[&str]) -> Result<Vec<EpisodeMeta>> {
    let video_cols: Vec<[String; 4]> = video_keys.iter().map(|k| video_columns(k)).collect();
    let mut required = vec![
        "episode_index",
        "length",
        "data/chunk_index",
        "data/file_index",
    ];
    required.extend(video_cols.iter().flatten().map(String::as_str));
    let (schema, batches) = read_parquet(
        path,
        &required,
        &["tasks", "dataset_from_index", "dataset_to_index"],
        |_| Ok(()),
    )?;
    let has = |c: &str| schema.index_of(c).is_ok();
    let has_tasks = has("tasks");
    let has_range = has("dataset_from_index") && has("dataset_to_index");
    let mut metas = Vec::new();
    for b in &batches {
        let b = Batch::new(path, b);
        let mut rows = episode_rows(b, has_tasks, has_range)?;
        for cols in &video_cols {
            let places = video_places(b, cols)?;
            for (m, place) in rows.iter_mut().zip(places) {
                m.videos.push(place);
            }
        }
        metas.extend(rows);
    }
    Ok(metas)
}

/// One camera's video places of a batch of episode rows, checked: non-negative indices and
/// `from_timestamp <= to_timestamp`.
fn video_places(b: Batch, cols: &[String; 4]) -> Result<Vec<VideoPlace>> {
    let (chunk, file) = (b.ints(&cols[0])?, b.ints(&cols[1])?);
    let (from, to) = (b.doubles(&cols[2])?, b.doubles(&cols[3])?);
    (0..chunk.len())
        .map(|r| {
            let place = VideoPlace {
                chunk: chunk[r],
                file: file[r],
                from_timestamp: from[r],
                to_timestamp: Some(to[r]),
            };
            let ok = place.chunk >= 0
                && place.file >= 0
                && place.from_timestamp >= 0.0
                && place.from_timestamp <= to[r];
            if ok {
                Ok(place)
            } else {
                Err(DataError::invalid(
                    b.path(),
                    format!("episode row {r}: {}", cols.join(", ")),
                    "non-negative indices and 0 <= from_timestamp <= to_timestamp",
                    format!("{place:?}"),
                ))
            }
        })
        .collect()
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
            videos: Vec::new(),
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
    wanted.extend(
        (0..layout.cameras.len())
            .filter(|&c| !layout.is_video(c))
            .map(|c| layout.cameras[c].as_str()),
    );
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
    /// `images[camera][row]`: PNG bytes (`None` where null), for the loaded cameras (no
    /// rows for a video camera).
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
            images: (0..layout.cameras.len())
                .map(|c| match layout.is_video(c) {
                    true => Ok(Vec::new()),
                    false => b.image_bytes(&layout.cameras[c]),
                })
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
            if layout.is_video(c) {
                continue;
            }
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
        for cam in self.images.iter_mut().filter(|cam| !cam.is_empty()) {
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
    // every loaded camera has its frames.
    let mut pngs = b.images;
    pngs.resize_with(layout.cameras.len(), Vec::new);
    let mut places = meta.videos.iter();
    let cameras = pngs
        .into_iter()
        .enumerate()
        .map(|(c, frames)| {
            if !layout.is_video(c) {
                return Ok(CameraFrames::Png(frames));
            }
            let place = places.next().expect("one place per video camera");
            video_segment(layout, &layout.cameras[c], place)
        })
        .collect::<Result<Vec<_>>>()?;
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
        cameras,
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

/// Camera `key`'s video segment at `place`, its file from `info.json`'s `video_path`.
fn video_segment(layout: &Layout, key: &str, place: &VideoPlace) -> Result<CameraFrames> {
    let info_path = layout.root.join(INFO_PATH);
    let rel = layout
        .info
        .video_file(key, place.chunk as u64, place.file as u64)
        .map_err(|found| {
            DataError::invalid(
                &info_path,
                "video_path",
                "a template with {video_key}, {chunk_index:03d} and {file_index:03d}",
                found,
            )
        })?;
    Ok(CameraFrames::Video(VideoSegment {
        path: layout.root.join(rel),
        from_timestamp: place.from_timestamp,
        to_timestamp: place.to_timestamp,
    }))
}

/// Checks every video file the episodes use from its header: it opens, its stream has the
/// camera's size and the dataset's fps, and each episode's frames lie within the file and
/// within its `to_timestamp`.
fn check_videos(info: &Info, episodes: &[EpisodeData], layout: &Layout) -> Result<()> {
    let mut streams: HashMap<PathBuf, video::StreamInfo> = HashMap::new();
    for ep in episodes {
        for (c, cam) in ep.cameras.iter().enumerate() {
            let CameraFrames::Video(seg) = cam else {
                continue;
            };
            let err = |frame: usize, message: String| DataError::Image {
                path: seg.path.clone(),
                column: layout.cameras[c].clone(),
                episode: ep.index,
                frame,
                message,
            };
            if !streams.contains_key(&seg.path) {
                let stream = video::stream_info(&seg.path).map_err(|e| err(0, e.message))?;
                check_stream(info, layout.shapes.images[c], &stream).map_err(|m| err(0, m))?;
                streams.insert(seg.path.clone(), stream);
            }
            let stream = &streams[&seg.path];
            let Some(last) = ep.frames.checked_sub(1) else {
                continue;
            };
            let t = seg.from_timestamp + f64::from(ep.timestamps[last]);
            let end = seg.to_timestamp.unwrap_or(f64::INFINITY);
            if stream.duration_s > 0.0 && t >= stream.duration_s + TOLERANCE_S {
                let message = format!(
                    "frame at t = {t:.6} s in the file, past the end of the video ({:.6} s)",
                    stream.duration_s
                );
                return Err(err(last, message));
            }
            if t >= end + TOLERANCE_S {
                let message = format!(
                    "frame at t = {t:.6} s in the file, past the episode's to_timestamp ({end:.6} s)"
                );
                return Err(err(last, message));
            }
        }
    }
    Ok(())
}

/// A video stream's size and rate against the camera's `info.json` shape and the fps.
fn check_stream(
    info: &Info,
    (h, w): (usize, usize),
    stream: &video::StreamInfo,
) -> std::result::Result<(), String> {
    if !video::decodes(&stream.codec) {
        return Err(video::codec_needs_ffmpeg(&stream.codec));
    }
    if (stream.height, stream.width) != (h, w) {
        return Err(format!(
            "expected a {h}x{w} video (meta/info.json shape), found {}x{} ({})",
            stream.height, stream.width, stream.codec
        ));
    }
    if stream.fps > 0.0 && (stream.fps - info.fps).abs() > 1e-3 * info.fps {
        return Err(format!(
            "the video runs at {:.3} fps, meta/info.json says {} fps",
            stream.fps, info.fps
        ));
    }
    Ok(())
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
