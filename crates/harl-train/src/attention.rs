//! Spatial attention (METHOD.md section 6) as a per-cell gain on the encoder's cube.
//!
//! Z_spatial = Z_c + w_ped (Z_ped * Z_c) + w_cross (Z_cross * Z_c) + w_veh (Z_veh * Z_c)
//! = Z_c * (1 + w_ped Z_ped + w_cross Z_cross + w_veh Z_veh), the masks broadcast over
//! channels. The masks are the map's one-hot class groups resized to the cube's side
//! bilinearly (half-pixel centres); resizing is linear, so the weighted sum of the
//! one-hot masks is resized once instead of three masks separately.

use harl::config::{Attention, Classes};

/// The gain `1 + sum_k w_k Z_k` for each of the `cube * cube` cells, row-major, from a
/// `size * size` class map.
pub fn gain(map: &[u8], size: usize, cube: usize, classes: &Classes, w: &Attention) -> Vec<f32> {
    debug_assert_eq!(map.len(), size * size);
    let mut weight = [0f32; 256];
    for (ids, wk) in [
        (&classes.pedestrian, w.w_ped),
        (&classes.crossing, w.w_cross),
        (&classes.vehicle, w.w_veh),
    ] {
        for &id in ids {
            weight[id as usize] += wk as f32;
        }
    }
    let taps = taps(size, cube);
    let mut out = vec![1f32; cube * cube];
    for (oy, &(y0, y1, fy)) in taps.iter().enumerate() {
        let (r0, r1) = (&map[y0 * size..][..size], &map[y1 * size..][..size]);
        for (ox, &(x0, x1, fx)) in taps.iter().enumerate() {
            let top = weight[r0[x0] as usize] * (1.0 - fx) + weight[r0[x1] as usize] * fx;
            let bottom = weight[r1[x0] as usize] * (1.0 - fx) + weight[r1[x1] as usize] * fx;
            out[oy * cube + ox] += top * (1.0 - fy) + bottom * fy;
        }
    }
    out
}

/// The gain's maximum over each cell of a `grid * grid` partition of the `cube * cube`
/// gain, row-major.
pub fn pooled(gain: &[f32], cube: usize, grid: usize) -> Vec<f32> {
    debug_assert_eq!(gain.len(), cube * cube);
    let k = cube / grid;
    let mut out = vec![f32::MIN; grid * grid];
    for (y, row) in gain.chunks_exact(cube).enumerate() {
        for (x, &g) in row.iter().enumerate() {
            let cell = &mut out[(y / k) * grid + x / k];
            *cell = cell.max(g);
        }
    }
    out
}

/// Bilinear taps for resizing `src` samples to `dst`, half-pixel centres, clamped at
/// the edges: (first, second, weight of the second).
fn taps(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let x = ((d as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
            let x0 = x.floor() as usize;
            let x1 = (x0 + 1).min(src - 1);
            (x0, x1, (x - x0 as f64) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (Classes, Attention) {
        (Classes::default(), Attention::default())
    }

    #[test]
    fn pooled_takes_each_cells_largest_gain() {
        let mut g = vec![1f32; 16];
        g[4 + 1] = 2.0; // row 1, column 1: cell (0, 0)
        g[2 * 4 + 3] = 1.5; // row 2, column 3: cell (1, 1)
        g[3 * 4 + 2] = 1.75; // row 3, column 2: cell (1, 1)
        assert_eq!(pooled(&g, 4, 2), vec![2.0, 1.0, 1.0, 1.75]);
        assert_eq!(pooled(&g, 4, 1), vec![2.0]);
    }

    #[test]
    fn empty_scene_has_unit_gain() {
        let (c, w) = setup();
        let map = vec![0u8; 224 * 224];
        assert!(gain(&map, 224, 56, &c, &w).iter().all(|&g| g == 1.0));
    }

    #[test]
    fn class_weights_land_where_the_class_is() {
        let (c, w) = setup();
        let mut map = vec![0u8; 224 * 224];
        // Pedestrian over cells (2..4, 10..12) of the 56 grid: pixels 8..16 x 40..48.
        for y in 8..16 {
            for x in 40..48 {
                map[y * 224 + x] = c.pedestrian[0];
            }
        }
        // A crossing over the bottom rows.
        for v in &mut map[200 * 224..] {
            *v = c.crossing[0];
        }
        let g = gain(&map, 224, 56, &c, &w);
        assert_eq!(g[2 * 56 + 10], 2.0);
        assert_eq!(g[3 * 56 + 11], 2.0);
        assert_eq!(g[2 * 56 + 12], 1.0);
        assert_eq!(g[55 * 56], 1.75);
        assert_eq!(g[40 * 56], 1.0);
    }

    #[test]
    fn a_mask_edge_is_blended() {
        let (c, w) = setup();
        // Vehicle pixels from column 57 of a 112 map: a 56 cell samples two source
        // columns with weight 0.5 each.
        let size = 112;
        let mut map = vec![0u8; size * size];
        for y in 0..size {
            for x in 57..size {
                map[y * size + x] = c.vehicle[0];
            }
        }
        let g = gain(&map, size, 56, &c, &w);
        // Cell 28 samples columns 56 (none) and 57 (vehicle).
        assert!((g[28] - 1.25).abs() < 1e-6, "{}", g[28]);
        assert_eq!(g[29], 1.5);
        assert_eq!(g[27], 1.0);
    }
}
