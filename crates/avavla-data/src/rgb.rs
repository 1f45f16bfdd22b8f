//! [`RgbImage`]: a decoded camera frame, and the one resize of the project.

/// A decoded image, height x width x 3 (RGB), row-major, `u8`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` bytes, HWC.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// This image resized to `size` x `size` (itself when it already is), with a triangle
    /// (bilinear) filter: the one resize of the project, shared by training (frames of
    /// any size train a model of any image size) and serving (requests of any size).
    /// `None` when `data` does not hold `height * width * 3` bytes.
    pub fn resized(self, size: usize) -> Option<RgbImage> {
        if (self.height, self.width) == (size, size) {
            return (self.data.len() == size * size * 3).then_some(self);
        }
        let (w, h, s) = (
            u32::try_from(self.width).ok()?,
            u32::try_from(self.height).ok()?,
            u32::try_from(size).ok()?,
        );
        let img = image::RgbImage::from_raw(w, h, self.data)?;
        let data = image::imageops::resize(&img, s, s, image::imageops::FilterType::Triangle);
        Some(RgbImage {
            height: size,
            width: size,
            data: data.into_raw(),
        })
    }
}
