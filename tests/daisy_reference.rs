//! External reference: the DaISy evaporator protocol of
//! `../shared/reference/README.md` (MATLAB `arx`/`compare` conventions), whose
//! printed one-step and simulation fit figures come from numpy and statsmodels.

use fleetgeom::ident::{fit_segments, Segment, Structure};
use std::path::PathBuf;

fn reference_file(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/reference/daisy")
        .join(name);
    if p.exists() {
        Some(p)
    } else {
        eprintln!(
            "skipping: {} not found (the shared reference folder is absent)",
            p.display()
        );
        None
    }
}

fn load(path: &PathBuf, cols: usize) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).expect("readable reference file");
    let mut out = vec![Vec::new(); cols];
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: Vec<f64> = line.split_whitespace().map(|s| s.parse().expect("number")).collect();
        assert_eq!(v.len(), cols, "row width");
        for (c, x) in out.iter_mut().zip(v) {
            c.push(x);
        }
    }
    out
}

fn fit_percent(y: &[f64], yhat: &[f64]) -> f64 {
    let m = y.iter().sum::<f64>() / y.len() as f64;
    let e: f64 = y.iter().zip(yhat).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    let d: f64 = y.iter().map(|a| (a - m).powi(2)).sum::<f64>().sqrt();
    100.0 * (1.0 - e / d)
}

/// Returns (one-step fit %, simulation fit %) per output.
fn protocol(data: &[Vec<f64>], na: usize, nb: usize) -> (Vec<f64>, Vec<f64>) {
    // 1. Remove each channel's mean over the whole record.
    let centred: Vec<Vec<f64>> = data
        .iter()
        .map(|c| {
            let m = c.iter().sum::<f64>() / c.len() as f64;
            c.iter().map(|v| v - m).collect()
        })
        .collect();
    let n = centred[0].len();
    let ne = 2 * n / 3;
    let split = |range: std::ops::Range<usize>| Segment {
        y: centred[3..6].iter().map(|c| c[range.clone()].to_vec()).collect(),
        u: centred[0..3].iter().map(|c| c[range.clone()].to_vec()).collect(),
    };
    let est = split(0..ne);
    let val = split(ne..n);
    let fit = fit_segments(&[est], &Structure::arx_scalar(3, 3, na, nb, 1), 0.0).expect("fit");
    let m = na.max(nb);
    let u: Vec<&[f64]> = val.u.iter().map(|c| c.as_slice()).collect();
    let y: Vec<&[f64]> = val.y.iter().map(|c| c.as_slice()).collect();
    let pred = fit.poly.predict(&u, &y);
    let sim = fit.poly.simulate(&u);
    let one: Vec<f64> = (0..3).map(|i| fit_percent(&y[i][m..], &pred[i][m..])).collect();
    let free: Vec<f64> = (0..3).map(|i| fit_percent(y[i], &sim[i])).collect();
    (one, free)
}

fn assert_close(got: &[f64], want: &[f64], what: &str) {
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() <= 0.051, "{what}: got {got:.2?}, reference {want:?}");
    }
}

#[test]
fn evaporator_order_2_matches_reference_figures() {
    let Some(p) = reference_file("evaporator.dat") else {
        return;
    };
    let data = load(&p, 6);
    let (one, free) = protocol(&data, 2, 2);
    assert_close(&one, &[83.2, 51.2, 85.1], "one-step na=nb=2");
    assert_close(&free, &[23.6, 18.4, 30.4], "simulation na=nb=2");
}

#[test]
fn evaporator_order_10_matches_reference_figures() {
    let Some(p) = reference_file("evaporator.dat") else {
        return;
    };
    let data = load(&p, 6);
    let (one, free) = protocol(&data, 10, 10);
    assert_close(&one, &[82.9, 59.4, 85.3], "one-step na=nb=10");
    assert_close(&free, &[44.9, 55.4, 28.6], "simulation na=nb=10");
}
