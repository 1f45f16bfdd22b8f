//! What `avavla data info` and `avavla data check` report: a dataset's contents from its
//! metadata alone ([`contents`]), and every problem a full read of it finds ([`check`]).
//!
//! The reader ([`Dataset::open_with`]) refuses a dataset at its first structural problem
//! (a missing file, a wrong column type, frame indices with a gap), naming it. `check`
//! adds what a read does not look at, and names every instance, one line per episode and
//! kind: timestamps that are not `frame_index / fps` within LeRobot's `tolerance_s`,
//! non-finite states and actions, images that do not decode or have another size than
//! `info.json` says, and totals in `info.json` that disagree with the episode table.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::Result;
use crate::lerobot::reader::{
    read_episode_metas, read_tasks, CameraFrames, Dataset, EpisodeData, ReadOptions,
};
use crate::lerobot::{FeatureMap, Info, INFO_PATH, TOLERANCE_S};

/// Tasks listed by [`Contents`]'s display before it only counts the rest.
const TASKS_SHOWN: usize = 10;

/// A dataset's metadata: `meta/info.json`, the task table and the episode lengths.
pub struct Contents {
    pub root: PathBuf,
    pub info: Info,
    pub tasks: Vec<String>,
    /// Frames per episode, in `episode_index` order.
    pub episode_lengths: Vec<u64>,
}

/// Reads the metadata of the dataset at `root` (no data file is opened).
pub fn contents(root: &Path) -> Result<Contents> {
    let info = Info::load(&root.join(INFO_PATH))?;
    let tasks = read_tasks(root, &info)?;
    let episode_lengths = read_episode_metas(root, &info, &[])?
        .iter()
        .map(|m| m.length.max(0) as u64)
        .collect();
    Ok(Contents {
        root: root.to_path_buf(),
        info,
        tasks,
        episode_lengths,
    })
}

impl fmt::Display for Contents {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let info = &self.info;
        let lengths = &self.episode_lengths;
        let frames: u64 = lengths.iter().sum();
        writeln!(f, "dataset   {}", self.root.display())?;
        writeln!(
            f,
            "format    LeRobot {}, robot {}, {} fps",
            info.codebase_version,
            info.robot_type.as_deref().unwrap_or("(not given)"),
            info.fps
        )?;
        write!(f, "episodes  {}", lengths.len())?;
        if let (Some(min), Some(max)) = (lengths.iter().min(), lengths.iter().max()) {
            let mean = frames as f64 / lengths.len() as f64;
            write!(f, ", {min} to {max} frames each (mean {mean:.1})")?;
        }
        writeln!(f)?;
        writeln!(
            f,
            "frames    {frames} ({:.1} s at {} fps)",
            frames as f64 / info.fps.max(f64::MIN_POSITIVE),
            info.fps
        )?;
        writeln!(f, "tasks     {}", self.tasks.len())?;
        for t in self.tasks.iter().take(TASKS_SHOWN) {
            writeln!(f, "          {t:?}")?;
        }
        if self.tasks.len() > TASKS_SHOWN {
            writeln!(
                f,
                "          ... and {} more",
                self.tasks.len() - TASKS_SHOWN
            )?;
        }
        writeln!(f, "features")?;
        let width = info.features.keys().map(String::len).max().unwrap_or(0);
        for (name, feature) in &info.features {
            write!(
                f,
                "  {name:<width$}  {:<8} {:?}",
                feature.dtype, feature.shape
            )?;
            if let Some(codec) = video_codec(feature) {
                write!(f, "  {codec}")?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

/// "codec av1, yuv420p" from a video feature's `info` (LeRobot's `video.codec`,
/// `video.pix_fmt`), if it has one.
fn video_codec(feature: &crate::lerobot::Feature) -> Option<String> {
    let info = feature.extra.get("info")?.as_object()?;
    let field = |k: &str| info.get(k).and_then(|v| v.as_str()).map(str::to_string);
    let codec = field("video.codec")?;
    Some(match field("video.pix_fmt") {
        Some(pix) => format!("codec {codec}, {pix}"),
        None => format!("codec {codec}"),
    })
}

/// Every problem found in the dataset at `root` read with the features of `map`, one line
/// each (empty: none found). A problem that keeps the dataset from being read at all ends
/// the list.
pub fn check(root: &Path, map: &FeatureMap) -> Vec<String> {
    let contents = match contents(root) {
        Ok(c) => c,
        Err(e) => return vec![e.to_string()],
    };
    let mut problems = totals_problems(&contents);
    let options = ReadOptions {
        totals: false,
        ..ReadOptions::default()
    };
    match Dataset::open_with(root, map, &options) {
        Ok(dataset) => {
            for episode in &dataset.episodes {
                problems.extend(episode_problems(episode, dataset.info.fps));
            }
        }
        Err(e) => problems.push(e.to_string()),
    }
    problems
}

/// `info.json`'s totals against the episode and task tables.
fn totals_problems(c: &Contents) -> Vec<String> {
    let path = c.root.join(INFO_PATH);
    let frames: u64 = c.episode_lengths.iter().sum();
    let mut problems = Vec::new();
    let mut compare = |key: &str, said: u64, found: u64, what: &str| {
        if said != found {
            problems.push(format!(
                "{}: \"{key}\" is {said}, but {what} hold {found}",
                path.display()
            ));
        }
    };
    compare(
        "total_episodes",
        c.info.total_episodes,
        c.episode_lengths.len() as u64,
        "the rows of meta/episodes",
    );
    compare(
        "total_frames",
        c.info.total_frames,
        frames,
        "the episode lengths in meta/episodes",
    );
    compare(
        "total_tasks",
        c.info.total_tasks,
        c.tasks.len() as u64,
        "the rows of meta/tasks.parquet",
    );
    problems
}

/// One line per kind of problem in `episode`: the first frame that has it and how many do.
fn episode_problems(episode: &EpisodeData, fps: f64) -> Vec<String> {
    let at = format!(
        "{}: episode {}",
        episode.data_file().display(),
        episode.index
    );
    let mut problems = Vec::new();
    let mut report = |frames: Vec<usize>, describe: &dyn Fn(usize) -> String| {
        if let Some(&first) = frames.first() {
            problems.push(format!(
                "{at}: {} ({} of {} frames)",
                describe(first),
                frames.len(),
                episode.len()
            ));
        }
    };
    let expected = |k: usize| k as f64 / fps;
    let late: Vec<usize> = (0..episode.len())
        .filter(|&k| (episode.timestamps[k] as f64 - expected(k)).abs() > TOLERANCE_S)
        .collect();
    report(late, &|k| {
        format!(
            "frame {k}: timestamp {} s, expected {:.6} s (frame_index / fps, tolerance {} s)",
            episode.timestamps[k],
            expected(k),
            TOLERANCE_S
        )
    });
    report(non_finite(&episode.states, episode.state_dim), &|k| {
        format!("frame {k}: non-finite state {:?}", episode.state(k))
    });
    report(non_finite(&episode.actions, episode.action_dim), &|k| {
        format!("frame {k}: non-finite action {:?}", episode.action(k))
    });
    for (camera, frames) in episode.cameras.iter().enumerate() {
        if matches!(frames, CameraFrames::Video(_)) {
            // One pass over the episode's part of the file; it stops at the first frame
            // that does not decode or is not where its timestamp says.
            let all: Vec<usize> = (0..episode.len()).collect();
            if let Err(e) = episode.camera_images(camera, &all) {
                problems.push(format!("{e} (decoding this camera stopped there)"));
            }
            continue;
        }
        let broken: Vec<(usize, String)> = (0..episode.len())
            .filter_map(|k| episode.image(camera, k).err().map(|e| (k, e.to_string())))
            .collect();
        if let Some((_, first)) = broken.first() {
            problems.push(format!(
                "{first} ({} of {} frames of this camera)",
                broken.len(),
                episode.len()
            ));
        }
    }
    problems
}

/// The frames (rows of `dim` values) holding a NaN or an infinity.
fn non_finite(values: &[f32], dim: usize) -> Vec<usize> {
    values
        .chunks(dim.max(1))
        .enumerate()
        .filter(|(_, row)| row.iter().any(|v| !v.is_finite()))
        .map(|(k, _)| k)
        .collect()
}
