//! AV1 in MP4, decoded in pure Rust: the samples the MP4 index places, through rav1d
//! (`re_rav1d`'s safe `dav1d` API), converted to RGB as swscale does ([`super::yuv`]).

use std::fs::File;

use re_rav1d::dav1d::{Decoder, Error, PixelLayout, PlanarImageComponent, Settings};

use super::mp4::Index;
use super::yuv::{i420_to_rgb24, Planes};
use super::{Decoded, FrameError, RgbImage};

/// Decodes into `out` every frame from the keyframe at or before `first` up to the first
/// frame at or after `out.last` (or the end of the track).
pub(super) fn decode_into(index: &Index, first: f64, out: &mut Decoded) -> Result<(), FrameError> {
    let mut file = File::open(&index.path)
        .map_err(|e| FrameError::file(format!("cannot open the video file ({e})")))?;
    // As PyAV's seek in lerobot: one frame's margin before the first timestamp.
    let start = index.keyframe_at_or_before(first - 1e-3);
    let mut settings = Settings::new();
    // One thread and no frame delay: the callers decode many short segments, often on
    // several threads of their own, where a decoder's own pool costs more than it gives.
    settings.set_n_threads(1);
    settings.set_max_frame_delay(1);
    let mut decoder = Decoder::with_settings(&settings)
        .map_err(|e| FrameError::file(format!("cannot start the AV1 decoder ({e})")))?;
    for (i, sample) in index.samples.iter().enumerate().skip(start) {
        let data = index.read(&mut file, sample)?;
        let mut sent = decoder.send_data(data, None, Some(i as i64), None);
        // `Again`: the decoder holds pictures to hand out before it takes the rest.
        while sent.as_ref().is_err_and(Error::is_again) {
            if take_pictures(&mut decoder, index, out)? {
                return Ok(());
            }
            sent = decoder.send_pending_data();
        }
        sent.map_err(|e| corrupt(sample.time, e))?;
        if take_pictures(&mut decoder, index, out)? {
            return Ok(());
        }
    }
    Ok(())
}

fn corrupt(t: f64, e: Error) -> FrameError {
    FrameError::file(format!("corrupt AV1 data at t = {t:.6} s ({e})"))
}

/// Hands every picture the decoder has ready to `out`; true once they reach `out.last`.
fn take_pictures(
    decoder: &mut Decoder,
    index: &Index,
    out: &mut Decoded,
) -> Result<bool, FrameError> {
    loop {
        let picture = match decoder.get_picture() {
            Ok(p) => p,
            Err(e) if e.is_again() => return Ok(false),
            Err(e) => return Err(corrupt(out.times.last().copied().unwrap_or(0.0), e)),
        };
        // The timestamp given with the sample: its position in the index.
        let sample = picture
            .timestamp()
            .and_then(|i| usize::try_from(i).ok())
            .and_then(|i| index.samples.get(i))
            .ok_or_else(|| FrameError::file("the AV1 decoder returned an unknown frame"))?;
        if out.push(sample.time, rgb(&picture, sample.time)?) {
            return Ok(true);
        }
    }
}

/// The RGB image of a decoded 8-bit 4:2:0 picture.
fn rgb(picture: &re_rav1d::dav1d::Picture, t: f64) -> Result<RgbImage, FrameError> {
    let (layout, bits) = (picture.pixel_layout(), picture.bit_depth());
    if layout != PixelLayout::I420 || bits != 8 {
        return Err(FrameError::file(format!(
            "the AV1 frame at t = {t:.6} s is {layout:?} at {bits} bits; avavla converts \
             8-bit 4:2:0 (lerobot's yuv420p)"
        )));
    }
    let (width, height) = (picture.width() as usize, picture.height() as usize);
    let (y, u, v) = (
        picture.plane(PlanarImageComponent::Y),
        picture.plane(PlanarImageComponent::U),
        picture.plane(PlanarImageComponent::V),
    );
    let planes = Planes {
        y: &y,
        y_stride: picture.stride(PlanarImageComponent::Y) as usize,
        u: &u,
        v: &v,
        uv_stride: picture.stride(PlanarImageComponent::U) as usize,
    };
    Ok(RgbImage {
        height,
        width,
        data: i420_to_rgb24(&planes, width, height),
    })
}
