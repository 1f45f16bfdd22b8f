//! Camera frames stored as video (LeRobot's default: AV1 in MP4; H.264 and HEVC too).
//!
//! AV1 decodes in every build, in pure Rust: the MP4 index (sample offsets, sizes, times,
//! keyframes) through Rerun's demuxer `re_mp4`, the bitstream through `re_rav1d` (rav1d, the
//! memory-safe Rust port of dav1d, without its x86 assembly, which would need nasm), and the
//! YUV -> RGB conversion here ([`yuv`]) as swscale computes it, which is what both of
//! lerobot's decoders (torchcodec and PyAV) return. Every other codec goes through FFmpeg's
//! libraries behind the opt-in `ffmpeg` cargo feature; without it such a file is refused at
//! open time, naming the codec and the feature.
//!
//! Frame lookup follows LeRobot's `decode_video_frames`: the frames asked for are given as
//! timestamps in the file (a v3.0 episode's `from_timestamp` plus the frame's `timestamp`);
//! the decoder starts at the keyframe at or before the first, decodes forward until it has
//! passed the last, and each timestamp takes the decoded frame closest to it, which must lie
//! within `tolerance_s` (LeRobot's 1e-4 s), else the lookup fails naming the timestamp and
//! the closest frame.

use std::path::{Path, PathBuf};

use crate::rgb::RgbImage;

mod av1;
#[cfg(feature = "ffmpeg")]
mod ffmpeg;
mod mp4;
pub mod yuv;

/// Where one episode's frames of one camera lie in a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSegment {
    pub path: PathBuf,
    /// Time in the file of the episode's frame 0 (v3.0's `from_timestamp`; 0 for v2.1's
    /// one file per episode).
    pub from_timestamp: f64,
    /// End of the episode in the file (v3.0's `to_timestamp`), where the format gives it.
    pub to_timestamp: Option<f64>,
}

/// What the video stream of a file holds, from its container header.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamInfo {
    /// FFmpeg's codec name (`av1`, `h264`, `hevc`, ...).
    pub codec: String,
    pub height: usize,
    pub width: usize,
    /// Average frame rate, frames per second (0 where the container does not say).
    pub fps: f64,
    /// Duration of the stream in seconds (0 where the container does not say).
    pub duration_s: f64,
}

/// Why frames could not be had from a video file: `query` is the position, in the
/// timestamps asked for, of the one at fault, where one is.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameError {
    pub query: Option<usize>,
    pub message: String,
}

impl FrameError {
    fn file(message: impl Into<String>) -> Self {
        FrameError {
            query: None,
            message: message.into(),
        }
    }
}

/// Whether this build decodes `codec` (a [`StreamInfo::codec`] name; `av1` is 8-bit 4:2:0).
pub fn decodes(codec: &str) -> bool {
    codec == "av1" || cfg!(feature = "ffmpeg")
}

/// What to tell a user whose video is in a codec this build cannot decode.
pub fn codec_needs_ffmpeg(codec: &str) -> String {
    format!(
        "the video is {codec}; this build decodes 8-bit 4:2:0 AV1 (lerobot's default) only: \
         build avavla with `--features ffmpeg` to read it (it links the system's FFmpeg: \
         `apt-get update && apt-get install -y pkg-config clang libclang-dev libavformat-dev \
         libavcodec-dev libavutil-dev libswscale-dev`), or re-encode the dataset as AV1"
    )
}

/// The header facts of the video stream of `path`.
pub fn stream_info(path: &Path) -> Result<StreamInfo, FrameError> {
    match mp4::Index::cached(path) {
        Ok(index) => Ok(index.info()),
        #[cfg(feature = "ffmpeg")]
        Err(_) if path.is_file() => ffmpeg::stream_info(path),
        Err(e) => Err(e),
    }
}

/// The time of the last video frame whose data the file holds (a file cut short has lost
/// its last frames, whatever its header says).
pub fn last_frame_time(path: &Path) -> Result<f64, FrameError> {
    match mp4::Index::cached(path) {
        Ok(index) => index.last_frame_time(),
        #[cfg(feature = "ffmpeg")]
        Err(_) if path.is_file() => ffmpeg::last_frame_time(path),
        Err(e) => Err(e),
    }
}

/// Decodes the frames of `path` closest to each of `timestamps` (seconds in the file,
/// any order), each within `tolerance_s`, as RGB.
pub fn decode_frames(
    path: &Path,
    timestamps: &[f64],
    tolerance_s: f64,
) -> Result<Vec<RgbImage>, FrameError> {
    decode_frames_by(decode_into, path, timestamps, tolerance_s)
}

/// [`decode_frames`] through FFmpeg whatever the codec (AV1 too): the reference the native
/// AV1 path is checked and benchmarked against.
#[cfg(feature = "ffmpeg")]
pub fn decode_frames_through_ffmpeg(
    path: &Path,
    timestamps: &[f64],
    tolerance_s: f64,
) -> Result<Vec<RgbImage>, FrameError> {
    decode_frames_by(ffmpeg::decode_into, path, timestamps, tolerance_s)
}

type DecodeInto = fn(&Path, f64, &mut Decoded) -> Result<(), FrameError>;

fn decode_frames_by(
    decode_into: DecodeInto,
    path: &Path,
    timestamps: &[f64],
    tolerance_s: f64,
) -> Result<Vec<RgbImage>, FrameError> {
    if timestamps.is_empty() {
        return Ok(Vec::new());
    }
    let first = timestamps.iter().copied().fold(f64::INFINITY, f64::min);
    let last = timestamps.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut out = Decoded::new(last);
    if let Err(e) = decode_into(path, first, &mut out) {
        // Name the first frame asked for that the failure kept from decoding.
        let done = out.times.last().copied();
        let query = timestamps
            .iter()
            .position(|&t| done.is_none_or(|d| t > d + tolerance_s));
        return Err(FrameError { query, ..e });
    }
    let picks = match_timestamps(timestamps, &out.times, tolerance_s)?;
    Ok(picks.into_iter().map(|i| out.frames[i].clone()).collect())
}

/// Decodes into `out` every frame from the keyframe at or before `first` up to the first
/// frame at or after `out.last` (or the end of the stream), with the codec's decoder.
fn decode_into(path: &Path, first: f64, out: &mut Decoded) -> Result<(), FrameError> {
    let index = match mp4::Index::cached(path) {
        Ok(index) => index,
        #[cfg(feature = "ffmpeg")]
        Err(_) if path.is_file() => return ffmpeg::decode_into(path, first, out),
        Err(e) => return Err(e),
    };
    match index.codec.as_str() {
        "av1" => av1::decode_into(&index, first, out),
        #[cfg(feature = "ffmpeg")]
        _ => ffmpeg::decode_into(path, first, out),
        #[cfg(not(feature = "ffmpeg"))]
        codec => Err(FrameError::file(codec_needs_ffmpeg(codec))),
    }
}

/// The frames a decoder produced so far, in decoding order, with their times in the file.
struct Decoded {
    /// Decoding stops at the first frame at or after this time.
    last: f64,
    times: Vec<f64>,
    frames: Vec<RgbImage>,
}

impl Decoded {
    fn new(last: f64) -> Self {
        Decoded {
            last,
            times: Vec::new(),
            frames: Vec::new(),
        }
    }

    /// Keeps one frame; true once the frames reach `last`.
    fn push(&mut self, t: f64, frame: RgbImage) -> bool {
        self.times.push(t);
        self.frames.push(frame);
        t >= self.last
    }
}

/// For each query timestamp, the position of the closest of `loaded` (sorted or not), which
/// must be closer than `tolerance_s` (LeRobot's rule: `min_ < tolerance_s`).
pub fn match_timestamps(
    queries: &[f64],
    loaded: &[f64],
    tolerance_s: f64,
) -> Result<Vec<usize>, FrameError> {
    queries
        .iter()
        .enumerate()
        .map(|(q, &ts)| {
            let closest = loaded
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1 - ts).abs().total_cmp(&(b.1 - ts).abs()));
            match closest {
                Some((i, &at)) if (at - ts).abs() < tolerance_s => Ok(i),
                Some((_, &at)) => Err(FrameError {
                    query: Some(q),
                    message: format!(
                        "no video frame within {tolerance_s} s of t = {ts:.6} s in the file \
                         (closest decoded frame at {at:.6} s)"
                    ),
                }),
                None => Err(FrameError {
                    query: Some(q),
                    message: format!("no video frame decodes at or after t = {ts:.6} s"),
                }),
            }
        })
        .collect()
}
