//! Turning images into the network's input, and padding sizes the network cannot take.
//!
//! Normalisation is the official pipeline's: `rgb/255`, then ImageNet mean/std per channel.
//! Images smaller than [`MIN_INPUT_SIZE`] in either dimension are padded on the right and bottom
//! by repeating the last column/row (so left-image columns keep their x), run, and cropped back.

use image::{DynamicImage, RgbImage};

use crate::error::{Error, Result};
use crate::model::MIN_INPUT_SIZE;

pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// A normalised image, `[3, height, width]` row-major (planar RGB).
#[derive(Debug, Clone, PartialEq)]
pub struct NormalizedImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl NormalizedImage {
    /// From 8-bit RGB. Each channel's 256 values are normalised once, into a table: the same
    /// f32 values as normalising every pixel, at a table look-up per value.
    pub fn from_rgb8(img: &RgbImage) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let table: [[f32; 256]; 3] = std::array::from_fn(|c| {
            std::array::from_fn(|v| ((v as f64 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32)
        });
        let mut data = Vec::with_capacity(3 * w * h);
        for (c, table) in table.iter().enumerate() {
            data.extend(img.as_raw().iter().skip(c).step_by(3).map(|&v| table[v as usize]));
        }
        Self { width: w, height: h, data }
    }

    /// From any decoded image: grayscale, RGBA and 16-bit images are first converted to 8-bit
    /// RGB as the `image` crate does (gray replicated, alpha dropped, 16-bit rounded to 8).
    pub fn from_image(img: &DynamicImage) -> Self {
        Self::from_rgb8(&img.to_rgb8())
    }

    /// From RGB values in `[0, 1]`, planar `[3, h, w]`.
    pub fn from_unit_rgb(data: &[f32], width: usize, height: usize) -> Result<Self> {
        check_planar_len(data.len(), width, height)?;
        if let Some(bad) = data.iter().find(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!("image holds a non-finite value ({bad})")));
        }
        let plane = width * height;
        let data = data
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let c = i / plane;
                ((v as f64 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32
            })
            .collect();
        Ok(Self { width, height, data })
    }

    /// Already normalised planar data.
    pub fn from_normalized(data: Vec<f32>, width: usize, height: usize) -> Result<Self> {
        check_planar_len(data.len(), width, height)?;
        Ok(Self { width, height, data })
    }

    /// Pads right and bottom to at least `min_h × min_w` by edge replication.
    pub(crate) fn pad_to(&self, min_h: usize, min_w: usize) -> Self {
        let (h, w) = (self.height.max(min_h), self.width.max(min_w));
        if (h, w) == (self.height, self.width) {
            return self.clone();
        }
        let mut data = Vec::with_capacity(3 * h * w);
        for c in 0..3 {
            let plane = &self.data[c * self.height * self.width..(c + 1) * self.height * self.width];
            for y in 0..h {
                let src = &plane[y.min(self.height - 1) * self.width..][..self.width];
                data.extend_from_slice(src);
                data.extend(std::iter::repeat_n(src[self.width - 1], w - self.width));
            }
        }
        Self { width: w, height: h, data }
    }
}

fn check_planar_len(len: usize, width: usize, height: usize) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::InvalidInput(format!("image is {width}x{height}; both sides must be at least 1")));
    }
    if len != 3 * width * height {
        return Err(Error::InvalidInput(format!(
            "expected 3x{height}x{width} = {} values, got {len}",
            3 * width * height
        )));
    }
    Ok(())
}

/// Checks that a pair has one size.
pub fn check_pair(left: &NormalizedImage, right: &NormalizedImage) -> Result<()> {
    if (left.width, left.height) != (right.width, right.height) {
        return Err(Error::SizeMismatch {
            left_w: left.width,
            left_h: left.height,
            right_w: right.width,
            right_h: right.height,
        });
    }
    Ok(())
}

/// The size the network runs at for an input of `h × w`.
pub fn padded_size(h: usize, w: usize) -> (usize, usize) {
    (h.max(MIN_INPUT_SIZE), w.max(MIN_INPUT_SIZE))
}

/// Top-left `out_h × out_w` crop of a row-major `[h, w]` plane.
pub(crate) fn crop(plane: &[f32], w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    (0..out_h).flat_map(|y| plane[y * w..y * w + out_w].iter().copied()).collect()
}

/// Loads an image file as a normalised image.
pub fn load_image(path: &std::path::Path) -> Result<NormalizedImage> {
    Ok(NormalizedImage::from_rgb8(&open_rgb8(path)?))
}

/// Decodes an image file and converts it to 8-bit RGB (see [`NormalizedImage::from_image`]).
pub fn open_rgb8(path: &std::path::Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_rgb8(&bytes, path)
}

/// Decodes the bytes of an image file (PNG or JPEG, at most
/// [`MAX_PIXELS`](crate::formats::png::MAX_PIXELS)) to 8-bit RGB; `path` names it in errors, and
/// its extension gives the format where the bytes do not.
pub fn decode_rgb8(bytes: &[u8], path: &std::path::Path) -> Result<RgbImage> {
    let hint = image::ImageFormat::from_path(path).ok();
    let img = crate::formats::png::decode_limited(bytes, hint)
        .map_err(|reason| Error::BadImage { path: path.to_path_buf(), reason })?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_is_imagenet() {
        let img = RgbImage::from_pixel(2, 1, image::Rgb([255, 0, 128]));
        let n = NormalizedImage::from_rgb8(&img);
        assert!((n.data[0] - ((1.0 - 0.485) / 0.229) as f32).abs() < 1e-6);
        assert!((n.data[2] - ((0.0 - 0.456) / 0.224) as f32).abs() < 1e-6);
        assert!((n.data[4] - ((128.0 / 255.0 - 0.406) / 0.225) as f32).abs() < 1e-6);
    }

    #[test]
    fn the_table_gives_the_formula_s_value_for_every_byte_and_channel() {
        // 256 × 1 pixels, each channel running through every value (shifted per channel).
        let img = RgbImage::from_fn(256, 1, |x, _| image::Rgb([x as u8, (x + 85) as u8, (x + 170) as u8]));
        let n = NormalizedImage::from_rgb8(&img);
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                let formula = ((px.0[c] as f64 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]) as f32;
                assert_eq!(n.data[c * 256 + i].to_bits(), formula.to_bits(), "value {} channel {c}", px.0[c]);
            }
        }
    }

    #[test]
    fn padding_replicates_edges_and_crop_undoes_it() {
        let data: Vec<f32> = (0..3 * 2 * 3).map(|v| v as f32).collect();
        let img = NormalizedImage::from_normalized(data, 3, 2).unwrap();
        let padded = img.pad_to(4, 5);
        assert_eq!((padded.height, padded.width), (4, 5));
        // channel 0 row 0 is 0 1 2 then 2 2; rows 2, 3 repeat row 1
        assert_eq!(&padded.data[0..5], &[0.0, 1.0, 2.0, 2.0, 2.0]);
        assert_eq!(&padded.data[15..20], &[3.0, 4.0, 5.0, 5.0, 5.0]);
        let back = crop(&padded.data[..20], 5, 2, 3);
        assert_eq!(back, img.data[..6].to_vec());
    }

    #[test]
    fn grayscale_and_16_bit_become_rgb8() {
        let gray = DynamicImage::ImageLuma8(image::GrayImage::from_pixel(1, 1, image::Luma([200])));
        let rgb = NormalizedImage::from_rgb8(&RgbImage::from_pixel(1, 1, image::Rgb([200, 200, 200])));
        assert_eq!(NormalizedImage::from_image(&gray), rgb);
        let deep = DynamicImage::ImageRgb16(image::ImageBuffer::from_pixel(1, 1, image::Rgb([200 * 257u16; 3])));
        assert_eq!(NormalizedImage::from_image(&deep), rgb);
    }
}
