//! The index of an MP4 file's video track (codec, size, and each sample's place, time and
//! keyframe flag), read with Rerun's demuxer `re_mp4`, and the samples' bytes.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::SystemTime;

use re_mp4::{Mp4, StsdBoxContent, TrackKind};

use super::{FrameError, StreamInfo};

/// One coded frame of the video track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Sample {
    /// Presentation time in the file, seconds.
    pub time: f64,
    pub offset: u64,
    pub size: u64,
    /// A keyframe: decoding can start here.
    pub sync: bool,
}

/// The video track of one MP4 file.
#[derive(Debug, Clone)]
pub(super) struct Index {
    pub path: PathBuf,
    /// FFmpeg's name of the codec (`av1`, `h264`, `hevc`, ...), or the sample entry's
    /// four-character code where FFmpeg's name is not known here.
    pub codec: String,
    pub height: usize,
    pub width: usize,
    pub duration_s: f64,
    /// Frames per second over the whole track (FFmpeg's `avg_frame_rate` of an MP4 stream:
    /// the sample count over the summed sample durations).
    pub fps: f64,
    /// In decoding order.
    pub samples: Vec<Sample>,
    /// Bytes the file holds: the samples that end past it were cut off.
    pub file_len: u64,
}

/// Indexes read so far, with the length and modification time of the file they were read
/// from: a v3.0 file packs many episodes, and training decodes one short window of it at a
/// time, so its sample tables (tens of thousands of entries) are read once, not per window.
type Cache = HashMap<PathBuf, (u64, SystemTime, Arc<Index>)>;

/// Files whose index the cache keeps; past that it starts afresh.
const CACHED_FILES: usize = 512;

impl Index {
    /// The index of `path`, from the cache when the file has not changed since it was read.
    pub fn cached(path: &Path) -> Result<Arc<Index>, FrameError> {
        static CACHE: OnceLock<Mutex<Cache>> = OnceLock::new();
        let cache = CACHE.get_or_init(Default::default);
        let stamp = std::fs::metadata(path)
            .ok()
            .and_then(|m| Some((m.len(), m.modified().ok()?)));
        if let Some((len, modified)) = stamp {
            let cache = cache.lock().expect("video index cache");
            if let Some((l, m, index)) = cache.get(path) {
                if (*l, *m) == (len, modified) {
                    return Ok(index.clone());
                }
            }
        }
        let index = Arc::new(Index::open(path)?);
        if let Some((len, modified)) = stamp {
            let mut cache = cache.lock().expect("video index cache");
            if cache.len() >= CACHED_FILES {
                cache.clear();
            }
            cache.insert(path.to_path_buf(), (len, modified, index.clone()));
        }
        Ok(index)
    }

    /// Reads the index of `path`'s first video track.
    fn open(path: &Path) -> Result<Self, FrameError> {
        if !path.is_file() {
            return Err(FrameError::file("missing video file"));
        }
        let not_mp4 = |e: String| FrameError::file(format!("not a readable MP4 file ({e})"));
        let mut file = File::open(path).map_err(|e| not_mp4(e.to_string()))?;
        let file_len = file.metadata().map_err(|e| not_mp4(e.to_string()))?.len();
        let boxes_len = whole_boxes_len(&mut file, file_len).map_err(|e| not_mp4(e.to_string()))?;
        file.seek(SeekFrom::Start(0))
            .map_err(|e| not_mp4(e.to_string()))?;
        // re_mp4 indexes a malformed table (a chunk offset past the table's end, ...) without
        // checking it first; its panic is this file's error, not the caller's.
        let mp4 = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            Mp4::read(BufReader::new(file), boxes_len)
        }))
        .map_err(|_| not_mp4("its sample tables are inconsistent".into()))?
        .map_err(|e| not_mp4(e.to_string()))?;
        let track = mp4
            .tracks()
            .values()
            .find(|t| t.kind == Some(TrackKind::Video))
            .ok_or_else(|| FrameError::file("no video stream in the file"))?;
        let timescale = track.timescale.max(1) as f64;
        let samples: Vec<Sample> = track
            .samples
            .iter()
            .map(|s| Sample {
                time: s.composition_timestamp as f64 / timescale,
                offset: s.offset,
                size: s.size,
                sync: s.is_sync,
            })
            .collect();
        let ticks: u64 = track.samples.iter().map(|s| s.duration).sum();
        Ok(Index {
            path: path.to_path_buf(),
            codec: codec_name(&track.trak(&mp4).mdia.minf.stbl.stsd.contents),
            height: usize::from(track.height),
            width: usize::from(track.width),
            duration_s: track.duration as f64 / timescale,
            fps: if ticks > 0 {
                samples.len() as f64 * timescale / ticks as f64
            } else {
                0.0
            },
            samples,
            file_len,
        })
    }

    pub fn info(&self) -> StreamInfo {
        StreamInfo {
            codec: self.codec.clone(),
            height: self.height,
            width: self.width,
            fps: self.fps,
            duration_s: self.duration_s,
        }
    }

    /// The time of the last frame whose data lies within the file.
    pub fn last_frame_time(&self) -> Result<f64, FrameError> {
        self.samples
            .iter()
            .filter(|s| s.offset + s.size <= self.file_len)
            .map(|s| s.time)
            .max_by(f64::total_cmp)
            .ok_or_else(|| FrameError::file("no video frame in the file"))
    }

    /// The position of the last keyframe at or before time `t` (the first sample when none
    /// is).
    pub fn keyframe_at_or_before(&self, t: f64) -> usize {
        self.samples
            .iter()
            .rposition(|s| s.sync && s.time <= t)
            .unwrap_or(0)
    }

    /// The bytes of `sample`, read from `file` (this index's file).
    pub fn read(&self, file: &mut File, sample: &Sample) -> Result<Vec<u8>, FrameError> {
        if sample.offset + sample.size > self.file_len {
            return Err(FrameError::file(format!(
                "the file is cut short: the frame at t = {:.6} s lies past its end ({} bytes)",
                sample.time, self.file_len
            )));
        }
        let mut bytes = vec![0; sample.size as usize];
        file.seek(SeekFrom::Start(sample.offset))
            .and_then(|_| file.read_exact(&mut bytes))
            .map_err(|e| {
                FrameError::file(format!(
                    "cannot read the frame at t = {:.6} s ({e})",
                    sample.time
                ))
            })?;
        Ok(bytes)
    }
}

/// FFmpeg's codec name for an MP4 sample entry; AV1 other than 8-bit 4:2:0 (lerobot's
/// `yuv420p`, what the native decoder converts) carries its format, e.g. `av1 (10-bit 4:2:0)`.
fn codec_name(entry: &StsdBoxContent) -> String {
    match entry {
        StsdBoxContent::Av01(b) => {
            let c = &b.av1c;
            let sampling = match (c.monochrome, c.chroma_subsampling_x, c.chroma_subsampling_y) {
                (true, _, _) => "4:0:0",
                (false, 1, 1) => "4:2:0",
                (false, 1, 0) => "4:2:2",
                _ => "4:4:4",
            };
            match (c.bit_depth, sampling) {
                (8, "4:2:0") => "av1".into(),
                (bits, sampling) => format!("av1 ({bits}-bit {sampling})"),
            }
        }
        StsdBoxContent::Avc1(_) => "h264".into(),
        StsdBoxContent::Hvc1(_) | StsdBoxContent::Hev1(_) => "hevc".into(),
        StsdBoxContent::Vp08(_) => "vp8".into(),
        StsdBoxContent::Vp09(_) => "vp9".into(),
        StsdBoxContent::Mp4a(_) => "aac".into(),
        StsdBoxContent::Tx3g(_) => "mov_text".into(),
        StsdBoxContent::Unknown(fourcc) => fourcc.to_string(),
    }
}

/// The length of the file's leading run of whole top-level boxes. A file cut short ends in a
/// box (the media data) that claims more bytes than are left; re_mp4 refuses such a file,
/// while its index (written first by lerobot) still places the frames before the cut, which
/// FFmpeg reads. Walking the box headers (size, type, 64-bit size) is all this does: no box
/// is parsed here.
fn whole_boxes_len(file: &mut File, file_len: u64) -> std::io::Result<u64> {
    let mut at = 0u64;
    while at + 8 <= file_len {
        let mut header = [0u8; 16];
        file.seek(SeekFrom::Start(at))?;
        let n = if at + 16 <= file_len { 16 } else { 8 };
        file.read_exact(&mut header[..n])?;
        let size32 = u32::from_be_bytes(header[..4].try_into().expect("4 bytes"));
        let size = match size32 {
            0 => file_len - at,
            1 if n == 16 => u64::from_be_bytes(header[8..16].try_into().expect("8 bytes")),
            _ => u64::from(size32),
        };
        if size < 8 || at + size > file_len {
            break;
        }
        at += size;
    }
    Ok(at)
}
