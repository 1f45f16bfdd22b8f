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

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::{
    DataType, Float32Type, Float64Type, Int32Type, Int64Type, SchemaRef, UInt32Type, UInt64Type,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use super::{arrow_type_name, FeatureMap, Info, EPISODES_DIR, INFO_PATH, TASKS_PATH};
use crate::error::{DataError, Result};

/// What [`Dataset::open_with`] loads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadOptions {
    /// Load the camera columns (PNG bytes). False leaves [`EpisodeData::images`] empty.
    pub images: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions { images: true }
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
struct EpisodeMeta {
    index: i64,
    tasks: Vec<String>,
    length: i64,
    data_chunk: i64,
    data_file: i64,
}

#[derive(Default)]
struct EpisodeBuilder {
    frame_index: Vec<i64>,
    task_index: Vec<i64>,
    timestamps: Vec<f32>,
    states: Vec<f32>,
    actions: Vec<f32>,
    images: Vec<Vec<Vec<u8>>>,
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
        let MappedShapes {
            state_dim,
            action_dim,
            images: image_shapes,
        } = check_feature_map(&info_path, &info, map)?;
        let tasks = read_tasks(&root.join(TASKS_PATH))?;
        let metas = read_episode_metas(&root)?;

        let mut by_file: BTreeMap<(i64, i64), Vec<usize>> = BTreeMap::new();
        for (i, m) in metas.iter().enumerate() {
            by_file
                .entry((m.data_chunk, m.data_file))
                .or_default()
                .push(i);
        }
        let cameras: &[String] = if options.images { &map.cameras } else { &[] };
        let mut builders: Vec<EpisodeBuilder> = (0..metas.len())
            .map(|_| EpisodeBuilder::default())
            .collect();
        let mut files: Vec<PathBuf> = vec![PathBuf::new(); metas.len()];
        for ((chunk, file), eps) in &by_file {
            let rel = info
                .data_file(*chunk as u64, *file as u64)
                .map_err(|found| {
                    DataError::invalid(
                        &info_path,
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
            read_data_file(
                &path,
                map,
                cameras,
                state_dim,
                action_dim,
                &slots,
                &mut builders,
            )?;
        }

        let mut episodes = Vec::with_capacity(metas.len());
        for ((meta, b), data_file) in metas.iter().zip(builders).zip(files) {
            episodes.push(finish_episode(
                meta,
                b,
                data_file,
                map,
                cameras,
                &tasks,
                state_dim,
                action_dim,
                &image_shapes,
            )?);
        }
        let total_frames: u64 = episodes.iter().map(|e| e.frames as u64).sum();
        if info.total_episodes != 0 && info.total_episodes != episodes.len() as u64 {
            return Err(DataError::invalid(
                &info_path,
                "total_episodes",
                format!("{} (rows of {EPISODES_DIR})", episodes.len()),
                info.total_episodes.to_string(),
            ));
        }
        if info.total_frames != 0 && info.total_frames != total_frames {
            return Err(DataError::invalid(
                &info_path,
                "total_frames",
                format!("{total_frames} (frames found in the data files)"),
                info.total_frames.to_string(),
            ));
        }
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
    let mut shapes = Vec::new();
    for (i, key) in map.cameras.iter().enumerate() {
        let f = lookup(&format!("camera {i}"), key)?;
        if f.dtype == "video" {
            return Err(DataError::Unsupported {
                path: info_path.to_path_buf(),
                feature: key.clone(),
                what: "dtype \"video\" (MP4-encoded frames; re-encode the dataset with image features)".into(),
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
        let hw = f.image_hw().ok_or_else(|| {
            DataError::invalid(
                info_path,
                format!("features.\"{key}\".shape"),
                "[height, width, 3]",
                format!("{:?}", f.shape),
            )
        })?;
        shapes.push(hw);
    }
    let vector = |role: &str, key: &str| -> Result<usize> {
        let f = lookup(role, key)?;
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
    };
    let state_dim = vector("state", &map.state)?;
    let action_dim = vector("action", &map.action)?;
    Ok(MappedShapes {
        state_dim,
        action_dim,
        images: shapes,
    })
}

/// Opens a parquet file and reads the root columns `required` (all must exist) and those
/// of `optional` that exist. `check` sees the file's Arrow schema before anything is
/// decoded, so a wrong column type is reported without reading a whole file of images.
fn read_parquet(
    path: &Path,
    required: &[&str],
    optional: &[&str],
    check: impl FnOnce(&SchemaRef) -> Result<()>,
) -> Result<(SchemaRef, Vec<RecordBatch>)> {
    let file = File::open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile {
                path: path.to_path_buf(),
                what: "a parquet file the dataset refers to".into(),
            }
        } else {
            DataError::io(path, e)
        }
    })?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|source| DataError::Parquet {
            path: path.to_path_buf(),
            source,
        })?;
    let schema = builder.schema().clone();
    let mut roots = Vec::with_capacity(required.len() + optional.len());
    roots.extend(
        optional
            .iter()
            .filter_map(|name| schema.index_of(name).ok()),
    );
    for name in required {
        match schema.index_of(name) {
            Ok(i) => roots.push(i),
            Err(_) => {
                return Err(DataError::MissingColumn {
                    path: path.to_path_buf(),
                    column: name.to_string(),
                    present: schema
                        .fields()
                        .iter()
                        .map(|f| f.name().as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                })
            }
        }
    }
    check(&schema)?;
    // Feature names contain dots, so dotted leaf paths would be ambiguous: select by root index.
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(1024)
        .build()
        .map_err(|source| DataError::Parquet {
            path: path.to_path_buf(),
            source,
        })?;
    let mut batches = Vec::new();
    for batch in reader {
        batches.push(batch.map_err(|source| DataError::Arrow {
            path: path.to_path_buf(),
            source,
        })?);
    }
    Ok((schema, batches))
}

fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| DataError::MissingColumn {
            path: path.to_path_buf(),
            column: name.to_string(),
            present: batch
                .schema()
                .fields()
                .iter()
                .map(|f| f.name().as_str())
                .collect::<Vec<_>>()
                .join(", "),
        })
}

fn no_nulls(path: &Path, name: &str, arr: &dyn Array) -> Result<()> {
    if arr.null_count() > 0 {
        return Err(DataError::invalid(
            path,
            format!("column \"{name}\""),
            "no null values",
            format!("{} nulls", arr.null_count()),
        ));
    }
    Ok(())
}

fn type_error(path: &Path, name: &str, expected: impl Into<String>, found: &DataType) -> DataError {
    DataError::ColumnType {
        path: path.to_path_buf(),
        column: name.to_string(),
        expected: expected.into(),
        found: arrow_type_name(found),
    }
}

/// An integer column as `i64` (LeRobot writes int64; int32/uint are accepted too).
fn ints(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<i64>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Int64 => arr.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => arr
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| v as i64)
            .collect(),
        DataType::UInt32 => arr
            .as_primitive::<UInt32Type>()
            .values()
            .iter()
            .map(|&v| v as i64)
            .collect(),
        DataType::UInt64 => arr
            .as_primitive::<UInt64Type>()
            .values()
            .iter()
            .map(|&v| {
                i64::try_from(v).map_err(|_| {
                    DataError::invalid(
                        path,
                        format!("column \"{name}\""),
                        "values below 2^63",
                        v.to_string(),
                    )
                })
            })
            .collect::<Result<_>>()?,
        other => return Err(type_error(path, name, "int64", other)),
    })
}

/// A float scalar column as `f32` (float; double accepted for timestamps).
fn floats(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<f32>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Float32 => arr.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => arr
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect(),
        other => return Err(type_error(path, name, "float", other)),
    })
}

/// Checks a vector feature's column type: `fixed_size_list<float>[dim]` or `list<float>`.
fn check_vector_type(path: &Path, name: &str, dt: &DataType, dim: usize) -> Result<()> {
    let ok = match dt {
        DataType::FixedSizeList(f, n) => *f.data_type() == DataType::Float32 && *n as usize == dim,
        DataType::List(f) | DataType::LargeList(f) => *f.data_type() == DataType::Float32,
        _ => false,
    };
    if ok {
        Ok(())
    } else {
        Err(type_error(
            path,
            name,
            format!("fixed_size_list<float>[{dim}] (or list<float>)"),
            dt,
        ))
    }
}

/// Appends a vector feature column's rows (each `dim` floats) to `out`.
fn vectors(path: &Path, name: &str, arr: &ArrayRef, dim: usize, out: &mut Vec<f32>) -> Result<()> {
    check_vector_type(path, name, arr.data_type(), dim)?;
    no_nulls(path, name, arr)?;
    let row_err = |row: usize, len: usize| {
        DataError::invalid(
            path,
            format!("column \"{name}\" row {row}"),
            format!("{dim} values"),
            format!("{len}"),
        )
    };
    match arr.data_type() {
        DataType::FixedSizeList(..) => {
            let list = arr.as_fixed_size_list();
            no_nulls(path, name, list.values())?;
            let values = list.values().as_primitive::<Float32Type>().values();
            for i in 0..list.len() {
                let start = list.value_offset_at(i);
                out.extend_from_slice(&values[start..start + dim]);
            }
        }
        DataType::List(_) => {
            let list = arr.as_list::<i32>();
            no_nulls(path, name, list.values())?;
            let values = list.values().as_primitive::<Float32Type>().values();
            for (i, w) in list.value_offsets().windows(2).enumerate() {
                let (s, e) = (w[0] as usize, w[1] as usize);
                if e - s != dim {
                    return Err(row_err(i, e - s));
                }
                out.extend_from_slice(&values[s..e]);
            }
        }
        DataType::LargeList(_) => {
            let list = arr.as_list::<i64>();
            no_nulls(path, name, list.values())?;
            let values = list.values().as_primitive::<Float32Type>().values();
            for (i, w) in list.value_offsets().windows(2).enumerate() {
                let (s, e) = (w[0] as usize, w[1] as usize);
                if e - s != dim {
                    return Err(row_err(i, e - s));
                }
                out.extend_from_slice(&values[s..e]);
            }
        }
        _ => unreachable!("checked by check_vector_type"),
    }
    Ok(())
}

const IMAGE_TYPE: &str = "struct<bytes: binary, path: string>";

/// The `bytes` child of an image struct column, per row (`None` where null).
fn image_bytes(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<Option<Vec<u8>>>> {
    let Some(st) = arr.as_struct_opt() else {
        return Err(type_error(path, name, IMAGE_TYPE, arr.data_type()));
    };
    let Some(bytes) = st.column_by_name("bytes") else {
        return Err(type_error(path, name, IMAGE_TYPE, arr.data_type()));
    };
    let n = st.len();
    let valid = |i: usize| st.is_valid(i) && bytes.is_valid(i);
    Ok(match bytes.data_type() {
        DataType::Binary => {
            let b = bytes.as_binary::<i32>();
            (0..n)
                .map(|i| valid(i).then(|| b.value(i).to_vec()))
                .collect()
        }
        DataType::LargeBinary => {
            let b = bytes.as_binary::<i64>();
            (0..n)
                .map(|i| valid(i).then(|| b.value(i).to_vec()))
                .collect()
        }
        DataType::BinaryView => {
            let b = bytes.as_binary_view();
            (0..n)
                .map(|i| valid(i).then(|| b.value(i).to_vec()))
                .collect()
        }
        _ => return Err(type_error(path, name, IMAGE_TYPE, arr.data_type())),
    })
}

/// A string column (string, large_string or string_view).
fn strings(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<String>> {
    no_nulls(path, name, arr)?;
    Ok(match arr.data_type() {
        DataType::Utf8 => arr
            .as_string::<i32>()
            .iter()
            .map(|s| s.unwrap_or_default().to_string())
            .collect(),
        DataType::LargeUtf8 => arr
            .as_string::<i64>()
            .iter()
            .map(|s| s.unwrap_or_default().to_string())
            .collect(),
        DataType::Utf8View => arr
            .as_string_view()
            .iter()
            .map(|s| s.unwrap_or_default().to_string())
            .collect(),
        other => return Err(type_error(path, name, "string", other)),
    })
}

fn is_string(dt: &DataType) -> bool {
    matches!(
        dt,
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
    )
}

/// A `list<string>` column, per row.
fn string_lists(path: &Path, name: &str, arr: &ArrayRef) -> Result<Vec<Vec<String>>> {
    no_nulls(path, name, arr)?;
    let (values, offsets): (&ArrayRef, Vec<usize>) = match arr.data_type() {
        DataType::List(f) if is_string(f.data_type()) => {
            let l = arr.as_list::<i32>();
            (
                l.values(),
                l.value_offsets().iter().map(|&o| o as usize).collect(),
            )
        }
        DataType::LargeList(f) if is_string(f.data_type()) => {
            let l = arr.as_list::<i64>();
            (
                l.values(),
                l.value_offsets().iter().map(|&o| o as usize).collect(),
            )
        }
        other => return Err(type_error(path, name, "list<string>", other)),
    };
    let flat = strings(path, name, values)?;
    Ok(offsets
        .windows(2)
        .map(|w| flat[w[0]..w[1]].to_vec())
        .collect())
}

/// `meta/tasks.parquet`: `task_index` plus the task string, either as a `task` column
/// (lerobot 0.6) or as the pandas index (`__index_level_0__`, older writers).
fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let file = File::open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile {
                path: path.to_path_buf(),
                what: "the task table".into(),
            }
        } else {
            DataError::io(path, e)
        }
    })?;
    let schema = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|source| DataError::Parquet {
            path: path.to_path_buf(),
            source,
        })?
        .schema()
        .clone();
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
        })?
        .to_string();
    let (_, batches) = read_parquet(path, &["task_index", &task_col], &[], |_| Ok(()))?;
    let mut pairs = Vec::new();
    for b in &batches {
        let idx = ints(path, "task_index", column(path, b, "task_index")?)?;
        let names = strings(path, &task_col, column(path, b, &task_col)?)?;
        pairs.extend(idx.into_iter().zip(names));
    }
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
fn read_episode_metas(root: &Path) -> Result<Vec<EpisodeMeta>> {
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
        let (schema, batches) = read_parquet(
            &path,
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
        for b in &batches {
            let idx = ints(&path, "episode_index", column(&path, b, "episode_index")?)?;
            let length = ints(&path, "length", column(&path, b, "length")?)?;
            let chunk = ints(
                &path,
                "data/chunk_index",
                column(&path, b, "data/chunk_index")?,
            )?;
            let file = ints(
                &path,
                "data/file_index",
                column(&path, b, "data/file_index")?,
            )?;
            let tasks = if has_tasks {
                string_lists(&path, "tasks", column(&path, b, "tasks")?)?
            } else {
                vec![Vec::new(); idx.len()]
            };
            if has_range {
                let from = ints(
                    &path,
                    "dataset_from_index",
                    column(&path, b, "dataset_from_index")?,
                )?;
                let to = ints(
                    &path,
                    "dataset_to_index",
                    column(&path, b, "dataset_to_index")?,
                )?;
                for r in 0..idx.len() {
                    if to[r] - from[r] != length[r] {
                        return Err(DataError::invalid(
                            &path,
                            format!("episode {}: dataset_to_index - dataset_from_index", idx[r]),
                            format!("length = {}", length[r]),
                            format!("{} - {} = {}", to[r], from[r], to[r] - from[r]),
                        ));
                    }
                }
            }
            for r in 0..idx.len() {
                if idx[r] < 0 || length[r] < 0 || chunk[r] < 0 || file[r] < 0 {
                    return Err(DataError::invalid(
                        &path,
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
                    tasks: tasks[r].clone(),
                    length: length[r],
                    data_chunk: chunk[r],
                    data_file: file[r],
                });
            }
        }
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

/// Reads one data file and appends each row to the builder of its episode.
fn read_data_file(
    path: &Path,
    map: &FeatureMap,
    cameras: &[String],
    state_dim: usize,
    action_dim: usize,
    slots: &HashMap<i64, usize>,
    builders: &mut [EpisodeBuilder],
) -> Result<()> {
    let mut wanted: Vec<&str> = vec![
        "episode_index",
        "frame_index",
        "task_index",
        "timestamp",
        &map.state,
        &map.action,
    ];
    wanted.extend(cameras.iter().map(String::as_str));
    let field_type = |schema: &SchemaRef, name: &str| {
        schema
            .field_with_name(name)
            .map(|f| f.data_type().clone())
            .unwrap_or(DataType::Null)
    };
    let (_, batches) = read_parquet(path, &wanted, &[], |schema| {
        check_vector_type(path, &map.state, &field_type(schema, &map.state), state_dim)?;
        check_vector_type(
            path,
            &map.action,
            &field_type(schema, &map.action),
            action_dim,
        )
    })?;
    for b in &batches {
        let ep = ints(path, "episode_index", column(path, b, "episode_index")?)?;
        let frame = ints(path, "frame_index", column(path, b, "frame_index")?)?;
        let task = ints(path, "task_index", column(path, b, "task_index")?)?;
        let ts = floats(path, "timestamp", column(path, b, "timestamp")?)?;
        let mut states = Vec::with_capacity(b.num_rows() * state_dim);
        vectors(
            path,
            &map.state,
            column(path, b, &map.state)?,
            state_dim,
            &mut states,
        )?;
        let mut actions = Vec::with_capacity(b.num_rows() * action_dim);
        vectors(
            path,
            &map.action,
            column(path, b, &map.action)?,
            action_dim,
            &mut actions,
        )?;
        let mut images = Vec::with_capacity(cameras.len());
        for cam in cameras {
            images.push(image_bytes(path, cam, column(path, b, cam)?)?);
        }
        for r in 0..b.num_rows() {
            let slot = *slots.get(&ep[r]).ok_or_else(|| {
                DataError::invalid(
                    path,
                    format!("column \"episode_index\" row {r}"),
                    "an episode that meta/episodes places in this file",
                    ep[r].to_string(),
                )
            })?;
            let bld = &mut builders[slot];
            bld.frame_index.push(frame[r]);
            bld.task_index.push(task[r]);
            bld.timestamps.push(ts[r]);
            bld.states
                .extend_from_slice(&states[r * state_dim..(r + 1) * state_dim]);
            bld.actions
                .extend_from_slice(&actions[r * action_dim..(r + 1) * action_dim]);
            if bld.images.len() < cameras.len() {
                bld.images.resize_with(cameras.len(), Vec::new);
            }
            for (c, col) in images.iter_mut().enumerate() {
                let bytes = col[r].take().ok_or_else(|| DataError::Image {
                    path: path.to_path_buf(),
                    column: cameras[c].clone(),
                    episode: ep[r] as u64,
                    frame: frame[r].max(0) as usize,
                    message: "image bytes are null (images stored as separate files by `path` are not supported yet)".into(),
                })?;
                bld.images[c].push(bytes);
            }
        }
    }
    Ok(())
}

/// Orders an episode's rows by `frame_index`, checks them against its `meta/episodes` row
/// and checks every PNG header.
#[allow(clippy::too_many_arguments)]
fn finish_episode(
    meta: &EpisodeMeta,
    mut b: EpisodeBuilder,
    data_file: PathBuf,
    map: &FeatureMap,
    cameras: &[String],
    tasks: &[String],
    state_dim: usize,
    action_dim: usize,
    image_shapes: &[(usize, usize)],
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
    if !b.frame_index.windows(2).all(|w| w[0] <= w[1]) {
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| b.frame_index[i]);
        let permute_rows = |v: &[f32], d: usize| -> Vec<f32> {
            order
                .iter()
                .flat_map(|&i| v[i * d..(i + 1) * d].iter().copied())
                .collect()
        };
        b.states = permute_rows(&b.states, state_dim);
        b.actions = permute_rows(&b.actions, action_dim);
        b.timestamps = permute_rows(&b.timestamps, 1);
        b.task_index = order.iter().map(|&i| b.task_index[i]).collect();
        for cam in &mut b.images {
            let mut taken: Vec<Option<Vec<u8>>> = cam.drain(..).map(Some).collect();
            *cam = order
                .iter()
                .map(|&i| taken[i].take().unwrap_or_default())
                .collect();
        }
        b.frame_index = order.iter().map(|&i| b.frame_index[i]).collect();
    }
    if let Some((k, &f)) = b
        .frame_index
        .iter()
        .enumerate()
        .find(|(k, &f)| f != *k as i64)
    {
        return Err(DataError::invalid(
            &data_file,
            format!("episode {}: column \"frame_index\"", meta.index),
            format!("frames 0..{} each once (frame {k})", n),
            format!("frame_index {f}"),
        ));
    }
    let mut task_indices = Vec::with_capacity(n);
    for (k, &t) in b.task_index.iter().enumerate() {
        let t = usize::try_from(t)
            .ok()
            .filter(|&t| t < tasks.len())
            .ok_or_else(|| {
                DataError::invalid(
                    &data_file,
                    format!("episode {} frame {k}: column \"task_index\"", meta.index),
                    format!("a task index below {}", tasks.len()),
                    t.to_string(),
                )
            })?;
        task_indices.push(t);
    }
    let task = match meta.tasks.first() {
        Some(t) => t.clone(),
        None => task_indices
            .first()
            .map(|&t| tasks[t].clone())
            .unwrap_or_default(),
    };
    for (c, cam) in b.images.iter().enumerate() {
        for (frame, bytes) in cam.iter().enumerate() {
            check_png_header(bytes, image_shapes[c]).map_err(|message| DataError::Image {
                path: data_file.clone(),
                column: cameras[c].clone(),
                episode: meta.index as u64,
                frame,
                message,
            })?;
        }
    }
    // An episode without rows never got its per-camera lists; give it empty ones so that
    // `images[camera]` exists whenever images were loaded.
    let mut images = b.images;
    images.resize_with(cameras.len(), Vec::new);
    Ok(EpisodeData {
        index: meta.index as u64,
        task,
        frames: n,
        task_indices,
        timestamps: b.timestamps,
        state_dim,
        action_dim,
        states: b.states,
        actions: b.actions,
        images,
        data_file,
        camera_keys: map.cameras.clone(),
        image_shapes: image_shapes.to_vec(),
    })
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
