//! Eight-lane f64 vectors for the kernels of [`super::kernel`]: one
//! AVX-512 register, two AVX2 registers, or a plain array.
//!
//! The kernels are written once, generic over [`Simd8`], and instantiated
//! inside functions compiled with the matching target features; LLVM does
//! not vectorise the fused chunk (exponent, exponential, weight, sums) by
//! itself — the first version of the fused kernel compiled to 3 368 scalar
//! instructions — so the lanes are explicit here.
//!
//! The exponential (MATH.md §2's n² exponentials are the hot loop):
//!
//! - AVX-512: x = (16k + j) ln2/16 + r with |r| ≤ ln2/32, 2^(j/16) from a
//!   16-entry table held in two registers (`vpermi2pd`), exp(r) by a
//!   degree-7 Taylor polynomial (truncation < 1.2e-18 relative; Estrin's
//!   scheme), and
//!   2^k applied by `vscalefpd`, which also gives the correct 0, subnormal
//!   or +∞ outside the normal range (x clamped to ±1000 first so that ±∞
//!   inputs cannot produce ∞ − ∞).
//! - AVX2 and portable: x = k ln2 + r with |r| ≤ ½ ln2, a degree-12 Taylor
//!   polynomial (truncation < 2e-16) and 2ᵏ from the exponent bits; 0 below
//!   −708, +∞ above 709.
//!
//! Either way within about 1 ulp of the correctly rounded value (tested
//! against std's exp over [−700, 700], < 1e-15 relative); NaN propagates.
//!
//! The kernels' `exp_finite` (arguments ≤ 0 up to rounding, or the −∞
//! padding) on AVX2 is cheaper: a degree-10 minimax polynomial instead of
//! the degree-12 Taylor one, no upper clamp or range tests, 2ᵏ by one
//! shift (17 vector operations per four lanes instead of 26; within 4 ulp
//! on [−708, 0], tested).

/// The kernels' vector operations (8 lanes of f64).
///
/// # Safety
///
/// The methods use CPU instructions of the implementing type's build; they
/// may only run on a CPU that has them, which [`super::kernel::Isa`]
/// guarantees (each implementor is only used behind its detected `Isa`).
pub(crate) unsafe trait Simd8: Copy {
    type V: Copy;
    unsafe fn splat(self, x: f64) -> Self::V;
    unsafe fn load(self, p: &[f64; 8]) -> Self::V;
    unsafe fn store(self, p: &mut [f64; 8], v: Self::V);
    /// Eight values from `p` (which must be valid for eight reads).
    #[inline(always)]
    unsafe fn load_ptr(self, p: *const f64) -> Self::V {
        // SAFETY: the caller guarantees eight readable values.
        unsafe { self.load(&*(p as *const [f64; 8])) }
    }
    /// Eight values to `p` (which must be valid for eight writes).
    #[inline(always)]
    unsafe fn store_ptr(self, p: *mut f64, v: Self::V) {
        // SAFETY: the caller guarantees eight writable values.
        unsafe { self.store(&mut *(p as *mut [f64; 8]), v) }
    }
    unsafe fn add(self, a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    /// a·b + c (fused where the build has FMA).
    unsafe fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn exp(self, x: Self::V) -> Self::V;
    /// exp for the kernels, whose arguments are finite (or −∞ padding):
    /// may skip work that only +∞ or NaN inputs need.
    #[inline(always)]
    unsafe fn exp_finite(self, x: Self::V) -> Self::V {
        // SAFETY: as `exp`.
        unsafe { self.exp(x) }
    }
    /// Σ of the lanes, pairwise in a fixed order.
    unsafe fn sum(self, v: Self::V) -> f64;
    /// Σ of the lanes of four vectors, each in a fixed order (not
    /// necessarily [`Self::sum`]'s; AVX2 reduces the four together).
    #[inline(always)]
    unsafe fn sum4(self, v: [Self::V; 4]) -> [f64; 4] {
        // SAFETY: as `sum`.
        unsafe {
            [
                self.sum(v[0]),
                self.sum(v[1]),
                self.sum(v[2]),
                self.sum(v[3]),
            ]
        }
    }
}

/// The portable build: arrays, separate multiplies and adds.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

// SAFETY: plain Rust, runs anywhere.
unsafe impl Simd8 for Portable {
    type V = [f64; 8];
    #[inline(always)]
    unsafe fn splat(self, x: f64) -> [f64; 8] {
        [x; 8]
    }
    #[inline(always)]
    unsafe fn load(self, p: &[f64; 8]) -> [f64; 8] {
        *p
    }
    #[inline(always)]
    unsafe fn store(self, p: &mut [f64; 8], v: [f64; 8]) {
        *p = v;
    }
    #[inline(always)]
    unsafe fn add(self, a: [f64; 8], b: [f64; 8]) -> [f64; 8] {
        std::array::from_fn(|l| a[l] + b[l])
    }
    #[inline(always)]
    unsafe fn mul(self, a: [f64; 8], b: [f64; 8]) -> [f64; 8] {
        std::array::from_fn(|l| a[l] * b[l])
    }
    #[inline(always)]
    unsafe fn fma(self, a: [f64; 8], b: [f64; 8], c: [f64; 8]) -> [f64; 8] {
        std::array::from_fn(|l| a[l] * b[l] + c[l])
    }
    #[inline(always)]
    unsafe fn exp(self, x: [f64; 8]) -> [f64; 8] {
        std::array::from_fn(|l| exp_scalar(x[l]))
    }
    #[inline(always)]
    unsafe fn sum(self, v: [f64; 8]) -> f64 {
        ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]))
    }
}

/// The scalar exponential of the portable build (see the module doc).
#[inline(always)]
pub(crate) fn exp_scalar(x: f64) -> f64 {
    let xc = x.clamp(-708.0, 709.0);
    let y = xc * LOG2E + SHIFT;
    let kf = y - SHIFT;
    let r = (xc - kf * LN2_HI) - kf * LN2_LO;
    let mut p = TAYLOR12[0];
    for &c in &TAYLOR12[1..] {
        p = p * r + c;
    }
    let bits = (y.to_bits().wrapping_sub(SHIFT.to_bits()).wrapping_add(1023)) << 52;
    let v = p * f64::from_bits(bits);
    if x < -708.0 {
        0.0
    } else if x > 709.0 {
        f64::INFINITY
    } else {
        v
    }
}

const LOG2E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split into a high part with 21 trailing zero bits (k·LN2_HI is exact
/// for |k| < 2²¹) and the rest.
const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
/// 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits.
const SHIFT: f64 = 6_755_399_441_055_744.0;
/// 1/12!, 1/11!, …, 1/1!, 1/0! (Horner order).
const TAYLOR12: [f64; 13] = [
    1.0 / 479_001_600.0,
    1.0 / 39_916_800.0,
    1.0 / 3_628_800.0,
    1.0 / 362_880.0,
    1.0 / 40_320.0,
    1.0 / 5_040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
    1.0,
    1.0,
];

/// The degree-10 minimax polynomial of exp(r) on |r| ≤ ½ ln 2 for relative
/// error (Remez exchange in 50-digit arithmetic; equioscillation 2.11e-16,
/// 3.05e-16 with the coefficients rounded to f64), highest degree first
/// (Horner order): the kernels' AVX2 exponential.
const MINIMAX10: [f64; 11] = [
    2.7488444636228427e-07,
    2.7639768179962096e-06,
    2.4801917684268042e-05,
    0.00019841171384408064,
    0.001388888849914246,
    0.008333333384665643,
    0.041666666668426,
    0.16666666666557742,
    0.49999999999997286,
    1.0000000000000064,
    1.0,
];

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{Avx2, Avx512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{LN2_HI, LN2_LO, LOG2E, MINIMAX10, SHIFT, Simd8, TAYLOR12};

    /// AVX-512F (+FMA): one `__m512d`.
    #[derive(Clone, Copy)]
    pub(crate) struct Avx512;

    /// 2^(j/16), j = 0..16, correctly rounded (computed to 60 digits).
    const EXP2_16THS: [f64; 16] = [
        1.0,
        1.0442737824274138,
        1.0905077326652577,
        1.1387886347566916,
        1.189207115002721,
        1.241857812073484,
        1.2968395546510096,
        1.3542555469368927,
        std::f64::consts::SQRT_2,
        1.4768261459394993,
        1.5422108254079407,
        1.6104903319492543,
        1.681792830507429,
        1.7562521603732995,
        1.8340080864093424,
        1.9152065613971474,
    ];

    // SAFETY: used only behind `Isa::Avx512` (AVX-512F and FMA detected).
    unsafe impl Simd8 for Avx512 {
        type V = __m512d;
        #[inline(always)]
        unsafe fn splat(self, x: f64) -> __m512d {
            unsafe { _mm512_set1_pd(x) }
        }
        #[inline(always)]
        unsafe fn load(self, p: &[f64; 8]) -> __m512d {
            unsafe { _mm512_loadu_pd(p.as_ptr()) }
        }
        #[inline(always)]
        unsafe fn store(self, p: &mut [f64; 8], v: __m512d) {
            unsafe { _mm512_storeu_pd(p.as_mut_ptr(), v) }
        }
        #[inline(always)]
        unsafe fn add(self, a: __m512d, b: __m512d) -> __m512d {
            unsafe { _mm512_add_pd(a, b) }
        }
        #[inline(always)]
        unsafe fn mul(self, a: __m512d, b: __m512d) -> __m512d {
            unsafe { _mm512_mul_pd(a, b) }
        }
        #[inline(always)]
        unsafe fn fma(self, a: __m512d, b: __m512d, c: __m512d) -> __m512d {
            unsafe { _mm512_fmadd_pd(a, b, c) }
        }
        #[inline(always)]
        unsafe fn exp(self, x: __m512d) -> __m512d {
            // min/max return their second operand when one is NaN.
            unsafe { exp8(_mm512_min_pd(_mm512_set1_pd(1000.0), x)) }
        }
        #[inline(always)]
        unsafe fn exp_finite(self, x: __m512d) -> __m512d {
            // Without the upper clamp: +∞ would give NaN, finite arguments
            // above 709.8 still give +∞ (vscalefpd overflows).
            unsafe { exp8(x) }
        }
        #[inline(always)]
        unsafe fn sum(self, v: __m512d) -> f64 {
            unsafe {
                // (v0+v1)+(v2+v3) and (v4+v5)+(v6+v7), then their sum.
                let lo = _mm512_castpd512_pd256(v);
                let hi = _mm512_extractf64x4_pd::<1>(v);
                super::pairwise4(lo) + super::pairwise4(hi)
            }
        }
    }

    /// The AVX-512 exponential (module doc) for x ≤ 1000 or NaN; the
    /// polynomial by Estrin's scheme (depth 3 instead of Horner's 7: the
    /// fused kernel is bound by this latency, not by its throughput).
    #[inline(always)]
    unsafe fn exp8(x: __m512d) -> __m512d {
        unsafe {
            let x = _mm512_max_pd(_mm512_set1_pd(-1000.0), x);
            // y = x·16/ln2 + SHIFT: k16 = 16k + j in the low mantissa bits.
            let y = _mm512_fmadd_pd(x, _mm512_set1_pd(16.0 * LOG2E), _mm512_set1_pd(SHIFT));
            let k16 = _mm512_sub_pd(y, _mm512_set1_pd(SHIFT));
            let r = _mm512_fnmadd_pd(k16, _mm512_set1_pd(LN2_HI / 16.0), x);
            let r = _mm512_fnmadd_pd(k16, _mm512_set1_pd(LN2_LO / 16.0), r);
            let r2 = _mm512_mul_pd(r, r);
            let r4 = _mm512_mul_pd(r2, r2);
            let a01 = _mm512_add_pd(r, _mm512_set1_pd(1.0));
            let a23 = _mm512_fmadd_pd(_mm512_set1_pd(1.0 / 6.0), r, _mm512_set1_pd(0.5));
            let a45 = _mm512_fmadd_pd(_mm512_set1_pd(1.0 / 120.0), r, _mm512_set1_pd(1.0 / 24.0));
            let a67 = _mm512_fmadd_pd(_mm512_set1_pd(1.0 / 5040.0), r, _mm512_set1_pd(1.0 / 720.0));
            let a03 = _mm512_fmadd_pd(a23, r2, a01);
            let a47 = _mm512_fmadd_pd(a67, r2, a45);
            let p = _mm512_fmadd_pd(a47, r4, a03);
            let lo = _mm512_loadu_pd(EXP2_16THS.as_ptr());
            let hi = _mm512_loadu_pd(EXP2_16THS.as_ptr().add(8));
            let t = _mm512_permutex2var_pd(lo, _mm512_castpd_si512(y), hi);
            // k = floor(k16 / 16), exactly (k16 is an integer below 2⁵³).
            let k = _mm512_roundscale_pd::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(
                _mm512_mul_pd(k16, _mm512_set1_pd(1.0 / 16.0)),
            );
            _mm512_scalef_pd(_mm512_mul_pd(p, t), k)
        }
    }

    /// AVX2 + FMA: two `__m256d`.
    #[derive(Clone, Copy)]
    pub(crate) struct Avx2;

    // SAFETY: used only behind `Isa::Avx2Fma` (AVX2 and FMA detected).
    unsafe impl Simd8 for Avx2 {
        type V = (__m256d, __m256d);
        #[inline(always)]
        unsafe fn splat(self, x: f64) -> Self::V {
            unsafe { (_mm256_set1_pd(x), _mm256_set1_pd(x)) }
        }
        #[inline(always)]
        unsafe fn load(self, p: &[f64; 8]) -> Self::V {
            unsafe {
                (
                    _mm256_loadu_pd(p.as_ptr()),
                    _mm256_loadu_pd(p.as_ptr().add(4)),
                )
            }
        }
        #[inline(always)]
        unsafe fn store(self, p: &mut [f64; 8], v: Self::V) {
            unsafe {
                _mm256_storeu_pd(p.as_mut_ptr(), v.0);
                _mm256_storeu_pd(p.as_mut_ptr().add(4), v.1);
            }
        }
        #[inline(always)]
        unsafe fn add(self, a: Self::V, b: Self::V) -> Self::V {
            unsafe { (_mm256_add_pd(a.0, b.0), _mm256_add_pd(a.1, b.1)) }
        }
        #[inline(always)]
        unsafe fn mul(self, a: Self::V, b: Self::V) -> Self::V {
            unsafe { (_mm256_mul_pd(a.0, b.0), _mm256_mul_pd(a.1, b.1)) }
        }
        #[inline(always)]
        unsafe fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
            unsafe {
                (
                    _mm256_fmadd_pd(a.0, b.0, c.0),
                    _mm256_fmadd_pd(a.1, b.1, c.1),
                )
            }
        }
        #[inline(always)]
        unsafe fn exp(self, x: Self::V) -> Self::V {
            unsafe { (exp4(x.0), exp4(x.1)) }
        }
        #[inline(always)]
        unsafe fn exp_finite(self, x: Self::V) -> Self::V {
            unsafe { (exp4_finite(x.0), exp4_finite(x.1)) }
        }
        #[inline(always)]
        unsafe fn sum(self, v: Self::V) -> f64 {
            unsafe { super::pairwise4(v.0) + super::pairwise4(v.1) }
        }
        /// t_k = lo_k + hi_k, then ((t_k0 + t_k1) + (t_k2 + t_k3)) for the
        /// four at once (two horizontal adds, two lane permutes, one add:
        /// 9 instructions for what four `sum`s do in about 52).
        #[inline(always)]
        unsafe fn sum4(self, v: [Self::V; 4]) -> [f64; 4] {
            unsafe {
                let t: [__m256d; 4] = std::array::from_fn(|k| _mm256_add_pd(v[k].0, v[k].1));
                // [t0₀+t0₁, t1₀+t1₁, t0₂+t0₃, t1₂+t1₃] and the same for t2, t3.
                let h01 = _mm256_hadd_pd(t[0], t[1]);
                let h23 = _mm256_hadd_pd(t[2], t[3]);
                let lo = _mm256_permute2f128_pd::<0x20>(h01, h23);
                let hi = _mm256_permute2f128_pd::<0x31>(h01, h23);
                let mut out = [0.0; 4];
                _mm256_storeu_pd(out.as_mut_ptr(), _mm256_add_pd(lo, hi));
                out
            }
        }
    }

    /// The degree-12 exponential on four lanes (AVX2 + FMA): 0 below −708,
    /// +∞ above 709, NaN propagates.
    #[inline(always)]
    unsafe fn exp4(x: __m256d) -> __m256d {
        unsafe {
            let xc = _mm256_min_pd(
                _mm256_set1_pd(709.0),
                _mm256_max_pd(_mm256_set1_pd(-708.0), x),
            );
            let y = _mm256_fmadd_pd(xc, _mm256_set1_pd(LOG2E), _mm256_set1_pd(SHIFT));
            let kf = _mm256_sub_pd(y, _mm256_set1_pd(SHIFT));
            let r = _mm256_fnmadd_pd(kf, _mm256_set1_pd(LN2_HI), xc);
            let r = _mm256_fnmadd_pd(kf, _mm256_set1_pd(LN2_LO), r);
            let mut p = _mm256_set1_pd(TAYLOR12[0]);
            for &c in &TAYLOR12[1..] {
                p = _mm256_fmadd_pd(p, r, _mm256_set1_pd(c));
            }
            let bits = _mm256_slli_epi64::<52>(_mm256_add_epi64(
                _mm256_sub_epi64(
                    _mm256_castpd_si256(y),
                    _mm256_set1_epi64x(SHIFT.to_bits() as i64),
                ),
                _mm256_set1_epi64x(1023),
            ));
            let v = _mm256_mul_pd(p, _mm256_castsi256_pd(bits));
            // 0 below −708, +∞ above 709 (ordered compares: NaN stays).
            let below = _mm256_cmp_pd::<_CMP_LT_OQ>(x, _mm256_set1_pd(-708.0));
            let above = _mm256_cmp_pd::<_CMP_GT_OQ>(x, _mm256_set1_pd(709.0));
            let v = _mm256_andnot_pd(below, v);
            _mm256_blendv_pd(v, _mm256_set1_pd(f64::INFINITY), above)
        }
    }

    /// The kernels' exponential on four lanes (AVX2 + FMA), for arguments
    /// at most 0 up to rounding (the pair exponents, MATH.md §2) or −∞
    /// (the padding): 17 vector operations instead of [`exp4`]'s 26.
    ///
    /// - No upper clamp and no range tests: below −708 (−∞ included) the
    ///   result is exp(−708) ≈ 3.3e-308 instead of 0 (the padding's weight
    ///   is zero), and arguments above 709 are outside the contract.
    /// - The bias 1023 is added with the rounding constant, so 2ᵏ is one
    ///   shift of y's bits (k + 1023 ∈ [2, 2046] sits in y's low mantissa
    ///   bits): 1 integer operation instead of 3.
    /// - exp(r) on |r| ≤ ½ ln 2 by the degree-10 minimax polynomial for
    ///   relative error ([`MINIMAX10`]: 2.1e-16, 3.0e-16 with its
    ///   coefficients rounded to f64) instead of the degree-12 Taylor one.
    ///
    /// Within 4 ulp of the correctly rounded value on [−708, 0] (tested).
    #[inline(always)]
    pub(crate) unsafe fn exp4_finite(x: __m256d) -> __m256d {
        unsafe {
            let xc = _mm256_max_pd(_mm256_set1_pd(-708.0), x);
            let y = _mm256_fmadd_pd(xc, _mm256_set1_pd(LOG2E), _mm256_set1_pd(SHIFT_BIASED));
            let kf = _mm256_sub_pd(y, _mm256_set1_pd(SHIFT_BIASED));
            let r = _mm256_fnmadd_pd(kf, _mm256_set1_pd(LN2_HI), xc);
            let r = _mm256_fnmadd_pd(kf, _mm256_set1_pd(LN2_LO), r);
            let mut p = _mm256_set1_pd(MINIMAX10[0]);
            for &c in &MINIMAX10[1..] {
                p = _mm256_fmadd_pd(p, r, _mm256_set1_pd(c));
            }
            let bits = _mm256_slli_epi64::<52>(_mm256_castpd_si256(y));
            _mm256_mul_pd(p, _mm256_castsi256_pd(bits))
        }
    }

    /// SHIFT + 1023: y = x log₂e + SHIFT_BIASED holds k + 1023 in its low
    /// mantissa bits (exactly, for |k| < 2⁵⁰).
    const SHIFT_BIASED: f64 = SHIFT + 1023.0;

    /// (v0 + v1) + (v2 + v3) of four lanes.
    #[inline(always)]
    pub(super) unsafe fn pairwise4_impl(v: __m256d) -> f64 {
        unsafe {
            let lo = _mm256_castpd256_pd128(v);
            let hi = _mm256_extractf128_pd::<1>(v);
            let s01 = _mm_add_sd(lo, _mm_unpackhi_pd(lo, lo));
            let s23 = _mm_add_sd(hi, _mm_unpackhi_pd(hi, hi));
            _mm_cvtsd_f64(_mm_add_sd(s01, s23))
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pairwise4(v: std::arch::x86_64::__m256d) -> f64 {
    unsafe { x86::pairwise4_impl(v) }
}
