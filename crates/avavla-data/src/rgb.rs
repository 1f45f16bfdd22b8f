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

    /// The image whose three channel planes of `height * width` bytes each are `chw`
    /// (the inverse of [`Self::push_chw`]); `None` when `chw` has another length.
    pub fn from_chw(height: usize, width: usize, chw: &[u8]) -> Option<RgbImage> {
        let plane = height * width;
        if chw.len() != 3 * plane {
            return None;
        }
        let mut data = vec![0u8; 3 * plane];
        for c in 0..3 {
            for (i, &p) in chw[c * plane..(c + 1) * plane].iter().enumerate() {
                data[i * 3 + c] = p;
            }
        }
        Some(RgbImage {
            height,
            width,
            data,
        })
    }

    /// Appends this image to `buf` as CHW (channel planes, each row-major): the layout of
    /// the model's pixel tensors and of the training frame store.
    pub fn push_chw(&self, buf: &mut Vec<u8>) {
        let hw = self.height * self.width;
        for c in 0..3 {
            buf.extend(self.data[c..].iter().step_by(3).take(hw));
        }
    }

    /// The centred square of `area` of this (square) image, resized back to its size: the
    /// inference counterpart of training's random crop, as OpenVLA-OFT center-crops the
    /// models trained with it. `None` when `data` has the wrong length.
    pub fn center_cropped(self, area: f64) -> Option<RgbImage> {
        let size = self.height.min(self.width);
        let side = crop_side(size, area);
        let (top, left) = ((self.height - side) / 2, (self.width - side) / 2);
        self.cropped(top, left, side)?.resized(size)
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

/// The side of a square crop holding `area` of a `size` x `size` image (at least 1 pixel,
/// at most the image).
pub fn crop_side(size: usize, area: f64) -> usize {
    ((area.clamp(0.0, 1.0).sqrt() * size as f64).round() as usize).clamp(1, size.max(1))
}
