//! The OpenVLA-OFT fixture made by the reference code (`tools/fixtures/make_oft_fixture.py`),
//! shared by the loading and the export tests.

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
