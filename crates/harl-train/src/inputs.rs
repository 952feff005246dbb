//! Which parts of a frame's feature row the policy reads (`fit --inputs`; beyond the
//! paper, whose policy reads them all).
//!
//! A row is, in this order ([`crate::features::Featurizer::dim`]): the encoder's code
//! pooled to its feature grid, the attention's gain pooled to the gain grid (where
//! pedestrians, crossings and vehicles are in the image), the ego speed, and with
//! `--risk-features` the risk tracker's floats. The cache keeps whole rows; a policy
//! that reads fewer parts picks their columns out of each row, in training, in the
//! collision test and in off-policy evaluation alike, so the same cache serves every
//! choice. The choice is part of the policy's configuration.

use std::ops::Range;

/// A part of a feature row.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    /// The encoder's code of the (boosted) cube.
    Code,
    /// The attention's gain grid.
    Grid,
    /// The ego speed.
    Speed,
    /// The risk tracker's floats (`--risk-features`).
    Risk,
}

impl Part {
    /// Every part, in row order.
    pub const ALL: [Part; 4] = [Part::Code, Part::Grid, Part::Speed, Part::Risk];

    /// The flag's name of the part.
    pub fn name(self) -> &'static str {
        match self {
            Part::Code => "code",
            Part::Grid => "grid",
            Part::Speed => "speed",
            Part::Risk => "risk",
        }
    }

    /// The part a flag names.
    pub fn parse(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("expected one of code, grid, speed, risk, found {s:?}"))
    }
}

/// Floats of each part in a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowLayout {
    /// The encoder's code.
    pub code: usize,
    /// The gain grid.
    pub grid: usize,
    /// The risk tracker's floats (0 without `--risk-features`).
    pub risk: usize,
}

impl RowLayout {
    /// The rows of an encoder of `config`, with the risk tracker's floats or without.
    pub fn of(config: &crate::encoder::EncoderConfig, risk: bool) -> Self {
        Self {
            code: config.feature_code_dim(),
            grid: config.gain_dim(),
            risk: if risk { crate::risk::DIM } else { 0 },
        }
    }

    /// Floats of a whole row.
    pub fn width(&self) -> usize {
        self.code + self.grid + 1 + self.risk
    }

    /// The columns of `part` in a row.
    fn range(&self, part: Part) -> Range<usize> {
        let (start, len) = match part {
            Part::Code => (0, self.code),
            Part::Grid => (self.code, self.grid),
            Part::Speed => (self.code + self.grid, 1),
            Part::Risk => (self.code + self.grid + 1, self.risk),
        };
        start..start + len
    }
}

/// The parts a policy reads, in row order; `None`: the whole row (every policy
/// written before the flag).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Inputs(Option<Vec<Part>>);

impl Inputs {
    /// The whole row.
    pub const ALL: Self = Self(None);

    /// The parts `parts` (order and repeats do not matter); none named (the flag not
    /// given): the whole row.
    pub fn of(parts: &[Part]) -> Self {
        if parts.is_empty() {
            return Self::ALL;
        }
        let mut parts = parts.to_vec();
        parts.sort_unstable();
        parts.dedup();
        Self(Some(parts))
    }

    /// Whether the policy reads the whole row.
    pub fn is_all(&self) -> bool {
        self.0.is_none()
    }

    /// The columns the policy reads of a row of `layout`, in order: merged ranges.
    /// Refused when a named part has no columns there (the risk floats without
    /// `--risk-features`).
    pub fn columns(&self, layout: &RowLayout) -> Result<Columns, String> {
        let Some(parts) = &self.0 else {
            return Ok(Columns::all(layout.width()));
        };
        let mut ranges: Vec<Range<usize>> = Vec::new();
        for &p in parts {
            let r = layout.range(p);
            if r.is_empty() {
                return Err(format!(
                    "--inputs {}: expected a part the rows carry, found none of it{}",
                    p.name(),
                    if p == Part::Risk {
                        " (give --risk-features)"
                    } else {
                        ""
                    }
                ));
            }
            match ranges.last_mut() {
                Some(last) if last.end == r.start => last.end = r.end,
                _ => ranges.push(r),
            }
        }
        Ok(Columns {
            ranges,
            row: layout.width(),
        })
    }
}

/// Columns picked out of rows of a given width.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Columns {
    ranges: Vec<Range<usize>>,
    row: usize,
}

impl Columns {
    /// Every column of rows of `row` floats.
    pub fn all(row: usize) -> Self {
        Self {
            ranges: std::iter::once(0..row).collect(),
            row,
        }
    }

    /// Floats of a whole row.
    pub fn row(&self) -> usize {
        self.row
    }

    /// Floats picked from each row.
    pub fn width(&self) -> usize {
        self.ranges.iter().map(ExactSizeIterator::len).sum()
    }

    /// Writes the picked columns of `row` (`self.row()` floats) into `out`
    /// (`self.width()` floats).
    pub fn pick(&self, row: &[f32], out: &mut [f32]) {
        debug_assert_eq!(row.len(), self.row);
        let mut at = 0;
        for r in &self.ranges {
            let n = r.len();
            out[at..at + n].copy_from_slice(&row[r.clone()]);
            at += n;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: RowLayout = RowLayout {
        code: 3,
        grid: 4,
        risk: 2,
    };

    fn row() -> Vec<f32> {
        (0..LAYOUT.width()).map(|i| i as f32).collect()
    }

    #[test]
    fn the_parts_pick_their_own_columns_in_row_order() {
        let pick = |parts: &[Part]| {
            let c = Inputs::of(parts).columns(&LAYOUT).unwrap();
            let mut out = vec![0.0; c.width()];
            c.pick(&row(), &mut out);
            out
        };
        assert_eq!(pick(&[Part::Speed, Part::Risk]), [7.0, 8.0, 9.0]);
        assert_eq!(pick(&[Part::Risk, Part::Code]), [0.0, 1.0, 2.0, 8.0, 9.0]);
        assert_eq!(pick(&[Part::Grid, Part::Grid]), [3.0, 4.0, 5.0, 6.0]);
        assert_eq!(pick(&Part::ALL), row());
        let all = Inputs::ALL.columns(&LAYOUT).unwrap();
        assert_eq!(all, Columns::all(LAYOUT.width()));
        assert_eq!(all.width(), 10);
    }

    #[test]
    fn risk_without_risk_rows_is_refused_and_no_parts_is_all() {
        assert!(Inputs::of(&[]).is_all());
        let plain = RowLayout { risk: 0, ..LAYOUT };
        let e = Inputs::of(&[Part::Speed, Part::Risk])
            .columns(&plain)
            .unwrap_err();
        assert!(e.contains("--risk-features"), "{e}");
        assert!(Inputs::ALL.columns(&plain).is_ok());
        assert!(Part::parse("speed").is_ok());
        assert!(Part::parse("pixels").is_err());
    }

    #[test]
    fn the_choice_round_trips_through_a_policy_config() {
        #[derive(serde::Serialize, serde::Deserialize)]
        struct C {
            #[serde(default, skip_serializing_if = "Inputs::is_all")]
            inputs: Inputs,
        }
        let text = toml::to_string(&C {
            inputs: Inputs::of(&[Part::Risk, Part::Speed]),
        })
        .unwrap();
        assert_eq!(text.trim(), r#"inputs = ["speed", "risk"]"#);
        let back: C = toml::from_str(&text).unwrap();
        assert_eq!(back.inputs, Inputs::of(&[Part::Speed, Part::Risk]));
        let old: C = toml::from_str("").unwrap();
        assert!(old.inputs.is_all());
        assert_eq!(toml::to_string(&old).unwrap(), "");
    }
}
