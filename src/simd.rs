//! Four-wide f64 vectors for the hot CPU kernels. A kernel is written once,
//! generic over [`F64x4`], and runs on AVX2 registers when the processor has
//! them (detected at run time, so the binary still runs on any x86-64) or on
//! plain arrays otherwise. Only lane-wise IEEE multiply, add and subtract are
//! offered (never fused multiply-add), so every path gives identical bytes.

/// Four f64 lanes with lane-wise arithmetic.
pub trait F64x4: Copy {
    fn zero() -> Self;
    fn splat(v: f64) -> Self;
    /// The first four values of `s`.
    fn load(s: &[f64]) -> Self;
    /// Into the first four values of `s`.
    fn store(self, s: &mut [f64]);
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn mul(self, o: Self) -> Self;
    fn to_array(self) -> [f64; 4];
    /// Rows become columns: `out[i].lane(j) = v[j].lane(i)`.
    fn transpose(v: [Self; 4]) -> [Self; 4];
}

/// A kernel generic over the vector type, run by [`Isa::run`].
pub trait Kernel {
    type Output;
    fn run<V: F64x4>(self) -> Self::Output;
}

/// Instruction sets a kernel can run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Plain,
    Avx2,
}

impl Isa {
    /// The fastest one this processor has.
    pub fn best() -> Isa {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
        Isa::Plain
    }

    /// Every one this processor has (tests compare them byte for byte).
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Plain];
        if Isa::best() == Isa::Avx2 {
            v.push(Isa::Avx2);
        }
        v
    }

    /// Runs `k` on this instruction set; panics if the processor lacks it.
    pub fn run<K: Kernel>(self, k: K) -> K::Output {
        match self {
            Isa::Plain => k.run::<Plain>(),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                assert!(
                    std::arch::is_x86_feature_detected!("avx2"),
                    "this processor has no AVX2"
                );
                // SAFETY: the feature the function is compiled for was detected above.
                unsafe { avx::run(k) }
            }
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx2 => panic!("AVX2 exists only on x86-64"),
        }
    }
}

/// Lane loops the compiler may or may not vectorise: the portable fallback.
#[derive(Clone, Copy)]
pub struct Plain([f64; 4]);

impl F64x4 for Plain {
    #[inline(always)]
    fn zero() -> Self {
        Plain([0.0; 4])
    }
    #[inline(always)]
    fn splat(v: f64) -> Self {
        Plain([v; 4])
    }
    #[inline(always)]
    fn load(s: &[f64]) -> Self {
        Plain(s[..4].try_into().expect("four values"))
    }
    #[inline(always)]
    fn store(self, s: &mut [f64]) {
        s[..4].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Plain(std::array::from_fn(|l| self.0[l] + o.0[l]))
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Plain(std::array::from_fn(|l| self.0[l] - o.0[l]))
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Plain(std::array::from_fn(|l| self.0[l] * o.0[l]))
    }
    #[inline(always)]
    fn to_array(self) -> [f64; 4] {
        self.0
    }
    #[inline(always)]
    fn transpose(v: [Self; 4]) -> [Self; 4] {
        std::array::from_fn(|i| Plain(std::array::from_fn(|j| v[j].0[i])))
    }
}

#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{F64x4, Kernel};
    use std::arch::x86_64::*;

    /// One AVX register. Values of this type exist only inside kernels that
    /// [`run`] started after AVX2 was detected, which is what makes the
    /// intrinsics below sound; the type is private so nothing else can
    /// instantiate a kernel with it.
    #[derive(Clone, Copy)]
    pub(super) struct Avx(__m256d);

    /// # Safety
    /// The processor must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn run<K: Kernel>(k: K) -> K::Output {
        k.run::<Avx>()
    }

    // SAFETY (every block below): AVX is present, see `Avx`; loads and
    // stores go through slices checked to hold four values.
    impl F64x4 for Avx {
        #[inline(always)]
        fn zero() -> Self {
            Avx(unsafe { _mm256_setzero_pd() })
        }
        #[inline(always)]
        fn splat(v: f64) -> Self {
            Avx(unsafe { _mm256_set1_pd(v) })
        }
        #[inline(always)]
        fn load(s: &[f64]) -> Self {
            let s = &s[..4];
            Avx(unsafe { _mm256_loadu_pd(s.as_ptr()) })
        }
        #[inline(always)]
        fn store(self, s: &mut [f64]) {
            let s = &mut s[..4];
            unsafe { _mm256_storeu_pd(s.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            Avx(unsafe { _mm256_add_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            Avx(unsafe { _mm256_sub_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn mul(self, o: Self) -> Self {
            Avx(unsafe { _mm256_mul_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn to_array(self) -> [f64; 4] {
            let mut out = [0.0; 4];
            self.store(&mut out);
            out
        }
        #[inline(always)]
        fn transpose(v: [Self; 4]) -> [Self; 4] {
            unsafe {
                let lo01 = _mm256_unpacklo_pd(v[0].0, v[1].0);
                let hi01 = _mm256_unpackhi_pd(v[0].0, v[1].0);
                let lo23 = _mm256_unpacklo_pd(v[2].0, v[3].0);
                let hi23 = _mm256_unpackhi_pd(v[2].0, v[3].0);
                [
                    Avx(_mm256_permute2f128_pd(lo01, lo23, 0x20)),
                    Avx(_mm256_permute2f128_pd(hi01, hi23, 0x20)),
                    Avx(_mm256_permute2f128_pd(lo01, lo23, 0x31)),
                    Avx(_mm256_permute2f128_pd(hi01, hi23, 0x31)),
                ]
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Ops;

    impl Kernel for Ops {
        type Output = Vec<[f64; 4]>;
        fn run<V: F64x4>(self) -> Self::Output {
            let a = V::load(&[1.5, -2.0, 3.25, 0.1]);
            let b = V::splat(0.3);
            let mut s = [0.0; 5];
            a.mul(b).store(&mut s[1..]);
            let mut out = vec![
                a.add(b).to_array(),
                a.sub(b).to_array(),
                V::load(&s[1..]).to_array(),
                V::zero().to_array(),
            ];
            let rows = [a, b, a.mul(a), a.sub(b)];
            out.extend(V::transpose(rows).iter().map(|v| v.to_array()));
            out
        }
    }

    #[test]
    fn every_isa_gives_the_plain_bytes() {
        let want = Isa::Plain.run(Ops);
        assert_eq!(want[0], [1.5 + 0.3, -2.0 + 0.3, 3.25 + 0.3, 0.1 + 0.3]);
        assert_eq!(want[4], [1.5, 0.3, 2.25, 1.5 - 0.3]);
        for isa in Isa::available() {
            let got = isa.run(Ops);
            let bits = |v: &Vec<[f64; 4]>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{isa:?}");
        }
    }
}
