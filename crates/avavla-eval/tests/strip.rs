//! Omega strips: one column per policy step and one row per camera, frames upscaled to
//! at least 160 px, omega blended over them on the blue-white-red scale, text in the
//! label row and column, and the colour scale under the frames.

use std::path::Path;

use avavla_eval::strip::{write_strip, StripFrame};
use avavla_model::PatchGrid;
use avavla_sim::CAMERA_NAMES;
use image::{Rgb, RgbImage};

const SIZE: usize = 32;
const COLUMNS: usize = 5;
const RANGE: (f32, f32) = (0.1, 1.9);
// Layout for 32 px frames: a 110 px camera-name column, then per column a 5 x 32 = 160 px
// frame and a 4 px gap; a 26 px step-label row above the frames, a 4 px gap under each
// row, and the 56 px colour scale under them.
const CELL: u32 = 160;
const X0: u32 = 110;
const Y0: u32 = 26;
const PITCH: u32 = CELL + 4;

/// Solid colour of column `col`, camera `cam`.
fn fill(col: usize, cam: usize) -> [u8; 3] {
    [(40 + 50 * col) as u8, (200 - 60 * cam) as u8, 90]
}

/// Column 0 has no omega, the others omega at the low (odd columns) or high end.
fn frames() -> Vec<StripFrame> {
    (0..COLUMNS)
        .map(|col| StripFrame {
            t: 8 * col,
            images: (0..CAMERA_NAMES.len())
                .map(|cam| fill(col, cam).repeat(SIZE * SIZE))
                .collect(),
            omega: (col > 0).then(|| {
                CAMERA_NAMES
                    .iter()
                    .map(|c| PatchGrid {
                        camera: c.to_string(),
                        rows: 4,
                        cols: 4,
                        values: vec![if col % 2 == 1 { RANGE.0 } else { RANGE.1 }; 16],
                    })
                    .collect()
            }),
        })
        .collect()
}

fn blend(image: [u8; 3], heat: [u8; 3]) -> Rgb<u8> {
    Rgb(std::array::from_fn(|c| {
        (0.6 * image[c] as f32 + 0.4 * heat[c] as f32).round() as u8
    }))
}

fn dark_pixels(img: &RgbImage, (x0, y0): (u32, u32), (x1, y1): (u32, u32)) -> usize {
    (y0..y1)
        .flat_map(|y| (x0..x1).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 100))
        .count()
}

fn read(path: &Path) -> RgbImage {
    image::open(path).unwrap().to_rgb8()
}

#[test]
fn strip_shows_labelled_upscaled_frames_heat_and_scale() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("strip.png");
    write_strip(&path, &frames(), SIZE, &CAMERA_NAMES, Some(RANGE)).unwrap();
    let img = read(&path);
    let rows = CAMERA_NAMES.len() as u32;
    assert_eq!(
        img.dimensions(),
        (X0 + COLUMNS as u32 * PITCH, Y0 + rows * PITCH + 56)
    );
    for col in 0..COLUMNS {
        for cam in 0..CAMERA_NAMES.len() {
            let (x, y) = (X0 + col as u32 * PITCH, Y0 + cam as u32 * PITCH);
            let want = match col {
                0 => Rgb(fill(col, cam)),
                c if c % 2 == 1 => blend(fill(col, cam), [0, 0, 255]),
                _ => blend(fill(col, cam), [255, 0, 0]),
            };
            // The whole cell is the frame (nothing of it is cut or covered) ...
            for (dx, dy) in [(0, 0), (CELL - 1, 0), (0, CELL - 1), (CELL - 1, CELL - 1)] {
                assert_eq!(
                    *img.get_pixel(x + dx, y + dy),
                    want,
                    "column {col} camera {cam}"
                );
            }
            // ... and the gap after it is background.
            assert_eq!(*img.get_pixel(x + CELL, y + CELL / 2), Rgb([255; 3]));
            // Each column's step label above it, each row's camera name left of it.
            assert!(
                dark_pixels(&img, (x, 0), (x + CELL, Y0)) > 10,
                "no label above column {col}"
            );
            if col == 0 {
                assert!(
                    dark_pixels(&img, (0, y), (X0, y + CELL)) > 30,
                    "no label for camera {cam}"
                );
            }
        }
    }
    // "t=0" and "t=16" are different text.
    let label = |col: u32| {
        let x = X0 + col * PITCH;
        image::imageops::crop_imm(&img, x, 0, CELL, Y0).to_image()
    };
    assert_ne!(label(0), label(2));
    // The colour scale: blue at omega's low end, red at its high end, white between,
    // with its values written under it.
    let bar_y = Y0 + rows * PITCH + 6 + 7;
    assert_eq!(*img.get_pixel(X0, bar_y), Rgb([0, 0, 255]));
    assert_eq!(*img.get_pixel(X0 + 255, bar_y), Rgb([255, 0, 0]));
    let mid = img.get_pixel(X0 + 128, bar_y).0;
    assert!(mid.iter().all(|&c| c > 245), "scale middle {mid:?}");
    assert!(dark_pixels(&img, (X0 - 20, bar_y + 8), (X0 + 280, img.height())) > 30);
}

#[test]
fn strip_without_omega_has_no_scale() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("strip.png");
    let mut frames = frames();
    frames.truncate(1);
    write_strip(&path, &frames, SIZE, &CAMERA_NAMES, None).unwrap();
    let img = read(&path);
    let rows = CAMERA_NAMES.len() as u32;
    assert_eq!(img.dimensions(), (X0 + PITCH, Y0 + rows * PITCH));
    assert_eq!(
        *img.get_pixel(X0 + CELL / 2, Y0 + CELL / 2),
        Rgb(fill(0, 0))
    );
}
