//! The semantic map: one class id per pixel, square, `classes.map_size` on a side.

use crate::bytes::SharedBytes;

/// A semantic map of `size` x `size` class ids, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClassMap {
    /// Side length in pixels.
    pub size: usize,
    /// `size * size` class ids, row after row (shared: a map taken from a message as it
    /// is, or handed between stages, is not copied).
    pub data: SharedBytes,
}

impl ClassMap {
    /// A map filled with one class.
    pub fn filled(size: usize, class: u8) -> Self {
        Self {
            size,
            data: SharedBytes::from_vec(vec![class; size * size]),
        }
    }

    /// Paints the `w` x `h` rectangle at (`x0`, `y0`) with `class` (tests draw scenes
    /// with it).
    #[cfg(test)]
    pub(crate) fn paint(&mut self, x0: usize, y0: usize, w: usize, h: usize, class: u8) {
        let size = self.size;
        let data = self.data.make_mut();
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                data[y * size + x] = class;
            }
        }
    }

    /// Brings a `width` x `height` image of class ids (rows `step` bytes apart) to
    /// `size` x `size` by nearest-neighbour sampling: destination pixel (x, y) takes
    /// source pixel (floor(x * width / size), floor(y * height / size)).
    ///
    /// The caller has checked that `data` holds `height` rows of `step >= width` bytes.
    pub fn resized(width: usize, height: usize, step: usize, data: &[u8], size: usize) -> Self {
        if width == size && height == size && step == size {
            return Self {
                size,
                data: SharedBytes::from_vec(data[..size * size].to_vec()),
            };
        }
        let columns: Vec<usize> = (0..size).map(|x| x * width / size).collect();
        let mut out = Vec::with_capacity(size * size);
        for y in 0..size {
            let row = &data[(y * height / size) * step..];
            out.extend(columns.iter().map(|&sx| row[sx]));
        }
        Self {
            size,
            data: SharedBytes::from_vec(out),
        }
    }

    /// [`ClassMap::resized`] of shared bytes: a map already `size` x `size` with rows
    /// `size` apart is taken as it is, not copied.
    pub fn resized_shared(
        width: usize,
        height: usize,
        step: usize,
        data: &SharedBytes,
        size: usize,
    ) -> Self {
        if width == size && height == size && step == size {
            return Self {
                size,
                data: data.prefix(size * size),
            };
        }
        Self::resized(width, height, step, data, size)
    }

    /// The class id at column `x`, row `y`.
    pub fn at(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.size + x]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_a_copy() {
        let data: Vec<u8> = (0..16).collect();
        let m = ClassMap::resized(4, 4, 4, &data, 4);
        assert_eq!(&*m.data, &data[..]);
    }

    #[test]
    fn upsampling_repeats_pixels() {
        // 2x2 -> 4x4: each source pixel becomes a 2x2 block.
        let m = ClassMap::resized(2, 2, 2, &[1, 2, 3, 4], 4);
        assert_eq!(&*m.data, &[1, 1, 2, 2, 1, 1, 2, 2, 3, 3, 4, 4, 3, 3, 4, 4]);
    }

    #[test]
    fn downsampling_honours_step_and_floor() {
        // 4x2 source with a padded step of 5; to 2x2 takes columns 0 and 2.
        let data = [10, 11, 12, 13, 99, 20, 21, 22, 23, 99];
        let m = ClassMap::resized(4, 2, 5, &data, 2);
        assert_eq!(&*m.data, &[10, 12, 20, 22]);
    }
}
