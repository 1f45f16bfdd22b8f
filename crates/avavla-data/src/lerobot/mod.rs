//! The LeRobot v3.0 dataset format (and v2.1's, which the reader also reads): the pieces
//! shared by the reader and the writer.
//!
//! This module owns the parsed `meta/info.json` ([`Info`], [`Feature`]), the path templates
//! and fixed file names of the layout, the [`FeatureMap`] that says which features feed the
//! model (cameras in model order, proprio state, action), a pyarrow-style rendering of
//! Arrow types for error messages, and the mappings of I/O, parquet and Arrow failures to
//! [`DataError`]s that name the file. The layout itself (one directory):
//!
//! ```text
//! meta/info.json                              codebase_version "v3.0", fps, features, templates, totals
//! meta/stats.json                             per feature min/max/mean/std/count/q01..q99
//! meta/tasks.parquet                          task_index: int64, task: string
//! meta/episodes/chunk-000/file-000.parquet    one row per episode
//! data/chunk-XXX/file-XXX.parquet             one row per frame, many episodes per file
//! videos/<camera>/chunk-XXX/file-XXX.mp4      video cameras, many episodes per file
//! ```
//!
//! v2.1 (lerobot < 0.4) keeps `meta/tasks.jsonl` and `meta/episodes.jsonl` (JSON lines)
//! instead of the two tables, and one file per episode:
//! `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet` and
//! `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`.

mod columns;
pub mod inspect;
pub mod reader;
mod v21;
pub mod video;
pub mod writer;

use std::collections::BTreeMap;
use std::path::Path;

use arrow::datatypes::DataType;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::{DataError, Result};

/// The codebase version written.
pub const CODEBASE_VERSION: &str = "v3.0";
/// The codebase version of lerobot before 0.4, also read: one data file and one video
/// file per episode, JSON-lines metadata.
pub const CODEBASE_VERSION_V21: &str = "v2.1";
pub const TASKS_JSONL_PATH: &str = "meta/tasks.jsonl";
pub const EPISODES_JSONL_PATH: &str = "meta/episodes.jsonl";
pub const INFO_PATH: &str = "meta/info.json";
pub const STATS_PATH: &str = "meta/stats.json";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
pub const EPISODES_DIR: &str = "meta/episodes";
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const DEFAULT_EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const DEFAULT_VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub const DEFAULT_CHUNKS_SIZE: u64 = 1000;
/// LeRobot's default `tolerance_s`: how far a frame's timestamp may be from
/// `frame_index / fps`, and a video frame from the time asked for.
pub const TOLERANCE_S: f64 = 1e-4;

/// Per-frame bookkeeping columns every LeRobot data file has, besides the features.
pub const INDEX_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `"image"`, `"video"`, `"float32"`, `"int64"`, ...
    pub dtype: String,
    pub shape: Vec<usize>,
    /// LeRobot writes a list of names, a map (`{"motors": [...]}`) or null; kept verbatim.
    pub names: Value,
    /// Any other keys (for example `info` of video features), kept verbatim.
    pub extra: Map<String, Value>,
}

impl Feature {
    pub fn new(dtype: &str, shape: Vec<usize>, names: Value) -> Self {
        Feature {
            dtype: dtype.to_string(),
            shape,
            names,
            extra: Map::new(),
        }
    }

    /// `(height, width)` of an image feature whose shape is `[H, W, 3]` (LeRobot's order)
    /// or `[3, H, W]` (older exports, recognised by their `names`).
    pub fn image_hw(&self) -> Option<(usize, usize)> {
        let channels_first = self
            .names
            .as_array()
            .and_then(|n| n.first())
            .and_then(Value::as_str)
            .is_some_and(|n| n.starts_with("channel"));
        match self.shape.as_slice() {
            [3, h, w] if channels_first => Some((*h, *w)),
            [h, w, 3] => Some((*h, *w)),
            _ => None,
        }
    }

    fn to_json(&self) -> Value {
        let mut obj = Map::new();
        obj.insert("dtype".into(), Value::from(self.dtype.clone()));
        obj.insert("shape".into(), Value::from(self.shape.clone()));
        obj.insert("names".into(), self.names.clone());
        for (k, v) in &self.extra {
            obj.insert(k.clone(), v.clone());
        }
        Value::Object(obj)
    }
}

/// Parsed `meta/info.json`. Keys this crate does not interpret are kept in `extra` and
/// written back unchanged.
#[derive(Debug, Clone, PartialEq)]
pub struct Info {
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub fps: f64,
    pub features: BTreeMap<String, Feature>,
    pub data_path: String,
    pub video_path: Option<String>,
    pub chunks_size: u64,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    pub splits: BTreeMap<String, String>,
    pub extra: Map<String, Value>,
}

impl Info {
    /// The keys of `info.json` that [`Info`] interprets; the others go to `extra`.
    const KNOWN_KEYS: [&'static str; 11] = [
        "codebase_version",
        "fps",
        "features",
        "data_path",
        "video_path",
        "robot_type",
        "chunks_size",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "splits",
    ];

    /// Reads and validates `path` (a `meta/info.json`).
    pub fn load(path: &Path) -> Result<Info> {
        if !path.is_file() {
            return Err(DataError::MissingFile {
                path: path.to_path_buf(),
                what: "not a LeRobot dataset, or one whose writer did not finish".into(),
            });
        }
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let value: Value = serde_json::from_str(&text).map_err(|e| DataError::json(path, e))?;
        Info::from_json(path, &value)
    }

    /// Interprets an `info.json` document; `path` only names it in errors.
    pub fn from_json(path: &Path, value: &Value) -> Result<Info> {
        let obj = value
            .as_object()
            .ok_or_else(|| DataError::invalid(path, "(document)", "a JSON object", kind(value)))?;
        let doc = JsonObject::new(path, obj, "");
        let version = doc.required_str("codebase_version")?;
        if version != CODEBASE_VERSION && version != CODEBASE_VERSION_V21 {
            return Err(DataError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: version.to_string(),
            });
        }
        let fps_v = doc.required("fps")?;
        let fps = fps_v.as_f64().filter(|f| *f > 0.0).ok_or_else(|| {
            DataError::invalid(path, "fps", "a positive number", fps_v.to_string())
        })?;
        let features = parse_features(path, doc.required("features")?)?;
        let data_path = doc.required_str("data_path")?.to_string();
        let video_path = doc.optional_str("video_path")?;
        let robot_type = doc.optional_str("robot_type")?;
        let chunks_size = doc.uint_or("chunks_size", DEFAULT_CHUNKS_SIZE)?;
        let total_episodes = doc.uint_or("total_episodes", 0)?;
        let total_frames = doc.uint_or("total_frames", 0)?;
        let total_tasks = doc.uint_or("total_tasks", 0)?;
        let splits = match obj.get("splits") {
            Some(sv) => parse_splits(path, sv)?,
            None => BTreeMap::new(),
        };
        Ok(Info {
            codebase_version: version.to_string(),
            robot_type,
            fps,
            features,
            data_path,
            video_path,
            chunks_size,
            total_episodes,
            total_frames,
            total_tasks,
            splits,
            extra: doc.other_keys(&Info::KNOWN_KEYS),
        })
    }

    /// The `info.json` document (LeRobot writes `fps` as an integer; so do we when it is one).
    pub fn to_json(&self) -> Value {
        let mut obj = Map::new();
        obj.insert(
            "codebase_version".into(),
            self.codebase_version.clone().into(),
        );
        obj.insert(
            "robot_type".into(),
            self.robot_type.clone().map_or(Value::Null, Value::from),
        );
        obj.insert("total_episodes".into(), self.total_episodes.into());
        obj.insert("total_frames".into(), self.total_frames.into());
        obj.insert("total_tasks".into(), self.total_tasks.into());
        obj.insert("chunks_size".into(), self.chunks_size.into());
        let fps = if self.fps.fract() == 0.0 && self.fps < u32::MAX as f64 {
            Value::from(self.fps as u64)
        } else {
            Value::from(self.fps)
        };
        obj.insert("fps".into(), fps);
        obj.insert(
            "splits".into(),
            Value::Object(
                self.splits
                    .iter()
                    .map(|(k, v)| (k.clone(), Value::from(v.clone())))
                    .collect(),
            ),
        );
        obj.insert("data_path".into(), self.data_path.clone().into());
        obj.insert(
            "video_path".into(),
            self.video_path.clone().map_or(Value::Null, Value::from),
        );
        obj.insert(
            "features".into(),
            Value::Object(
                self.features
                    .iter()
                    .map(|(k, f)| (k.clone(), f.to_json()))
                    .collect(),
            ),
        );
        for (k, v) in &self.extra {
            obj.insert(k.clone(), v.clone());
        }
        Value::Object(obj)
    }

    /// Whether this is a v2.1 dataset (one file per episode; see [`CODEBASE_VERSION_V21`]).
    pub fn is_v21(&self) -> bool {
        self.codebase_version == CODEBASE_VERSION_V21
    }

    /// The slots of the file templates: v3.0's `chunk_index` and `file_index`, or v2.1's
    /// `episode_chunk` and `episode_index` (there, `file` is the episode index).
    fn file_slots(&self, chunk: u64, file: u64) -> [(&'static str, Slot<'static>); 2] {
        if self.is_v21() {
            [
                ("episode_chunk", Slot::Int(chunk)),
                ("episode_index", Slot::Int(file)),
            ]
        } else {
            chunk_file(chunk, file)
        }
    }

    /// The data file path of `(chunk, file)` relative to the dataset root, from the
    /// `data_path` template; on failure the offending template text.
    pub(crate) fn data_file(&self, chunk: u64, file: u64) -> std::result::Result<String, String> {
        format_template(&self.data_path, &self.file_slots(chunk, file))
    }

    /// The video file of camera `key` at `(chunk, file)` relative to the dataset root, from
    /// the `video_path` template; on failure the offending template text.
    pub(crate) fn video_file(
        &self,
        key: &str,
        chunk: u64,
        file: u64,
    ) -> std::result::Result<String, String> {
        let template = self.video_path.as_deref().ok_or("null")?;
        let [c, f] = self.file_slots(chunk, file);
        format_template(template, &[("video_key", Slot::Str(key)), c, f])
    }
}

/// `info.json`'s `features` object, feature by feature.
fn parse_features(path: &Path, value: &Value) -> Result<BTreeMap<String, Feature>> {
    let obj = value
        .as_object()
        .ok_or_else(|| DataError::invalid(path, "features", "an object", kind(value)))?;
    obj.iter()
        .map(|(name, fv)| Ok((name.clone(), parse_feature(path, name, fv)?)))
        .collect()
}

/// The entry `name` of `features`.
fn parse_feature(path: &Path, name: &str, value: &Value) -> Result<Feature> {
    let obj = value.as_object().ok_or_else(|| {
        DataError::invalid(
            path,
            format!("features.\"{name}\""),
            "an object",
            kind(value),
        )
    })?;
    let prefix = format!("features.\"{name}\".");
    let doc = JsonObject::new(path, obj, &prefix);
    let dtype = doc.required_str("dtype")?;
    let shape_v = doc.required("shape")?;
    let shape = shape_v
        .as_array()
        .and_then(|a| {
            a.iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| {
            DataError::invalid(
                path,
                doc.field("shape"),
                "a list of non-negative integers",
                shape_v.to_string(),
            )
        })?;
    Ok(Feature {
        dtype: dtype.to_string(),
        shape,
        names: obj.get("names").cloned().unwrap_or(Value::Null),
        extra: doc.other_keys(&["dtype", "shape", "names"]),
    })
}

/// `info.json`'s `splits`: split name to an episode range `"a:b"`.
fn parse_splits(path: &Path, value: &Value) -> Result<BTreeMap<String, String>> {
    let obj = value
        .as_object()
        .ok_or_else(|| DataError::invalid(path, "splits", "an object", kind(value)))?;
    obj.iter()
        .map(|(k, v)| {
            let s = v.as_str().ok_or_else(|| {
                DataError::invalid(path, format!("splits.{k}"), "a string \"a:b\"", kind(v))
            })?;
            Ok((k.clone(), s.to_string()))
        })
        .collect()
}

/// One JSON object of the file `path`, read key by key; errors name each key as
/// `prefix` + key (`features."action".shape`).
struct JsonObject<'a> {
    path: &'a Path,
    obj: &'a Map<String, Value>,
    prefix: &'a str,
}

impl<'a> JsonObject<'a> {
    fn new(path: &'a Path, obj: &'a Map<String, Value>, prefix: &'a str) -> Self {
        JsonObject { path, obj, prefix }
    }

    /// How errors name `key`.
    fn field(&self, key: &str) -> String {
        format!("{}{key}", self.prefix)
    }

    fn required(&self, key: &str) -> Result<&'a Value> {
        self.obj.get(key).ok_or_else(|| DataError::MissingKey {
            path: self.path.to_path_buf(),
            key: self.field(key),
        })
    }

    fn required_str(&self, key: &str) -> Result<&'a str> {
        let v = self.required(key)?;
        v.as_str()
            .ok_or_else(|| DataError::invalid(self.path, self.field(key), "a string", kind(v)))
    }

    /// A string that may be absent or null (`None` then).
    fn optional_str(&self, key: &str) -> Result<Option<String>> {
        match self.obj.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.clone())),
            Some(v) => Err(DataError::invalid(
                self.path,
                self.field(key),
                "a string or null",
                kind(v),
            )),
        }
    }

    /// A non-negative integer, `default` when absent.
    fn uint_or(&self, key: &str, default: u64) -> Result<u64> {
        match self.obj.get(key) {
            None => Ok(default),
            Some(v) => v.as_u64().ok_or_else(|| {
                DataError::invalid(
                    self.path,
                    self.field(key),
                    "a non-negative integer",
                    v.to_string(),
                )
            }),
        }
    }

    /// The entries whose key is not in `known`, kept verbatim.
    fn other_keys(&self, known: &[&str]) -> Map<String, Value> {
        self.obj
            .iter()
            .filter(|(k, _)| !known.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }
}

/// A value for a placeholder of a path template.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Slot<'a> {
    Int(u64),
    Str(&'a str),
}

/// Expands a Python `str.format` path template with the named `slots`
/// (`{chunk_index:03d}`, `{video_key}`, ...). Every slot must appear in the template (so
/// that distinct values give distinct paths), and every placeholder must be a slot. On
/// failure returns the offending template text.
pub(crate) fn format_template(
    template: &str,
    slots: &[(&str, Slot)],
) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    let mut seen = vec![false; slots.len()];
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("\"{template}\" (unclosed '{{')"))?
            + open;
        let spec = &rest[open + 1..close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        let k = slots
            .iter()
            .position(|(n, _)| *n == name)
            .ok_or_else(|| format!("\"{template}\" (unknown placeholder \"{name}\")"))?;
        seen[k] = true;
        let unsupported = || format!("\"{template}\" (unsupported format \"{fmt}\")");
        match slots[k].1 {
            Slot::Str(v) if fmt.is_empty() => out.push_str(v),
            Slot::Str(_) => return Err(unsupported()),
            Slot::Int(v) => {
                let width = match fmt.strip_suffix('d') {
                    _ if fmt.is_empty() => 0,
                    Some("") => 0,
                    Some(w) => w.parse::<usize>().map_err(|_| unsupported())?,
                    None => return Err(unsupported()),
                };
                out.push_str(&format!("{v:0width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    if seen.iter().any(|s| !s) {
        let names: Vec<&str> = slots.iter().map(|(n, _)| *n).collect();
        return Err(format!(
            "\"{template}\" (needs each of {})",
            names.join(", ")
        ));
    }
    Ok(out)
}

/// The slots of a v3.0 file template: `chunk_index` and `file_index`.
pub(crate) fn chunk_file(chunk: u64, file: u64) -> [(&'static str, Slot<'static>); 2] {
    [
        ("chunk_index", Slot::Int(chunk)),
        ("file_index", Slot::Int(file)),
    ]
}

/// Which features feed the model: the cameras (feature keys, in the model's camera order),
/// the proprio state and the action.
///
/// The default fits the datasets this project writes itself (`observation.images.image`,
/// `observation.images.wrist_image`, `observation.state`, `action`); the public `lerobot/libero`
/// has `observation.images.image` and `observation.images.image2`.
/// In a config file every field may be left out (it then takes the default), but unknown
/// fields are rejected so that a misspelt key is not silently ignored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureMap {
    pub cameras: Vec<String>,
    pub state: String,
    pub action: String,
}

impl Default for FeatureMap {
    fn default() -> Self {
        FeatureMap {
            cameras: vec![
                "observation.images.image".into(),
                "observation.images.wrist_image".into(),
            ],
            state: "observation.state".into(),
            action: "action".into(),
        }
    }
}

/// A JSON value's kind, for "expected X, found Y".
pub(crate) fn kind(v: &Value) -> String {
    match v {
        Value::Null => "null".into(),
        Value::Bool(_) => "a boolean".into(),
        Value::Number(n) => format!("the number {n}"),
        Value::String(s) => format!("the string \"{s}\""),
        Value::Array(_) => "a list".into(),
        Value::Object(_) => "an object".into(),
    }
}

/// An Arrow type written the way pyarrow prints it, minus field names
/// (`fixed_size_list<float>[8]`, `list<double>`, `struct<bytes: binary, path: string>`).
pub fn arrow_type_name(dt: &DataType) -> String {
    match dt {
        DataType::Null => "null".into(),
        DataType::Boolean => "bool".into(),
        DataType::Int8 => "int8".into(),
        DataType::Int16 => "int16".into(),
        DataType::Int32 => "int32".into(),
        DataType::Int64 => "int64".into(),
        DataType::UInt8 => "uint8".into(),
        DataType::UInt16 => "uint16".into(),
        DataType::UInt32 => "uint32".into(),
        DataType::UInt64 => "uint64".into(),
        DataType::Float16 => "halffloat".into(),
        DataType::Float32 => "float".into(),
        DataType::Float64 => "double".into(),
        DataType::Utf8 => "string".into(),
        DataType::LargeUtf8 => "large_string".into(),
        DataType::Utf8View => "string_view".into(),
        DataType::Binary => "binary".into(),
        DataType::LargeBinary => "large_binary".into(),
        DataType::BinaryView => "binary_view".into(),
        DataType::List(f) => format!("list<{}>", arrow_type_name(f.data_type())),
        DataType::LargeList(f) => format!("large_list<{}>", arrow_type_name(f.data_type())),
        DataType::FixedSizeList(f, n) => {
            format!("fixed_size_list<{}>[{n}]", arrow_type_name(f.data_type()))
        }
        DataType::Struct(fields) => format!(
            "struct<{}>",
            fields
                .iter()
                .map(|f| format!("{}: {}", f.name(), arrow_type_name(f.data_type())))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        other => format!("{other:?}").to_lowercase(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn template_expands_python_format_specs() {
        let t = |template: &str, chunk, file| format_template(template, &chunk_file(chunk, file));
        assert_eq!(
            t(DEFAULT_DATA_PATH, 2, 17).unwrap(),
            "data/chunk-002/file-017.parquet"
        );
        assert_eq!(
            t("d/{chunk_index}/{file_index:05d}.parquet", 1, 3).unwrap(),
            "d/1/00003.parquet"
        );
        assert!(t("data/{episode_index}.parquet", 0, 0).is_err());
        assert!(t("data/{chunk_index:03x}/{file_index}.parquet", 0, 0).is_err());
        assert!(t("data/{chunk_index}.parquet", 0, 0).is_err());
        let video = [("video_key", Slot::Str("observation.images.image"))];
        let slots: Vec<_> = video.into_iter().chain(chunk_file(0, 4)).collect();
        assert_eq!(
            format_template(DEFAULT_VIDEO_PATH, &slots).unwrap(),
            "videos/observation.images.image/chunk-000/file-004.mp4"
        );
    }
}
