//! Four- and eight-wide f64 vectors for the hot CPU kernels. A kernel is
//! written once, generic over [`F64x4`] or [`F64x8`], and runs on AVX2 or
//! AVX-512 registers when the processor has them (detected at run time, so
//! the binary still runs on any x86-64) or on plain arrays otherwise. Only
//! lane-wise IEEE operations are offered, each rounded once as IEEE 754
//! defines it (fused multiply-add included: `f64::mul_add` on plain arrays,
//! the FMA instructions on vectors), so every path gives identical bytes.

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
    /// `self * b + c`, rounded once.
    fn mul_add(self, b: Self, c: Self) -> Self;
    /// `c - self * b`, rounded once.
    fn neg_mul_add(self, b: Self, c: Self) -> Self;
    fn to_array(self) -> [f64; 4];
    /// Rows become columns: `out[i].lane(j) = v[j].lane(i)`.
    fn transpose(v: [Self; 4]) -> [Self; 4];
}

/// Eight f64 lanes: one AVX-512 register, or two [`F64x4`] elsewhere.
pub trait F64x8: Copy {
    fn zero() -> Self;
    fn splat(v: f64) -> Self;
    /// The first eight values of `s`.
    fn load(s: &[f64]) -> Self;
    /// Into the first eight values of `s`.
    fn store(self, s: &mut [f64]);
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn mul(self, o: Self) -> Self;
    /// `self * b + c`, rounded once.
    fn mul_add(self, b: Self, c: Self) -> Self;
    /// `c - self * b`, rounded once.
    fn neg_mul_add(self, b: Self, c: Self) -> Self;
    /// Rows become columns: `out[i].lane(j) = v[j].lane(i)`.
    fn transpose(v: [Self; 8]) -> [Self; 8];
}

/// Two four-wide halves: lanes 0..4 and 4..8.
impl<V: F64x4> F64x8 for [V; 2] {
    #[inline(always)]
    fn zero() -> Self {
        [V::zero(); 2]
    }
    #[inline(always)]
    fn splat(v: f64) -> Self {
        [V::splat(v); 2]
    }
    #[inline(always)]
    fn load(s: &[f64]) -> Self {
        [V::load(&s[..4]), V::load(&s[4..8])]
    }
    #[inline(always)]
    fn store(self, s: &mut [f64]) {
        self[0].store(&mut s[..4]);
        self[1].store(&mut s[4..8]);
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        [self[0].add(o[0]), self[1].add(o[1])]
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        [self[0].sub(o[0]), self[1].sub(o[1])]
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        [self[0].mul(o[0]), self[1].mul(o[1])]
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        [self[0].mul_add(b[0], c[0]), self[1].mul_add(b[1], c[1])]
    }
    #[inline(always)]
    fn neg_mul_add(self, b: Self, c: Self) -> Self {
        [self[0].neg_mul_add(b[0], c[0]), self[1].neg_mul_add(b[1], c[1])]
    }
    /// Four 4 x 4 block transposes; the off-diagonal blocks swap places.
    #[inline(always)]
    fn transpose(v: [Self; 8]) -> [Self; 8] {
        let block = |r: usize, h: usize| V::transpose(std::array::from_fn(|i| v[r + i][h]));
        let (lo_top, lo_bot, hi_top, hi_bot) = (block(0, 0), block(4, 0), block(0, 1), block(4, 1));
        std::array::from_fn(|i| {
            if i < 4 {
                [lo_top[i], lo_bot[i]]
            } else {
                [hi_top[i - 4], hi_bot[i - 4]]
            }
        })
    }
}

/// A kernel generic over the four-wide vector type, run by [`Isa::run`].
pub trait Kernel {
    type Output;
    fn run<V: F64x4>(self) -> Self::Output;
}

/// A kernel generic over the eight-wide vector type, run by [`Isa::run8`].
pub trait Kernel8 {
    type Output;
    fn run<V: F64x8>(self) -> Self::Output;
}

/// Instruction sets a kernel can run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Plain,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F: eight-wide kernels use its registers, four-wide ones the AVX2 code.
    Avx512,
}

impl Isa {
    /// The fastest one this processor has.
    pub fn best() -> Isa {
        Isa::available().pop().unwrap_or(Isa::Plain)
    }

    /// Every one this processor has, slowest first (tests compare them byte for byte).
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Plain];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            v.push(Isa::Avx2);
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(Isa::Avx512);
            }
        }
        v
    }

    /// Panics unless this processor has the instruction set.
    fn check(self) {
        assert!(Isa::available().contains(&self), "this processor has no {self:?}");
    }

    /// Runs `k` on this instruction set; panics if the processor lacks it.
    pub fn run<K: Kernel>(self, k: K) -> K::Output {
        self.check();
        match self {
            Isa::Plain => k.run::<Plain>(),
            // SAFETY: `check` detected the features the function is compiled for.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 | Isa::Avx512 => unsafe { avx::run(k) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("only Plain is available off x86-64"),
        }
    }

    /// Runs `k` on this instruction set; panics if the processor lacks it.
    pub fn run8<K: Kernel8>(self, k: K) -> K::Output {
        self.check();
        match self {
            Isa::Plain => k.run::<[Plain; 2]>(),
            // SAFETY (both): `check` detected the features the functions are compiled for.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { avx::run8(k) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { avx512::run8(k) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("only Plain is available off x86-64"),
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
    fn mul_add(self, b: Self, c: Self) -> Self {
        Plain(std::array::from_fn(|l| self.0[l].mul_add(b.0[l], c.0[l])))
    }
    #[inline(always)]
    fn neg_mul_add(self, b: Self, c: Self) -> Self {
        Plain(std::array::from_fn(|l| (-self.0[l]).mul_add(b.0[l], c.0[l])))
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
    use super::{F64x4, Kernel, Kernel8};
    use std::arch::x86_64::*;

    /// One AVX register. Values of this type exist only inside kernels that
    /// [`run`] started after AVX2 and FMA were detected, which is what makes the
    /// intrinsics below sound; the type is private so nothing else can
    /// instantiate a kernel with it.
    #[derive(Clone, Copy)]
    pub(super) struct Avx(__m256d);

    /// # Safety
    /// The processor must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run<K: Kernel>(k: K) -> K::Output {
        k.run::<Avx>()
    }

    /// # Safety
    /// The processor must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run8<K: Kernel8>(k: K) -> K::Output {
        k.run::<[Avx; 2]>()
    }

    // SAFETY (every block below): AVX2 and FMA are present, see `Avx`; loads and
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
        fn mul_add(self, b: Self, c: Self) -> Self {
            Avx(unsafe { _mm256_fmadd_pd(self.0, b.0, c.0) })
        }
        #[inline(always)]
        fn neg_mul_add(self, b: Self, c: Self) -> Self {
            Avx(unsafe { _mm256_fnmadd_pd(self.0, b.0, c.0) })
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

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{F64x8, Kernel8};
    use std::arch::x86_64::*;

    /// One AVX-512 register; like `avx::Avx`, private and only created inside
    /// kernels that [`run8`] started after AVX-512F was detected.
    #[derive(Clone, Copy)]
    pub(super) struct Zmm(__m512d);

    /// # Safety
    /// The processor must have AVX-512F.
    #[target_feature(enable = "avx2,fma,avx512f")]
    pub(super) unsafe fn run8<K: Kernel8>(k: K) -> K::Output {
        k.run::<Zmm>()
    }

    // SAFETY (every block below): AVX-512F is present, see `Zmm`; loads and
    // stores go through slices checked to hold eight values.
    impl F64x8 for Zmm {
        #[inline(always)]
        fn zero() -> Self {
            Zmm(unsafe { _mm512_setzero_pd() })
        }
        #[inline(always)]
        fn splat(v: f64) -> Self {
            Zmm(unsafe { _mm512_set1_pd(v) })
        }
        #[inline(always)]
        fn load(s: &[f64]) -> Self {
            let s = &s[..8];
            Zmm(unsafe { _mm512_loadu_pd(s.as_ptr()) })
        }
        #[inline(always)]
        fn store(self, s: &mut [f64]) {
            let s = &mut s[..8];
            unsafe { _mm512_storeu_pd(s.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            Zmm(unsafe { _mm512_add_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            Zmm(unsafe { _mm512_sub_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn mul(self, o: Self) -> Self {
            Zmm(unsafe { _mm512_mul_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn mul_add(self, b: Self, c: Self) -> Self {
            Zmm(unsafe { _mm512_fmadd_pd(self.0, b.0, c.0) })
        }
        #[inline(always)]
        fn neg_mul_add(self, b: Self, c: Self) -> Self {
            Zmm(unsafe { _mm512_fnmadd_pd(self.0, b.0, c.0) })
        }
        /// Pairs within 128-bit blocks, then 128-bit blocks twice: 24 shuffles.
        #[inline(always)]
        fn transpose(v: [Self; 8]) -> [Self; 8] {
            unsafe {
                let t: [__m512d; 8] = std::array::from_fn(|i| {
                    let (a, b) = (v[i & !1].0, v[i | 1].0);
                    if i % 2 == 0 {
                        _mm512_unpacklo_pd(a, b)
                    } else {
                        _mm512_unpackhi_pd(a, b)
                    }
                });
                // u[4g + k] holds column k (and k + 4) of rows 4g .. 4g + 4.
                let u: [__m512d; 8] = std::array::from_fn(|i| {
                    let (g, k) = (i / 4, i % 4);
                    let (a, b) = (t[4 * g + k % 2], t[4 * g + 2 + k % 2]);
                    if k < 2 {
                        _mm512_shuffle_f64x2::<0x88>(a, b)
                    } else {
                        _mm512_shuffle_f64x2::<0xdd>(a, b)
                    }
                });
                std::array::from_fn(|i| {
                    let (a, b) = (u[i % 4], u[4 + i % 4]);
                    Zmm(if i < 4 {
                        _mm512_shuffle_f64x2::<0x88>(a, b)
                    } else {
                        _mm512_shuffle_f64x2::<0xdd>(a, b)
                    })
                })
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
            out.push(a.mul_add(b, a).to_array());
            out.push(a.neg_mul_add(b, a).to_array());
            let rows = [a, b, a.mul(a), a.sub(b)];
            out.extend(V::transpose(rows).iter().map(|v| v.to_array()));
            out
        }
    }

    #[test]
    fn every_isa_gives_the_plain_bytes() {
        let want = Isa::Plain.run(Ops);
        assert_eq!(want[0], [1.5 + 0.3, -2.0 + 0.3, 3.25 + 0.3, 0.1 + 0.3]);
        let x = [1.5, -2.0, 3.25, 0.1];
        assert_eq!(want[4], x.map(|v: f64| v.mul_add(0.3, v)));
        assert_eq!(want[5], x.map(|v: f64| (-v).mul_add(0.3, v)));
        assert_eq!(want[6], [1.5, 0.3, 2.25, 1.5 - 0.3]);
        for isa in Isa::available() {
            let got = isa.run(Ops);
            let bits = |v: &Vec<[f64; 4]>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{isa:?}");
        }
    }

    struct Ops8;

    impl Kernel8 for Ops8 {
        type Output = Vec<[f64; 8]>;
        fn run<V: F64x8>(self) -> Self::Output {
            let row = |k: f64| std::array::from_fn::<f64, 8, _>(|l| k * 10.0 + l as f64 + 0.25);
            let a = V::load(&row(1.0));
            let b = V::splat(0.3);
            let arr = |v: V| {
                let mut s = [0.0; 9];
                v.store(&mut s[1..]);
                <[f64; 8]>::try_from(&s[1..]).expect("eight")
            };
            let mut out = vec![arr(a.add(b)), arr(a.sub(b)), arr(a.mul(b)), arr(V::zero())];
            out.push(arr(a.mul_add(b, a)));
            out.push(arr(a.neg_mul_add(b, a)));
            let rows: [V; 8] = std::array::from_fn(|k| V::load(&row(k as f64)));
            out.extend(V::transpose(rows).map(arr));
            out
        }
    }

    #[test]
    fn every_isa_gives_the_plain_bytes_eight_wide() {
        let want = Isa::Plain.run8(Ops8);
        assert_eq!(want[0][7], 17.25 + 0.3);
        assert_eq!(want[2][1], 11.25 * 0.3);
        let x: [f64; 8] = std::array::from_fn(|l| 10.0 + l as f64 + 0.25);
        assert_eq!(want[4], x.map(|v| v.mul_add(0.3, v)));
        assert_eq!(want[5], x.map(|v| (-v).mul_add(0.3, v)));
        // Transposed: row i holds lane i of every input row, lane j of row j = 10 j + i + 0.25.
        for (i, r) in want[6..].iter().enumerate() {
            assert_eq!(*r, std::array::from_fn(|j| j as f64 * 10.0 + i as f64 + 0.25));
        }
        for isa in Isa::available() {
            let got = isa.run8(Ops8);
            let bits = |v: &Vec<[f64; 8]>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{isa:?}");
        }
    }
}
