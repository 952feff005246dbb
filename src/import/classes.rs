//! Colour tables: a dataset's label colours onto harl's taxonomy (METHOD.md section 2).
//!
//! A table is data (`schemas/<dataset>_classes.toml`): a `name`, the `taxonomy`
//! (`harl28`), and `classes`, each `{ colour = "#rrggbb", name, id, why }`. The A2D2
//! table is built in ([`A2D2`]); `--class-map FILE` reads another of the same shape.
//! [`ClassTable::convert`] turns label pixels into class ids; a colour not in the table
//! becomes Unlabeled (0) and is counted in [`Unknown`].

use std::collections::BTreeMap;

use serde::Deserialize;
use sha2::Digest as _;

use super::ImportError;

/// The built-in A2D2 table.
pub const A2D2: &str = include_str!("../../schemas/a2d2_classes.toml");
/// How the built-in A2D2 table is named in messages and metadata.
pub const A2D2_SOURCE: &str = "schemas/a2d2_classes.toml (built in)";
/// The only taxonomy harl's rules know.
pub const TAXONOMY: &str = "harl28";
/// The class id of pixels whose colour is not in the table.
pub const UNLABELED: u8 = 0;
/// Distinct unknown colours counted one by one; the rest are summed.
const MAX_TRACKED: usize = 32;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TableFile {
    name: String,
    taxonomy: String,
    classes: Vec<EntryFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryFile {
    colour: String,
    name: String,
    id: i64,
    #[serde(default)]
    why: String,
}

/// One class of the dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Class {
    /// Its label colour.
    pub colour: [u8; 3],
    /// The dataset's name for it.
    pub name: String,
    /// The taxonomy id it maps to.
    pub id: u8,
    /// Why that id.
    pub why: String,
}

/// A validated colour table.
#[derive(Debug, Clone)]
pub struct ClassTable {
    /// The table's name (for example `a2d2`).
    pub name: String,
    /// Where it came from.
    pub source: String,
    /// sha256 of the table's text, hex.
    pub sha256: String,
    /// The classes, in file order.
    pub classes: Vec<Class>,
    /// (colour key, id), sorted by key for lookups.
    sorted: Vec<(u32, u8)>,
}

/// Parses `#rrggbb` (either case).
pub fn parse_colour(text: &str) -> Option<[u8; 3]> {
    let hex = text.strip_prefix('#')?;
    if hex.len() != 6 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let byte = |i: usize| u8::from_str_radix(&hex[i..i + 2], 16).ok();
    Some([byte(0)?, byte(2)?, byte(4)?])
}

/// `#rrggbb` of a colour.
pub fn colour_hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn key(c: [u8; 3]) -> u32 {
    (u32::from(c[0]) << 16) | (u32::from(c[1]) << 8) | u32::from(c[2])
}

fn unkey(k: u32) -> [u8; 3] {
    [(k >> 16) as u8, (k >> 8) as u8, k as u8]
}

impl ClassTable {
    /// Parses and validates a table; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<Self, ImportError> {
        let bad = |entry: String, expected: &str, found: String| ImportError::ClassMap {
            file: source.to_string(),
            entry,
            expected: expected.to_string(),
            found,
        };
        let file: TableFile = toml::from_str(text).map_err(|e| {
            bad(
                "file".into(),
                "a class map (name, taxonomy, classes = [{ colour, name, id, why }])",
                e.to_string().trim_end().replace('\n', " "),
            )
        })?;
        if file.taxonomy != TAXONOMY {
            return Err(bad(
                "taxonomy".into(),
                &format!("\"{TAXONOMY}\" (METHOD.md section 2)"),
                format!("{:?}", file.taxonomy),
            ));
        }
        if file.classes.is_empty() {
            return Err(bad("classes".into(), "at least one class", "none".into()));
        }
        let count = i64::from(crate::config::Classes::default().count);
        let mut classes = Vec::with_capacity(file.classes.len());
        let mut sorted: Vec<(u32, u8)> = Vec::with_capacity(file.classes.len());
        for (i, e) in file.classes.into_iter().enumerate() {
            let entry = format!("classes[{i}] ({:?})", e.name);
            let colour = parse_colour(&e.colour)
                .ok_or_else(|| bad(entry.clone(), "a colour #rrggbb", format!("{:?}", e.colour)))?;
            if !(0..count).contains(&e.id) {
                return Err(bad(
                    entry,
                    &format!("a taxonomy id in 0..={}", count - 1),
                    e.id.to_string(),
                ));
            }
            if let Some(first) = classes.iter().find(|c: &&Class| c.colour == colour) {
                return Err(bad(
                    entry,
                    "each colour once",
                    format!("{} already given to {:?}", colour_hex(colour), first.name),
                ));
            }
            let id = e.id as u8;
            sorted.push((key(colour), id));
            classes.push(Class {
                colour,
                name: e.name,
                id,
                why: e.why,
            });
        }
        sorted.sort_unstable();
        Ok(Self {
            name: file.name,
            source: source.to_string(),
            sha256: format!("{:x}", sha2::Sha256::digest(text.as_bytes())),
            classes,
            sorted,
        })
    }

    /// The built-in A2D2 table.
    pub fn a2d2() -> Result<Self, ImportError> {
        Self::parse(A2D2, A2D2_SOURCE)
    }

    /// The taxonomy id of a colour, if the table has it.
    pub fn id_of(&self, colour: [u8; 3]) -> Option<u8> {
        self.lookup(key(colour))
    }

    fn lookup(&self, k: u32) -> Option<u8> {
        self.sorted
            .binary_search_by_key(&k, |&(c, _)| c)
            .ok()
            .map(|i| self.sorted[i].1)
    }

    /// The classes of `listed` (colour to name, as a dataset's own class list) that the
    /// table lacks, as (`#rrggbb`, name).
    pub fn missing_from(&self, listed: &BTreeMap<String, String>) -> Vec<(String, String)> {
        listed
            .iter()
            .filter(|(colour, _)| parse_colour(colour).is_none_or(|c| self.id_of(c).is_none()))
            .map(|(c, n)| (c.clone(), n.clone()))
            .collect()
    }

    /// Converts label pixels (`channels` bytes each, red green blue first; a fourth,
    /// alpha, is ignored) to class ids, replacing `out`, and counts unknown colours.
    /// `channels` other than 3 and 4 give an empty map.
    pub fn convert(
        &self,
        pixels: &[u8],
        channels: usize,
        out: &mut Vec<u8>,
        unknown: &mut Unknown,
    ) {
        out.clear();
        match channels {
            3 => self.convert_n::<3>(pixels, out, unknown),
            4 => self.convert_n::<4>(pixels, out, unknown),
            _ => {}
        }
    }

    fn convert_n<const N: usize>(&self, pixels: &[u8], out: &mut Vec<u8>, unknown: &mut Unknown) {
        let (pixels, _) = pixels.as_chunks::<N>();
        out.resize(pixels.len(), UNLABELED);
        let Some(first) = pixels.first() else {
            return;
        };
        // Label images are long runs of one colour: look a colour up once per run.
        let mut colour = [first[0], first[1], first[2]];
        let mut id = self.id_of(colour);
        let mut run_start = 0;
        for (i, (px, o)) in pixels.iter().zip(out.iter_mut()).enumerate() {
            let c = [px[0], px[1], px[2]];
            if c != colour {
                if id.is_none() {
                    unknown.add(key(colour), (i - run_start) as u64);
                }
                colour = c;
                id = self.id_of(c);
                run_start = i;
            }
            *o = id.unwrap_or(UNLABELED);
        }
        if id.is_none() {
            unknown.add(key(colour), (pixels.len() - run_start) as u64);
        }
    }
}

/// Pixels whose colour is not in the table.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Unknown {
    /// All such pixels.
    pub pixels: u64,
    /// Pixels per colour, for the first few distinct colours seen.
    colours: BTreeMap<u32, u64>,
    /// Pixels of colours beyond those.
    pub other_pixels: u64,
}

impl Unknown {
    fn add(&mut self, k: u32, n: u64) {
        self.pixels += n;
        if let Some(count) = self.colours.get_mut(&k) {
            *count += n;
        } else if self.colours.len() < MAX_TRACKED {
            self.colours.insert(k, n);
        } else {
            self.other_pixels += n;
        }
    }

    /// Adds another count to this one.
    pub fn merge(&mut self, other: &Unknown) {
        for (&k, &n) in &other.colours {
            self.add(k, n);
        }
        self.pixels += other.other_pixels;
        self.other_pixels += other.other_pixels;
    }

    /// (`#rrggbb`, pixels), most pixels first.
    pub fn colours(&self) -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = self
            .colours
            .iter()
            .map(|(&k, &n)| (colour_hex(unkey(k)), n))
            .collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(classes: &str) -> Result<ClassTable, ImportError> {
        ClassTable::parse(
            &format!("name = \"t\"\ntaxonomy = \"harl28\"\nclasses = [\n{classes}\n]\n"),
            "t.toml",
        )
    }

    fn message(r: Result<ClassTable, ImportError>) -> String {
        match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn built_in_a2d2_table_has_every_class_list_colour() {
        let t = ClassTable::a2d2().expect("the built-in table parses");
        assert_eq!(t.name, "a2d2");
        assert_eq!(t.classes.len(), 55);
        let by_name = |n: &str| {
            t.classes
                .iter()
                .find(|c| c.name == n)
                .map(|c| (colour_hex(c.colour), c.id))
        };
        assert_eq!(by_name("RD normal street"), Some(("#ff00ff".into(), 1)));
        assert_eq!(by_name("Sidewalk"), Some(("#b496c8".into(), 2)));
        assert_eq!(by_name("Zebra crossing"), Some(("#d23273".into(), 27)));
        assert_eq!(by_name("Pedestrian 1"), Some(("#cc99ff".into(), 12)));
        assert_eq!(by_name("Car 1"), Some(("#ff0000".into(), 14)));
        assert_eq!(by_name("Ego car"), Some(("#48d1cc".into(), 0)));
        assert_eq!(by_name("Dashed line").map(|c| c.1), Some(24));
        assert_eq!(by_name("Sky").map(|c| c.1), Some(11));
        assert!(
            t.classes.iter().all(|c| !c.why.is_empty()),
            "every choice explained"
        );
        // Nothing but real vehicles in the vehicle group.
        let vehicles = crate::config::Classes::default().vehicle;
        for c in &t.classes {
            let is_vehicle = vehicles.contains(&c.id);
            let named = [
                "Car",
                "Truck",
                "Utility",
                "Tractor",
                "Small vehicles",
                "Bicycle",
            ]
            .iter()
            .any(|p| c.name.starts_with(p));
            assert_eq!(is_vehicle, named, "{}", c.name);
        }
    }

    #[test]
    fn colours_parse_in_either_case_and_bad_ones_are_named() {
        assert_eq!(parse_colour("#FF00ff"), Some([255, 0, 255]));
        assert_eq!(parse_colour("ff00ff"), None);
        assert_eq!(parse_colour("#ff00f"), None);
        assert_eq!(parse_colour("#gg0000"), None);
        let e = message(table(r##"{ colour = "#ff00", name = "Road", id = 1 }"##));
        assert!(
            e.contains("t.toml") && e.contains("classes[0]") && e.contains("#rrggbb"),
            "{e}"
        );
    }

    #[test]
    fn ids_outside_the_taxonomy_duplicates_and_unknown_keys_are_refused() {
        let e = message(table(r##"{ colour = "#ff0000", name = "Car", id = 28 }"##));
        assert!(e.contains("0..=27") && e.contains("found 28"), "{e}");
        let e = message(table(r##"{ colour = "#ff0000", name = "Car", id = -1 }"##));
        assert!(e.contains("found -1"), "{e}");
        let e = message(table(
            r##"{ colour = "#ff0000", name = "A", id = 14 }, { colour = "#FF0000", name = "B", id = 15 }"##,
        ));
        assert!(
            e.contains("classes[1]") && e.contains("already given to \"A\""),
            "{e}"
        );
        let e = message(table(
            r##"{ colour = "#ff0000", name = "A", id = 14, colr = 1 }"##,
        ));
        assert!(e.contains("colr"), "{e}");
        let e = message(ClassTable::parse(
            "name = \"t\"\ntaxonomy = \"cityscapes\"\nclasses = []\n",
            "t.toml",
        ));
        assert!(e.contains("taxonomy") && e.contains("harl28"), "{e}");
        let e = message(table(""));
        assert!(e.contains("at least one class"), "{e}");
    }

    #[test]
    fn convert_maps_colours_ignores_alpha_and_counts_unknowns() {
        let t = table(
            r##"{ colour = "#ff00ff", name = "Road", id = 1 }, { colour = "#cc99ff", name = "Ped", id = 12 }"##,
        )
        .expect("parses");
        let rgb = [
            255, 0, 255, 255, 0, 255, 204, 153, 255, 1, 2, 3, 1, 2, 3, 255, 0, 255,
        ];
        let mut out = Vec::new();
        let mut unknown = Unknown::default();
        t.convert(&rgb, 3, &mut out, &mut unknown);
        assert_eq!(out, vec![1, 1, 12, 0, 0, 1]);
        assert_eq!(unknown.pixels, 2);
        assert_eq!(unknown.colours(), vec![("#010203".to_string(), 2)]);
        // The same pixels with an alpha channel of any value give the same map.
        let rgba: Vec<u8> = rgb
            .chunks_exact(3)
            .enumerate()
            .flat_map(|(i, p)| [p[0], p[1], p[2], (i * 40) as u8])
            .collect();
        let mut out4 = Vec::new();
        let mut unknown4 = Unknown::default();
        t.convert(&rgba, 4, &mut out4, &mut unknown4);
        assert_eq!(out4, out);
        assert_eq!(unknown4, unknown);
    }

    #[test]
    fn unknown_counts_stay_bounded_and_merge() {
        let mut a = Unknown::default();
        for k in 0..100u32 {
            a.add(k, 1);
        }
        assert_eq!(a.pixels, 100);
        assert_eq!(a.colours().len(), MAX_TRACKED);
        assert_eq!(a.other_pixels, 100 - MAX_TRACKED as u64);
        let mut b = Unknown::default();
        b.merge(&a);
        b.merge(&a);
        assert_eq!(b.pixels, 200);
        assert_eq!(
            b.colours().iter().map(|c| c.1).sum::<u64>() + b.other_pixels,
            200
        );
    }

    #[test]
    fn missing_from_names_listed_colours_the_table_lacks() {
        let t = table(r##"{ colour = "#ff00ff", name = "Road", id = 1 }"##).expect("parses");
        let listed: BTreeMap<String, String> = [
            ("#ff00ff".to_string(), "RD normal street".to_string()),
            ("#123456".to_string(), "New class".to_string()),
        ]
        .into();
        assert_eq!(
            t.missing_from(&listed),
            vec![("#123456".to_string(), "New class".to_string())]
        );
    }
}
