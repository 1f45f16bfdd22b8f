//! `RgbImage::resized`, the one resize of training and serving.

use avavla_data::RgbImage;

fn image(width: usize, height: usize, pixel: impl Fn(usize, usize) -> [u8; 3]) -> RgbImage {
    let mut data = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            data.extend(pixel(x, y));
        }
    }
    RgbImage {
        height,
        width,
        data,
    }
}

#[test]
fn resizing_keeps_constant_regions_and_the_layout() {
    let flat = image(64, 48, |_, _| [10, 20, 30]).resized(32).unwrap();
    assert_eq!(
        (flat.width, flat.height, flat.data.len()),
        (32, 32, 32 * 32 * 3)
    );
    assert!(flat.data.chunks(3).all(|p| p == [10, 20, 30]));

    // Left half black, right half white: far from the edge each side keeps its value,
    // and rows stay rows (no transposition).
    let split = image(64, 64, |x, _| if x < 32 { [0; 3] } else { [255; 3] })
        .resized(16)
        .unwrap();
    let at = |x: usize, y: usize| split.data[(y * 16 + x) * 3];
    for y in 0..16 {
        assert_eq!((at(2, y), at(13, y)), (0, 255));
    }
    // Same size: the image itself.
    let same = image(8, 8, |x, y| [x as u8, y as u8, 0]);
    assert_eq!(same.clone().resized(8).unwrap(), same);
}

#[test]
fn a_buffer_of_the_wrong_size_is_refused() {
    let mut bad = image(8, 8, |_, _| [0; 3]);
    bad.data.pop();
    assert!(bad.clone().resized(4).is_none());
    assert!(bad.resized(8).is_none());
}
