//! Distance to the pedestrian, d_t (METHOD.md section 4): the pinhole estimate from the
//! map, overridden by a measured distance or a collision when the log has them.

use crate::risk::Blob;

/// D = H f / h: `height_m` the assumed pedestrian height, `focal_px` the vertical focal
/// length and `height_px` the blob's height, both at the map's resolution.
pub fn pinhole(height_m: f64, focal_px: f64, height_px: u32) -> f64 {
    height_m * focal_px / f64::from(height_px)
}

/// The smallest pinhole distance over blobs on the road surface, or over all blobs when
/// none is on the road; `None` when there is no blob.
pub fn estimate(blobs: &[Blob], height_m: f64, focal_px: f64) -> Option<f64> {
    let on_road = blobs.iter().any(Blob::on_road);
    blobs
        .iter()
        .filter(|b| !on_road || b.on_road())
        .map(|b| pinhole(height_m, focal_px, b.height()))
        .reduce(f64::min)
}

/// d_t: 0 on a collision, else the measured distance when the log has one for the
/// frame, else the estimate.
pub fn frame_distance(estimate: Option<f64>, measured: Option<f64>, collided: bool) -> Option<f64> {
    if collided {
        Some(0.0)
    } else {
        measured.or(estimate)
    }
}

/// The focal length at the map's resolution: fy scaled by map_size / image height.
pub fn focal_at_map(fy: f64, image_height: u32, map_size: usize) -> f64 {
    fy * map_size as f64 / f64::from(image_height)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(top: u32, bottom: u32, on_road: bool) -> Blob {
        Blob {
            pixels: 100,
            top,
            bottom,
            left: 0,
            right: 3,
            road_below: u32::from(on_road),
            sidewalk_below: 0,
            crossing_below: 0,
            at_bottom_edge: false,
        }
    }

    #[test]
    fn pinhole_model() {
        // 1.7 m tall, f = 112 px, 19 px tall -> 10.02 m.
        assert!((pinhole(1.7, 112.0, 19) - 1.7 * 112.0 / 19.0).abs() < 1e-12);
        assert!((pinhole(1.7, 100.0, 17) - 10.0).abs() < 1e-12);
    }

    #[test]
    fn nearest_road_blob_wins_over_closer_sidewalk_blob() {
        let blobs = [blob(0, 9, true), blob(0, 39, false), blob(0, 19, true)];
        // Road blobs: heights 10 and 20 -> 17 m and 8.5 m; the 40 px sidewalk blob is ignored.
        assert_eq!(estimate(&blobs, 1.7, 100.0), Some(8.5));
        // No road blob: over all blobs.
        let blobs = [blob(0, 9, false), blob(0, 33, false)];
        assert_eq!(estimate(&blobs, 1.7, 100.0), Some(5.0));
        assert_eq!(estimate(&[], 1.7, 100.0), None);
    }

    #[test]
    fn overrides() {
        assert_eq!(frame_distance(Some(8.0), Some(7.5), false), Some(7.5));
        assert_eq!(frame_distance(Some(8.0), None, false), Some(8.0));
        assert_eq!(frame_distance(None, Some(3.0), true), Some(0.0));
        assert_eq!(frame_distance(None, None, false), None);
    }

    #[test]
    fn focal_scaling() {
        // A2D2-like: fy 1687 at 1208 rows, map 224.
        assert!((focal_at_map(1687.0, 1208, 224) - 1687.0 * 224.0 / 1208.0).abs() < 1e-9);
        assert_eq!(focal_at_map(112.0, 224, 224), 112.0);
    }
}
