//! The OpenVLA-OFT fixture made by the reference code (`tools/fixtures/make_oft_fixture.py`),
//! and the AVA-VLA generator file made for it (`tools/fixtures/make_ava_fixture.py`), shared
//! by the loading and the export tests (each test binary uses a part of this).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use avavla_model::CameraImage;

/// The fixture's checkpoint directory.
pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/oft-tiny")
}

/// One of the fixture's observation frames (`observations/NAME`) as a camera image.
pub fn png(name: &str) -> CameraImage {
    let img = image::open(fixture().join("observations").join(name))
        .unwrap()
        .to_rgb8();
    CameraImage {
        width: img.width() as usize,
        height: img.height() as usize,
        channels: 3,
        pixels: img.into_raw(),
    }
}

/// The fixture copied into a temporary directory (for damaging, or adding to).
pub fn copy_fixture() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(fixture()).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
        }
    }
    tmp
}

/// The AVA fixture's directory: the release's generator file for oft-tiny's model and the
/// reference's outputs.
pub fn ava_fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ava-tiny")
}

pub const AVA_GENERATOR: &str = "vision_attn_weight_generator--100_checkpoint.pt";

/// oft-tiny plus the AVA release's generator file: an AVA-VLA fine-tuning directory.
pub fn ava_checkpoint() -> tempfile::TempDir {
    let tmp = copy_fixture();
    std::fs::copy(
        ava_fixture().join(AVA_GENERATOR),
        tmp.path().join(AVA_GENERATOR),
    )
    .unwrap();
    tmp
}

/// What the AVA fixture's evaluation sets (`reference.json`'s `sink_tokens` and
/// `score_config`), as loading options.
pub fn ava_options() -> avavla_model::hf::HfOptions {
    #[derive(serde::Deserialize)]
    struct Settings {
        sink_tokens: Vec<usize>,
        score_config: (f64, f64, f64),
    }
    let text = std::fs::read_to_string(ava_fixture().join("reference.json")).unwrap();
    let s: Settings = serde_json::from_str(&text).unwrap();
    avavla_model::hf::HfOptions {
        ava: avavla_model::hf::AvaOptions {
            score: s.score_config,
            sink_tokens: Some(s.sink_tokens),
        },
        ..Default::default()
    }
}
