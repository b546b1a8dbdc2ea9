//! Small FFT for the track module: iterative radix-2 for powers of two and
//! Bluestein's chirp-z for other lengths, so the crate needs no FFT dependency.

use std::f64::consts::PI;

/// A complex number, just enough arithmetic for the transforms below.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Complex {
    pub re: f64,
    pub im: f64,
}

impl Complex {
    pub fn new(re: f64, im: f64) -> Self {
        Complex { re, im }
    }

    /// `e^{i theta}`.
    pub fn cis(theta: f64) -> Self {
        Complex::new(theta.cos(), theta.sin())
    }

    pub fn conj(self) -> Self {
        Complex::new(self.re, -self.im)
    }

    pub fn norm_sqr(self) -> f64 {
        self.re * self.re + self.im * self.im
    }

    pub fn scale(self, s: f64) -> Self {
        Complex::new(self.re * s, self.im * s)
    }
}

impl std::ops::Add for Complex {
    type Output = Complex;
    fn add(self, o: Complex) -> Complex {
        Complex::new(self.re + o.re, self.im + o.im)
    }
}

impl std::ops::Sub for Complex {
    type Output = Complex;
    fn sub(self, o: Complex) -> Complex {
        Complex::new(self.re - o.re, self.im - o.im)
    }
}

impl std::ops::Mul for Complex {
    type Output = Complex;
    fn mul(self, o: Complex) -> Complex {
        Complex::new(self.re * o.re - self.im * o.im, self.re * o.im + self.im * o.re)
    }
}

/// `(cos, sin)` of `2 pi k / n` for k < n / 2 (n a power of two), each
/// computed directly, not by repeated multiplication, to keep round-off at
/// machine precision for long transforms; only the first octant calls
/// `cos` and `sin`, the rest follow by the circle's exact symmetries.
fn unit_circle(n: usize) -> Vec<(f64, f64)> {
    let (quarter, eighth) = (n / 4, n / 8);
    let octant: Vec<(f64, f64)> = (0..=eighth)
        .map(|k| {
            let t = 2.0 * PI * k as f64 / n as f64;
            (t.cos(), t.sin())
        })
        .collect();
    // 0 <= k <= n / 4: reflect about the diagonal beyond the first octant.
    let first_quadrant = |k: usize| {
        if k <= eighth {
            octant[k]
        } else {
            let (c, s) = octant[quarter - k];
            (s, c)
        }
    };
    (0..n / 2)
        .map(|k| {
            if k <= quarter {
                first_quadrant(k)
            } else {
                let (c, s) = first_quadrant(n / 2 - k);
                (-c, s)
            }
        })
        .collect()
}

/// Unnormalised in-place transform of a power-of-two length:
/// `X_k = sum_n x_n e^{-+ 2 pi i k n / N}` (minus sign forward, plus inverse).
///
/// # Panics
/// If the length is not a power of two (an internal invariant of callers).
pub(crate) fn fft_pow2(data: &mut [Complex], inverse: bool) {
    let n = data.len();
    if n <= 1 {
        return;
    }
    assert!(n.is_power_of_two(), "fft_pow2 needs a power-of-two length");
    let bits = n.trailing_zeros();
    for i in 0..n {
        let j = i.reverse_bits() >> (usize::BITS - bits);
        if j > i {
            data.swap(i, j);
        }
    }
    let sign = if inverse { 1.0 } else { -1.0 };
    let twiddles: Vec<Complex> = unit_circle(n)
        .into_iter()
        .map(|(c, s)| Complex::new(c, sign * s))
        .collect();
    let mut len = 2;
    while len <= n {
        let half = len / 2;
        let stride = n / len;
        for start in (0..n).step_by(len) {
            for k in 0..half {
                let w = twiddles[k * stride];
                let a = data[start + k];
                let b = data[start + k + half] * w;
                data[start + k] = a + b;
                data[start + k + half] = a - b;
            }
        }
        len *= 2;
    }
}

/// Forward unnormalised DFT of any length (Bluestein when not a power of two).
pub(crate) fn dft(input: &[Complex]) -> Vec<Complex> {
    let n = input.len();
    if n.is_power_of_two() || n <= 1 {
        let mut out = input.to_vec();
        fft_pow2(&mut out, false);
        return out;
    }
    // Chirp w_k = e^{-i pi k^2 / n}; k^2 reduced modulo 2n keeps the phase exact.
    let chirp: Vec<Complex> = (0..n)
        .map(|k| {
            let k2 = (k as u128 * k as u128) % (2 * n as u128);
            Complex::cis(-PI * k2 as f64 / n as f64)
        })
        .collect();
    let m = (2 * n - 1).next_power_of_two();
    let mut a = vec![Complex::default(); m];
    for k in 0..n {
        a[k] = input[k] * chirp[k];
    }
    let mut b = vec![Complex::default(); m];
    b[0] = chirp[0].conj();
    for k in 1..n {
        b[k] = chirp[k].conj();
        b[m - k] = chirp[k].conj();
    }
    fft_pow2(&mut a, false);
    fft_pow2(&mut b, false);
    for (x, y) in a.iter_mut().zip(&b) {
        *x = *x * *y;
    }
    fft_pow2(&mut a, true);
    let inv_m = 1.0 / m as f64;
    (0..n).map(|k| a[k].scale(inv_m) * chirp[k]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_circle_equals_direct_cos_and_sin() {
        for n in [2usize, 4, 8, 16, 64, 1 << 12] {
            let got = unit_circle(n);
            assert_eq!(got.len(), n / 2);
            for (k, (c, s)) in got.iter().enumerate() {
                let t = 2.0 * PI * k as f64 / n as f64;
                assert!(
                    (c - t.cos()).abs() < 1e-15 && (s - t.sin()).abs() < 1e-15,
                    "n {n} k {k}"
                );
            }
        }
    }

    fn naive_dft(x: &[Complex], inverse: bool) -> Vec<Complex> {
        let n = x.len();
        let sign = if inverse { 1.0 } else { -1.0 };
        (0..n)
            .map(|k| {
                x.iter().enumerate().fold(Complex::default(), |acc, (j, v)| {
                    let ph = sign * 2.0 * PI * ((k * j) % n) as f64 / n as f64;
                    acc + *v * Complex::cis(ph)
                })
            })
            .collect()
    }

    fn test_signal(n: usize) -> Vec<Complex> {
        let mut r = crate::rng::Rng::new(n as u64);
        (0..n).map(|_| Complex::new(r.normal(), r.normal())).collect()
    }

    fn max_err(a: &[Complex], b: &[Complex]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x - *y).norm_sqr().sqrt())
            .fold(0.0, f64::max)
    }

    #[test]
    fn radix2_matches_naive_dft_both_directions() {
        for &n in &[1usize, 2, 8, 64, 256] {
            let x = test_signal(n);
            for inverse in [false, true] {
                let mut y = x.clone();
                fft_pow2(&mut y, inverse);
                let e = max_err(&y, &naive_dft(&x, inverse));
                assert!(e < 1e-9, "n {n} inverse {inverse}: error {e}");
            }
        }
    }

    #[test]
    fn bluestein_matches_naive_dft() {
        for &n in &[3usize, 5, 12, 100, 243, 1000] {
            let x = test_signal(n);
            let e = max_err(&dft(&x), &naive_dft(&x, false));
            assert!(e < 1e-8, "n {n}: error {e}");
        }
    }
}
