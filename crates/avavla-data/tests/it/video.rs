//! Video camera features, read from datasets written by the real lerobot
//! (tests/fixtures/make_lerobot_video_fixtures.py): the decoded frames against the frames
//! lerobot's own loader returned for the same dataset (saved by the script in
//! `reference.safetensors`), states and actions exactly; and the errors of broken video
//! files. AV1 decodes in every build; H.264 and HEVC need the `ffmpeg` feature, and are
//! refused by name without it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{AsArray, Float64Array};
use arrow::datatypes::Float64Type;
use avavla_data::lerobot::inspect::check;
use avavla_data::{CameraFrames, Dataset, FeatureMap};
use safetensors::SafeTensors;

use crate::errors::{assert_has, assert_open_fails, edit_info, rewrite_column};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A tensor of the fixture's `reference.safetensors`: its shape and raw bytes.
fn reference(name: &str, key: &str) -> (Vec<usize>, Vec<u8>) {
    let bytes = std::fs::read(fixture(name).join("reference.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(key).unwrap();
    (t.shape().to_vec(), t.data().to_vec())
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// Largest per-pixel difference between our frames of every episode and camera and
/// lerobot's (one pass per episode through `images_of`), after checking states and
/// actions bit for bit.
fn max_difference(name: &str) -> u8 {
    let ds = Dataset::open(fixture(name), &FeatureMap::default()).unwrap();
    assert_eq!(ds.episodes.len(), 3);
    assert_eq!(ds.image_shapes, vec![(48, 64); 2]);
    let (_, state) = reference(name, "state");
    let (_, action) = reference(name, "action");
    let ours_state: Vec<f32> = ds.episodes.iter().flat_map(|e| e.states.clone()).collect();
    let ours_action: Vec<f32> = ds.episodes.iter().flat_map(|e| e.actions.clone()).collect();
    assert_eq!(ours_state, floats(&state), "{name}: states");
    assert_eq!(ours_action, floats(&action), "{name}: actions");
    let mut worst = 0u8;
    for (c, cam) in ds.feature_map.cameras.iter().enumerate() {
        let (shape, want) = reference(name, cam);
        assert_eq!(shape, vec![ds.num_frames(), 48, 64, 3]);
        let frame_bytes = 48 * 64 * 3;
        let mut global = 0;
        for ep in &ds.episodes {
            let all: Vec<usize> = (0..ep.len()).collect();
            for imgs in ep.images_of(&all).unwrap() {
                let want = &want[global * frame_bytes..(global + 1) * frame_bytes];
                let d = imgs[c].data.iter().zip(want).map(|(a, b)| a.abs_diff(*b));
                worst = worst.max(d.max().unwrap());
                global += 1;
            }
        }
    }
    worst
}

/// Purpose: AV1 videos (lerobot's default encoder, libsvtav1) packed three episodes to a
/// file decode to lerobot's frames in every build. Tolerance 0: AV1 decoding is bit-exact
/// by specification (rav1d here, dav1d or libaom in lerobot's FFmpeg) and the YUV -> RGB
/// conversion is swscale's arithmetic, so any difference is a wrong frame or a wrong
/// conversion, not rounding.
#[test]
fn av1_frames_match_lerobots_loader() {
    assert_eq!(max_difference("lerobot_v30_av1"), 0);
    let problems = check(&fixture("lerobot_v30_av1"), &FeatureMap::default());
    assert!(problems.is_empty(), "{problems:?}");
}

/// Purpose: with the `ffmpeg` feature, H.264 and HEVC decode to lerobot's frames exactly
/// (FFmpeg's decoders and swscale on both sides).
#[cfg(feature = "ffmpeg")]
#[test]
fn h264_and_hevc_frames_match_lerobots_loader() {
    for name in ["lerobot_v30_h264", "lerobot_v30_hevc"] {
        assert_eq!(max_difference(name), 0, "{name}");
        let problems = check(&fixture(name), &FeatureMap::default());
        assert!(problems.is_empty(), "{name}: {problems:?}");
    }
}

/// Purpose: without the `ffmpeg` feature, a dataset in another codec is refused when it
/// opens (before any training), naming the file, the codec, the feature and the apt line.
#[cfg(not(feature = "ffmpeg"))]
#[test]
fn other_codecs_are_refused_by_name_without_ffmpeg() {
    for (name, codec) in [("lerobot_v30_h264", "h264"), ("lerobot_v30_hevc", "hevc")] {
        assert_open_fails(
            &fixture(name),
            &[
                "file-000.mp4",
                &format!("the video is {codec}"),
                "--features ffmpeg",
                "apt-get update && apt-get install",
            ],
        );
    }
}

/// Purpose: with the `ffmpeg` feature, the native AV1 path and FFmpeg's give the same
/// frames for every episode's frames of both AV1 fixtures, and the same header facts.
#[cfg(feature = "ffmpeg")]
#[test]
fn native_av1_equals_ffmpeg() {
    use avavla_data::lerobot::video;
    for name in ["lerobot_v30_av1", "lerobot_v21_av1"] {
        let ds = Dataset::open(fixture(name), &FeatureMap::default()).unwrap();
        for ep in &ds.episodes {
            for cam in &ep.cameras {
                let CameraFrames::Video(seg) = cam else {
                    panic!("a video camera")
                };
                let times: Vec<f64> = ep
                    .timestamps
                    .iter()
                    .map(|&t| seg.from_timestamp + f64::from(t))
                    .collect();
                let native = video::decode_frames(&seg.path, &times, 1e-4).unwrap();
                let ffmpeg = video::decode_frames_through_ffmpeg(&seg.path, &times, 1e-4).unwrap();
                assert!(native == ffmpeg, "{name} episode {}", ep.index);
            }
        }
    }
}

/// Purpose: a LeRobot v2.1 dataset (written by lerobot 0.3.3: JSON-lines metadata, one
/// data file and one AV1 video per episode and camera) reads to lerobot's frames, states
/// and actions, and `check` finds nothing wrong in it.
#[test]
fn v21_dataset_matches_lerobots_loader() {
    assert_eq!(max_difference("lerobot_v21_av1"), 0);
    let ds = Dataset::open(fixture("lerobot_v21_av1"), &FeatureMap::default()).unwrap();
    assert_eq!(ds.info.codebase_version, "v2.1");
    assert_eq!(ds.tasks, ["put the bowl on the plate", "open the drawer"]);
    let tasks: Vec<&str> = ds.episodes.iter().map(|e| e.task.as_str()).collect();
    assert_eq!(tasks, [&ds.tasks[0], &ds.tasks[1], &ds.tasks[0]]);
    let CameraFrames::Video(seg) = &ds.episodes[1].cameras[0] else {
        panic!("a video camera")
    };
    assert!(seg
        .path
        .ends_with("videos/chunk-000/observation.images.image/episode_000001.mp4"));
    let problems = check(&fixture("lerobot_v21_av1"), &FeatureMap::default());
    assert!(problems.is_empty(), "{problems:?}");
}

/// Purpose: the same dataset written with `use_videos=False` (PNG in parquet) reads to
/// the exact frames, so the video and image paths agree on layout and order.
#[test]
fn image_dataset_written_by_lerobot_matches_its_loader() {
    assert_eq!(max_difference("lerobot_v30_png"), 0);
}

/// Purpose: a single frame seeks into the middle of a packed file (episode 2 starts at
/// t = 1.2 s in it) and gives the frame a whole-episode pass gives.
#[test]
fn single_frame_seek_equals_sequential_decode() {
    let ds = Dataset::open(fixture("lerobot_v30_av1"), &FeatureMap::default()).unwrap();
    let ep = &ds.episodes[2];
    let CameraFrames::Video(seg) = &ep.cameras[1] else {
        panic!("a video camera")
    };
    assert!((seg.from_timestamp - 1.2).abs() < 1e-9);
    let all: Vec<usize> = (0..ep.len()).collect();
    let pass = ep.camera_images(1, &all).unwrap();
    for k in [0, 3, 6] {
        assert_eq!(ep.image(1, k).unwrap(), pass[k], "frame {k}");
    }
}

/// A copy of fixture `name` in a temporary directory, to break.
fn copy_of(name: &str) -> tempfile::TempDir {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let path = entry.unwrap().path();
            let dest = to.join(path.file_name().unwrap());
            if path.is_dir() {
                copy(&path, &dest);
            } else {
                std::fs::copy(&path, &dest).unwrap();
            }
        }
    }
    let dir = tempfile::tempdir().unwrap();
    copy(&fixture(name), dir.path());
    dir
}

const WRIST_VIDEO: &str = "videos/observation.images.wrist_image/chunk-000/file-000.mp4";
const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";

/// Purpose: a missing video file is refused at open time, naming the file, the camera and
/// the episode.
#[test]
fn missing_video_file() {
    let dir = copy_of("lerobot_v30_av1");
    std::fs::remove_file(dir.path().join(WRIST_VIDEO)).unwrap();
    assert_open_fails(
        dir.path(),
        &[
            WRIST_VIDEO,
            "observation.images.wrist_image",
            "episode 0",
            "missing video file",
        ],
    );
}

/// Purpose: an MP4 cut short (the header is whole: lerobot writes the index first) opens,
/// and the first frame past the cut fails to decode with its file, episode and frame named.
#[test]
fn truncated_video_file() {
    let dir = copy_of("lerobot_v30_av1");
    let path = dir.path().join(WRIST_VIDEO);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() * 9 / 10]).unwrap();
    let ds = Dataset::open(dir.path(), &FeatureMap::default()).unwrap();
    let ep = &ds.episodes[2];
    let all: Vec<usize> = (0..ep.len()).collect();
    let msg = ep.images_of(&all).unwrap_err().to_string();
    assert_has(&msg, &[WRIST_VIDEO, "episode 2 frame"]);
    // The frames before the cut still decode, so the frame named is not the first.
    assert!(!msg.contains("episode 2 frame 0:"), "{msg}");
}

/// Purpose: an episode whose frames would lie past the end of its video file (a wrong
/// `from_timestamp`) is refused at open time, naming the episode and its last frame.
#[test]
fn timestamps_outside_the_file() {
    let dir = copy_of("lerobot_v30_av1");
    for col in ["from_timestamp", "to_timestamp"] {
        let name = format!("videos/observation.images.image/{col}");
        rewrite_column(&dir.path().join(EPISODES), &name, |a| {
            let old = a.as_primitive::<Float64Type>();
            let new: Float64Array = old.iter().map(|v| v.map(|t| t + 5.0)).collect();
            Arc::new(new)
        });
    }
    assert_open_fails(
        dir.path(),
        &[
            "videos/observation.images.image/chunk-000/file-000.mp4",
            "episode 0 frame 6",
            "past the end of the video",
        ],
    );
}

/// Purpose: `info.json`'s fps disagreeing with the video's frame rate is refused, with
/// both rates.
#[test]
fn mismatched_fps() {
    let dir = copy_of("lerobot_v30_av1");
    edit_info(dir.path(), |v| v["fps"] = 15.into());
    assert_open_fails(
        dir.path(),
        &[
            "file-000.mp4",
            "runs at 10.000 fps",
            "meta/info.json says 15 fps",
        ],
    );
}
