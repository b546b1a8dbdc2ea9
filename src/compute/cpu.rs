//! The CPU backend: rayon over segments and (model, run) pairs, f64
//! throughout; also the reference the GPU backend is compared with.
//!
//! Layer: compute backends. May import the kernel layer and rayon, and the
//! shared types of `super`.

use super::{Backend, CellSegment, ComputeError, Filter, LagGram, Poly, Signals};
use crate::kernel::fft_fir::{fft_pays, FftFir};
use rayon::prelude::*;

/// rayon over segments and (model, run) pairs; f64 throughout.
pub struct CpuBackend;

/// Segments one CPU task sums before its partial Gram is merged: enough to
/// amortise a partial for many short segments, few enough to spread them.
const SEGMENTS_PER_TASK: usize = 8;

impl Backend for CpuBackend {
    fn describe(&self) -> String {
        format!("CPU (rayon, {} threads, f64)", rayon::current_num_threads())
    }

    /// Segments are summed in fixed runs of [`SEGMENTS_PER_TASK`] and the
    /// runs merged in order, so the bytes do not depend on the thread count.
    fn gram_cells(
        &self,
        segments: &[CellSegment],
        channels: usize,
        max_lag: usize,
        cells: usize,
    ) -> Result<Vec<LagGram>, ComputeError> {
        let fresh = || (0..cells).map(|_| LagGram::new(channels, max_lag)).collect::<Vec<_>>();
        let runs: Vec<Vec<LagGram>> = segments
            .par_chunks(SEGMENTS_PER_TASK)
            .map(|run| {
                let mut acc = fresh();
                for s in run {
                    acc[s.cell].add_segment(&s.z);
                }
                acc
            })
            .collect();
        let mut total = fresh();
        for run in &runs {
            for (x, y) in total.iter_mut().zip(run) {
                x.merge(y);
            }
        }
        Ok(total)
    }

    /// Sums the raw data and divides each Gram entry by its two channels'
    /// scales afterwards (D G D), instead of a standardised copy of every
    /// channel: one pass over the data fewer and no large allocation.
    fn gram_standardised(
        &self,
        segments: &[Vec<&[f64]>],
        scales: &[f64],
        max_lag: usize,
    ) -> Result<LagGram, ComputeError> {
        let cells: Vec<CellSegment> = segments.iter().map(|z| CellSegment { cell: 0, z: z.clone() }).collect();
        let mut g = self.gram_cells(&cells, scales.len(), max_lag, 1)?.remove(0);
        g.standardise(scales);
        Ok(g)
    }

    /// A pure FIR runs by overlap-save FFT convolution wherever the cost
    /// model says it is cheaper than the direct form
    /// (`kernel::fft_fir::fft_pays`); its tap spectra are made once per
    /// model, for all runs.
    fn run_filters(&self, models: &[Filter], runs: &[&Signals]) -> Result<Vec<Signals>, ComputeError> {
        let plans: Vec<Option<FftFir>> = models
            .par_iter()
            .map(|m| {
                let pays = runs.iter().any(|u| uses_fft(&m.poly, u));
                if pays {
                    FftFir::new(&m.poly)
                } else {
                    None
                }
            })
            .collect();
        let pairs: Vec<(usize, usize)> = (0..models.len())
            .flat_map(|m| (0..runs.len()).map(move |r| (m, r)))
            .collect();
        Ok(pairs
            .par_iter()
            .map(|&(m, r)| simulate_with(&models[m], plans[m].as_ref(), runs[r]))
            .collect())
    }
}

/// Whether `poly` over `u` goes through the FFT: a pure FIR, one channel
/// per model input, and cheaper so by the cost model.
fn uses_fft(poly: &Poly, u: &Signals) -> bool {
    u.channels() == poly.nu && fft_pays(poly, u.len())
}

/// The CPU free run of one model over one run (the reference for the GPU):
/// by FFT where [`CpuBackend::run_filters`] would use it, otherwise the
/// direct form (`Poly::simulate`).
pub fn simulate_one(model: &Filter, u: &Signals) -> Signals {
    let plan = if uses_fft(&model.poly, u) {
        FftFir::new(&model.poly)
    } else {
        None
    };
    simulate_with(model, plan.as_ref(), u)
}

/// One model over one run, through `plan` (the model's tap spectra) where
/// this run's length pays for it.
fn simulate_with(model: &Filter, plan: Option<&FftFir>, u: &Signals) -> Signals {
    let plan = plan.filter(|_| uses_fft(&model.poly, u));
    let run = |u: &Signals| match plan {
        Some(p) => p.run(&u.slices()),
        None => model.poly.simulate(&u.slices()),
    };
    if model.reverse {
        let mut y = run(&u.reversed());
        y.iter_mut().for_each(|c| c.reverse());
        y
    } else {
        run(u)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compute::{CellSegment, Filter};

    /// The CPU Gram without its `gram_standardised` override: the trait's
    /// default, which standardises copies of the data.
    struct Copying;

    impl Backend for Copying {
        fn describe(&self) -> String {
            "copying".into()
        }
        fn gram_cells(
            &self,
            segments: &[CellSegment],
            channels: usize,
            max_lag: usize,
            cells: usize,
        ) -> Result<Vec<LagGram>, ComputeError> {
            CpuBackend.gram_cells(segments, channels, max_lag, cells)
        }
        fn run_filters(&self, models: &[Filter], runs: &[&Signals]) -> Result<Vec<Signals>, ComputeError> {
            CpuBackend.run_filters(models, runs)
        }
    }

    #[test]
    fn folded_scaling_equals_standardised_copies() {
        let mut r = crate::rng::Rng::new(3);
        let data: Vec<Vec<Vec<f64>>> = [500usize, 9, 4100, 2]
            .iter()
            .map(|&n| {
                (0..3)
                    .map(|k| (0..n).map(|_| (k + 1) as f64 * r.normal() + 0.2).collect())
                    .collect()
            })
            .collect();
        let segs: Vec<Vec<&[f64]>> = data.iter().map(|s| s.iter().map(|c| c.as_slice()).collect()).collect();
        let scales = [0.7, 2.5, 40.0];
        let want = Copying.gram_standardised(&segs, &scales, 5).unwrap();
        let got = CpuBackend.gram_standardised(&segs, &scales, 5).unwrap();
        assert_eq!((got.rows, got.segments), (want.rows, want.segments));
        let scale = want.g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in got.g.iter().zip(&want.g) {
            assert!((a - b).abs() <= 1e-12 * scale, "{a} vs {b}");
        }
    }
}
