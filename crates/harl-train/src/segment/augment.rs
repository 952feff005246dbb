//! Seeded augmentation of a training frame: brightness, contrast and a small shift,
//! and the window a training sample is cut from.
//!
//! Brightness and contrast act on the grey level in [0, 1] before normalisation
//! (`v' = (v - 0.5) * contrast + 0.5 + brightness`), which on the normalised input is
//! one affine map. The shift moves frame and map together by whole pixels, repeating
//! the edge rows and columns into the gap.
//!
//! A [`Window`] smaller than the frame trains the fully convolutional network on
//! crops: objects keep their size in pixels while a step costs a fraction of a whole
//! frame's. `focus` of the crops are centred (give or take a quarter of the crop) on a
//! pixel of the focus classes (the pedestrians) when the map has one, so that a rare
//! class is seen in far more samples than its share of the frames.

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

/// The square of a frame a sample is cut from: its top-left corner and its side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Left column.
    pub x0: usize,
    /// Top row.
    pub y0: usize,
    /// Side in pixels.
    pub side: usize,
}

impl Window {
    /// The whole frame.
    pub fn whole(side: usize) -> Self {
        Self { x0: 0, y0: 0, side }
    }

    /// A `crop`-pixel window of a `side`-pixel frame: with probability `focus` centred
    /// near a pixel of `classes` in `map` (when there is one), anywhere otherwise. The
    /// whole frame, drawing nothing, when `crop >= side`.
    pub fn draw(
        rng: &mut Rng,
        map: &[u8],
        side: usize,
        crop: usize,
        focus: f64,
        classes: &[u8],
    ) -> Self {
        if crop >= side {
            return Self::whole(side);
        }
        let room = side - crop;
        let focused = rng.uniform() < focus;
        let hits = if focused {
            map.iter().filter(|m| classes.contains(m)).count()
        } else {
            0
        };
        if hits == 0 {
            return Self {
                x0: rng.below(room + 1),
                y0: rng.below(room + 1),
                side: crop,
            };
        }
        let k = rng.below(hits);
        let at = map
            .iter()
            .enumerate()
            .filter(|(_, m)| classes.contains(m))
            .nth(k)
            .map_or(0, |(i, _)| i);
        let quarter = crop / 4;
        let mut corner = |centre: usize| {
            let jitter = rng.below(2 * quarter + 1) as i64 - quarter as i64;
            (centre as i64 + jitter - (crop / 2) as i64).clamp(0, room as i64) as usize
        };
        let x0 = corner(at % side);
        let y0 = corner(at / side);
        Self { x0, y0, side: crop }
    }
}

impl Augment {
    /// None at all.
    pub const OFF: Self = Self {
        brightness: 0.0,
        contrast: 0.0,
        shift_px: 0,
    };

    /// Appends the augmented `window` of `image` and `map` (both `side * side`) to the
    /// batch buffers; `mean` and `std` are the normalisation the image carries.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &self,
        rng: &mut Rng,
        image: &[f32],
        map: &[u8],
        side: usize,
        window: Window,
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
        let w = window;
        for y in w.y0..w.y0 + w.side {
            let sy = clamp(y as i64 - dy);
            let (row, mrow) = (&image[sy * side..][..side], &map[sy * side..][..side]);
            for x in w.x0..w.x0 + w.side {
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
        let whole = Window::whole(side);
        Augment::OFF.apply(
            &mut rng,
            &image,
            &map,
            side,
            whole,
            (0.4, 0.2),
            &mut im,
            &mut mp,
        );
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
            shifting.apply(
                &mut rng,
                &image,
                &map,
                side,
                whole,
                (0.4, 0.2),
                &mut im,
                &mut mp,
            );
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
            a.apply(
                &mut rng,
                &[0.0],
                &[0],
                1,
                Window::whole(1),
                (mean, std),
                &mut im,
                &mut mp,
            );
            let grey = f64::from(im[0]) * std + mean;
            assert!((grey - ((0.7 - 0.5) * c + 0.5)).abs() < 1e-6);
        }
    }

    #[test]
    fn a_window_cuts_its_square_and_focus_centres_it_on_the_class() {
        let side = 64;
        let mut map = vec![0u8; side * side];
        // One pedestrian pixel near the bottom-right corner.
        map[60 * side + 58] = 12;
        let image: Vec<f32> = (0..side * side).map(|v| v as f32).collect();
        let (mut near, drawn) = (0, 200);
        for seed in 0..drawn {
            let mut rng = Rng::new(seed);
            let w = Window::draw(&mut rng, &map, side, 32, 1.0, &[12]);
            assert_eq!(w.side, 32);
            assert!(w.x0 + 32 <= side && w.y0 + 32 <= side);
            // Centred within a quarter crop of the pixel: always inside the window.
            assert!((w.x0..w.x0 + 32).contains(&58) && (w.y0..w.y0 + 32).contains(&60));
            let (mut im, mut mp) = (Vec::new(), Vec::new());
            Augment::OFF.apply(
                &mut rng,
                &image,
                &map,
                side,
                w,
                (0.4, 0.2),
                &mut im,
                &mut mp,
            );
            assert_eq!(im.len(), 32 * 32);
            assert_eq!(im[0], (w.y0 * side + w.x0) as f32);
            assert_eq!(mp.iter().filter(|&&m| m == 12).count(), 1);
        }
        // Without focus the pixel is in a random window's square far less often.
        for seed in 0..drawn {
            let w = Window::draw(&mut Rng::new(seed), &map, side, 32, 0.0, &[12]);
            near += usize::from((w.x0..w.x0 + 32).contains(&58) && (w.y0..w.y0 + 32).contains(&60));
        }
        assert!(near < drawn as usize / 2, "{near} of {drawn}");
        let w = Window::draw(&mut Rng::new(0), &map, side, 64, 1.0, &[12]);
        assert_eq!(w, Window::whole(side));
    }
}
