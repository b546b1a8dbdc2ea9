//! `bank build` on a small grid: deviations from the nominal model grow with
//! the mass difference (thesis Table 4.2's trend, on our simulator), and the
//! written bank covers its declared range without gaps or overlaps. A bad
//! `[bank]` table or output is refused before any simulation, naming the
//! scenario file and the field, and nothing of the user's is touched.

mod common;
use common::snapshot;
use fleetgeom::banks::build::{build_bank, BuildError};
use fleetgeom::batch::{NoProgress, Progress};
use fleetgeom::compute::CpuBackend;
use fleetgeom::uncertainty::Bank;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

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
    let rep = build_bank(&sc, &out, &CpuBackend, &NoProgress).unwrap();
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
            assert!(bank.select(mass, speed, "A").is_some(), "({mass}, {speed}) not covered");
        }
    }
    assert!(
        !out.with_extension("partial").exists(),
        "no half-written bank left behind"
    );
}

/// The scenario with `key = value` lines of its [bank] table replaced (or
/// added when absent; removed when the value is empty).
fn with_bank(changes: &[(&str, &str)]) -> String {
    let (head, bank) = SCENARIO.split_once("[bank]").unwrap();
    let mut lines: Vec<String> = bank.lines().map(String::from).collect();
    for (key, value) in changes {
        let new = format!("{key} = {value}");
        let at = lines
            .iter()
            .position(|l| l.split('=').next().map(str::trim) == Some(key));
        match (at, value.is_empty()) {
            (Some(i), true) => {
                lines.remove(i);
            }
            (Some(i), false) => lines[i] = new,
            (None, _) => lines.push(new),
        }
    }
    format!("{head}[bank]{}\n", lines.join("\n"))
}

/// Counts the runs `build_bank` simulates: it notes each one's id.
struct Simulated(AtomicUsize);

impl Progress for Simulated {
    fn start(&self, _: &str, _: Option<u64>) {}
    fn advance(&self, _: u64) {}
    fn note(&self, _: &str) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
    fn finish(&self) {}
}

/// Runs `build_bank` and returns its error and how many runs it simulated.
fn refused(scenario: &Path, out: &Path) -> (BuildError, usize) {
    let simulated = Simulated(AtomicUsize::new(0));
    let e = build_bank(scenario, out, &CpuBackend, &simulated).expect_err("refused");
    (e, simulated.0.load(Ordering::Relaxed))
}

/// `[bank]` keys changed, the field the error must name, and text it must hold.
type Case<'a> = (&'a [(&'a str, &'a str)], &'a str, &'a str);

#[test]
fn bad_bank_tables_are_refused_before_any_simulation_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[Case] = &[
        (&[("masses_kg", "[]")], "masses_kg", "is empty"),
        (&[("masses_kg", "[52000.0, nan]")], "masses_kg", "NaN kg"),
        (&[("masses_kg", "[40000.0, 52000.0]")], "masses_kg", "40000 kg"),
        (&[("masses_kg", "[52000.0, 54000.0, 52000.0]")], "masses_kg", "twice"),
        (&[("speeds_mps", "[]")], "speeds_mps", "is empty"),
        (&[("speeds_mps", "[25.0, -30.0]")], "speeds_mps", "-30 m/s"),
        (&[("speeds_mps", "[25.0, inf]")], "speeds_mps", "inf m/s"),
        (&[("lead", "100000")], "lead", "100000 is above"),
        (&[("lag", "100000")], "lag", "100000 is above"),
        (
            &[("structure", "\"arx\""), ("lead", ""), ("lag", ""), ("na", "100000")],
            "na",
            "100000 is above",
        ),
        (
            &[("structure", "\"arx\""), ("lead", ""), ("lag", ""), ("nb", "0")],
            "nb",
            "at least one",
        ),
        (&[("lead", "400"), ("lag", "400")], "lead/lag", "parameters per output"),
        (
            &[("lead", "500"), ("lag", "500"), ("lpv", "[1, 4]")],
            "lpv",
            "Gram matrix",
        ),
        (
            &[("lpv", "[2, 1]")],
            "lpv",
            "speed order 2 needs at least 3 grid points",
        ),
        (
            &[("lead", "100"), ("lag", "100"), ("lpv", "[1, 4]")],
            "lpv",
            "6 runs give",
        ),
        (&[("length_m", "nan")], "length_m", "NaN m"),
        (&[("length_m", "100.0")], "length_m", "100 m"),
        (&[("sample_rate_hz", "0.0")], "sample_rate_hz", "0 Hz"),
        (&[("sample_rate_hz", "1000.0")], "sample_rate_hz", "1000 Hz"),
        (&[("step_m", "0.0")], "step_m", "0 m"),
        (&[("band_hz", "[0.9, 50.0]")], "band_hz", "Nyquist"),
        (&[("band_hz", "[2.0, 1.0]")], "band_hz", "[2, 1] Hz"),
        (
            &[("standards_mm", "{ I_ll = 4.0, I_vl = 7.0 }")],
            "standards_mm",
            "`I_e`",
        ),
        (
            &[("standards_mm", "{ I_ll = 4.0, I_vl = 7.0, I_e = -5.0 }")],
            "standards_mm",
            "-5 mm",
        ),
        (
            &[("standards_mm", "{ I_ll = 4.0, I_vl = 7.0, I_e = 5.0, I_x = 1.0 }")],
            "standards_mm",
            "`I_x`",
        ),
        (&[("noise_ug_rthz", "-1.0")], "noise_ug_rthz", "-1"),
        (&[("line", "\"nowhere\"")], "line", "`nowhere`"),
        (&[("vehicle", "\"nobody\"")], "vehicle", "`nobody`"),
    ];
    // Runs that do not fit the line, or last for hours.
    let short_line = with_bank(&[]).replace("length_m = 2600.0", "length_m = 200.0");
    let long_line = with_bank(&[("speeds_mps", "[1.0, 30.0]"), ("length_m", "50000.0")])
        .replace("length_m = 2600.0", "length_m = 100000.0");
    let mut texts: Vec<(String, &str, &str)> = cases
        .iter()
        .map(|(changes, field, why)| (with_bank(changes), *field, *why))
        .collect();
    texts.push((short_line, "line", "200 m long"));
    texts.push((long_line, "length_m", "lasts 50000 s"));
    for (k, (text, field, why)) in texts.iter().enumerate() {
        let changes = text.split_once("[bank]").unwrap().1;
        let sc = dir.path().join(format!("case{k}.toml"));
        std::fs::write(&sc, text).unwrap();
        let out = dir.path().join(format!("bank{k}"));
        let (e, simulated) = refused(&sc, &out);
        let msg = e.to_string();
        assert!(
            matches!(&e, BuildError::Field { field: f, .. } if f == field),
            "{changes:?}: want field {field}, got {msg}"
        );
        assert!(
            msg.starts_with(&format!("{}: [bank] {field}: ", sc.display())) && msg.contains(why),
            "{changes:?}: {msg}"
        );
        assert!(!msg.contains('\n'), "one line: {msg}");
        assert_eq!(simulated, 0, "{changes:?}: refused before any simulation");
        assert!(!out.exists(), "{changes:?}: nothing written");
    }
}

/// A structure word or order that does not belong is refused while the
/// table is read, before any simulation, naming the key.
#[test]
fn structure_keys_of_the_wrong_kind_are_refused_on_reading() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&[(&str, &str)], &str)] = &[
        (&[("structure", "\"ssm\"")], "structure `ssm`: expected arx or fir"),
        (
            &[("structure", "\"arx\"")],
            "`lead` is an order of structure = \"fir\", not of \"arx\"",
        ),
        (
            &[("na", "4")],
            "`na` is an order of structure = \"arx\", not of \"fir\"",
        ),
    ];
    for (k, (changes, why)) in cases.iter().enumerate() {
        let sc = dir.path().join(format!("case{k}.toml"));
        std::fs::write(&sc, with_bank(changes)).unwrap();
        let out = dir.path().join(format!("bank{k}"));
        let (e, simulated) = refused(&sc, &out);
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("{}: [bank] table", sc.display())) && msg.contains(why),
            "{changes:?}: {msg}"
        );
        assert_eq!(simulated, 0, "{changes:?}: refused before any simulation");
        assert!(!out.exists(), "{changes:?}: nothing written");
    }
}

#[test]
fn outputs_that_are_not_a_bank_are_refused_and_left_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let sc = d.join("s.toml");
    std::fs::write(&sc, SCENARIO).unwrap();
    // An unrelated folder: kept byte for byte.
    let thesis = d.join("thesis");
    std::fs::create_dir_all(thesis.join("figures")).unwrap();
    std::fs::write(thesis.join("thesis.tex"), b"\\chapter{Banks}").unwrap();
    std::fs::write(thesis.join("figures/sigma.svg"), b"<svg/>").unwrap();
    let before = snapshot(d);
    let (e, simulated) = refused(&sc, &thesis);
    assert!(e.to_string().contains("bank.json"), "{e}");
    assert_eq!(simulated, 0);
    assert_eq!(snapshot(d), before, "nothing of the user's changed, nothing added");
    // A file: refused, unchanged, no FILE.old-* beside it.
    let file = d.join("notes.txt");
    std::fs::write(&file, b"keep me").unwrap();
    let before = snapshot(d);
    let (e, simulated) = refused(&sc, &file);
    assert!(e.to_string().contains("not a folder"), "{e}");
    assert_eq!(simulated, 0);
    assert_eq!(snapshot(d), before, "the file is left as it was, nothing renamed aside");
    // The scenario's own folder holds an input.
    let (e, _) = refused(&sc, d);
    assert!(e.to_string().contains("holds the input"), "{e}");
    assert_eq!(snapshot(d), before);
}
