//! Seeded augmentation of a training frame: brightness, contrast and a small shift.
//!
//! Brightness and contrast act on the grey level in [0, 1] before normalisation
//! (`v' = (v - 0.5) * contrast + 0.5 + brightness`), which on the normalised input is
//! one affine map. The shift moves frame and map together by whole pixels, repeating
//! the edge rows and columns into the gap.

use harl::sim::rng::Rng;

/// How strong the augmentation is.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Brightness offset drawn from [-b, b] (grey levels in [0, 1]).
    pub brightness: f64,
    /// Contrast factor drawn from [1 - c, 1 + c].
    pub contrast: f64,
    /// Shift drawn from [-s, s] pixels on each axis.
    pub shift_px: usize,
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            brightness: 0.1,
            contrast: 0.2,
            shift_px: 8,
        }
    }
}

impl Augment {
    /// None at all.
    pub const OFF: Self = Self {
        brightness: 0.0,
        contrast: 0.0,
        shift_px: 0,
    };

    /// Appends the augmented `image` and `map` (both `side * side`) to the batch
    /// buffers; `mean` and `std` are the normalisation the image carries.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &self,
        rng: &mut Rng,
        image: &[f32],
        map: &[u8],
        side: usize,
        (mean, std): (f64, f64),
        images: &mut Vec<f32>,
        maps: &mut Vec<u8>,
    ) {
        let b = (rng.uniform() * 2.0 - 1.0) * self.brightness;
        let c = 1.0 + (rng.uniform() * 2.0 - 1.0) * self.contrast;
        let s = self.shift_px as i64;
        let mut shift = || {
            if s == 0 {
                0
            } else {
                rng.below(2 * s as usize + 1) as i64 - s
            }
        };
        let (dx, dy) = (shift(), shift());
        // x_norm' = ((x_norm * std + mean - 0.5) * c + 0.5 + b - mean) / std
        let scale = c as f32;
        let offset = (((mean - 0.5) * c + 0.5 + b - mean) / std) as f32;
        let clamp = |v: i64| v.clamp(0, side as i64 - 1) as usize;
        for y in 0..side {
            let sy = clamp(y as i64 - dy);
            let (row, mrow) = (&image[sy * side..][..side], &map[sy * side..][..side]);
            for x in 0..side {
                let sx = clamp(x as i64 - dx);
                images.push(row[sx] * scale + offset);
                maps.push(mrow[sx]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_is_the_identity_and_a_shift_moves_frame_and_map_together() {
        let side = 4;
        let image: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let map: Vec<u8> = (0..16).collect();
        let (mut im, mut mp) = (Vec::new(), Vec::new());
        let mut rng = Rng::new(1);
        Augment::OFF.apply(&mut rng, &image, &map, side, (0.4, 0.2), &mut im, &mut mp);
        assert_eq!(im, image);
        assert_eq!(mp, map);
        let shifting = Augment {
            brightness: 0.0,
            contrast: 0.0,
            shift_px: 1,
        };
        let mut moved = false;
        for seed in 0..20 {
            let (mut im, mut mp) = (Vec::new(), Vec::new());
            let mut rng = Rng::new(seed);
            shifting.apply(&mut rng, &image, &map, side, (0.4, 0.2), &mut im, &mut mp);
            // The map went where the frame went: each pixel's value names its source.
            for (v, &m) in im.iter().zip(&mp) {
                assert_eq!(*v, f32::from(m));
            }
            moved |= mp != map;
        }
        assert!(moved);
    }

    #[test]
    fn brightness_and_contrast_act_on_grey_levels() {
        // Normalised 0 is grey `mean`; with contrast 1 + 0.5 about 0.5 grey and no
        // offset, grey 0.7 becomes 0.8.
        let (mean, std) = (0.7, 0.25);
        let a = Augment {
            brightness: 0.0,
            contrast: 0.5,
            shift_px: 0,
        };
        for seed in 0..10 {
            let mut rng = Rng::new(seed);
            let c = {
                let mut r = Rng::new(seed);
                r.uniform();
                1.0 + (r.uniform() * 2.0 - 1.0) * 0.5
            };
            let (mut im, mut mp) = (Vec::new(), Vec::new());
            a.apply(&mut rng, &[0.0], &[0], 1, (mean, std), &mut im, &mut mp);
            let grey = f64::from(im[0]) * std + mean;
            assert!((grey - ((0.7 - 0.5) * c + 0.5)).abs() < 1e-6);
        }
    }
}
