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

    /// The `side` x `side` square of this image whose top-left corner is `(top, left)`
    /// (the crop of OpenVLA-OFT's training augmentation, resized back by [`Self::resized`]).
    /// `None` when the square does not fit or `data` has the wrong length.
    pub fn cropped(self, top: usize, left: usize, side: usize) -> Option<RgbImage> {
        let fits = top + side <= self.height && left + side <= self.width;
        if !fits || self.data.len() != self.height * self.width * 3 {
            return None;
        }
        let mut data = Vec::with_capacity(side * side * 3);
        for y in top..top + side {
            let row = (y * self.width + left) * 3;
            data.extend_from_slice(&self.data[row..row + side * 3]);
        }
        Some(RgbImage {
            height: side,
            width: side,
            data,
        })
    }
}
