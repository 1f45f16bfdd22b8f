//! Video through FFmpeg's libraries (`ffmpeg-next`; the `ffmpeg` cargo feature): every
//! codec FFmpeg decodes, converted to RGB with swscale's bilinear `rgb24` conversion.

use std::path::Path;
use std::sync::Once;

use ffmpeg_next as ff;

use super::{Decoded, FrameError, RgbImage, StreamInfo};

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

/// An opened decoder for a stream, on one thread (the callers decode many short segments,
/// often on several threads of their own, where a decoder's own pool costs more than it
/// gives). AV1 opens libaom's decoder, never FFmpeg's default libdav1d wrapper: this binary
/// also links rav1d, which exports the same `dav1d_*` C symbols with its own ABI, so
/// libdav1d's calls would land in rav1d and crash. (AV1 decoding is bit-exact by
/// specification: libaom's frames are dav1d's.)
fn video_decoder(params: ff::codec::Parameters) -> Result<ff::decoder::Video, FrameError> {
    let no_decoder =
        |e: ff::Error| FrameError::file(format!("the video stream has no decoder ({e})"));
    let mut context = ff::codec::context::Context::from_parameters(params).map_err(no_decoder)?;
    context.set_threading(ff::codec::threading::Config::count(1));
    if context.id() != ff::codec::Id::AV1 {
        return context.decoder().video().map_err(no_decoder);
    }
    let libaom = ff::decoder::find_by_name("libaom-av1").ok_or_else(|| {
        FrameError::file("this FFmpeg has no libaom-av1 decoder (libdav1d cannot run beside rav1d)")
    })?;
    context
        .decoder()
        .open_as(libaom)
        .and_then(|o| o.video())
        .map_err(no_decoder)
}

/// The header facts of the best video stream of `path`.
pub fn stream_info(path: &Path) -> Result<StreamInfo, FrameError> {
    let input = open(path)?;
    let stream = input
        .streams()
        .best(ff::media::Type::Video)
        .ok_or_else(|| FrameError::file("no video stream in the file"))?;
    let decoder = video_decoder(stream.parameters())?;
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

/// Decodes into `out` every frame from the keyframe at or before `first` up to the
/// first frame at or after `out.last` (or the end of the stream).
pub(super) fn decode_into(path: &Path, first: f64, out: &mut Decoded) -> Result<(), FrameError> {
    let mut input = open(path)?;
    let stream = input
        .streams()
        .best(ff::media::Type::Video)
        .ok_or_else(|| FrameError::file("no video stream in the file"))?;
    let index = stream.index();
    let mut sink = Sink {
        time_base: seconds(stream.time_base()),
        scaler: None,
        out,
    };
    let mut decoder = video_decoder(stream.parameters())?;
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
        if sink.drain(&mut decoder)? {
            return Ok(());
        }
    }
    // End of the file (truncated or simply the last frames): flush the decoder.
    let _ = decoder.send_eof();
    sink.drain(&mut decoder)?;
    Ok(())
}

/// Takes the decoder's frames into a [`Decoded`], converted to RGB by swscale.
struct Sink<'a> {
    time_base: f64,
    scaler: Option<ff::software::scaling::Context>,
    out: &'a mut Decoded,
}

impl Sink<'_> {
    /// Receives every frame the decoder has ready; true once a frame at or after
    /// `out.last` came.
    fn drain(&mut self, decoder: &mut ff::decoder::Video) -> Result<bool, FrameError> {
        let mut frame = ff::frame::Video::empty();
        while decoder.receive_frame(&mut frame).is_ok() {
            let Some(pts) = frame.pts().or(frame.timestamp()) else {
                continue;
            };
            let rgb = self.rgb(&frame)?;
            if self.out.push(pts as f64 * self.time_base, rgb) {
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
