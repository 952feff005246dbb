//! The renderer: a frame's grey camera image and its ground-truth semantic map, drawn
//! with a depth buffer through the pinhole [`Camera`].
//!
//! The camera never pitches, rolls or yaws, which makes every surface cheap: the ground
//! has one depth per image row; a box face across the road (normal along x) is a
//! rectangle at one depth; a face along the road (normal along y) has one depth per
//! column; a top face one depth per row. Pedestrians are flat figures (legs, torso,
//! head) facing the camera at their depth; a figure less than two pixels wide also gets
//! a one-pixel spine, so a distant pedestrian keeps its full height in pixels (the
//! pinhole distance H f / h depends on it) without growing wider than it is.
//!
//! The semantic map samples each pixel's centre ray. The grey image averages stripes,
//! lines and windows over the pixel's footprint, so distant markings fade to grey
//! instead of flickering (and the png stays small).

use super::camera::{Camera, SIZE};
use super::rng::Rng;
use super::world::{Block, Pedestrian, Surface, World, class};

/// Closest depth drawn, m.
const NEAR: f64 = 0.1;
/// Side of the ground-grain tile in cells.
const TILE: usize = 64;
/// Asphalt and paving grain: cell size, amplitude in grey levels, and the depth by
/// which it has faded out (finer or stronger grain costs png bytes, not realism).
const GRAIN_CELL_M: f64 = 2.0;
const GRAIN_GREY: f32 = 4.0;
const GRAIN_FADE_M: f64 = 25.0;
/// Added to grain coordinates (a whole number of tiles) to keep them positive.
const GRAIN_SHIFT: f64 = (TILE * 64) as f64;

/// Brightness and haze of an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Multiplies every grey level (exposure, time of day).
    pub gain: f32,
    /// Sky grey at the top row.
    pub sky_top: f32,
    /// Sky grey at the horizon.
    pub sky_horizon: f32,
    /// Grey that distant surfaces fade to.
    pub haze: f32,
    /// Distance at which a surface is half haze, m.
    pub haze_m: f32,
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            gain: 1.0,
            sky_top: 165.0,
            sky_horizon: 215.0,
            haze: 190.0,
            haze_m: 250.0,
        }
    }
}

impl Lighting {
    /// The haze at depth `z`.
    fn haze_at(&self, z: f64) -> Haze {
        let z = z as f32;
        let w = z / (z + self.haze_m);
        Haze {
            keep: 1.0 - w,
            add: self.haze * w,
        }
    }
}

/// Blends a grey toward the haze: grey * keep + add.
#[derive(Debug, Clone, Copy)]
struct Haze {
    keep: f32,
    add: f32,
}

impl Haze {
    fn apply(self, grey: f32) -> f32 {
        grey * self.keep + self.add
    }
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// SIZE x SIZE grey levels, row-major.
    pub image: Vec<u8>,
    /// SIZE x SIZE class ids (METHOD.md section 2), row-major.
    pub semantic: Vec<u8>,
    /// Pixels showing each actor, indexed by actor id (the ego, id 0, is never drawn).
    pub visible_pixels: Vec<u32>,
}

/// The camera geometry of one frame, in the scalars the inner loops use.
#[derive(Debug, Clone, Copy)]
struct View {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// The eye in world coordinates.
    ex: f64,
    ey: f64,
    ez: f64,
}

impl View {
    /// Image column of a point `y` at depth `z`.
    fn u(&self, y: f64, z: f64) -> f64 {
        self.cx - self.fx * (y - self.ey) / z
    }

    /// Image row of a height `h` at depth `z`.
    fn v(&self, h: f64, z: f64) -> f64 {
        self.cy - self.fy * (h - self.ez) / z
    }
}

/// floor(x) for |x| < 2^52 without a libm call: the baseline x86-64 target has no
/// rounding instruction, and this runs for most pixels.
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

fn ceil(x: f64) -> f64 {
    -floor(-x)
}

/// Pixel indices whose centres lie in [a, b), clipped to the image; with `at_least_one`,
/// the pixel nearest the middle when no centre does.
fn span(a: f64, b: f64, at_least_one: bool) -> Option<(usize, usize)> {
    let (lo, hi) = (ceil(a), ceil(b) - 1.0);
    let (lo, hi) = if hi >= lo {
        (lo, hi)
    } else if at_least_one {
        let mid = floor(0.5 * (a + b) + 0.5);
        (mid, mid)
    } else {
        return None;
    };
    let max = (SIZE - 1) as f64;
    if hi < 0.0 || lo > max || lo.is_nan() {
        return None;
    }
    Some((lo.max(0.0) as usize, hi.min(max) as usize))
}

/// A square wave: on where (t + offset) mod period < duty.
#[derive(Debug, Clone, Copy)]
struct Pattern {
    period: f64,
    inv_period: f64,
    duty: f64,
    offset: f64,
}

impl Pattern {
    const fn new(period: f64, duty: f64, offset: f64) -> Self {
        Self {
            period,
            inv_period: 1.0 / period,
            duty,
            offset,
        }
    }

    fn integral(&self, t: f64) -> f64 {
        let n = floor(t * self.inv_period);
        n * self.duty + (t - n * self.period).min(self.duty)
    }

    /// The share of [a, a + width] where the wave is on (`inv_width` = 1 / width); a
    /// point sample when the width is 0.
    fn cover(&self, a: f64, width: f64, inv_width: f64) -> f64 {
        let a = a + self.offset;
        if width < 1e-9 {
            let n = floor(a * self.inv_period);
            return f64::from(u8::from(a - n * self.period < self.duty));
        }
        ((self.integral(a + width) - self.integral(a)) * inv_width).clamp(0.0, 1.0)
    }
}

/// Windows 1.4 m wide every 2.8 m, 1.0-2.3 m above each 3.2 m floor.
const WINDOWS_ALONG: Pattern = Pattern::new(2.8, 1.4, 0.0);
const WINDOWS_UP: Pattern = Pattern::new(3.2, 1.3, -1.0);
/// Zebra stripes 0.5 m wide, centred on whole metres of y.
const ZEBRA: Pattern = Pattern::new(1.0, 0.5, 50.25);
/// Centre-line dashes: 3 m of paint every 9 m.
const DASHES: Pattern = Pattern::new(9.0, 3.0, 0.0);

/// The share of [a, a + width] inside [lo, hi] (`inv_width` = 1 / width).
fn overlap(a: f64, width: f64, inv_width: f64, lo: f64, hi: f64) -> f64 {
    (((a + width).min(hi) - a.max(lo)).max(0.0) * inv_width).min(1.0)
}

fn mix(a: f32, b: f32, t: f64) -> f32 {
    a + (b - a) * t as f32
}

/// Which way a face looks, for its lighting (sun from the front left, high).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Face {
    /// Normal -x, toward the camera.
    Front,
    /// Normal +y.
    Left,
    /// Normal -y.
    Right,
    /// Normal +z.
    Top,
}

impl Face {
    fn light(self) -> f32 {
        match self {
            Self::Front => 0.85,
            Self::Left => 1.0,
            Self::Right => 0.7,
            Self::Top => 1.1,
        }
    }
}

/// A face's shading, split into a factor from the position along the face (computed
/// once per column where it can be) and the height.
#[derive(Debug, Clone, Copy)]
struct Shade<'a> {
    surface: &'a Surface,
    face: Face,
    /// Where a vehicle's glass may be along the face (inset from its edges).
    glass_along: (f64, f64),
}

impl<'a> Shade<'a> {
    fn new(b: &'a Block, face: Face) -> Self {
        let glass_along = match face {
            Face::Front => (b.min[1] + 0.15, b.max[1] - 0.15),
            _ => (b.min[0] + 0.4, b.max[0] - 0.4),
        };
        Self {
            surface: &b.surface,
            face,
            glass_along,
        }
    }

    /// The factor of the position `along` the face, over a pixel footprint `width`.
    fn along(&self, along: f64, width: f64) -> f64 {
        match self.surface {
            Surface::Plain(_) => 0.0,
            Surface::Facade { .. } => {
                WINDOWS_ALONG.cover(along - width / 2.0, width, 1.0 / width.max(1e-9))
            }
            Surface::Vehicle { .. } => {
                let (lo, hi) = self.glass_along;
                f64::from(u8::from(along > lo && along < hi))
            }
        }
    }

    /// The grey at height `z` (pixel footprint `dz`, `inv_dz` = 1 / dz) given the factor
    /// along the face.
    fn grey(&self, along: f64, z: f64, dz: f64, inv_dz: f64) -> f32 {
        let base = match *self.surface {
            Surface::Plain(g) => g,
            Surface::Facade { wall, .. } if self.face == Face::Top => wall,
            Surface::Facade { wall, window } => {
                if along == 0.0 {
                    wall
                } else {
                    mix(
                        wall,
                        window,
                        along * WINDOWS_UP.cover(z - dz / 2.0, dz, inv_dz),
                    )
                }
            }
            Surface::Vehicle { body, .. } if self.face == Face::Top => body,
            Surface::Vehicle { body, glass, band } => {
                if z < 0.35 {
                    // Tyres and bumper.
                    body * 0.35
                } else {
                    let (lo, hi) = (f64::from(band.0), f64::from(band.1));
                    mix(
                        body,
                        glass,
                        along * overlap(z - dz / 2.0, dz, inv_dz, lo, hi),
                    )
                }
            }
        };
        base * self.face.light()
    }
}

/// Ground greys before haze.
const ASPHALT: f32 = 88.0;
const PAINT: f32 = 215.0;
const SIDEWALK: f32 = 150.0;
const KERB: f32 = 178.0;
const TERRAIN: f32 = 100.0;
/// Width of the kerb stones at the sidewalk's edge, m.
const KERB_STONE_M: f64 = 0.2;
/// The centre line's half width, and the edge lines' distances from the kerb, m.
const CENTRE_LINE_M: f64 = 0.06;
const EDGE_LINE_M: (f64, f64) = (0.23, 0.35);

/// One image row of ground: its geometry and what lies along it.
#[derive(Debug, Clone, Copy)]
struct GroundRow {
    ey: f64,
    cx: f64,
    /// Pixel footprint across the road, m, and its inverse.
    wy: f64,
    inv_wy: f64,
    kerb: f64,
    building: f64,
    /// The row's centre ray lands on the crossing.
    crossing_row: bool,
    /// Share of the row's footprint along the road on the crossing.
    crossing_cover: f64,
    /// Share of the row's footprint on centre-line paint.
    dash_cover: f64,
    /// The row's centre ray lands on a dash.
    dash_centre: bool,
    /// Grain amplitude at this depth.
    grain: f32,
}

impl GroundRow {
    fn y(&self, i: usize) -> f64 {
        self.ey - (i as f64 - self.cx) * self.wy
    }

    /// Column (fractional) where the ground is at `y`.
    fn u(&self, y: f64) -> f64 {
        self.cx - (y - self.ey) * self.inv_wy
    }

    /// The class at pixel `i`'s centre and its grey (before grain and haze), the paint
    /// and kerb stones averaged over the pixel's footprint.
    fn pixel(&self, i: usize) -> (u8, f32) {
        let (y, wy, inv) = (self.y(i), self.wy, self.inv_wy);
        let y0 = y - wy / 2.0;
        let ay = y.abs();
        let kerb = self.kerb;
        // The footprint folded onto |y|, for the features mirrored about the centre.
        let near = y0.abs().min((y0 + wy).abs());
        if ay >= self.building {
            (class::TERRAIN, TERRAIN)
        } else if ay >= kerb {
            let stone = if ay < kerb + KERB_STONE_M + wy {
                overlap(near, wy, inv, kerb, kerb + KERB_STONE_M)
            } else {
                0.0
            };
            (class::SIDEWALK, mix(SIDEWALK, KERB, stone))
        } else if self.crossing_row || self.crossing_cover > 0.0 {
            let stripes = ZEBRA.cover(y0, wy, inv) * self.crossing_cover;
            let class = if self.crossing_row {
                class::ZEBRA_CROSSING
            } else {
                class::ROAD
            };
            (class, mix(ASPHALT, PAINT, stripes))
        } else {
            let (edge0, edge1) = (kerb - EDGE_LINE_M.1, kerb - EDGE_LINE_M.0);
            let mut paint = 0.0;
            let mut class = class::ROAD;
            if ay < CENTRE_LINE_M + wy {
                paint += overlap(y0, wy, inv, -CENTRE_LINE_M, CENTRE_LINE_M) * self.dash_cover;
                if ay < CENTRE_LINE_M && self.dash_centre {
                    class = class::ROAD_LINE;
                }
            }
            if ay > edge0 - wy && ay < edge1 + wy {
                paint += overlap(near, wy, inv, edge0, edge1);
                if ay > edge0 && ay < edge1 {
                    class = class::ROAD_LINE;
                }
            }
            (class, mix(ASPHALT, PAINT, paint.min(1.0)))
        }
    }

    /// Columns within reach of a class boundary, a line or a kerb stone: everywhere
    /// else a run of pixels has one class and one grey.
    fn special_columns(&self) -> [bool; SIZE] {
        let mut special = [false; SIZE];
        let (kerb, wy) = (self.kerb, self.wy);
        let bands = [
            (self.building, self.building),
            (kerb, kerb + KERB_STONE_M),
            (kerb - EDGE_LINE_M.1, kerb - EDGE_LINE_M.0),
        ];
        let mut mark = |lo: f64, hi: f64| {
            // Two footprints of slack on each side cover every pixel whose footprint
            // or whose centre test can touch the band.
            let (a, b) = (self.u(hi + 2.0 * wy), self.u(lo - 2.0 * wy));
            let a = floor(a).max(0.0);
            let b = ceil(b).min((SIZE - 1) as f64);
            if a <= b {
                special[a as usize..=b as usize].fill(true);
            }
        };
        for (lo, hi) in bands {
            mark(lo, hi);
            mark(-hi, -lo);
        }
        mark(-CENTRE_LINE_M, CENTRE_LINE_M);
        special
    }
}

/// Reusable buffers for rendering frames.
#[derive(Debug, Clone)]
pub struct Renderer {
    depth: Vec<f32>,
    grey: Vec<f32>,
    semantic: Vec<u8>,
    ids: Vec<u8>,
    /// Ground grain, TILE x TILE cells (x-major), values in [-1, 1].
    texture: Vec<f32>,
    /// One row of the grain, interpolated along x for the current image row.
    grain_row: Vec<f32>,
    /// Per-column factor along the face being drawn.
    along: Vec<f64>,
}

impl Renderer {
    /// Buffers for SIZE x SIZE frames; `texture_seed` varies the ground's grain.
    pub fn new(texture_seed: u64) -> Self {
        let mut rng = Rng::new(texture_seed);
        let texture = (0..TILE * TILE)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let n = SIZE * SIZE;
        Self {
            depth: vec![0.0; n],
            grey: vec![0.0; n],
            semantic: vec![0; n],
            ids: vec![0; n],
            texture,
            grain_row: vec![0.0; TILE + 1],
            along: vec![0.0; SIZE],
        }
    }

    /// Renders `world` as the camera on its ego sees it.
    pub fn render(&mut self, world: &World, camera: &Camera, light: &Lighting) -> Frame {
        let eye = camera.eye(world.ego.front_x, world.ego.y);
        let view = View {
            fx: camera.fx(),
            fy: camera.fy(),
            cx: camera.cx(),
            cy: camera.cy(),
            ex: eye.x,
            ey: eye.y,
            ez: eye.z,
        };
        self.ground_and_sky(world, &view, light);
        for block in &world.scenery {
            self.block(block, 0, &view, light);
        }
        self.block(
            &world.occluder,
            super::world::OCCLUDER_ID as u8,
            &view,
            light,
        );
        for p in &world.pedestrians {
            self.pedestrian(p, &view, light);
        }
        // Most pixels show no actor (id 0): skipping runs of zeros keeps the histogram
        // from serialising on one counter.
        let mut visible_pixels = vec![0u32; world.pedestrians.len() + 2];
        for chunk in self.ids.chunks(16) {
            if chunk.iter().all(|&id| id == 0) {
                continue;
            }
            for &id in chunk.iter().filter(|&&id| id != 0) {
                if let Some(n) = visible_pixels.get_mut(usize::from(id)) {
                    *n += 1;
                }
            }
        }
        let gain = light.gain;
        Frame {
            image: self
                .grey
                .iter()
                .map(|&g| (g * gain + 0.5).clamp(0.0, 255.0) as u8)
                .collect(),
            semantic: self.semantic.clone(),
            visible_pixels,
        }
    }

    fn put(&mut self, k: usize, depth: f32, grey: f32, class: u8, id: u8) {
        if depth < self.depth[k] {
            self.depth[k] = depth;
            self.grey[k] = grey;
            self.semantic[k] = class;
            self.ids[k] = id;
        }
    }

    /// Interpolates the grain tile along x for a ground row at `x`.
    fn prepare_grain_row(&mut self, x: f64) {
        let gx = x / GRAIN_CELL_M;
        let fx = floor(gx);
        let t = (gx - fx) as f32;
        let x0 = (fx as i64).rem_euclid(TILE as i64) as usize;
        let x1 = (x0 + 1) % TILE;
        for k in 0..TILE {
            let a = self.texture[x0 * TILE + k];
            let b = self.texture[x1 * TILE + k];
            self.grain_row[k] = a + (b - a) * t;
        }
        self.grain_row[TILE] = self.grain_row[0];
    }

    /// Grain at `y` on the prepared row.
    fn grain(&self, y: f64) -> f32 {
        let gy = y / GRAIN_CELL_M + GRAIN_SHIFT;
        let fy = floor(gy);
        let k = (fy as usize) % TILE;
        let (a, b) = (self.grain_row[k], self.grain_row[k + 1]);
        a + (b - a) * (gy - fy) as f32
    }

    /// `base` plus grain, hazed, for a run of pixels from column `start` of a row: the
    /// grain is stepped from pixel to pixel (it is linear within a cell) rather than
    /// looked up for each.
    fn grain_run(
        &mut self,
        g: &GroundRow,
        start: usize,
        base: f32,
        haze: Haze,
        run: std::ops::Range<usize>,
    ) {
        let mut gy = g.y(start) / GRAIN_CELL_M + GRAIN_SHIFT;
        let step = g.wy / GRAIN_CELL_M;
        let mut fy = floor(gy);
        let mut k = (fy as usize) % TILE;
        for out in &mut self.grey[run] {
            while gy < fy {
                fy -= 1.0;
                k = (k + TILE - 1) % TILE;
            }
            let (a, b) = (self.grain_row[k], self.grain_row[k + 1]);
            *out = haze.apply(base + g.grain * (a + (b - a) * (gy - fy) as f32));
            gy -= step;
        }
    }

    /// Every pixel: the sky above the horizon, the ground plane below it.
    fn ground_and_sky(&mut self, world: &World, view: &View, light: &Lighting) {
        let layout = &world.layout;
        let (kerb, building) = (layout.kerb(), layout.building_line());
        let (cross0, cross1) = (layout.crossing_x, layout.crossing_end());
        for j in 0..SIZE {
            let row = j * SIZE;
            let dv = j as f64 - view.cy;
            if dv <= 0.0 {
                let t = (j as f32 / view.cy as f32).min(1.0);
                let grey = light.sky_top + (light.sky_horizon - light.sky_top) * t;
                self.depth[row..row + SIZE].fill(f32::INFINITY);
                self.grey[row..row + SIZE].fill(grey);
                self.semantic[row..row + SIZE].fill(class::SKY);
                self.ids[row..row + SIZE].fill(0);
                continue;
            }
            let z = view.fy * view.ez / dv;
            let x = view.ex + z;
            // The row's footprint along the road, for the dashes and the crossing's edges.
            let x_near = view.ex + view.fy * view.ez / (dv + 0.5);
            let x_far = if dv > 0.5 {
                view.ex + view.fy * view.ez / (dv - 0.5)
            } else {
                x + 1000.0
            };
            let (row_len, inv_row_len) = (x_far - x_near, 1.0 / (x_far - x_near));
            let crossing_cover = overlap(x_near, row_len, inv_row_len, cross0, cross1);
            let g = GroundRow {
                ey: view.ey,
                cx: view.cx,
                wy: z / view.fx,
                inv_wy: view.fx / z,
                kerb,
                building,
                crossing_row: (cross0..=cross1).contains(&x),
                crossing_cover,
                dash_cover: DASHES.cover(x_near, row_len, inv_row_len) * (1.0 - crossing_cover),
                dash_centre: DASHES.cover(x, 0.0, 0.0) > 0.5,
                grain: (GRAIN_GREY * (1.0 - z / GRAIN_FADE_M) as f32).max(0.0),
            };
            if g.grain > 0.0 {
                self.prepare_grain_row(x);
            }
            let w = light.haze_at(z);
            self.depth[row..row + SIZE].fill(z as f32);
            self.ids[row..row + SIZE].fill(0);
            // Pixels near a class boundary or a marking take the exact per-pixel path;
            // the uniform runs between them are filled in tight loops.
            let special = g.special_columns();
            let mut i = 0;
            while i < SIZE {
                if special[i] || g.crossing_cover > 0.0 {
                    let (class, grey) = g.pixel(i);
                    let grey = grey + g.grain * self.grain(g.y(i));
                    self.semantic[row + i] = class;
                    self.grey[row + i] = w.apply(grey);
                    i += 1;
                    continue;
                }
                let start = i;
                while i < SIZE && !special[i] {
                    i += 1;
                }
                let (class, base) = g.pixel(start);
                self.semantic[row + start..row + i].fill(class);
                if g.grain > 0.0 {
                    self.grain_run(&g, start, base, w, row + start..row + i);
                } else {
                    self.grey[row + start..row + i].fill(w.apply(base));
                }
            }
        }
    }

    /// The faces of a box that look toward the camera.
    fn block(&mut self, b: &Block, id: u8, view: &View, light: &Lighting) {
        let xa = b.min[0].max(view.ex + NEAR);
        let xb = b.max[0];
        if xa >= xb {
            return;
        }
        // The face across the road, when it is in front of the camera (not clipped).
        if b.min[0] >= view.ex + NEAR {
            let z = b.min[0] - view.ex;
            let cols = span(view.u(b.max[1], z), view.u(b.min[1], z), false);
            let rows = span(view.v(b.max[2], z), view.v(b.min[2], z), false);
            if let (Some((i0, i1)), Some((j0, j1))) = (cols, rows) {
                let shade = Shade::new(b, Face::Front);
                let (d_along, dz, inv_dz) = (z / view.fx, z / view.fy, view.fy / z);
                for i in i0..=i1 {
                    let y = view.ey - (i as f64 - view.cx) * d_along;
                    self.along[i] = shade.along(y, d_along);
                }
                let (w, depth) = (light.haze_at(z), z as f32);
                for j in j0..=j1 {
                    let h = view.ez - (j as f64 - view.cy) * dz;
                    for i in i0..=i1 {
                        let g = w.apply(shade.grey(self.along[i], h, dz, inv_dz));
                        self.put(j * SIZE + i, depth, g, b.class, id);
                    }
                }
            }
        }
        // The face along the road on the camera's side.
        let side = if view.ey > b.max[1] {
            Some((b.max[1], Face::Left))
        } else if view.ey < b.min[1] {
            Some((b.min[1], Face::Right))
        } else {
            None
        };
        if let Some((y, face)) = side {
            let lateral = y - view.ey;
            let shade = Shade::new(b, face);
            let (ua, ub) = (view.u(y, xa - view.ex), view.u(y, xb - view.ex));
            if let Some((i0, i1)) = span(ua.min(ub), ua.max(ub), false) {
                for i in i0..=i1 {
                    let du = i as f64 - view.cx;
                    if du * lateral >= 0.0 {
                        continue;
                    }
                    let z = -view.fx * lateral / du;
                    if z < xa - view.ex || z > xb - view.ex {
                        continue;
                    }
                    let Some((j0, j1)) = span(view.v(b.max[2], z), view.v(b.min[2], z), false)
                    else {
                        continue;
                    };
                    // Footprint along the face: |dz/du| = z^2 / (fx |lateral|).
                    let along = shade.along(view.ex + z, z * z / (view.fx * lateral.abs()));
                    let (dz, inv_dz) = (z / view.fy, view.fy / z);
                    let (w, depth) = (light.haze_at(z), z as f32);
                    for j in j0..=j1 {
                        let h = view.ez - (j as f64 - view.cy) * dz;
                        let g = w.apply(shade.grey(along, h, dz, inv_dz));
                        self.put(j * SIZE + i, depth, g, b.class, id);
                    }
                }
            }
        }
        // The top, when the camera is above it.
        let top = b.max[2];
        if view.ez > top {
            let drop = view.ez - top;
            let shade = Shade::new(b, Face::Top);
            let grey = shade.grey(0.0, top, 0.0, 0.0);
            let (dv0, dv1) = (
                view.fy * drop / (xb - view.ex),
                view.fy * drop / (xa - view.ex),
            );
            if let Some((j0, j1)) = span(view.cy + dv0, view.cy + dv1, false) {
                for j in j0..=j1 {
                    let dv = j as f64 - view.cy;
                    if dv <= 0.0 {
                        continue;
                    }
                    let z = view.fy * drop / dv;
                    let Some((i0, i1)) = span(view.u(b.max[1], z), view.u(b.min[1], z), false)
                    else {
                        continue;
                    };
                    let (g, depth) = (light.haze_at(z).apply(grey), z as f32);
                    for i in i0..=i1 {
                        self.put(j * SIZE + i, depth, g, b.class, id);
                    }
                }
            }
        }
    }

    /// A pedestrian as a flat figure facing the camera.
    fn pedestrian(&mut self, p: &Pedestrian, view: &View, light: &Lighting) {
        let z = p.x - view.ex;
        if z < NEAR {
            return;
        }
        let h = p.height;
        let scale = h / 1.75;
        // Seen from the side when walking across the view: narrower, legs apart in stride.
        let side_view = p.vy.abs() > p.vx.abs() && p.vy.abs() > 0.1;
        let torso = if side_view { 0.15 } else { 0.22 } * scale;
        let legs_apart = if side_view {
            // A triangle wave of the distance walked: one stride per 1.4 m.
            let phase = p.walked / 1.4;
            0.04 + 0.2 * (2.0 * (phase - floor(phase)) - 1.0).abs()
        } else {
            0.09
        } * scale;
        let leg = 0.065 * scale;
        let head = 0.1 * scale;
        // Narrower than two pixels: a one-column spine at the centre keeps the head's
        // rows (and so the figure's full height) when the head is thinner than a pixel.
        let spine = 2.0 * torso * view.fx / z < 2.0;
        let parts = [
            (
                p.y - legs_apart - leg,
                p.y - legs_apart + leg,
                0.0,
                0.5 * h,
                p.look.legs,
                false,
            ),
            (
                p.y + legs_apart - leg,
                p.y + legs_apart + leg,
                0.0,
                0.5 * h,
                p.look.legs,
                false,
            ),
            (
                p.y - torso,
                p.y + torso,
                0.48 * h,
                0.87 * h,
                p.look.torso,
                false,
            ),
            (p.y - head, p.y + head, 0.86 * h, h, p.look.head, false),
            (p.y, p.y, 0.0, 0.5 * h, p.look.legs, spine),
            (p.y, p.y, 0.48 * h, 0.87 * h, p.look.torso, spine),
            (p.y, p.y, 0.86 * h, h, p.look.head, spine),
        ];
        let id = u8::try_from(p.id).unwrap_or(u8::MAX);
        let (w, depth) = (light.haze_at(z), z as f32);
        for (left, right, bottom, top, grey, one_column) in parts {
            if left == right && !one_column {
                continue;
            }
            let cols = span(view.u(right, z), view.u(left, z), one_column);
            let rows = span(view.v(top, z), view.v(bottom, z), false);
            let (Some((i0, i1)), Some((j0, j1))) = (cols, rows) else {
                continue;
            };
            let g = w.apply(grey);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    self.put(j * SIZE + i, depth, g, class::PEDESTRIAN, id);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::world::{Dynamics, Ego, Layout, Look};
    use super::*;

    fn ped(id: u32, x: f64, y: f64, height: f64) -> Pedestrian {
        let look = Look {
            head: 120.0,
            torso: 60.0,
            legs: 40.0,
        };
        super::super::scenario::pedestrian(id, x, y, height, look)
    }

    fn van(front_x: f64) -> Block {
        Block {
            min: [front_x - 5.9, -3.1, 0.0],
            max: [front_x, -1.1, 2.6],
            class: class::TRUCK,
            surface: Surface::Vehicle {
                body: 200.0,
                glass: 40.0,
                band: (1.3, 2.0),
            },
        }
    }

    /// An empty road with the ego's bumper at x = 0 and the van parked far away.
    fn world(pedestrians: Vec<Pedestrian>, occluder: Block) -> World {
        let layout = Layout::default();
        World {
            ego: Ego::new(0.0, layout.ego_lane(), 0.0),
            layout,
            dynamics: Dynamics::default(),
            occluder,
            pedestrians,
            scenery: vec![],
            time_s: 0.0,
        }
    }

    fn render(w: &World) -> Frame {
        Renderer::new(1).render(w, &Camera::default(), &Lighting::default())
    }

    /// (top, bottom, left, right) of the pixels of `class`.
    fn bounds(map: &[u8], class: u8) -> Option<(usize, usize, usize, usize)> {
        let mut b: Option<(usize, usize, usize, usize)> = None;
        for (k, _) in map.iter().enumerate().filter(|(_, c)| **c == class) {
            let (i, j) = (k % SIZE, k / SIZE);
            b = Some(match b {
                None => (j, j, i, i),
                Some((t, bo, l, r)) => (t.min(j), bo.max(j), l.min(i), r.max(i)),
            });
        }
        b
    }

    fn far_van() -> Block {
        van(-50.0)
    }

    #[test]
    fn pinhole_distance_of_a_rendered_pedestrian_is_within_10_percent() {
        let cam = Camera::default();
        for depth in [5.0, 7.5, 10.0, 15.0, 20.0, 25.0, 30.0] {
            for lateral in [0.0, -2.0] {
                let eye_x = cam.mount.x; // the bumper is at 0
                let w = world(vec![ped(2, eye_x + depth, 1.625 + lateral, 1.7)], far_van());
                let frame = render(&w);
                let (top, bottom, ..) = bounds(&frame.semantic, class::PEDESTRIAN).unwrap();
                let h = (bottom - top + 1) as f64;
                let estimate = 1.7 * cam.fy() / h;
                assert!(
                    (estimate - depth).abs() <= 0.1 * depth,
                    "at {depth} m: {h} px -> {estimate:.2} m"
                );
                assert_eq!(
                    frame.visible_pixels[2] as usize,
                    frame
                        .semantic
                        .iter()
                        .filter(|&&c| c == class::PEDESTRIAN)
                        .count()
                );
            }
        }
    }

    fn band_below(map: &[u8], class: u8) -> (usize, usize) {
        let (_, bottom, left, right) = bounds(map, class).unwrap();
        let (mut road, mut sidewalk) = (0, 0);
        for j in bottom + 1..(bottom + 11).min(SIZE) {
            for i in left..=right {
                match map[j * SIZE + i] {
                    1 | 24 | 27 => road += 1,
                    2 => sidewalk += 1,
                    _ => {}
                }
            }
        }
        (road, sidewalk)
    }

    #[test]
    fn a_pedestrian_on_the_road_has_road_below_and_one_on_the_sidewalk_sidewalk() {
        let cam = Camera::default();
        for depth in [6.0, 12.0, 20.0] {
            // On the road: in the ego's lane, on the centre line, in the right lane, on
            // the crossing.
            for (x, y) in [(depth, 1.6), (depth, 0.0), (depth, -2.0), (61.0, 0.5)] {
                let w = world(vec![ped(2, x + cam.mount.x, y, 1.7)], far_van());
                let (road, sidewalk) = band_below(&render(&w).semantic, class::PEDESTRIAN);
                assert!(
                    road > sidewalk && road > 0,
                    "({x}, {y}): {road} vs {sidewalk}"
                );
            }
        }
        // On either sidewalk, away from the kerb (and inside the 90 degree view).
        for depth in [10.0, 15.0, 20.0] {
            for y in [5.5, -5.5, -6.5] {
                let w = world(vec![ped(2, depth + cam.mount.x, y, 1.7)], far_van());
                let (road, sidewalk) = band_below(&render(&w).semantic, class::PEDESTRIAN);
                assert!(sidewalk > road, "({depth}, {y}): {road} vs {sidewalk}");
            }
        }
    }

    #[test]
    fn the_van_hides_a_pedestrian_behind_it_by_depth_and_covers_5_percent_when_near() {
        let cam = Camera::default();
        // Van rear 6 m ahead of the camera; a pedestrian just beyond its front, in line.
        let rear = cam.mount.x + 6.0;
        let w = world(vec![ped(2, rear + 6.5, -2.1, 1.7)], van(rear + 5.9));
        let frame = render(&w);
        assert_eq!(frame.visible_pixels[2], 0);
        let van_px = frame
            .semantic
            .iter()
            .filter(|&&c| c == class::TRUCK)
            .count();
        assert!(van_px as f64 >= 0.05 * (SIZE * SIZE) as f64, "{van_px}");
        assert_eq!(frame.visible_pixels[1] as usize, van_px);
        // The same pedestrian in front of the van is drawn over it.
        let w = world(vec![ped(2, rear - 1.0, -2.1, 1.7)], van(rear + 5.9));
        assert!(render(&w).visible_pixels[2] > 100);
    }

    #[test]
    fn sky_above_the_horizon_ground_below_crossing_ahead() {
        let mut w = world(vec![], far_van());
        w.ego.front_x = 45.0;
        let frame = render(&w);
        let at = |i: usize, j: usize| frame.semantic[j * SIZE + i];
        assert_eq!(at(112, 0), class::SKY);
        assert_eq!(at(112, 111), class::SKY);
        assert_eq!(at(100, 223), class::ROAD);
        let crossing = frame
            .semantic
            .iter()
            .filter(|&&c| c == class::ZEBRA_CROSSING)
            .count();
        assert!(crossing >= 50, "{crossing}");
        assert!(frame.semantic.contains(&class::SIDEWALK));
        assert!(frame.semantic.contains(&class::ROAD_LINE));
        // Zebra stripes show in the grey image: light and dark pixels in the crossing.
        let greys: Vec<u8> = frame
            .semantic
            .iter()
            .zip(&frame.image)
            .filter(|(c, _)| **c == class::ZEBRA_CROSSING)
            .map(|(_, g)| *g)
            .collect();
        let (lo, hi) = (greys.iter().min().unwrap(), greys.iter().max().unwrap());
        assert!(hi - lo > 60, "{lo}..{hi}");
    }

    #[test]
    fn coverage_helpers() {
        let half = Pattern::new(1.0, 0.5, 0.0);
        assert_eq!(half.cover(0.0, 1.0, 1.0), 0.5);
        assert_eq!(half.cover(0.25, 0.0, 0.0), 1.0);
        assert_eq!(half.cover(0.75, 0.0, 0.0), 0.0);
        assert!((half.cover(0.25, 0.5, 2.0) - 0.5).abs() < 1e-12);
        assert!((half.cover(-3.75, 0.5, 2.0) - 0.5).abs() < 1e-12);
        // Zebra stripes are centred on whole metres across the road.
        assert_eq!(ZEBRA.cover(0.0, 0.0, 0.0), 1.0);
        assert_eq!(ZEBRA.cover(-2.0, 0.0, 0.0), 1.0);
        assert_eq!(ZEBRA.cover(0.5, 0.0, 0.0), 0.0);
        assert_eq!(overlap(0.0, 2.0, 0.5, 1.0, 5.0), 0.5);
        for x in [-2.5, -2.0, -0.3, 0.0, 0.7, 3.0, 1e6] {
            assert_eq!(floor(x), x.floor());
            assert_eq!(ceil(x), x.ceil());
        }
        assert_eq!(span(1.2, 3.7, false), Some((2, 3)));
        assert_eq!(span(1.2, 1.7, false), None);
        assert_eq!(span(1.2, 1.7, true), Some((1, 1)));
        assert_eq!(span(-5.0, -1.0, true), None);
    }
}
