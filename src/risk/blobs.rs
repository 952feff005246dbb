//! Pedestrian blobs: 8-connected components of pedestrian pixels, their bounding box, and
//! the surface in the band of rows below them; plus the crossing and vehicle pixel counts,
//! all in one pass over the map.

use crate::config::Classes;
use crate::map::ClassMap;

const PEDESTRIAN: u8 = 1;
const ROAD: u8 = 2;
const SIDEWALK: u8 = 4;
const CROSSING: u8 = 8;
const VEHICLE: u8 = 16;

/// Class id to group bits: the risk tracker sees groups, not classes.
#[derive(Debug, Clone)]
pub struct ClassGroups {
    bits: [u8; 256],
    pedestrian: Vec<ClassRange>,
    crossing: Vec<ClassRange>,
    vehicle: Vec<ClassRange>,
}

/// A run of consecutive class ids, `first..=first + span`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ClassRange {
    first: u8,
    span: u8,
}

/// The classes of a group as runs of consecutive ids (vehicles 14..=19 are one run).
fn ranges(bits: &[u8; 256], bit: u8) -> Vec<ClassRange> {
    let mut out: Vec<ClassRange> = Vec::new();
    for c in 0..=255u8 {
        if bits[usize::from(c)] & bit == 0 {
            continue;
        }
        match out.last_mut() {
            Some(r) if usize::from(r.first) + usize::from(r.span) + 1 == usize::from(c) => {
                r.span += 1
            }
            _ => out.push(ClassRange { first: c, span: 0 }),
        }
    }
    out
}

/// Pixels of `row` whose class lies in one of `ranges`. Written as a plain compare and
/// sum over at most 255 bytes at a time so the compiler turns it into vector code.
fn count_in(row: &[u8], ranges: &[ClassRange]) -> u32 {
    ranges
        .iter()
        .map(|r| {
            row.chunks(255)
                .map(|c| {
                    let n = c
                        .iter()
                        .fold(0u8, |n, &b| n + u8::from(b.wrapping_sub(r.first) <= r.span));
                    u32::from(n)
                })
                .sum::<u32>()
        })
        .sum()
}

impl ClassGroups {
    /// The lookup table of a configuration's class groups.
    pub fn new(classes: &Classes) -> Self {
        let mut bits = [0u8; 256];
        for (group, bit) in [
            (&classes.pedestrian, PEDESTRIAN),
            (&classes.road_surface, ROAD),
            (&classes.sidewalk, SIDEWALK),
            (&classes.crossing, CROSSING),
            (&classes.vehicle, VEHICLE),
        ] {
            for &id in group {
                bits[usize::from(id)] |= bit;
            }
        }
        Self {
            pedestrian: ranges(&bits, PEDESTRIAN),
            crossing: ranges(&bits, CROSSING),
            vehicle: ranges(&bits, VEHICLE),
            bits,
        }
    }

    fn of(&self, class: u8) -> u8 {
        self.bits[usize::from(class)]
    }

    /// Whether `class` is a vehicle class.
    pub fn is_vehicle(&self, class: u8) -> bool {
        self.of(class) & VEHICLE != 0
    }

    /// Whether `class` is road surface (the carriageway, crossings among it).
    pub fn is_road(&self, class: u8) -> bool {
        self.of(class) & (ROAD | CROSSING) != 0
    }

    /// Whether `class` is a crossing class.
    pub fn is_crossing(&self, class: u8) -> bool {
        self.of(class) & CROSSING != 0
    }
}

/// One pedestrian blob.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Blob {
    /// Number of pixels.
    pub pixels: u32,
    /// Highest row (smallest y).
    pub top: u32,
    /// Lowest row (largest y).
    pub bottom: u32,
    /// Leftmost column.
    pub left: u32,
    /// Rightmost column.
    pub right: u32,
    /// Road-surface pixels in the probe band below the blob.
    pub road_below: u32,
    /// Sidewalk pixels in the probe band below the blob.
    pub sidewalk_below: u32,
    /// Crossing pixels in the probe band below the blob (also road surface when the
    /// crossing classes are).
    pub crossing_below: u32,
    /// The blob's lowest row is the image's last row: no band, right in front of the car.
    pub at_bottom_edge: bool,
}

impl Blob {
    /// Height in pixels: lowest row - highest row + 1.
    pub fn height(&self) -> u32 {
        self.bottom - self.top + 1
    }

    /// On the road: more road surface than sidewalk below it, or at the bottom edge.
    pub fn on_road(&self) -> bool {
        self.at_bottom_edge || self.road_below > self.sidewalk_below
    }

    /// Where it stands, for people: on the road, and there on a crossing when crossing
    /// pixels are most of the surface below it; else on the sidewalk.
    pub fn level(&self) -> Level {
        if !self.on_road() {
            Level::Sidewalk
        } else if 2 * self.crossing_below > self.road_below.max(self.crossing_below) {
            Level::Crossing
        } else {
            Level::Road
        }
    }
}

/// Where a pedestrian blob stands ([`Blob::level`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// On the road (F_p high).
    Road,
    /// On the road, on a crossing (F_p high).
    Crossing,
    /// On the sidewalk (F_p low).
    Sidewalk,
}

impl Level {
    /// `road`, `crossing` or `sidewalk`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Road => "road",
            Self::Crossing => "crossing",
            Self::Sidewalk => "sidewalk",
        }
    }
}

/// What one pass over a map finds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scene {
    /// Pedestrian blobs of at least `min_blob_pixels` pixels.
    pub blobs: Vec<Blob>,
    /// Crossing pixels in the map.
    pub crossing_pixels: u32,
    /// Vehicle pixels in the map.
    pub vehicle_pixels: u32,
    /// All pixels in the map.
    pub total_pixels: u32,
}

/// Reusable scratch space for the component search, so a frame allocates nothing.
#[derive(Debug, Default)]
pub struct BlobFinder {
    /// Per pixel: the generation that last visited it.
    seen: Vec<u32>,
    generation: u32,
    stack: Vec<u32>,
    /// Rows holding pedestrian pixels in the current map.
    rows: Vec<usize>,
}

impl BlobFinder {
    /// Scans `map`: counts crossing and vehicle pixels and finds pedestrian blobs of at
    /// least `min_pixels` pixels, probing `probe_rows` rows below each.
    ///
    /// Each row is counted with vectorised compares (a handful of class runs), noting
    /// the rows that hold pedestrian pixels; components are grown only from those rows.
    pub fn scan(
        &mut self,
        map: &ClassMap,
        groups: &ClassGroups,
        min_pixels: u32,
        probe_rows: u32,
    ) -> Scene {
        let n = map.size;
        let total = n * n;
        let mut scene = Scene {
            total_pixels: total as u32,
            ..Scene::default()
        };
        self.rows.clear();
        for (y, row) in map.data.chunks_exact(n).enumerate() {
            scene.crossing_pixels += count_in(row, &groups.crossing);
            scene.vehicle_pixels += count_in(row, &groups.vehicle);
            if count_in(row, &groups.pedestrian) > 0 {
                self.rows.push(y);
            }
        }
        if self.rows.is_empty() {
            return scene;
        }
        if self.seen.len() != total {
            self.seen = vec![0; total];
            self.generation = 0;
        }
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.seen.fill(0);
            self.generation = 1;
        }
        let generation = self.generation;
        let rows = std::mem::take(&mut self.rows);
        for &y in &rows {
            for i in y * n..(y + 1) * n {
                if groups.of(map.data[i]) & PEDESTRIAN == 0 || self.seen[i] == generation {
                    continue;
                }
                let mut blob = self.flood(map, groups, i, generation);
                if blob.pixels >= min_pixels {
                    probe_surface(&mut blob, map, groups, probe_rows);
                    scene.blobs.push(blob);
                }
            }
        }
        self.rows = rows;
        scene
    }

    /// Marks and measures the 8-connected pedestrian component containing `start`.
    fn flood(
        &mut self,
        map: &ClassMap,
        groups: &ClassGroups,
        start: usize,
        generation: u32,
    ) -> Blob {
        let c = component(
            (&map.data, map.size),
            start,
            |class| groups.of(class) & PEDESTRIAN != 0,
            &mut self.seen,
            generation,
            &mut self.stack,
        );
        Blob {
            pixels: c.pixels,
            top: c.top,
            bottom: c.bottom,
            left: c.left,
            right: c.right,
            road_below: 0,
            sidewalk_below: 0,
            crossing_below: 0,
            at_bottom_edge: false,
        }
    }
}

/// An 8-connected component's size and bounding box (inclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Component {
    /// Pixels.
    pub pixels: u32,
    /// Leftmost column.
    pub left: u32,
    /// Highest row.
    pub top: u32,
    /// Rightmost column.
    pub right: u32,
    /// Lowest row.
    pub bottom: u32,
}

/// Grows the 8-connected component of the pixels whose class is a `member` from
/// `start` in `classes`, a square of side `n` row after row (a [`ClassMap`]'s data),
/// marking each pixel it takes with `mark` in `seen` (one entry a pixel; pixels already
/// marked are taken as visited). `stack` is scratch space.
pub fn component(
    (classes, n): (&[u8], usize),
    start: usize,
    member: impl Fn(u8) -> bool,
    seen: &mut [u32],
    mark: u32,
    stack: &mut Vec<u32>,
) -> Component {
    let (x0, y0) = ((start % n) as u32, (start / n) as u32);
    let mut c = Component {
        pixels: 0,
        left: x0,
        top: y0,
        right: x0,
        bottom: y0,
    };
    seen[start] = mark;
    stack.clear();
    stack.push(start as u32);
    while let Some(p) = stack.pop() {
        let p = p as usize;
        let (x, y) = (p % n, p / n);
        c.pixels += 1;
        c.top = c.top.min(y as u32);
        c.bottom = c.bottom.max(y as u32);
        c.left = c.left.min(x as u32);
        c.right = c.right.max(x as u32);
        for ny in y.saturating_sub(1)..=(y + 1).min(n - 1) {
            for nx in x.saturating_sub(1)..=(x + 1).min(n - 1) {
                let q = ny * n + nx;
                if seen[q] != mark && member(classes[q]) {
                    seen[q] = mark;
                    stack.push(q as u32);
                }
            }
        }
    }
    c
}

/// Counts road and sidewalk pixels in the `rows` rows directly below the blob, over its
/// column span, clipped at the image's bottom edge.
fn probe_surface(blob: &mut Blob, map: &ClassMap, groups: &ClassGroups, rows: u32) {
    let last_row = map.size as u32 - 1;
    if blob.bottom == last_row {
        blob.at_bottom_edge = true;
        return;
    }
    let first = blob.bottom + 1;
    let end = (blob.bottom + rows).min(last_row);
    for y in first..=end {
        let row = &map.data[y as usize * map.size..][blob.left as usize..=blob.right as usize];
        for &class in row {
            let g = groups.of(class);
            blob.road_below += u32::from(g & ROAD != 0);
            blob.sidewalk_below += u32::from(g & SIDEWALK != 0);
            blob.crossing_below += u32::from(g & CROSSING != 0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn groups() -> ClassGroups {
        ClassGroups::new(&Classes::default())
    }

    fn scan(map: &ClassMap) -> Scene {
        BlobFinder::default().scan(map, &groups(), 12, 10)
    }

    #[test]
    fn diagonal_pixels_join_one_blob() {
        let mut m = ClassMap::filled(32, 1);
        for i in 0..12 {
            m.data.make_mut()[i * 32 + i] = 12; // a diagonal line: 8-connected, not 4-connected
        }
        let s = scan(&m);
        assert_eq!(s.blobs.len(), 1);
        assert_eq!(s.blobs[0].pixels, 12);
        assert_eq!((s.blobs[0].top, s.blobs[0].bottom), (0, 11));
    }

    #[test]
    fn blobs_below_min_pixels_are_ignored() {
        let mut m = ClassMap::filled(32, 1);
        m.paint(2, 2, 11, 1, 12); // 11 pixels
        m.paint(20, 2, 3, 4, 12); // 12 pixels
        let s = scan(&m);
        assert_eq!(s.blobs.len(), 1);
        assert_eq!(s.blobs[0].left, 20);
    }

    #[test]
    fn surface_band_decides_road_or_sidewalk() {
        let mut m = ClassMap::filled(64, 2); // all sidewalk
        m.paint(10, 10, 4, 10, 12); // pedestrian rows 10..=19, cols 10..=13
        m.paint(10, 20, 4, 6, 1); // 6 rows of road directly below, then sidewalk
        let s = scan(&m);
        let b = s.blobs[0];
        assert_eq!((b.road_below, b.sidewalk_below), (24, 16));
        assert!(b.on_road());
        // Road markings and the crossing count as road surface.
        m.paint(10, 20, 4, 6, 24);
        assert!(scan(&m).blobs[0].on_road());
        m.paint(10, 20, 4, 4, 1); // 4 road rows vs 6 sidewalk rows
        m.paint(10, 24, 4, 6, 2);
        assert!(!scan(&m).blobs[0].on_road());
    }

    #[test]
    fn band_is_clipped_and_bottom_row_is_in_front() {
        let mut m = ClassMap::filled(32, 2);
        m.paint(4, 20, 3, 9, 12); // bottom row 28: 3 rows left below
        m.paint(4, 29, 3, 3, 1);
        let b = scan(&m).blobs[0];
        assert_eq!((b.road_below, b.sidewalk_below), (9, 0));
        let mut m = ClassMap::filled(32, 2);
        m.paint(4, 22, 3, 10, 12); // reaches the last row
        let b = scan(&m).blobs[0];
        assert!(b.at_bottom_edge && b.on_road());
    }

    #[test]
    fn counts_crossing_and_vehicle_pixels() {
        let mut m = ClassMap::filled(32, 1);
        m.paint(0, 0, 10, 5, 27);
        m.paint(0, 10, 4, 4, 14);
        m.paint(10, 10, 2, 2, 19);
        let s = scan(&m);
        assert_eq!(
            (s.crossing_pixels, s.vehicle_pixels, s.total_pixels),
            (50, 20, 1024)
        );
        assert!(s.blobs.is_empty());
    }

    #[test]
    fn finder_is_reusable_across_frames() {
        let mut f = BlobFinder::default();
        let mut m = ClassMap::filled(16, 1);
        m.paint(2, 2, 4, 4, 12);
        assert_eq!(f.scan(&m, &groups(), 12, 10).blobs.len(), 1);
        assert_eq!(f.scan(&m, &groups(), 12, 10).blobs.len(), 1);
        assert!(
            f.scan(&ClassMap::filled(16, 1), &groups(), 12, 10)
                .blobs
                .is_empty()
        );
    }
}
