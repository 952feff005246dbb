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
//! class is seen in far more samples than its share of the frames. [`FocusOn`] says how
//! that pixel is drawn: from all the class's pixels (a near pedestrian of 300 pixels is
//! then drawn 20 times as often as a far one of 15), or from a pedestrian drawn first,
//! each 8-connected component alike (far pedestrians, which decide whether a frame is
//! unsafe as often as near ones, get as many crops).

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

/// How a focused crop's centre is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FocusOn {
    /// Any pixel of the focus classes, each alike.
    #[default]
    Pixels,
    /// A pixel of an 8-connected component of the focus classes, each component alike.
    Pedestrians,
}

impl FocusOn {
    /// Its name on the command line and in the model's metadata.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pixels => "pixels",
            Self::Pedestrians => "pedestrians",
        }
    }
}

impl std::str::FromStr for FocusOn {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "pixels" => Ok(Self::Pixels),
            "pedestrians" => Ok(Self::Pedestrians),
            other => Err(format!(
                "expected `pixels` or `pedestrians`, found `{other}`"
            )),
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
    /// near a pixel of `classes` in `map` (when there is one; drawn as `on` says),
    /// anywhere otherwise. The whole frame, drawing nothing, when `crop >= side`.
    pub fn draw(
        rng: &mut Rng,
        map: &[u8],
        side: usize,
        crop: usize,
        (focus, on): (f64, FocusOn),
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
        let at = match on {
            FocusOn::Pixels => {
                let k = rng.below(hits);
                map.iter()
                    .enumerate()
                    .filter(|(_, m)| classes.contains(m))
                    .nth(k)
                    .map_or(0, |(i, _)| i)
            }
            FocusOn::Pedestrians => component_pixel(rng, map, side, classes),
        };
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

/// A pixel of `classes` in `map`: one of its 8-connected components drawn alike, then
/// one of that component's pixels. The map must hold at least one such pixel.
fn component_pixel(rng: &mut Rng, map: &[u8], side: usize, classes: &[u8]) -> usize {
    let member = |c: u8| classes.contains(&c);
    let (mut seen, mut stack) = (vec![0u32; map.len()], Vec::new());
    // Each component's first pixel (in row order) and size.
    let mut components = Vec::new();
    for (i, &c) in map.iter().enumerate() {
        if seen[i] == 0 && member(c) {
            let mark = components.len() as u32 + 1;
            let grown =
                harl::risk::blobs::component((map, side), i, member, &mut seen, mark, &mut stack);
            components.push((i, grown.pixels as usize, mark));
        }
    }
    let (first, pixels, mark) = components[rng.below(components.len())];
    let k = rng.below(pixels);
    seen.iter()
        .enumerate()
        .skip(first)
        .filter(|(_, m)| **m == mark)
        .nth(k)
        .map_or(first, |(i, _)| i)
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
            let w = Window::draw(&mut rng, &map, side, 32, (1.0, FocusOn::Pixels), &[12]);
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
            let w = Window::draw(
                &mut Rng::new(seed),
                &map,
                side,
                32,
                (0.0, FocusOn::Pixels),
                &[12],
            );
            near += usize::from((w.x0..w.x0 + 32).contains(&58) && (w.y0..w.y0 + 32).contains(&60));
        }
        assert!(near < drawn as usize / 2, "{near} of {drawn}");
        let w = Window::draw(
            &mut Rng::new(0),
            &map,
            side,
            64,
            (1.0, FocusOn::Pixels),
            &[12],
        );
        assert_eq!(w, Window::whole(side));
    }

    #[test]
    fn focus_on_pedestrians_draws_each_pedestrian_alike() {
        let side = 64;
        let mut map = vec![0u8; side * side];
        // A near pedestrian of 20x10 = 200 pixels at the top left, a far one of 2x2 = 4
        // pixels at the bottom right; the windows (16 pixels) cannot hold both.
        for y in 2..22 {
            for x in 2..12 {
                map[y * side + x] = 12;
            }
        }
        for y in 58..60 {
            for x in 58..60 {
                map[y * side + x] = 12;
            }
        }
        let holds_far =
            |w: Window| (w.x0..w.x0 + w.side).contains(&58) && (w.y0..w.y0 + w.side).contains(&58);
        let count = |on| {
            (0..400)
                .filter(|&seed| {
                    holds_far(Window::draw(
                        &mut Rng::new(seed),
                        &map,
                        side,
                        16,
                        (1.0, on),
                        &[12],
                    ))
                })
                .count()
        };
        let (by_pixel, by_pedestrian) = (count(FocusOn::Pixels), count(FocusOn::Pedestrians));
        // By pixel the far pedestrian is drawn 4 times in 204; by pedestrian half the time.
        assert!(by_pixel < 30, "{by_pixel} of 400");
        assert!(
            (150..=250).contains(&by_pedestrian),
            "{by_pedestrian} of 400"
        );
        assert_eq!("pedestrians".parse::<FocusOn>(), Ok(FocusOn::Pedestrians));
        assert!(
            "people"
                .parse::<FocusOn>()
                .unwrap_err()
                .contains("`people`")
        );
    }
}
