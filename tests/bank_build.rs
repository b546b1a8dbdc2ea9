//! `bank build` on a small grid: deviations from the nominal model grow with
//! the mass difference (thesis Table 4.2's trend, on our simulator), and the
//! written bank covers its declared range without gaps or overlaps.

use fleetgeom::compute::CpuBackend;
use fleetgeom::uncertainty::build::build_bank;
use fleetgeom::uncertainty::Bank;

const SCENARIO: &str = r#"
name = "small-bank"
[[line]]
id = "calib"
length_m = 2600.0
spectrum = "fra6"
seed = 7
wavelength_max_m = 100.0
[[vehicle]]
id = "E2"
preset = "e2"
[[run]]
line = "calib"
vehicle = "E2"
date = "2026-12-01"
speed_mps = 25.0
[bank]
line = "calib"
vehicle = "E2"
masses_kg = [52000.0, 54000.0, 56000.0, 58000.0, 60000.0]
speeds_mps = [25.0, 30.0]
length_m = 2500.0
structure = "fir"
lead = 20
lag = 20
"#;

#[test]
fn deviation_grows_with_mass_difference_and_bank_covers_range() {
    let dir = tempfile::tempdir().unwrap();
    let sc = dir.path().join("s.toml");
    std::fs::write(&sc, SCENARIO).unwrap();
    let out = dir.path().join("bank");
    let rep = build_bank(&sc, &out, &CpuBackend, &|_| {}).unwrap();
    let m = &rep.mass_axis;
    assert_eq!(m.nominal_index, 2);
    let dev = |k: usize| -> f64 {
        m.deviations.variants[k]
            .deviation_mm
            .values()
            .fold(0.0, |a: f64, b| a.max(*b))
    };
    assert_eq!(dev(2), 0.0, "a model against itself has no deviation");
    assert!(
        dev(1) < dev(0),
        "52 t deviates more than 54 t from the 56 t model: {} vs {}",
        dev(0),
        dev(1)
    );
    assert!(
        dev(3) < dev(4),
        "60 t deviates more than 58 t: {} vs {}",
        dev(4),
        dev(3)
    );
    assert!(dev(1) > 0.0 && dev(3) > 0.0);
    let bank = Bank::from_json_str(&std::fs::read_to_string(out.join("bank.json")).unwrap()).unwrap();
    bank.validate().unwrap();
    for c in &bank.cells {
        assert!(out.join(&c.model).exists(), "cell model {} written", c.model);
    }
    let lo = bank.cells.iter().map(|c| c.mass_kg[0]).fold(f64::INFINITY, f64::min);
    let hi = bank.cells.iter().map(|c| c.mass_kg[1]).fold(0.0, f64::max);
    assert_eq!((lo, hi), (52000.0, 60000.0));
    // Every grid condition selects a cell.
    for mass in [52000.0, 53000.0, 56000.0, 59999.0, 60000.0] {
        for speed in [25.0, 27.0, 30.0] {
            assert!(bank.select(mass, speed).is_some(), "({mass}, {speed}) not covered");
        }
    }
    assert!(
        !out.with_extension("partial").exists(),
        "no half-written bank left behind"
    );
}
