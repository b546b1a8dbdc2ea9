//! Model bank design and use (thesis section 4.3, Tables 4.4-4.5).
//!
//! One model covers only a limited mass and speed range (thesis: +-5 % mass,
//! +-25 % speed), so the operating range is split into cells, one model each.
//! [`select_cells`] automates the thesis's assignment on a 1-D grid of
//! conditions; a 2-D bank is the product of a mass and a speed selection.
//!
//! Cells share their border grid point: cell k spans grid points
//! `lo_index..=hi_index` and cell k+1 starts at `hi_index` of cell k, so every
//! interval between adjacent grid points lies in exactly one cell, whose model
//! was checked at both ends of it (as the thesis's Table 4.4 borders 57,300 and
//! 62,600 kg belong to two neighbouring models).
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Why a bank could not be designed or used.
#[derive(Debug, thiserror::Error)]
pub enum BankError {
    #[error("condition grid: {0}")]
    InvalidGrid(String),
    #[error("no model is within standards at both {lo} and {hi}: the interval cannot be covered")]
    Uncovered { lo: f64, hi: f64 },
    #[error("bank has no cells")]
    Empty,
    #[error("cell '{model}': {why}")]
    InvalidCell { model: String, why: String },
    #[error("{axis} ranges leave a gap or overlap near {at}")]
    NotContiguous { axis: &'static str, at: f64 },
    #[error("bank.json: {0}")]
    Json(#[from] serde_json::Error),
}

/// One cell on a 1-D condition axis.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisCell {
    /// Grid index of the condition the cell's model is fitted at.
    pub nominal_index: usize,
    /// First grid index covered.
    pub lo_index: usize,
    /// Last grid index covered (shared with the next cell's `lo_index`).
    pub hi_index: usize,
    /// `grid[nominal_index]`.
    pub nominal: f64,
    /// `grid[lo_index]`.
    pub lo: f64,
    /// `grid[hi_index]`.
    pub hi: f64,
}

/// Fewest cells covering `grid` (strictly increasing; ties broken towards the
/// widest narrowest cell), where
/// `ok(a, b)` says that the model fitted at `grid[a]` is within standards at
/// `grid[b]`. Each cell's nominal lies inside it and its model is ok at every
/// grid point of the cell. `ok` is called only along the contiguous run of
/// each candidate around itself, so an expensive check is not wasted.
pub fn select_cells(grid: &[f64], mut ok: impl FnMut(usize, usize) -> bool) -> Result<Vec<AxisCell>, BankError> {
    let n = grid.len();
    if n == 0 {
        return Err(BankError::InvalidGrid("no conditions".into()));
    }
    if grid.iter().any(|x| !x.is_finite()) {
        return Err(BankError::InvalidGrid("non-finite condition".into()));
    }
    if let Some(w) = grid.windows(2).find(|w| w[1] <= w[0]) {
        return Err(BankError::InvalidGrid(format!(
            "not strictly increasing at {} -> {}",
            w[0], w[1]
        )));
    }
    // Contiguous validity run [left, right] of each candidate nominal.
    let runs: Vec<Option<(usize, usize)>> = (0..n)
        .map(|a| {
            if !ok(a, a) {
                return None;
            }
            let mut l = a;
            while l > 0 && ok(a, l - 1) {
                l -= 1;
            }
            let mut r = a;
            while r + 1 < n && ok(a, r + 1) {
                r += 1;
            }
            Some((l, r))
        })
        .collect();
    let nominal_for = |s: usize, e: usize| -> Option<usize> {
        let mid = 0.5 * (grid[s] + grid[e]);
        (s..=e)
            .filter(|&a| matches!(runs[a], Some((l, r)) if l <= s && r >= e))
            .min_by(|&x, &y| (grid[x] - mid).abs().total_cmp(&(grid[y] - mid).abs()))
    };
    let cell = |s: usize, e: usize, a: usize| AxisCell {
        nominal_index: a,
        lo_index: s,
        hi_index: e,
        nominal: grid[a],
        lo: grid[s],
        hi: grid[e],
    };
    if n == 1 {
        return match runs[0] {
            Some(_) => Ok(vec![cell(0, 0, 0)]),
            None => Err(BankError::Uncovered {
                lo: grid[0],
                hi: grid[0],
            }),
        };
    }
    // count[e]: fewest cells covering grid[0..=e] with a border at e; among
    // those, widest[e] is the largest achievable narrowest-cell width, so that
    // ties go to even cells instead of leaving a sliver at one end.
    let mut best: Vec<Option<(usize, usize, usize)>> = vec![None; n];
    let mut count = vec![usize::MAX; n];
    let mut widest = vec![f64::INFINITY; n];
    count[0] = 0;
    for e in 1..n {
        for s in 0..e {
            if count[s] == usize::MAX || count[s] + 1 > count[e] {
                continue;
            }
            let w = widest[s].min(grid[e] - grid[s]);
            if count[s] + 1 == count[e] && w <= widest[e] {
                continue;
            }
            if let Some(a) = nominal_for(s, e) {
                count[e] = count[s] + 1;
                widest[e] = w;
                best[e] = Some((s, e, a));
            }
        }
    }
    if count[n - 1] == usize::MAX {
        let i = (0..n - 1).find(|&i| nominal_for(i, i + 1).is_none()).unwrap_or(0);
        return Err(BankError::Uncovered {
            lo: grid[i],
            hi: grid[i + 1],
        });
    }
    let mut cells = Vec::new();
    let mut e = n - 1;
    while let Some((s, end, a)) = best[e] {
        cells.push(cell(s, end, a));
        if s == 0 {
            break;
        }
        e = s;
    }
    cells.reverse();
    Ok(cells)
}

/// Layout of a bank.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BankKind {
    /// Rows of mass ranges, each split into contiguous speed ranges.
    Grid,
}

/// One model of the bank and the conditions it serves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BankCell {
    /// Model file name inside the bank folder.
    pub model: String,
    /// `[lo, hi]` in kg.
    pub mass_kg: [f64; 2],
    /// `[lo, hi]` in m/s.
    pub speed_mps: [f64; 2],
    /// Mass the model was fitted at.
    pub nominal_mass_kg: f64,
    /// Speed the model was fitted at.
    pub nominal_speed_mps: f64,
    /// The model's error per wavelength band on held-out validation runs
    /// (`bank build`, `bank refit`); absent in banks built before it was
    /// measured, which then fuse with per-pass weights only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub band_accuracy: Option<BandAccuracy>,
    /// The car's end leading in the runs the model serves (`A` or `B`):
    /// with end B leading the sensors sit over the trailing bogie, and the
    /// car answers the track differently. Absent: the model serves runs led
    /// by either end (banks built before `[bank] leading_ends`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leading_end: Option<String>,
}

impl BankCell {
    /// Whether the cell serves runs led by `end`: a cell that
    /// names no end serves either.
    pub fn serves_end(&self, end: &str) -> bool {
        self.leading_end.as_deref().is_none_or(|e| e == end)
    }
}

/// Bands across D1 (3-25 m) that a model's validation error is measured in:
/// equal widths in wavenumber, because a vehicle's geometric filter (bogie
/// spacing, wheelbase) has its nulls at evenly spaced wavenumbers, 1/17.5 m
/// apart for 17.5 m bogie centres (bounce and pitch nulls alternate, half
/// that apart); 32 bands of 0.009 1/m resolve them.
pub const D1_BANDS: usize = 32;

/// The [`D1_BANDS`] bands as `[long, short]` wavelengths, m, from the
/// longest to the shortest, each starting where the last one ends.
pub fn d1_bands() -> Vec<[f64; 2]> {
    let (k_lo, k_hi) = (1.0 / 25.0, 1.0 / 3.0);
    let k = |i: usize| k_lo + (k_hi - k_lo) * i as f64 / D1_BANDS as f64;
    (0..D1_BANDS).map(|i| [1.0 / k(i), 1.0 / k(i + 1)]).collect()
}

/// A model's RMS error in each of a set of wavelength bands, per output,
/// measured against the truth on validation runs it was not fitted to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BandAccuracy {
    /// `[long, short]` wavelength of each band, m, by increasing wavenumber.
    pub wavelength_m: Vec<[f64; 2]>,
    /// Per output symbol (`I_ll`, ...): RMS error in each band, mm.
    pub rms_mm: BTreeMap<String, Vec<f64>>,
    /// Length of validation run scored, m.
    pub validated_m: f64,
}

impl BandAccuracy {
    /// Error variance per unit wavenumber of output `symbol` at wavenumber
    /// `k` (1/m), mm^2 m: what weights a pass in that band (bands may differ
    /// in width, so the variance is spread over each band's width). `None`
    /// outside the bands or for an output not measured.
    pub fn density(&self, symbol: &str, k: f64) -> Option<f64> {
        let rms = self.rms_mm.get(symbol)?;
        let b = self
            .wavelength_m
            .iter()
            .position(|[long, short]| 1.0 / long <= k && k < 1.0 / short)?;
        let width = 1.0 / self.wavelength_m[b][1] - 1.0 / self.wavelength_m[b][0];
        Some(rms[b] * rms[b] / width)
    }

    /// Why the record cannot weight a fusion, if it cannot.
    fn check(&self) -> Result<(), String> {
        if self.wavelength_m.is_empty() {
            return Err("band_accuracy has no bands".into());
        }
        let mut last_k = 0.0;
        for (i, [long, short]) in self.wavelength_m.iter().enumerate() {
            if !(long.is_finite() && short.is_finite() && *short > 0.0 && long > short) {
                return Err(format!(
                    "band_accuracy band {i}: [{long}, {short}] m is not a [long, short] wavelength range"
                ));
            }
            if 1.0 / long < last_k * (1.0 - 1e-9) {
                return Err(format!("band_accuracy band {i} overlaps the band before it"));
            }
            last_k = 1.0 / short;
        }
        for (out, rms) in &self.rms_mm {
            if rms.len() != self.wavelength_m.len() {
                return Err(format!(
                    "band_accuracy {out}: {} values for {} bands",
                    rms.len(),
                    self.wavelength_m.len()
                ));
            }
            if let Some(v) = rms.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
                return Err(format!(
                    "band_accuracy {out}: {v} mm: an error must be a positive number"
                ));
            }
        }
        if !(self.validated_m.is_finite() && self.validated_m > 0.0) {
            return Err(format!(
                "band_accuracy validated_m {}: must be positive",
                self.validated_m
            ));
        }
        Ok(())
    }
}

/// RMS of `err` (a signal on a uniform grid of step `dx_m`, m) in each band
/// (`[long, short]` wavelengths, m): the periodogram of the Hann-windowed
/// signal, its mean removed, summed over each band's bins (Parseval), the
/// window's power (3/8) divided out. The window keeps the long-wave error,
/// much larger than the D1 bands', from leaking into them.
pub fn band_rms(err: &[f64], dx_m: f64, bands: &[[f64; 2]]) -> Vec<f64> {
    let n = err.len();
    if n < 2 {
        return vec![f64::NAN; bands.len()];
    }
    let mean = err.iter().sum::<f64>() / n as f64;
    let mut x: Vec<f64> = err
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let w = 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / n as f64).cos();
            (e - mean) * w
        })
        .collect();
    let fft = realfft::RealFftPlanner::<f64>::new().plan_fft_forward(n);
    let mut spec = fft.make_output_vec();
    if fft.process(&mut x, &mut spec).is_err() {
        return vec![f64::NAN; bands.len()];
    }
    let mut var = vec![0.0; bands.len()];
    for (j, c) in spec.iter().enumerate().skip(1) {
        let k = j as f64 / (n as f64 * dx_m);
        // the bins above zero stand for their negative twins too, but Nyquist's has none
        let twin = if 2 * j == n { 1.0 } else { 2.0 };
        if let Some(b) = bands
            .iter()
            .position(|[long, short]| 1.0 / long <= k && k < 1.0 / short)
        {
            var[b] += twin * c.norm_sqr() / (n as f64 * n as f64);
        }
    }
    var.iter().map(|v| (v / 0.375).sqrt()).collect()
}

/// `bank.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Bank {
    /// Always `"grid"` for now.
    pub kind: BankKind,
    /// The cells, in any order.
    pub cells: Vec<BankCell>,
}

/// A mass row: its range and its cells ordered by speed.
struct Row {
    lo: f64,
    hi: f64,
    cells: Vec<usize>,
}

/// Borders written and read back through JSON may differ in the last bit.
fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

impl Bank {
    /// The product of a mass and a speed selection; `model_name(i, j)` names
    /// the model of mass cell `i` and speed cell `j`.
    pub fn from_axes(mass: &[AxisCell], speed: &[AxisCell], model_name: impl Fn(usize, usize) -> String) -> Bank {
        let mut cells = Vec::with_capacity(mass.len() * speed.len());
        for (i, m) in mass.iter().enumerate() {
            for (j, s) in speed.iter().enumerate() {
                cells.push(BankCell {
                    model: model_name(i, j),
                    mass_kg: [m.lo, m.hi],
                    speed_mps: [s.lo, s.hi],
                    nominal_mass_kg: m.nominal,
                    nominal_speed_mps: s.nominal,
                    band_accuracy: None,
                    leading_end: None,
                });
            }
        }
        Bank {
            kind: BankKind::Grid,
            cells,
        }
    }

    /// Parses and validates a `bank.json` text.
    pub fn from_json_str(text: &str) -> Result<Bank, BankError> {
        let bank: Bank = serde_json::from_str(text)?;
        bank.validate()?;
        Ok(bank)
    }

    /// The leading ends the cells name, in order (empty when none does).
    pub fn leading_ends(&self) -> Vec<&str> {
        let mut ends: Vec<&str> = self.cells.iter().filter_map(|c| c.leading_end.as_deref()).collect();
        ends.sort();
        ends.dedup();
        ends
    }

    /// Groups the cells serving runs led by `end` into mass rows (each
    /// sorted by speed).
    fn rows(&self, end: &str) -> Vec<Row> {
        let mut order: Vec<usize> = (0..self.cells.len())
            .filter(|&c| self.cells[c].serves_end(end))
            .collect();
        order.sort_by(|&a, &b| {
            let (ca, cb) = (&self.cells[a], &self.cells[b]);
            ca.mass_kg[0]
                .total_cmp(&cb.mass_kg[0])
                .then(ca.speed_mps[0].total_cmp(&cb.speed_mps[0]))
        });
        let mut rows: Vec<Row> = Vec::new();
        for i in order {
            let c = &self.cells[i];
            match rows.last_mut() {
                Some(r) if same(r.lo, c.mass_kg[0]) && same(r.hi, c.mass_kg[1]) => r.cells.push(i),
                _ => rows.push(Row {
                    lo: c.mass_kg[0],
                    hi: c.mass_kg[1],
                    cells: vec![i],
                }),
            }
        }
        rows
    }

    /// Checks that the mass rows, and the speed cells inside each row, follow
    /// each other without gaps or overlaps and that nominals lie in their cells.
    pub fn validate(&self) -> Result<(), BankError> {
        if self.cells.is_empty() {
            return Err(BankError::Empty);
        }
        let some_named = self.cells.iter().any(|c| c.leading_end.is_some());
        for c in &self.cells {
            let bad = |why: &str| {
                Err(BankError::InvalidCell {
                    model: c.model.clone(),
                    why: why.to_string(),
                })
            };
            let vals = [
                c.mass_kg[0],
                c.mass_kg[1],
                c.speed_mps[0],
                c.speed_mps[1],
                c.nominal_mass_kg,
                c.nominal_speed_mps,
            ];
            // The name is joined to the bank folder to read and write the
            // model: it must stay a file inside that folder.
            if let Err(why) = crate::data::outputs::check_component(&c.model) {
                return bad(&format!("model file name {why}"));
            }
            if vals.iter().any(|x| !x.is_finite()) {
                return bad("non-finite value");
            }
            if c.mass_kg[0] > c.mass_kg[1] || c.speed_mps[0] > c.speed_mps[1] {
                return bad("range with lo > hi");
            }
            if !(c.mass_kg[0]..=c.mass_kg[1]).contains(&c.nominal_mass_kg)
                || !(c.speed_mps[0]..=c.speed_mps[1]).contains(&c.nominal_speed_mps)
            {
                return bad("nominal condition outside its range");
            }
            if let Some(Err(why)) = c.band_accuracy.as_ref().map(BandAccuracy::check) {
                return bad(&why);
            }
            match c.leading_end.as_deref() {
                None | Some("A") | Some("B") => {}
                Some(other) => return bad(&format!("leading_end `{other}`: `A` or `B`")),
            }
            if c.leading_end.is_none() && some_named {
                return bad("no leading_end, where other cells name one: every cell names one, or none does");
            }
        }
        let ends = self.leading_ends();
        for end in if ends.is_empty() { vec!["A"] } else { ends } {
            self.validate_rows(end)?;
        }
        Ok(())
    }

    /// The cells of one leading end follow each other without gaps or
    /// overlaps, in mass and in speed.
    fn validate_rows(&self, end: &str) -> Result<(), BankError> {
        let rows = self.rows(end);
        for w in rows.windows(2) {
            if !same(w[0].hi, w[1].lo) {
                return Err(BankError::NotContiguous {
                    axis: "mass",
                    at: w[0].hi,
                });
            }
        }
        for r in &rows {
            for w in r.cells.windows(2) {
                let (a, b) = (&self.cells[w[0]], &self.cells[w[1]]);
                if !same(a.speed_mps[1], b.speed_mps[0]) {
                    return Err(BankError::NotContiguous {
                        axis: "speed",
                        at: a.speed_mps[1],
                    });
                }
            }
        }
        Ok(())
    }

    /// The mass row holding `mass_kg`: the upper row on a shared border.
    fn row_of(rows: &[Row], mass_kg: f64) -> Option<&Row> {
        let first = rows.first()?;
        let last = rows.last()?;
        if !(mass_kg >= first.lo && mass_kg <= last.hi) {
            return None;
        }
        rows.iter().rev().find(|r| r.lo <= mass_kg).or(Some(first))
    }

    /// Index of the cell serving `(mass_kg, speed_mps)` for a run led by
    /// `end` (`RecordingMeta::leading_end_or_default`); `None` outside the bank. A condition on a shared
    /// border goes to the upper cell.
    pub fn select(&self, mass_kg: f64, speed_mps: f64, end: &str) -> Option<usize> {
        Some(self.blend(mass_kg, speed_mps, 0.0, end)?[0].0)
    }

    /// Weights (summing to 1) of the cells to mix at `(mass_kg, speed_mps)`
    /// for smooth switching along speed: within `zone_mps / 2` of a speed
    /// border the two neighbours are mixed linearly (0.5 each on the border),
    /// elsewhere the one cell serving the condition has weight 1. The zone is
    /// narrowed where a neighbouring cell is shorter than it, so zones never
    /// overlap. Mass is not blended: it is constant during a run. `None`
    /// outside the bank; `zone_mps <= 0` gives hard switching.
    pub fn blend(&self, mass_kg: f64, speed_mps: f64, zone_mps: f64, end: &str) -> Option<Blend> {
        self.blender(mass_kg, zone_mps, end)?.at(speed_mps)
    }

    /// [`Bank::blend`] for one mass and leading end, its row of cells found
    /// once: a run has one mass, one leading end and a weight per sample.
    pub fn blender(&self, mass_kg: f64, zone_mps: f64, end: &str) -> Option<Blender> {
        let rows = self.rows(end);
        let row = Self::row_of(&rows, mass_kg)?;
        let speeds = |k: usize| row.cells.iter().map(|&i| self.cells[i].speed_mps[k]).collect();
        Some(Blender {
            cells: row.cells.clone(),
            lo: speeds(0),
            hi: speeds(1),
            zone_mps,
        })
    }
}

/// The blending weights of one mass row of a [`Bank`] ([`Bank::blender`]).
/// It holds the row's speed borders side by side: the nightly job and the
/// refit ask it at every sample, and reading them from the bank's cells
/// (one record each, far apart) took 6-8 % of the refit's time in a profile.
pub struct Blender {
    /// Bank indices of the row's cells, in increasing speed.
    cells: Vec<usize>,
    /// Each of those cells' lower and upper speed, m/s.
    lo: Vec<f64>,
    hi: Vec<f64>,
    zone_mps: f64,
}

impl Blender {
    /// The weights at `speed_mps` ([`Bank::blend`]); `None` outside the row.
    pub fn at(&self, speed_mps: f64) -> Option<Blend> {
        let (lo, hi) = (&self.lo, &self.hi);
        // The cell holding the speed, the upper one on a shared border.
        if !(speed_mps >= *lo.first()? && speed_mps <= *hi.last()?) {
            return None;
        }
        let p = lo.iter().rposition(|&l| l <= speed_mps).unwrap_or(0);
        if self.zone_mps <= 0.0 {
            // No zone: one cell everywhere (the refit asks at every sample).
            return Some(Blend::one(self.cells[p]));
        }
        let width = |q: usize| hi[q] - lo[q];
        let half = |lower: usize| {
            (0.5 * self.zone_mps)
                .min(0.5 * width(lower))
                .min(0.5 * width(lower + 1))
        };
        // Mix of the pair (lower, lower + 1) around their border b.
        let mix = |lower: usize, b: f64, h: f64| {
            let up = (speed_mps - (b - h)) / (2.0 * h);
            Blend::two((self.cells[lower], 1.0 - up), (self.cells[lower + 1], up))
        };
        if p > 0 {
            let b = lo[p];
            let h = half(p - 1);
            if h > 0.0 && speed_mps < b + h {
                return Some(mix(p - 1, b, h));
            }
        }
        if p + 1 < self.cells.len() {
            let b = lo[p + 1];
            let h = half(p);
            if h > 0.0 && speed_mps > b - h {
                return Some(mix(p, b, h));
            }
        }
        Some(Blend::one(self.cells[p]))
    }
}

/// One or two `(cell, weight)` pairs, weights summing to 1, held inline:
/// the nightly job asks for them at every sample. Reads as a slice.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Blend {
    pairs: [(usize, f64); 2],
    len: usize,
}

impl Blend {
    fn one(cell: usize) -> Blend {
        Blend {
            pairs: [(cell, 1.0), (0, 0.0)],
            len: 1,
        }
    }

    fn two(a: (usize, f64), b: (usize, f64)) -> Blend {
        Blend { pairs: [a, b], len: 2 }
    }
}

impl std::ops::Deref for Blend {
    type Target = [(usize, f64)];

    fn deref(&self) -> &[(usize, f64)] {
        &self.pairs[..self.len]
    }
}

#[cfg(test)]
mod tests;
