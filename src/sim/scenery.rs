//! The static scene around the road: rows of buildings behind both sidewalks with gaps
//! and trees, street lamps, the crossing's signs, and a block closing the view far
//! ahead. Drawn from the episode's generator, so streets differ between episodes.

use super::rng::Rng;
use super::world::{Block, Layout, Surface, class};

/// Buildings span this range along x; beyond it, only the far block.
const STREET_START_X: f64 = -30.0;
const STREET_END_X: f64 = 240.0;

fn plain(min: [f64; 3], max: [f64; 3], class: u8, grey: f32) -> Block {
    Block {
        min,
        max,
        class,
        surface: Surface::Plain(grey),
    }
}

/// The scenery of one episode.
pub fn build(layout: &Layout, rng: &mut Rng) -> Vec<Block> {
    let mut blocks = Vec::new();
    let line = layout.building_line();
    for side in [1.0, -1.0] {
        let mut x = STREET_START_X + rng.range(-10.0, 0.0);
        while x < STREET_END_X {
            if rng.chance(0.25) {
                // A gap with a tree in it.
                let gap = rng.range(3.0, 7.0);
                let (tx, ty) = (x + gap / 2.0, side * (line + 1.6));
                blocks.push(plain(
                    [tx - 0.18, ty - 0.18, 0.0],
                    [tx + 0.18, ty + 0.18, 2.6],
                    class::VEGETATION,
                    70.0,
                ));
                blocks.push(plain(
                    [tx - 1.4, ty - 1.4, 2.2],
                    [tx + 1.4, ty + 1.4, rng.range(4.8, 6.5)],
                    class::VEGETATION,
                    rng.range(75.0, 100.0) as f32,
                ));
                x += gap;
                continue;
            }
            let length = rng.range(8.0, 24.0);
            let setback = rng.range(0.0, 0.8);
            let (near, far) = (side * (line + setback), side * (line + setback + 12.0));
            let wall = rng.range(95.0, 195.0) as f32;
            let window = wall * rng.range(0.3, 0.55) as f32;
            // Some blank walls (warehouses, back walls): every window edge costs png bytes.
            let surface = if rng.chance(0.6) {
                Surface::Facade { wall, window }
            } else {
                Surface::Plain(wall)
            };
            blocks.push(Block {
                min: [x, near.min(far), 0.0],
                max: [x + length, near.max(far), rng.range(6.0, 22.0)],
                class: class::BUILDING,
                surface,
            });
            x += length;
        }
        // Street lamps every 25 m at the kerb.
        let mut lamp = rng.range(0.0, 25.0);
        while lamp < STREET_END_X {
            let y = side * (layout.kerb() + 0.4);
            blocks.push(plain(
                [lamp - 0.08, y - 0.08, 0.0],
                [lamp + 0.08, y + 0.08, 6.5],
                class::POLE,
                105.0,
            ));
            lamp += 25.0;
        }
        // The crossing's sign before it, on a post.
        let (sx, sy) = (layout.crossing_x - 0.8, side * (layout.kerb() + 0.4));
        blocks.push(plain(
            [sx - 0.05, sy - 0.05, 0.0],
            [sx + 0.05, sy + 0.05, 2.2],
            class::POLE,
            120.0,
        ));
        blocks.push(plain(
            [sx - 0.03, sy - 0.3, 2.2],
            [sx + 0.03, sy + 0.3, 2.8],
            class::TRAFFIC_SIGN,
            205.0,
        ));
    }
    // A block across the far end, so the view closes on buildings rather than bare ground.
    blocks.push(Block {
        min: [STREET_END_X + 20.0, -80.0, 0.0],
        max: [STREET_END_X + 40.0, 80.0, 18.0],
        class: class::BUILDING,
        surface: Surface::Facade {
            wall: 140.0,
            window: 60.0,
        },
    });
    blocks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buildings_stay_behind_the_sidewalks_and_off_the_road() {
        let layout = Layout::default();
        let blocks = build(&layout, &mut Rng::new(3));
        assert!(blocks.iter().filter(|b| b.class == class::BUILDING).count() > 10);
        for b in blocks.iter().filter(|b| b.max[0] < STREET_END_X + 20.0) {
            let inner = b.min[1].abs().min(b.max[1].abs());
            assert!(b.min[1] * b.max[1] > 0.0, "straddles the road: {b:?}");
            assert!(inner >= layout.kerb(), "on the road: {b:?}");
            if b.class == class::BUILDING {
                assert!(inner >= layout.building_line(), "on the sidewalk: {b:?}");
            }
        }
    }
}
