//! From a decoded request to the model's [`Observation`] and back to robot actions: which
//! keys hold the camera images, the proprio state and the prompt ([`ObservationMapping`],
//! defaulting to openpi's LIBERO keys), the episode controls (`reset`, `episode_id`), the
//! wire's image layouts (uint8 or [0, 1] float, HWC or CHW, any size, optionally rotated by
//! 180 degrees; the model's processor resizes and crops them) and, through the model's
//! [`PolicyProcessor`], the q01/q99 normalisation of proprio in and actions out with the
//! checkpoint's dataset statistics.
//! Every error names the key it is about, so a client can fix its request from the message.

use std::path::Path;

use avavla_data::{RgbImage, UnnormStatistics};
use avavla_model::{Observation, PolicyProcessor, VlaConfig};
use serde::{Deserialize, Serialize};

use crate::error::{RequestError, ServeError};
use crate::protocol::{shape_str, DType, NdArray, Value};

/// Observation key that starts a new episode on the same connection when true.
pub const RESET_KEY: &str = "reset";
/// Observation key (str or int) whose change starts a new episode.
pub const EPISODE_ID_KEY: &str = "episode_id";

/// Which request keys feed the model. Keys may be flat (`observation/image`, openpi's
/// LIBERO example) or `/`-paths into nested maps; both are tried, flat first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationMapping {
    /// Image keys, mapped onto the model's cameras in order; extra keys are ignored.
    pub images: Vec<String>,
    pub state: String,
    pub prompt: String,
    /// Rotate every image by 180 degrees before the model sees it (raw LIBERO renders
    /// come upside down; openpi's LIBERO client already flips them, so off by default).
    pub rotate_180: bool,
}

impl Default for ObservationMapping {
    fn default() -> Self {
        Self {
            images: vec!["observation/image".into(), "observation/wrist_image".into()],
            state: "observation/state".into(),
            prompt: "prompt".into(),
            rotate_180: false,
        }
    }
}

impl ObservationMapping {
    /// Reads a mapping from a `.json` file, or TOML for any other extension.
    pub fn from_file(path: &Path) -> Result<Self, ServeError> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            ServeError::Config(format!("observation mapping {}: {e}", path.display()))
        })?;
        let parsed = if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| e.to_string())
        } else {
            toml::from_str(&text).map_err(|e| e.to_string())
        };
        parsed
            .map_err(|e| ServeError::Config(format!("observation mapping {}: {e}", path.display())))
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum EpisodeId {
    Str(String),
    Int(i128),
}

impl std::fmt::Display for EpisodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EpisodeId::Str(s) => write!(f, "{s:?}"),
            EpisodeId::Int(i) => write!(f, "{i}"),
        }
    }
}

/// The episode keys of one request.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeControl {
    pub reset: bool,
    pub episode_id: Option<EpisodeId>,
}

/// A request ready for the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub observation: Observation,
    pub control: EpisodeControl,
}

/// Turns decoded requests into model observations and model actions into robot actions.
#[derive(Debug, Clone)]
pub struct RequestAdapter {
    mapping: ObservationMapping,
    cameras: Vec<String>,
    proprio_dim: usize,
    processor: PolicyProcessor,
}

impl RequestAdapter {
    /// Checks the mapping and the statistics against the model config.
    pub fn new(
        cfg: &VlaConfig,
        mut mapping: ObservationMapping,
        stats: Option<UnnormStatistics>,
    ) -> Result<Self, ServeError> {
        if mapping.images.len() < cfg.cameras.len() {
            return Err(ServeError::Config(format!(
                "the observation mapping names {} image keys ({}) but the model has {} cameras ({})",
                mapping.images.len(),
                mapping.images.join(", "),
                cfg.cameras.len(),
                cfg.cameras.join(", ")
            )));
        }
        mapping.images.truncate(cfg.cameras.len());
        let processor =
            PolicyProcessor::new(cfg, stats).map_err(|e| ServeError::Config(e.to_string()))?;
        Ok(Self {
            mapping,
            cameras: cfg.cameras.clone(),
            proprio_dim: cfg.proprio_dim,
            processor,
        })
    }

    /// The mapping in use (image keys cut to the model's camera count).
    pub fn mapping(&self) -> &ObservationMapping {
        &self.mapping
    }

    pub fn has_statistics(&self) -> bool {
        self.processor.statistics().is_some()
    }

    /// An openpi observation map, read through the mapping.
    pub fn openpi(&self, doc: &Value) -> Result<Request, RequestError> {
        require_map(doc)?;
        let images = self
            .mapping
            .images
            .iter()
            .map(|key| self.image(key, require(doc, key)?))
            .collect::<Result<Vec<_>, _>>()?;
        self.request(doc, images, &self.mapping.state, &self.mapping.prompt)
    }

    /// An OpenVLA-OFT `/act` body: `full_image` is the first camera, keys containing
    /// `wrist` (in the body's key order) the following ones, then `state`, `instruction`.
    pub fn oft(&self, doc: &Value) -> Result<Request, RequestError> {
        require_map(doc)?;
        let mut images = vec![self.image("full_image", require(doc, "full_image")?)?];
        let wrist: Vec<&str> = doc
            .keys()
            .into_iter()
            .filter(|k| k.contains("wrist"))
            .collect();
        let needed = self.cameras.len() - 1;
        if wrist.len() < needed {
            return Err(RequestError::Observation(format!(
                "the model has {} wrist cameras ({}) but the request has {} keys containing \"wrist\"",
                needed,
                self.cameras[1..].join(", "),
                wrist.len()
            )));
        }
        for key in wrist.into_iter().take(needed) {
            images.push(self.image(key, require(doc, key)?)?);
        }
        self.request(doc, images, "state", "instruction")
    }

    /// The request made of `images` and the proprio and prompt read at those keys.
    fn request(
        &self,
        doc: &Value,
        images: Vec<RgbImage>,
        state_key: &str,
        prompt_key: &str,
    ) -> Result<Request, RequestError> {
        let proprio = self.proprio(state_key, require(doc, state_key)?)?;
        let instruction = text(prompt_key, require(doc, prompt_key)?)?;
        Ok(Request {
            observation: Observation {
                images,
                proprio,
                instruction,
            },
            control: control(doc)?,
        })
    }

    /// Model actions (normalised) into robot units, in place; a no-op without statistics.
    pub fn unnormalize_actions(&self, actions: &mut [Vec<f32>]) {
        // Rows always have action_dim entries (the model's own output), which the
        // processor's statistics were checked to have.
        let _ = self.processor.actions(actions);
    }

    fn image(&self, key: &str, v: &Value) -> Result<RgbImage, RequestError> {
        let arr = v.to_ndarray().map_err(|e| obs_err(key, e.0))?;
        prepare_image(key, &arr, self.mapping.rotate_180)
    }

    fn proprio(&self, key: &str, v: &Value) -> Result<Vec<f32>, RequestError> {
        let arr = v.to_ndarray().map_err(|e| obs_err(key, e.0))?;
        if arr.dtype() == DType::Bool {
            return Err(obs_err(key, "expected numbers, found dtype bool".into()));
        }
        let values = arr.to_f64();
        if values.len() != self.proprio_dim {
            return Err(obs_err(
                key,
                format!(
                    "expected {} values, found {} (shape {})",
                    self.proprio_dim,
                    values.len(),
                    shape_str(arr.shape())
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(RequestError::Observation(format!(
                "{key}[{i}] is not finite ({})",
                values[i]
            )));
        }
        let mut out: Vec<f32> = values.iter().map(|&v| v as f32).collect();
        self.processor
            .state(&mut out)
            .map_err(|e| obs_err(key, e.to_string()))?;
        Ok(out)
    }
}

fn obs_err(key: &str, msg: String) -> RequestError {
    RequestError::Observation(format!("{key}: {msg}"))
}

fn require_map(doc: &Value) -> Result<(), RequestError> {
    match doc {
        Value::Map(_) => Ok(()),
        other => Err(RequestError::Observation(format!(
            "the observation must be a map, found {}",
            other.kind()
        ))),
    }
}

fn require<'a>(doc: &'a Value, key: &str) -> Result<&'a Value, RequestError> {
    doc.lookup(key).ok_or_else(|| {
        RequestError::Observation(format!(
            "{key}: missing (the observation has keys: {})",
            doc.keys().join(", ")
        ))
    })
}

fn text(key: &str, v: &Value) -> Result<String, RequestError> {
    let s = match v {
        Value::Str(s) => s.clone(),
        Value::Bytes(b) => String::from_utf8(b.clone())
            .map_err(|_| obs_err(key, "bytes are not valid UTF-8".into()))?,
        other => {
            return Err(obs_err(
                key,
                format!("expected a str, found {}", other.kind()),
            ))
        }
    };
    if s.trim().is_empty() {
        return Err(obs_err(key, "is empty".into()));
    }
    Ok(s)
}

fn control(doc: &Value) -> Result<EpisodeControl, RequestError> {
    let reset = match doc.lookup(RESET_KEY) {
        None | Some(Value::Nil) => false,
        Some(Value::Bool(b)) => *b,
        Some(Value::Int(i)) if *i == 0 || *i == 1 => *i == 1,
        Some(other) => {
            return Err(obs_err(
                RESET_KEY,
                format!("expected a bool, found {}", other.kind()),
            ))
        }
    };
    let episode_id = match doc.lookup(EPISODE_ID_KEY) {
        None | Some(Value::Nil) => None,
        Some(Value::Str(s)) => Some(EpisodeId::Str(s.clone())),
        Some(Value::Int(i)) => Some(EpisodeId::Int(*i)),
        Some(other) => {
            return Err(obs_err(
                EPISODE_ID_KEY,
                format!("expected a str or an int, found {}", other.kind()),
            ))
        }
    };
    Ok(EpisodeControl { reset, episode_id })
}

/// One camera image as HWC uint8 RGB at its own size (the model's processor resizes it,
/// [`avavla_model::processor::model_frame`]), turned half a turn when the mapping says so.
pub fn prepare_image(key: &str, arr: &NdArray, rotate_180: bool) -> Result<RgbImage, RequestError> {
    let (chw, h, w) = image_layout(key, arr)?;
    let bytes = to_u8(key, arr)?;
    let mut hwc = if chw {
        RgbImage::from_chw(h, w, &bytes)
            .ok_or_else(|| bad_image_shape(key, arr))?
            .data
    } else {
        bytes
    };
    if rotate_180 {
        rotate_half_turn(&mut hwc);
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data: hwc,
    })
}

/// The error for an array that is not an RGB image.
fn bad_image_shape(key: &str, arr: &NdArray) -> RequestError {
    obs_err(
        key,
        format!(
            "expected an RGB image of shape (H, W, 3) or (3, H, W), found shape {}",
            shape_str(arr.shape())
        ),
    )
}

/// Whether `arr` is channels-first, and its height and width.
fn image_layout(key: &str, arr: &NdArray) -> Result<(bool, usize, usize), RequestError> {
    let mut shape = arr.shape().to_vec();
    // A leading batch axis of one, (1, H, W, 3), is what some clients send for one frame.
    while shape.len() > 3 && shape[0] == 1 {
        shape.remove(0);
    }
    if shape.len() != 3 {
        return Err(bad_image_shape(key, arr));
    }
    let chw = match (shape[0], shape[2]) {
        (_, 3) => false,
        (3, _) => true,
        _ => return Err(bad_image_shape(key, arr)),
    };
    let (h, w) = if chw {
        (shape[1], shape[2])
    } else {
        (shape[0], shape[1])
    };
    if h == 0 || w == 0 {
        return Err(obs_err(
            key,
            format!("empty image of shape {}", shape_str(arr.shape())),
        ));
    }
    Ok((chw, h, w))
}

/// Rotates an HWC RGB image by 180 degrees in place: reversing the pixel order, each RGB
/// triple stays intact.
fn rotate_half_turn(hwc: &mut [u8]) {
    let n = hwc.len() / 3;
    for i in 0..n / 2 {
        let j = n - 1 - i;
        for c in 0..3 {
            hwc.swap(i * 3 + c, j * 3 + c);
        }
    }
}

/// uint8 as is; other integers must be in 0..=255; floats in [0, 1] (scaled by 255).
fn to_u8(key: &str, arr: &NdArray) -> Result<Vec<u8>, RequestError> {
    match arr.dtype() {
        DType::U8 => Ok(arr.data().to_vec()),
        DType::Bool => Err(obs_err(
            key,
            "dtype bool is not an image dtype (use uint8)".into(),
        )),
        d if d.is_float() => {
            let v = arr.to_f64();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(obs_err(
                    key,
                    format!("value at flat index {i} is not finite ({})", v[i]),
                ));
            }
            // A little slack for float rounding; 0-255 floats are a client bug worth naming.
            if let Some(x) = v.iter().find(|x| !(-1e-3..=1.0 + 1e-3).contains(*x)) {
                return Err(obs_err(
                    key,
                    format!("float images must be in [0, 1], found {x} (send uint8 for 0-255 pixel values)"),
                ));
            }
            Ok(v.iter()
                .map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect())
        }
        d => {
            let v = arr.to_f64();
            if let Some(x) = v.iter().find(|x| !(0.0..=255.0).contains(*x)) {
                return Err(obs_err(
                    key,
                    format!("{d} image values must be in 0..=255, found {x}"),
                ));
            }
            Ok(v.iter().map(|&x| x as u8).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr_u8(shape: Vec<usize>, data: Vec<u8>) -> NdArray {
        NdArray::new(DType::U8, shape, data, false).unwrap()
    }

    #[test]
    fn mapping_files() {
        let dir = tempfile::tempdir().unwrap();
        let toml_path = dir.path().join("map.toml");
        std::fs::write(
            &toml_path,
            "images = [\"cam/a\", \"cam/b\"]\nrotate_180 = true\n",
        )
        .unwrap();
        let m = ObservationMapping::from_file(&toml_path).unwrap();
        assert_eq!(m.images, vec!["cam/a", "cam/b"]);
        assert!(m.rotate_180);
        assert_eq!(m.state, "observation/state");
        let json_path = dir.path().join("map.json");
        std::fs::write(&json_path, r#"{"prompt": "task", "stat": "x"}"#).unwrap();
        let e = ObservationMapping::from_file(&json_path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `stat`"), "{e}");
    }

    #[test]
    fn rotation_and_chw() {
        // 2x2 image, pixels numbered 0..4 in the red channel.
        let hwc: Vec<u8> = (0..4u8).flat_map(|i| [i, 100 + i, 200 + i]).collect();
        let img = prepare_image("img", &arr_u8(vec![2, 2, 3], hwc.clone()), true).unwrap();
        let red: Vec<u8> = img.data.chunks(3).map(|p| p[0]).collect();
        assert_eq!(red, vec![3, 2, 1, 0]);
        assert_eq!(&img.data[..3], &[3, 103, 203]);
        let mut chw = vec![0u8; 12];
        for i in 0..4 {
            for c in 0..3 {
                chw[c * 4 + i] = hwc[i * 3 + c];
            }
        }
        let img = prepare_image("img", &arr_u8(vec![3, 2, 2], chw), false).unwrap();
        assert_eq!(img.data, hwc);
    }

    #[test]
    fn float_images() {
        let a = NdArray::from_f32(vec![1, 1, 3], &[0.0, 0.5, 1.0]);
        assert_eq!(
            prepare_image("img", &a, false).unwrap().data,
            vec![0, 128, 255]
        );
        let a = NdArray::from_f32(vec![1, 1, 3], &[0.0, 128.0, 255.0]);
        let e = prepare_image("img", &a, false).unwrap_err().to_string();
        assert!(e.contains("must be in [0, 1]"), "{e}");
        let a = NdArray::from_f32(vec![1, 1, 3], &[0.0, f32::NAN, 1.0]);
        assert!(prepare_image("img", &a, false)
            .unwrap_err()
            .to_string()
            .contains("not finite"));
    }

    #[test]
    fn bad_image_shapes() {
        let e = prepare_image("cam", &arr_u8(vec![4, 4], vec![0; 16]), false)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("cam: expected an RGB image"), "{e}");
        assert!(prepare_image("cam", &arr_u8(vec![4, 4, 4], vec![0; 64]), false).is_err());
        assert!(prepare_image("cam", &arr_u8(vec![0, 4, 3], vec![]), false).is_err());
    }
}
