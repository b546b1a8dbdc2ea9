//! Which model serves which sample: the bank (`bank.json` and its model
//! files, or one model file taken as a one-cell bank) and the blend weights
//! along a run, from its mass and its local speed (`Bank::blend`), so that a
//! run crossing a speed border switches models without a step; and the
//! estimation of many recordings by the models each needs, one backend call
//! per model ([`estimate_per_model`], shared with the `estimate` command).
//!
//! Layer: workflows (nightly). May import the analysis layer (`uncertainty`
//! for the bank), identification (`ident`), the compute backends and the
//! data types; nothing above.

use super::NightlyError;
use crate::compute::Backend;
use crate::data::Recording;
use crate::ident::{Estimate, IdentError, Model, Output};
use crate::uncertainty::bank::{Bank, BankCell, BankKind};
use std::collections::BTreeMap;
use std::path::Path;

/// The three outputs the nightly job fuses (the thesis's channels), in the
/// order of the profiles' channels (`values[c]`, see [`PerFused::CHANNEL`]).
pub const FUSED_OUTPUTS: [Output; 3] = [Output::LatLeft, Output::VertLeft, Output::Level];

/// One value for each fused output, named by output rather than by position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PerFused<T> {
    pub lat_left: T,
    pub vert_left: T,
    pub level: T,
}

impl PerFused<usize> {
    /// Where each fused output sits among a run's or a profile's channels
    /// (`RunResult::values`, `GridProfile::values`, `Fused::values`), which
    /// stay plain vectors because alignment and fusion treat every channel
    /// alike.
    pub const CHANNEL: PerFused<usize> = PerFused {
        lat_left: 0,
        vert_left: 1,
        level: 2,
    };
}

impl<T> PerFused<T> {
    /// The value of each output of [`FUSED_OUTPUTS`].
    pub fn from_fn(mut f: impl FnMut(Output) -> T) -> Self {
        let [lat_left, vert_left, level] = FUSED_OUTPUTS.map(&mut f);
        PerFused {
            lat_left,
            vert_left,
            level,
        }
    }

    /// [`PerFused::from_fn`] with a function that may fail; the first failure
    /// in [`FUSED_OUTPUTS`] order is returned.
    pub fn try_from_fn<E>(mut f: impl FnMut(Output) -> Result<T, E>) -> Result<Self, E> {
        let [lat_left, vert_left, level] = FUSED_OUTPUTS;
        Ok(PerFused {
            lat_left: f(lat_left)?,
            vert_left: f(vert_left)?,
            level: f(level)?,
        })
    }

    pub fn map<U>(self, mut f: impl FnMut(T) -> U) -> PerFused<U> {
        PerFused {
            lat_left: f(self.lat_left),
            vert_left: f(self.vert_left),
            level: f(self.level),
        }
    }

    pub fn zip<U>(self, other: PerFused<U>) -> PerFused<(T, U)> {
        PerFused {
            lat_left: (self.lat_left, other.lat_left),
            vert_left: (self.vert_left, other.vert_left),
            level: (self.level, other.level),
        }
    }

    pub fn as_mut(&mut self) -> PerFused<&mut T> {
        PerFused {
            lat_left: &mut self.lat_left,
            vert_left: &mut self.vert_left,
            level: &mut self.level,
        }
    }

    /// The values in channel order ([`PerFused::CHANNEL`]).
    pub fn into_array(self) -> [T; 3] {
        [self.lat_left, self.vert_left, self.level]
    }

    /// `(output, &value)` in channel order.
    pub fn iter(&self) -> impl Iterator<Item = (Output, &T)> {
        FUSED_OUTPUTS
            .into_iter()
            .zip([&self.lat_left, &self.vert_left, &self.level])
    }
}

impl<T> PerFused<Option<T>> {
    /// Every value, or `None` when one is missing.
    pub fn transpose(self) -> Option<PerFused<T>> {
        Some(PerFused {
            lat_left: self.lat_left?,
            vert_left: self.vert_left?,
            level: self.level?,
        })
    }
}

/// Written as an object keyed by the outputs' names, in channel order
/// (`{"I_ll": .., "I_vl": .., "I_e": ..}`).
impl<T: serde::Serialize> serde::Serialize for PerFused<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(FUSED_OUTPUTS.len()))?;
        for (o, v) in self.iter() {
            m.serialize_entry(o.symbol(), v)?;
        }
        m.end()
    }
}

/// A bank with its models loaded, in `bank.cells` order.
#[derive(Debug, Clone)]
pub struct LoadedBank {
    pub bank: Bank,
    /// `(file name, model, index of each fused output among the model's outputs)`.
    pub models: Vec<(String, Model, PerFused<usize>)>,
    /// The grid every model shares (one rate, or one chainage step).
    pub grid: crate::ident::fit::Grid,
}

/// The banks of a night (`nightly --bank` given once per vehicle type):
/// each run is estimated by the bank of its recording's `vehicle_type`.
/// With a single bank every run goes to it whatever its type, as before
/// several banks could be given.
#[derive(Debug, Clone)]
pub struct Banks {
    /// `(path as given, vehicle type of its models, bank)`, in the order given.
    pub banks: Vec<(std::path::PathBuf, Option<String>, LoadedBank)>,
}

impl Banks {
    /// Loads every bank ([`LoadedBank::load`]). With more than one, each
    /// bank's models must all name one vehicle type, and no two banks the
    /// same type: otherwise a run's bank would be ambiguous.
    pub fn load(paths: &[&Path]) -> Result<Banks, NightlyError> {
        let mut banks: Vec<(std::path::PathBuf, Option<String>, LoadedBank)> = Vec::with_capacity(paths.len());
        for path in paths {
            let lb = LoadedBank::load(path)?;
            let types: std::collections::BTreeSet<Option<&str>> =
                lb.models.iter().map(|(_, m, _)| m.vehicle_type.as_deref()).collect();
            let vtype = match types.iter().next() {
                Some(t) if types.len() == 1 => t.map(str::to_string),
                _ => None,
            };
            if paths.len() > 1 && vtype.is_none() {
                let why = if types.len() > 1 {
                    let names: Vec<&str> = types.iter().map(|t| t.unwrap_or("none")).collect();
                    format!("its models are of several vehicle types ({})", names.join(", "))
                } else {
                    "its models name no vehicle type".to_string()
                };
                return Err(NightlyError::Bank {
                    path: path.to_path_buf(),
                    what: format!("{why}: with several --bank, each bank serves one vehicle type"),
                });
            }
            let taken = banks.iter().find(|(_, t, _)| paths.len() > 1 && *t == vtype);
            if let Some((other, _, _)) = taken {
                return Err(NightlyError::Bank {
                    path: path.to_path_buf(),
                    what: format!(
                        "vehicle type `{}` already has a bank ({}): give one --bank per vehicle type",
                        vtype.as_deref().unwrap_or(""),
                        other.display()
                    ),
                });
            }
            banks.push((path.to_path_buf(), vtype, lb));
        }
        Ok(Banks { banks })
    }

    /// Index of the bank serving a run of vehicle type `vehicle_type`, or
    /// why there is none.
    pub fn for_type(&self, vehicle_type: &str) -> Result<usize, String> {
        if self.banks.len() == 1 {
            return Ok(0);
        }
        self.banks
            .iter()
            .position(|(_, t, _)| t.as_deref() == Some(vehicle_type))
            .ok_or_else(|| {
                let have: Vec<&str> = self.banks.iter().filter_map(|(_, t, _)| t.as_deref()).collect();
                format!(
                    "vehicle type `{vehicle_type}` has no bank (the banks serve {})",
                    have.join(", ")
                )
            })
    }

    /// What the `i`-th bank's model file names are prefixed with in a
    /// night's files: nothing with one bank (as before several could be
    /// given), else `<vehicle type>:`, since banks built alike name their
    /// model files alike.
    pub fn model_prefix(&self, i: usize) -> String {
        match &self.banks[i].1 {
            Some(t) if self.banks.len() > 1 => format!("{t}:"),
            _ => String::new(),
        }
    }

    /// The `i`-th bank.
    pub fn get(&self, i: usize) -> &LoadedBank {
        &self.banks[i].2
    }
}

/// Per-sample blend: cells and weights summing to 1; `None` outside the bank.
pub type Weights = Option<crate::uncertainty::bank::Blend>;

impl LoadedBank {
    /// Reads `DIR/bank.json` and every model it names, or, when `path` is a
    /// `.json` file, that one model as a bank of one cell serving every mass
    /// and speed.
    pub fn load(path: &Path) -> Result<LoadedBank, NightlyError> {
        let bad = |what: String| NightlyError::Bank {
            path: path.to_path_buf(),
            what,
        };
        let (bank, dir) = if path.is_file() {
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .ok_or_else(|| bad("not a file name".into()))?;
            let bank = Bank {
                kind: BankKind::Grid,
                cells: vec![BankCell {
                    model: name,
                    mass_kg: [0.0, 1.0e7],
                    speed_mps: [0.0, 1.0e3],
                    nominal_mass_kg: 0.0,
                    nominal_speed_mps: 0.0,
                    band_accuracy: None,
                    leading_end: None,
                }],
            };
            (bank, path.parent().unwrap_or(Path::new(".")).to_path_buf())
        } else {
            let file = path.join("bank.json");
            let text = std::fs::read_to_string(&file).map_err(|e| NightlyError::Bank {
                path: file.clone(),
                what: format!("cannot read ({e}): give a folder with bank.json or one model .json"),
            })?;
            let bank = Bank::from_json_str(&text).map_err(|e| NightlyError::Bank {
                path: file.clone(),
                what: e.to_string(),
            })?;
            (bank, path.to_path_buf())
        };
        let mut models = Vec::with_capacity(bank.cells.len());
        for c in &bank.cells {
            let m = Model::load(&dir.join(&c.model)).map_err(|e| bad(e.to_string()))?;
            let idx = PerFused::try_from_fn(|o| {
                m.outputs.iter().position(|x| *x == o).ok_or_else(|| {
                    bad(format!(
                        "model `{}` has no output {} (the nightly job fuses I_ll, I_vl, I_e)",
                        c.model,
                        o.symbol()
                    ))
                })
            })?;
            models.push((c.model.clone(), m, idx));
        }
        // Distance-grid models differ in their equivalent rates (speed / step)
        // but share the step, so their estimates land on one grid to blend.
        let grid = models[0].1.grid();
        if let Some((name, m, _)) = models.iter().find(|(_, m, _)| m.grid() != grid) {
            return Err(bad(format!(
                "model `{name}` runs on {:?}, `{}` on {grid:?}: a bank's models must share one grid",
                m.grid(),
                models[0].0
            )));
        }
        Ok(LoadedBank { bank, models, grid })
    }

    /// Lowest speed any cell of the mass row for runs led by `end` serves, m/s.
    pub fn lowest_speed(&self, mass_kg: f64, end: &str) -> Option<f64> {
        self.bank
            .cells
            .iter()
            .filter(|c| c.mass_kg[0] <= mass_kg && mass_kg <= c.mass_kg[1])
            .filter(|c| c.serves_end(end))
            .map(|c| c.speed_mps[0])
            .min_by(f64::total_cmp)
    }

    /// Why no cell serves a run of this mass led by `end`, if none does.
    pub fn refuses(&self, mass_kg: f64, end: &str) -> Option<String> {
        if self.lowest_speed(mass_kg, end).is_some() {
            return None;
        }
        let ends = self.bank.leading_ends();
        Some(if !ends.is_empty() && !ends.contains(&end) {
            format!(
                "leading end {end}: the bank's cells serve runs led by end {} only",
                ends.join(" or ")
            )
        } else {
            format!("mass {mass_kg} kg is outside every cell of the bank")
        })
    }

    /// Blend weights at each speed sample (`zone_mps` wide blending zones),
    /// one at a time: a long run's would take 48 bytes a sample.
    pub fn weights<'a>(
        &self,
        mass_kg: f64,
        end: &str,
        speed: &'a [f64],
        zone_mps: f64,
    ) -> impl Iterator<Item = Weights> + 'a {
        let blender = self.bank.blender(mass_kg, zone_mps, end);
        speed.iter().map(move |v| blender.as_ref().and_then(|b| b.at(*v)))
    }
}

/// Estimates `recordings` (`(name, recording)`) with the models, one
/// `estimate_batch` call per model over the recordings that need it
/// (`needs(recording index, model index)`), in model order: a filter bank
/// is set up once per model and a backend call carries many recordings.
/// Returns, per recording, each model it needed with that model's estimate
/// or error, keyed by model index.
pub fn estimate_per_model<'a>(
    models: impl IntoIterator<Item = &'a Model>,
    recordings: &[(&str, &Recording)],
    needs: impl Fn(usize, usize) -> bool,
    backend: &dyn Backend,
) -> Vec<BTreeMap<usize, Result<Estimate, IdentError>>> {
    let mut out: Vec<BTreeMap<usize, Result<Estimate, IdentError>>> =
        recordings.iter().map(|_| BTreeMap::new()).collect();
    for (m, model) in models.into_iter().enumerate() {
        let users: Vec<usize> = (0..recordings.len()).filter(|&i| needs(i, m)).collect();
        if users.is_empty() {
            continue;
        }
        let items: Vec<(&str, &Recording)> = users.iter().map(|&i| recordings[i]).collect();
        for (&i, r) in users.iter().zip(model.estimate_batch(&items, backend)) {
            out[i].insert(m, r);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_fused_channels_follow_fused_outputs() {
        let ch = PerFused::CHANNEL;
        for (o, c) in ch.iter() {
            assert_eq!(FUSED_OUTPUTS[*c], o);
        }
        assert_eq!(PerFused::from_fn(|o| o), PerFused::CHANNEL.map(|c| FUSED_OUTPUTS[c]));
        assert_eq!(PerFused::from_fn(|o| o).into_array(), FUSED_OUTPUTS);
        let failed = PerFused::try_from_fn(|o| if o == Output::Level { Err(o) } else { Ok(0) });
        assert_eq!(failed, Err(Output::Level));
        // written keyed by name, in channel order
        let v = PerFused {
            lat_left: 1.0,
            vert_left: 2.0,
            level: 3.0,
        };
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"I_ll":1.0,"I_vl":2.0,"I_e":3.0}"#
        );
    }

    fn two_cell_bank() -> LoadedBank {
        let cell = |name: &str, lo: f64, hi: f64| BankCell {
            model: name.into(),
            mass_kg: [50_000.0, 60_000.0],
            speed_mps: [lo, hi],
            nominal_mass_kg: 55_000.0,
            nominal_speed_mps: 0.5 * (lo + hi),
            band_accuracy: None,
            leading_end: None,
        };
        LoadedBank {
            bank: Bank {
                kind: BankKind::Grid,
                cells: vec![cell("a", 10.0, 20.0), cell("b", 20.0, 30.0)],
            },
            models: vec![],
            grid: crate::ident::fit::Grid::Time(20.0),
        }
    }

    #[test]
    fn weights_blend_across_a_speed_border_without_steps() {
        let b = two_cell_bank();
        // speed ramps through the 20 m/s border; zone 2 m/s: 19..21 mixes
        let speed: Vec<f64> = (0..=100).map(|k| 15.0 + 0.1 * k as f64).collect();
        let w: Vec<Weights> = b.weights(55_000.0, "A", &speed, 2.0).collect();
        let share_b = |k: usize| {
            w[k].as_ref()
                .map(|v| v.iter().filter(|(c, _)| *c == 1).map(|(_, x)| x).sum::<f64>())
                .unwrap_or(f64::NAN)
        };
        assert_eq!(share_b(0), 0.0); // 15 m/s
        assert!((share_b(50) - 0.5).abs() < 1e-9); // 20 m/s, on the border
        assert_eq!(share_b(100), 1.0); // 25 m/s
        for (k, v) in speed.iter().enumerate().skip(1) {
            // 0.1 m/s steps over a 2 m/s zone: at most 0.05 per step
            assert!((share_b(k) - share_b(k - 1)).abs() <= 0.05 + 1e-9, "step at {v}");
        }
        assert!(b.weights(55_000.0, "A", &[5.0], 2.0).all(|w| w.is_none()));
        assert!(b.refuses(70_000.0, "A").is_some_and(|w| w.contains("mass 70000 kg")));
        assert_eq!(b.lowest_speed(55_000.0, "A"), Some(10.0));
    }
}
