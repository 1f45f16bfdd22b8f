//! Camera frames stored as video (LeRobot's default: AV1 in MP4; H.264 and HEVC too),
//! decoded natively through FFmpeg's libraries (`ffmpeg-next`), behind the `video` cargo
//! feature because they are system libraries (Debian: `libavformat-dev libavcodec-dev
//! libswscale-dev`, and `libclang-dev` for the bindings).
//!
//! Frame lookup follows LeRobot's `decode_video_frames`: the frames asked for are given as
//! timestamps in the file (a v3.0 episode's `from_timestamp` plus the frame's `timestamp`);
//! the decoder seeks to the keyframe at or before the first, decodes forward until it has
//! passed the last, and each timestamp takes the decoded frame closest to it, which must lie
//! within `tolerance_s` (LeRobot's 1e-4 s), else the lookup fails naming the timestamp and
//! the closest frame. Frames are converted to RGB with swscale's bilinear `rgb24`
//! conversion, which is what both of lerobot's decoders (torchcodec and PyAV) return.

use std::path::PathBuf;

use crate::rgb::RgbImage;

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

/// Whether this build decodes video (the `video` cargo feature).
pub const SUPPORTED: bool = cfg!(feature = "video");

/// What to tell a user whose dataset has video features when this build cannot decode them.
pub const FEATURE_OFF: &str = "dtype \"video\" needs avavla built with the `video` cargo feature \
     (FFmpeg's libraries; see the README's set-up)";

#[cfg(feature = "video")]
pub use ffmpeg::{decode_frames, last_frame_time, stream_info};

#[cfg(not(feature = "video"))]
pub fn stream_info(_path: &std::path::Path) -> Result<StreamInfo, FrameError> {
    Err(FrameError::file(FEATURE_OFF))
}

#[cfg(not(feature = "video"))]
pub fn last_frame_time(_path: &std::path::Path) -> Result<f64, FrameError> {
    Err(FrameError::file(FEATURE_OFF))
}

#[cfg(not(feature = "video"))]
pub fn decode_frames(
    _path: &std::path::Path,
    _timestamps: &[f64],
    _tolerance_s: f64,
) -> Result<Vec<RgbImage>, FrameError> {
    Err(FrameError::file(FEATURE_OFF))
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

#[cfg(feature = "video")]
mod ffmpeg {
    use std::path::Path;
    use std::sync::Once;

    use ffmpeg_next as ff;

    use super::{match_timestamps, FrameError, RgbImage, StreamInfo};

    fn init() {
        static INIT: Once = Once::new();
        INIT.call_once(|| {
            // Only registers codecs; it cannot fail on the versions the bindings accept.
            let _ = ff::init();
            ff::util::log::set_level(ff::util::log::Level::Fatal);
        });
    }

    fn open(path: &Path) -> Result<ff::format::context::Input, FrameError> {
        init();
        if !path.is_file() {
            return Err(FrameError::file("missing video file"));
        }
        ff::format::input(path)
            .map_err(|e| FrameError::file(format!("not a readable video container ({e})")))
    }

    fn seconds(r: ff::Rational) -> f64 {
        if r.denominator() == 0 {
            0.0
        } else {
            f64::from(r.numerator()) / f64::from(r.denominator())
        }
    }

    /// The header facts of the best video stream of `path`.
    pub fn stream_info(path: &Path) -> Result<StreamInfo, FrameError> {
        let input = open(path)?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| FrameError::file("no video stream in the file"))?;
        let params = stream.parameters();
        let decoder = ff::codec::context::Context::from_parameters(params)
            .and_then(|c| c.decoder().video())
            .map_err(|e| FrameError::file(format!("the video stream has no decoder ({e})")))?;
        let duration = if stream.duration() > 0 {
            stream.duration() as f64 * seconds(stream.time_base())
        } else {
            input.duration().max(0) as f64 / f64::from(ff::ffi::AV_TIME_BASE)
        };
        Ok(StreamInfo {
            codec: decoder.id().name().to_string(),
            height: decoder.height() as usize,
            width: decoder.width() as usize,
            fps: seconds(stream.avg_frame_rate()),
            duration_s: duration,
        })
    }

    /// The time of the last video frame the file holds, from its packets (read, not
    /// decoded: a file cut short has lost its last packets, whatever its header says).
    pub fn last_frame_time(path: &Path) -> Result<f64, FrameError> {
        let mut input = open(path)?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| FrameError::file("no video stream in the file"))?;
        let (index, time_base) = (stream.index(), seconds(stream.time_base()));
        let last = input
            .packets()
            .filter(|(s, _)| s.index() == index)
            .filter_map(|(_, p)| p.pts())
            .max()
            .ok_or_else(|| FrameError::file("no video frame in the file"))?;
        Ok(last as f64 * time_base)
    }

    /// Decodes the frames of `path` closest to each of `timestamps` (seconds in the file,
    /// any order), each within `tolerance_s`, as RGB.
    pub fn decode_frames(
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
        let (loaded_ts, frames) = (out.times, out.frames);
        let picks = match_timestamps(timestamps, &loaded_ts, tolerance_s)?;
        Ok(picks.into_iter().map(|i| frames[i].clone()).collect())
    }

    /// Decodes into `out` every frame from the keyframe at or before `first` up to the
    /// first frame at or after `out.last` (or the end of the stream).
    fn decode_into(path: &Path, first: f64, out: &mut Decoded) -> Result<(), FrameError> {
        let mut input = open(path)?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| FrameError::file("no video stream in the file"))?;
        let index = stream.index();
        out.time_base = seconds(stream.time_base());
        // One thread per decoder: the callers decode many short segments, often on several
        // threads of their own, where the decoder's own thread pool costs more than it gives.
        let mut decoder = ff::codec::context::Context::from_parameters(stream.parameters())
            .and_then(|mut c| {
                c.set_threading(ff::codec::threading::Config::count(1));
                c.decoder().video()
            })
            .map_err(|e| FrameError::file(format!("the video stream has no decoder ({e})")))?;
        // As PyAV's seek in lerobot: one frame's margin before the first timestamp.
        let target = ((first - 1e-3).max(0.0) * f64::from(ff::ffi::AV_TIME_BASE)) as i64;
        input
            .seek(target, ..target)
            .map_err(|e| FrameError::file(format!("cannot seek to t = {first:.6} s ({e})")))?;
        for (s, packet) in input.packets() {
            if s.index() != index {
                continue;
            }
            decoder
                .send_packet(&packet)
                .map_err(|e| FrameError::file(format!("corrupt video packet ({e})")))?;
            if out.drain(&mut decoder)? {
                return Ok(());
            }
        }
        // End of the file (truncated or simply the last frames): flush the decoder.
        let _ = decoder.send_eof();
        out.drain(&mut decoder)?;
        Ok(())
    }

    /// Frames received from the decoder so far, converted to RGB.
    struct Decoded {
        time_base: f64,
        last: f64,
        scaler: Option<ff::software::scaling::Context>,
        times: Vec<f64>,
        frames: Vec<RgbImage>,
    }

    impl Decoded {
        fn new(last: f64) -> Self {
            Decoded {
                time_base: 0.0,
                last,
                scaler: None,
                times: Vec::new(),
                frames: Vec::new(),
            }
        }

        /// Receives every frame the decoder has ready; true once a frame at or after
        /// `last` came.
        fn drain(&mut self, decoder: &mut ff::decoder::Video) -> Result<bool, FrameError> {
            let mut frame = ff::frame::Video::empty();
            while decoder.receive_frame(&mut frame).is_ok() {
                let Some(pts) = frame.pts().or(frame.timestamp()) else {
                    continue;
                };
                let t = pts as f64 * self.time_base;
                let rgb = self.rgb(&frame)?;
                self.frames.push(rgb);
                self.times.push(t);
                if t >= self.last {
                    return Ok(true);
                }
            }
            Ok(false)
        }

        fn rgb(&mut self, frame: &ff::frame::Video) -> Result<RgbImage, FrameError> {
            let (w, h) = (frame.width(), frame.height());
            if self.scaler.is_none() {
                let scaler = ff::software::scaling::Context::get(
                    frame.format(),
                    w,
                    h,
                    ff::format::Pixel::RGB24,
                    w,
                    h,
                    ff::software::scaling::Flags::BILINEAR,
                )
                .map_err(|e| {
                    FrameError::file(format!(
                        "no rgb24 conversion from {:?} ({e})",
                        frame.format()
                    ))
                })?;
                self.scaler = Some(scaler);
            }
            let mut rgb = ff::frame::Video::empty();
            self.scaler
                .as_mut()
                .expect("set above")
                .run(frame, &mut rgb)
                .map_err(|e| FrameError::file(format!("rgb24 conversion failed ({e})")))?;
            let (w, h, stride) = (w as usize, h as usize, rgb.stride(0));
            let plane = rgb.data(0);
            let mut data = Vec::with_capacity(w * h * 3);
            for y in 0..h {
                data.extend_from_slice(&plane[y * stride..y * stride + w * 3]);
            }
            Ok(RgbImage {
                height: h,
                width: w,
                data,
            })
        }
    }
}
