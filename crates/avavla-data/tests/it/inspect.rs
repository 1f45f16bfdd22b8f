//! `avavla data info` / `data check`: the contents from the metadata, and every problem a
//! full read finds, each named with its file, episode and frame.

use std::path::Path;

use avavla_data::lerobot::inspect::{check, contents};
use avavla_data::{FeatureMap, LeRobotWriter, WriterConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use crate::common::{cameras, random_frames, write_small};

fn edit_info(dir: &Path, edit: impl FnOnce(&mut Value)) {
    let path = dir.join("meta/info.json");
    let mut info: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut info);
    std::fs::write(&path, serde_json::to_string_pretty(&info).unwrap()).unwrap();
}

#[test]
fn a_sound_dataset_is_listed_and_has_no_problems() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), None);
    let c = contents(dir.path()).unwrap();
    assert_eq!(c.episode_lengths, [5, 9, 3]);
    assert_eq!(c.tasks.len(), 2);
    let shown = c.to_string();
    assert!(shown.contains("episodes  3, 3 to 9 frames each"), "{shown}");
    assert!(shown.contains("frames    17 "), "{shown}");
    assert!(
        shown.contains("observation.images.wrist_image  image    [32, 24, 3]"),
        "{shown}"
    );
    assert!(check(dir.path(), &FeatureMap::default()).is_empty());
    // The dataset written by lerobot itself.
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_tiny");
    assert_eq!(
        check(&fixture, &FeatureMap::default()),
        Vec::<String>::new()
    );
}

#[test]
fn check_names_every_problem_with_its_episode_and_frame() {
    let dir = tempfile::tempdir().unwrap();
    let cams = cameras();
    let mut w = LeRobotWriter::create_with(dir.path(), WriterConfig::new(10.0, cams.clone(), 8, 7))
        .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for episode in 0..3 {
        let mut frames = random_frames(&mut rng, &cams, 6, 8, 7);
        match episode {
            1 => {
                frames[4].action[2] = f32::NAN;
                frames[5].action[0] = f32::INFINITY;
            }
            2 => frames[0].state[7] = f32::NEG_INFINITY,
            _ => {}
        }
        w.add_episode("stack the cups", &frames).unwrap();
    }
    w.finish().unwrap();
    edit_info(dir.path(), |info| info["total_frames"] = 20.into());
    let problems = check(dir.path(), &FeatureMap::default());
    assert_eq!(problems.len(), 3, "{problems:#?}");
    assert!(
        problems[0].contains("meta/info.json")
            && problems[0].contains("\"total_frames\" is 20")
            && problems[0].contains("hold 18"),
        "{}",
        problems[0]
    );
    assert!(
        problems[1].contains("episode 1: frame 4: non-finite action")
            && problems[1].contains("(2 of 6 frames)")
            && problems[1].contains("data/chunk-000/file-000.parquet"),
        "{}",
        problems[1]
    );
    assert!(
        problems[2].contains("episode 2: frame 0: non-finite state")
            && problems[2].contains("(1 of 6 frames)"),
        "{}",
        problems[2]
    );
}

#[test]
fn a_dataset_that_cannot_be_read_is_named_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), None);
    edit_info(dir.path(), |info| {
        info["features"]["observation.images.image"]["dtype"] = "video".into();
        info["features"]["observation.images.image"]["info"] =
            serde_json::json!({"video.codec": "av1", "video.pix_fmt": "yuv420p"});
    });
    let shown = contents(dir.path()).unwrap().to_string();
    assert!(
        shown.contains("video    [16, 16, 3]  codec av1, yuv420p"),
        "{shown}"
    );
    let problems = check(dir.path(), &FeatureMap::default());
    assert_eq!(problems.len(), 1, "{problems:#?}");
    assert!(
        problems[0].contains("observation.images.image") && problems[0].contains("video"),
        "{}",
        problems[0]
    );
    std::fs::remove_file(dir.path().join("meta/tasks.parquet")).unwrap();
    let problems = check(dir.path(), &FeatureMap::default());
    assert_eq!(problems.len(), 1, "{problems:#?}");
    assert!(
        problems[0].contains("meta/tasks.parquet"),
        "{}",
        problems[0]
    );
}
