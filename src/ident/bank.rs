//! Filter banks on the CPU: many single-input single-output recurrences over
//! many signals (the scipy `lfilter` workload), run eight at a time in
//! interleaved lanes so that the compiler keeps vector registers full and the
//! output recursion's latency is hidden behind independent lanes.

use rayon::prelude::*;

/// Lanes filtered together; a multiple of the 2- and 4-wide vector units.
const LANES: usize = 8;

/// A SISO recurrence in MATLAB/scipy form:
/// y(t) = sum_j b[j] u(t - first_lag - j) - sum_{k>=1} a[k-1] y(t-k).
#[derive(Debug, Clone, PartialEq)]
pub struct Siso {
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    /// Lag of b[0]; negative looks ahead.
    pub first_lag: i64,
}

impl Siso {
    /// Plain sample-by-sample recurrence (the reference for the lane kernel).
    pub fn filter(&self, u: &[f64]) -> Vec<f64> {
        let n = u.len();
        let mut y = vec![0.0; n];
        for t in 0..n {
            let mut acc = 0.0;
            for (j, bj) in self.b.iter().enumerate() {
                let s = t as i64 - self.first_lag - j as i64;
                if s >= 0 && (s as usize) < n {
                    acc += bj * u[s as usize];
                }
            }
            for (k, ak) in self.a.iter().enumerate() {
                if k < t {
                    acc -= ak * y[t - k - 1];
                }
            }
            y[t] = acc;
        }
        y
    }
}

/// Applies `filters[p.0]` to `inputs[p.1]` for every pair; all filters share
/// one shape (orders and first lag). Returns outputs in pair order.
pub fn siso_bank(filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)]) -> Vec<Vec<f64>> {
    let groups: Vec<&[(usize, usize)]> = pairs.chunks(LANES).collect();
    groups
        .par_iter()
        .flat_map_iter(|g| {
            let same_len = g.iter().all(|p| inputs[p.1].len() == inputs[g[0].1].len());
            let shape_ok = g.iter().all(|p| {
                let f = &filters[p.0];
                let f0 = &filters[g[0].0];
                f.a.len() == f0.a.len() && f.b.len() == f0.b.len() && f.first_lag == f0.first_lag
            });
            if g.len() == LANES && same_len && shape_ok {
                lanes(filters, inputs, g)
            } else {
                g.iter().map(|p| filters[p.0].filter(inputs[p.1])).collect()
            }
        })
        .collect()
}

/// Samples per chunk: the interleaved chunk buffers stay in L2 cache, and no
/// full-length scratch copy is ever allocated.
const CHUNK: usize = 2048;

/// Eight filters over eight equal-length inputs. Each chunk of time is
/// interleaved `[t][lane]` into a buffer zero-padded beyond the record (so
/// every step runs the same unchecked kernel), filtered, and written out; the
/// last `na` outputs carry the state into the next chunk.
fn lanes(filters: &[Siso], inputs: &[&[f64]], g: &[(usize, usize)]) -> Vec<Vec<f64>> {
    let f0 = &filters[g[0].0];
    let (na, nb, first) = (f0.a.len(), f0.b.len(), f0.first_lag);
    let n = inputs[g[0].1].len();
    let mut a = vec![[0.0f64; LANES]; na];
    let mut b = vec![[0.0f64; LANES]; nb];
    for (l, p) in g.iter().enumerate() {
        for (ak, v) in a.iter_mut().zip(&filters[p.0].a) {
            ak[l] = *v;
        }
        for (bj, v) in b.iter_mut().zip(&filters[p.0].b) {
            bj[l] = *v;
        }
    }
    // Input reach behind and ahead of the current sample.
    let back = (first + nb as i64 - 1).max(0) as usize;
    let ahead = (-first).max(0) as usize;
    let mut ub = vec![[0.0f64; LANES]; CHUNK + back + ahead];
    let mut yb = vec![[0.0f64; LANES]; na + CHUNK];
    let mut out: Vec<Vec<f64>> = (0..g.len()).map(|_| Vec::with_capacity(n)).collect();
    for c0 in (0..n).step_by(CHUNK) {
        let len = CHUNK.min(n - c0);
        // Buffer row k holds sample c0 + k - back; rows outside the record are zero.
        let rows = len + back + ahead;
        let k_lo = back.saturating_sub(c0);
        let k_hi = (n + back - c0).min(rows);
        ub[..k_lo].fill([0.0; LANES]);
        ub[k_hi..rows].fill([0.0; LANES]);
        for (l, p) in g.iter().enumerate() {
            let src = &inputs[p.1][c0 + k_lo - back..c0 + k_hi - back];
            for (row, v) in ub[k_lo..k_hi].iter_mut().zip(src) {
                row[l] = *v;
            }
        }
        kernel(&a, &b, back as i64 - first, &ub, &mut yb, len);
        for (l, o) in out.iter_mut().enumerate() {
            o.extend(yb[na..na + len].iter().map(|row| row[l]));
        }
        yb.copy_within(len..len + na, 0);
    }
    out
}

/// The recurrence over one chunk, with AVX2 when the processor has it
/// (checked at run time, so the binary still runs on any x86-64).
/// `ub[t + shift - j]` is the input of term j at output sample t;
/// `yb[na + t]` receives output t, `yb[..na]` holds the previous outputs.
fn kernel(
    a: &[[f64; LANES]],
    b: &[[f64; LANES]],
    shift: i64,
    ub: &[[f64; LANES]],
    yb: &mut [[f64; LANES]],
    len: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature the function is compiled for was detected above.
        unsafe { kernel_avx2(a, b, shift, ub, yb, len) };
        return;
    }
    kernel_body(a, b, shift, ub, yb, len)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn kernel_avx2(
    a: &[[f64; LANES]],
    b: &[[f64; LANES]],
    shift: i64,
    ub: &[[f64; LANES]],
    yb: &mut [[f64; LANES]],
    len: usize,
) {
    kernel_body(a, b, shift, ub, yb, len)
}

/// The input terms do not depend on earlier outputs, so they sum in their
/// own accumulator and only the output terms form the recursion's chain.
/// Plain multiplies and adds (no fused multiply-add): every processor path
/// gives the same bytes.
#[inline(always)]
fn kernel_body(
    a: &[[f64; LANES]],
    b: &[[f64; LANES]],
    shift: i64,
    ub: &[[f64; LANES]],
    yb: &mut [[f64; LANES]],
    len: usize,
) {
    let na = a.len();
    for t in 0..len {
        let base = (t as i64 + shift) as usize;
        let mut fwd = [0.0f64; LANES];
        for (j, bj) in b.iter().enumerate() {
            let us = &ub[base - j];
            for l in 0..LANES {
                fwd[l] += bj[l] * us[l];
            }
        }
        let mut back = [0.0f64; LANES];
        for (k, ak) in a.iter().enumerate().skip(1) {
            let yk = &yb[na + t - k - 1];
            for l in 0..LANES {
                back[l] += ak[l] * yk[l];
            }
        }
        let mut out = fwd;
        if let Some(a1) = a.first() {
            let y1 = yb[na + t - 1];
            for l in 0..LANES {
                out[l] = fwd[l] - back[l] - a1[l] * y1[l];
            }
        }
        yb[na + t] = out;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn lanes_equal_plain_recurrence_including_look_ahead_and_ragged_groups() {
        let mut r = Rng::new(5);
        for first in [1i64, 0, -3] {
            let filters: Vec<Siso> = (0..5)
                .map(|_| Siso {
                    a: (0..4).map(|k| 0.3f64.powi(k + 1) * r.normal()).collect(),
                    b: (0..6).map(|_| r.normal()).collect(),
                    first_lag: first,
                })
                .collect();
            let data: Vec<Vec<f64>> = (0..4).map(|_| (0..777).map(|_| r.normal()).collect()).collect();
            let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
            let pairs: Vec<(usize, usize)> = (0..5).flat_map(|m| (0..4).map(move |i| (m, i))).collect();
            let out = siso_bank(&filters, &inputs, &pairs);
            assert_eq!(out.len(), 20);
            for (o, p) in out.iter().zip(&pairs) {
                let want = filters[p.0].filter(inputs[p.1]);
                for (x, w) in o.iter().zip(&want) {
                    assert!(
                        (x - w).abs() <= 1e-12 * (1.0 + w.abs()),
                        "first_lag {first}: {x} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn siso_filter_matches_hand_values() {
        let f = Siso {
            a: vec![-0.5],
            b: vec![1.0, 1.0],
            first_lag: 0,
        };
        assert_eq!(f.filter(&[1.0, 0.0, 0.0]), vec![1.0, 1.5, 0.75]);
    }
}
#[cfg(test)]
mod timing {
    #[test]
    #[ignore]
    fn lane_timing() {
        use super::*;
        let mut r = crate::rng::Rng::new(1);
        let f: Vec<Siso> = (0..8).map(|_| crate::bench::stable_siso(10, &mut r)).collect();
        let d: Vec<Vec<f64>> = (0..8).map(|_| (0..1_000_000).map(|_| r.normal()).collect()).collect();
        let inp: Vec<&[f64]> = d.iter().map(|x| x.as_slice()).collect();
        let pairs: Vec<(usize, usize)> = (0..8).map(|k| (k, k)).collect();
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let y = lanes(&f, &inp, &pairs);
            eprintln!("lanes 8x1e6: {:?} {}", t.elapsed(), y[0][5]);
        }
        let t = std::time::Instant::now();
        let y = f[0].filter(inp[0]);
        eprintln!("plain 1x1e6: {:?} {}", t.elapsed(), y[5]);
    }
}
