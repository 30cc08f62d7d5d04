//! Tests of GP moment matching (references named in each test).

#![allow(clippy::needless_range_loop)]

use super::kernel::{self, Isa, PairInputs, PairSums, exp_fast, padded_len};
use super::*;
use crate::core::gp::{PredictiveOutput, SeArdHyper};
use crate::core::moments::testing::{check_input_jacobians, random_spd, random_vector, rng};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// A test GP built independently of the training code: random support
/// points and hyperparameters, smooth random targets, β = K_y⁻¹ y and
/// inv_k = K_y⁻¹ by nalgebra's Cholesky.
pub(crate) fn random_gp(rng: &mut ChaCha8Rng, n: usize, a: usize, e: usize) -> PredictiveGp {
    let support = DMatrix::from_fn(n, a, |_, _| rng.sample::<f64, _>(StandardNormal));
    let mut outputs = Vec::new();
    for _ in 0..e {
        let hyper = SeArdHyper {
            log_lengthscales: DVector::from_fn(a, |_, _| {
                0.3 * rng.sample::<f64, _>(StandardNormal) + 0.2
            }),
            log_signal_std: 0.3 * rng.sample::<f64, _>(StandardNormal),
            log_noise_std: -2.0,
        };
        let w = random_vector(rng, a, 1.0);
        let y = DVector::from_fn(n, |i, _| {
            (support.row(i) * &w)[0].sin() + 0.1 * i as f64 / n as f64
        });
        let ky = kernel(&support, &support, &hyper) + DMatrix::identity(n, n) * hyper.noise_var();
        let ch = ky.cholesky().expect("K_y is SPD");
        outputs.push(PredictiveOutput {
            beta: ch.solve(&y),
            inv_k: ch.inverse(),
            hyper,
        });
    }
    PredictiveGp { support, outputs }
}

/// k(x_i, y_j) for rows of x and y.
pub(crate) fn kernel(x: &DMatrix<f64>, y: &DMatrix<f64>, h: &SeArdHyper) -> DMatrix<f64> {
    let il = h.inv_lengthscales_sq();
    DMatrix::from_fn(x.nrows(), y.nrows(), |i, j| {
        let mut d2 = 0.0;
        for d in 0..x.ncols() {
            let v = x[(i, d)] - y[(j, d)];
            d2 += v * v * il[d];
        }
        h.signal_var() * (-0.5 * d2).exp()
    })
}

/// Posterior mean and noise-free variance of every output at a point.
fn predict(gp: &PredictiveGp, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = gp.n_support();
    let mut mean = Vec::new();
    let mut var = Vec::new();
    let mut k = DVector::zeros(n);
    for o in &gp.outputs {
        let il = o.hyper.inv_lengthscales_sq();
        for i in 0..n {
            let mut d2 = 0.0;
            for d in 0..z.len() {
                let v = gp.support[(i, d)] - z[d];
                d2 += v * v * il[d];
            }
            k[i] = o.hyper.signal_var() * (-0.5 * d2).exp();
        }
        mean.push(k.dot(&o.beta));
        var.push(o.hyper.signal_var() - (&o.inv_k * &k).dot(&k));
    }
    (mean, var)
}

/// Moments straight from MATH.md §2, with explicit inverses and
/// determinants and a double loop for Q: the slow independent reference.
fn naive_moments(
    gp: &PredictiveGp,
    var: OutputVariance,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
) -> Moments {
    let (n, a, e) = (gp.n_support(), gp.input_dim(), gp.output_dim());
    let id = DMatrix::<f64>::identity(a, a);
    let nu: Vec<DVector<f64>> = (0..n).map(|i| gp.support.row(i).transpose() - m).collect();
    let mut mean = DVector::zeros(e);
    let mut io = DMatrix::zeros(a, e);
    for (ia, o) in gp.outputs.iter().enumerate() {
        let lam = DMatrix::from_diagonal(&o.hyper.inv_lengthscales_sq().map(|v| 1.0 / v));
        let psi = (s + &lam).try_inverse().expect("invertible");
        let det = (s * lam.try_inverse().expect("diag") + &id).determinant();
        let mut w = DVector::zeros(a);
        for i in 0..n {
            let q = o.hyper.signal_var() / det.sqrt()
                * (-0.5 * (nu[i].transpose() * &psi * &nu[i])[0]).exp();
            mean[ia] += o.beta[i] * q;
            w += &nu[i] * (o.beta[i] * q);
        }
        io.set_column(ia, &(&psi * w));
    }
    let mut cov = DMatrix::zeros(e, e);
    for ia in 0..e {
        for ib in 0..e {
            let (oa, ob) = (&gp.outputs[ia], &gp.outputs[ib]);
            let la = DMatrix::from_diagonal(&oa.hyper.inv_lengthscales_sq());
            let lb = DMatrix::from_diagonal(&ob.hyper.inv_lengthscales_sq());
            let r = s * (&la + &lb) + &id;
            let t = r.clone().try_inverse().expect("invertible") * s;
            let det = r.determinant();
            let mut qm = DMatrix::zeros(n, n);
            for i in 0..n {
                for j in 0..n {
                    let ka = oa.hyper.signal_var()
                        * (-0.5 * (nu[i].transpose() * &la * &nu[i])[0]).exp();
                    let kb = ob.hyper.signal_var()
                        * (-0.5 * (nu[j].transpose() * &lb * &nu[j])[0]).exp();
                    let zeta = &la * &nu[i] + &lb * &nu[j];
                    qm[(i, j)] =
                        ka * kb / det.sqrt() * (0.5 * (zeta.transpose() * &t * &zeta)[0]).exp();
                }
            }
            let mut v = (oa.beta.transpose() * &qm * &ob.beta)[0] - mean[ia] * mean[ib];
            if ia == ib && var == OutputVariance::WithModelVariance {
                v += oa.hyper.signal_var() - (&oa.inv_k * &qm).trace();
            }
            cov[(ia, ib)] = v;
        }
    }
    Moments { mean, cov, io }
}

fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    crate::core::moments::testing::rel_err(a, b)
}

fn setup(
    seed: u64,
    n: usize,
    a: usize,
    e: usize,
    s_scale: f64,
) -> (PredictiveGp, DVector<f64>, DMatrix<f64>) {
    let mut r = rng(seed);
    let gp = random_gp(&mut r, n, a, e);
    let m = random_vector(&mut r, a, 0.5);
    let s = random_spd(&mut r, a, s_scale);
    (gp, m, s)
}

const CONFIGS: [(u64, usize, usize, usize); 2] = [(1, 20, 3, 2), (2, 30, 5, 4)];

#[test]
fn exp_fast_matches_std_exp() {
    // Reference: std's f64::exp; relative error below 4 ulp on [−700, 700],
    // for the scalar form and for every build of the slice exponential.
    let xs: Vec<f64> = (0..200_001)
        .map(|i| -700.0 + 1400.0 * i as f64 / 200_000.0)
        .collect();
    for isa in Isa::available() {
        let mut ys = xs.clone();
        kernel::exp_in_place_with(isa, &mut ys);
        let mut worst: f64 = 0.0;
        for (&x, &y) in xs.iter().zip(&ys) {
            let (f, r) = (exp_fast(x), x.exp());
            worst = worst.max(((f - r) / r).abs()).max(((y - r) / r).abs());
        }
        assert!(worst < 1e-15, "{isa:?}: worst relative error {worst:e}");
        let mut edge = [-800.0, 800.0, f64::NAN, 0.0, f64::NEG_INFINITY];
        kernel::exp_in_place_with(isa, &mut edge);
        assert_eq!(edge[0], 0.0);
        assert_eq!(edge[1], f64::INFINITY);
        assert!(edge[2].is_nan());
        assert_eq!(edge[3], 1.0);
        assert_eq!(edge[4], 0.0);
    }
    assert_eq!(exp_fast(-800.0), 0.0);
    assert_eq!(exp_fast(800.0), f64::INFINITY);
    assert!(exp_fast(f64::NAN).is_nan());
    assert_eq!(exp_fast(0.0), 1.0);
}

#[cfg(target_arch = "x86_64")]
#[test]
fn kernel_exp_finite_matches_std_exp() {
    // Reference: std's f64::exp; the AVX2 kernels' exponential (minimax,
    // no range tests) within 4 ulp on its domain [−708, 0], and the −∞
    // padding gives a tiny non-negative number.
    use super::simd::{Avx2, Simd8};
    if !Isa::available().contains(&Isa::Avx2Fma) {
        return;
    }
    let xs: Vec<f64> = (0..400_000)
        .map(|i| -708.0 * i as f64 / 399_999.0)
        .chain((0..400_000).map(|i| -1.5 * i as f64 / 399_999.0))
        .collect();
    let mut worst: f64 = 0.0;
    for ch in xs.chunks_exact(8) {
        let ch: &[f64; 8] = ch.try_into().unwrap();
        let mut out = [0.0; 8];
        // SAFETY: AVX2 and FMA were detected above.
        unsafe { Avx2.store(&mut out, Avx2.exp_finite(Avx2.load(ch))) };
        for (&x, &y) in ch.iter().zip(&out) {
            let r = x.exp();
            worst = worst.max(((y - r) / r).abs());
        }
    }
    assert!(worst < 1e-15, "worst relative error {worst:e}");
    let mut out = [0.0; 8];
    let pad = [
        f64::NEG_INFINITY,
        -708.0,
        -1e300,
        0.0,
        -0.0,
        -1e-300,
        -745.0,
        -709.0,
    ];
    // SAFETY: as above.
    unsafe { Avx2.store(&mut out, Avx2.exp_finite(Avx2.load(&pad))) };
    assert!(out.iter().all(|y| y.is_finite() && *y >= 0.0), "{out:?}");
    assert_eq!(out[3], 1.0);
    assert_eq!(out[4], 1.0);
}

/// Plain scalar reference of the pair kernel: the full n × n matrix
/// P_ij = W_ij exp(g_ij + u_i + v_j) with std's exp, then ΣP, r, c, Y over
/// the visited entries (lower triangle with diagonal when `lower`).
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn kernel_reference(
    n: usize,
    at: &DMatrix<f64>,
    b: &DMatrix<f64>,
    aa: &DMatrix<f64>,
    u: &[f64],
    v: &[f64],
    wa: &[f64],
    wb: &[f64],
    inv_k: Option<(&DMatrix<f64>, f64)>,
    lower: bool,
) -> (f64, Vec<f64>, Vec<f64>, DMatrix<f64>, Vec<f64>) {
    let a = at.ncols();
    let mut total = 0.0;
    let (mut r, mut c, mut y, mut diag) = (
        vec![0.0; n],
        vec![0.0; n],
        DMatrix::zeros(n, a),
        vec![0.0; n],
    );
    for j in 0..n {
        for i in 0..n {
            let g: f64 = (0..a).map(|d| at[(i, d)] * b[(j, d)]).sum();
            let w = wa[i] * wb[j] - inv_k.map_or(0.0, |(k, s)| s * k[(i, j)]);
            let p = w * (g + u[i] + v[j]).exp();
            total += p;
            if lower && i < j {
                continue;
            }
            r[i] += p;
            c[j] += p;
            for d in 0..a {
                y[(j, d)] += p * aa[(i, d)];
            }
            if i == j {
                diag[j] = p;
            }
        }
    }
    (total, r, c, y, diag)
}

#[test]
fn every_pair_kernel_build_matches_scalar_reference() {
    // Reference: kernel_reference (the whole P with std's exp), for the
    // portable, AVX2 and AVX-512 builds (whichever this CPU runs), full and
    // lower-triangle modes, with and without the K⁻¹ term, with and without
    // the Jacobian sums, at n not a multiple of the chunk (37; 14, whose
    // last block of Y columns is partial), exactly one chunk (8) and one row.
    let mut rn = rng(9);
    for n in [37, 14, 8, 1] {
        let a = 5;
        let stride = padded_len(n);
        let at = DMatrix::from_fn(n, a, |_, _| 0.3 * rn.sample::<f64, _>(StandardNormal));
        let bmat = DMatrix::from_fn(n, a, |_, _| 0.3 * rn.sample::<f64, _>(StandardNormal));
        let aa = DMatrix::from_fn(n, a, |_, _| rn.sample::<f64, _>(StandardNormal));
        let u = random_vector(&mut rn, n, 1.0);
        let wa = random_vector(&mut rn, n, 1.0);
        let ik = random_spd(&mut rn, n, 0.1);
        let pad = |m: &DMatrix<f64>| {
            let mut out = vec![0.0; stride * m.ncols()];
            for d in 0..m.ncols() {
                for i in 0..m.nrows() {
                    out[d * stride + i] = m[(i, d)];
                }
            }
            out
        };
        let padv = |x: &DVector<f64>, fill: f64| {
            let mut out = vec![fill; stride];
            out[..n].copy_from_slice(x.as_slice());
            out
        };
        for lower in [false, true] {
            // a = b in lower mode: the same rows on both sides.
            let (b, v, wb) = if lower {
                (at.clone(), u.clone(), wa.clone())
            } else {
                (
                    bmat.clone(),
                    random_vector(&mut rn, n, 1.0),
                    random_vector(&mut rn, n, 1.0),
                )
            };
            let at_l = if lower { b.clone() } else { at.clone() };
            for with_k in [false, true] {
                let inv_k = with_k.then_some((&ik, 1.7));
                let want = kernel_reference(
                    n,
                    &at_l,
                    &b,
                    &aa,
                    u.as_slice(),
                    v.as_slice(),
                    wa.as_slice(),
                    wb.as_slice(),
                    inv_k,
                    lower,
                );
                let (at_p, aa_p, u_p, wa_p) = (
                    pad(&at_l),
                    pad(&aa),
                    padv(&u, f64::NEG_INFINITY),
                    padv(&wa, 0.0),
                );
                let inputs = PairInputs {
                    n,
                    stride,
                    a_dim: a,
                    at: &at_p,
                    b: b.as_slice(),
                    ldb: n,
                    u: &u_p,
                    v: v.as_slice(),
                    wa: &wa_p,
                    wb: wb.as_slice(),
                    inv_k: inv_k.map(|(k, s)| (k.as_slice(), s)),
                    lower,
                };
                let close = |x: f64, y: f64, what: &str| {
                    assert!(
                        (x - y).abs() < 1e-12 * y.abs().max(1.0),
                        "n = {n}, lower {lower}, K {with_k}: {what} {x} vs {y}"
                    );
                };
                for isa in Isa::available() {
                    let mut bj = vec![0.0; a];
                    let sum = kernel::pair_kernel(isa, &inputs, &mut bj, None);
                    close(sum, want.0, "ΣP");
                    let (mut r, mut c, mut y, mut diag, mut pcol) = (
                        vec![0.0; stride],
                        vec![0.0; n],
                        DMatrix::zeros(n, a),
                        vec![0.0; n],
                        // Stale finite values must not matter.
                        vec![1e3; stride * kernel::Y_BLOCK],
                    );
                    let waa_p: Vec<f64> = (0..stride * a)
                        .map(|k| aa_p[k] * wa_p[k % stride])
                        .collect();
                    let mut sums = PairSums {
                        aa: &aa_p,
                        waa: &waa_p,
                        r: &mut r,
                        c: &mut c,
                        y: y.as_mut_slice(),
                        ldy: n,
                        diag: &mut diag,
                        pcol: &mut pcol,
                    };
                    let sum2 = kernel::pair_kernel(isa, &inputs, &mut bj, Some(&mut sums));
                    assert_eq!(sum, sum2, "{isa:?}: the Jacobian pass gives the same ΣP");
                    for i in 0..n {
                        close(r[i], want.1[i], "r");
                        close(c[i], want.2[i], "c");
                        if lower {
                            close(diag[i], want.4[i], "diag");
                        }
                        for d in 0..a {
                            close(y[(i, d)], want.3[(i, d)], "Y");
                        }
                    }
                    assert!(r[n..].iter().all(|&x| x == 0.0), "padding untouched");
                }
            }
        }
    }
}

#[test]
fn fused_path_equals_previous_implementation() {
    // Reference: the previous implementation (reference.rs: P materialised
    // by a GEMM and an exp pass, mirrored triangle, scalar-loop
    // contractions, nalgebra inverses), moments and all six Jacobians, at
    // shapes that exercise partial chunks, several pairs and n = 300.
    for (seed, n, a, e) in [
        (31, 1, 2, 1),
        (32, 13, 3, 3),
        (33, 64, 4, 2),
        (34, 300, 5, 4),
    ] {
        let (gp, m, s) = setup(seed, n, a, e, 0.5);
        for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
            let old = reference::moment_match(&gp, var, &m, &s, true).unwrap();
            let block = GpMoments::new(&gp, var).unwrap();
            let (mo, j) = block.moments_with_jacobians(&m, &s).unwrap();
            let oj = old.jacobians.unwrap();
            let tol = 1e-11;
            let col = |v: &DVector<f64>| DMatrix::from_column_slice(v.len(), 1, v.as_slice());
            assert!(rel(&col(&mo.mean), &col(&old.moments.mean)) < tol);
            assert!(rel(&mo.cov, &old.moments.cov) < tol, "n = {n}: S");
            assert!(rel(&mo.io, &old.moments.io) < tol);
            for (x, y, what) in [
                (&j.dmean_dm, &oj.dmean_dm, "dM/dm"),
                (&j.dmean_ds, &oj.dmean_ds, "dM/ds"),
                (&j.dcov_dm, &oj.dcov_dm, "dS/dm"),
                (&j.dcov_ds, &oj.dcov_ds, "dS/ds"),
                (&j.dio_dm, &oj.dio_dm, "dC/dm"),
                (&j.dio_ds, &oj.dio_ds, "dC/ds"),
            ] {
                let err = rel(x, y);
                assert!(err < tol, "n = {n}, {var:?}: {what} relative error {err:e}");
            }
            let r = moment_match(&gp, var, &m, &s, true).unwrap();
            for (p, q) in r.mean_parts.iter().zip(&old.mean_parts) {
                assert!(rel(&p.t, &q.t) < tol && rel(&p.psi, &q.psi) < tol);
                assert!(rel(&p.dio_ds, &q.dio_ds) < tol);
            }
        }
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    // Invariant: the pairs are split over threads but each is computed the
    // same way, so 1, 2 and 3 threads give bit-identical moments and
    // Jacobians (n chosen so that the work exceeds PARALLEL_MIN_WORK).
    let (gp, m, s) = setup(41, 240, 4, 4, 0.5);
    const { assert!(10 * 240 * 240 >= PARALLEL_MIN_WORK) };
    for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
        let one = GpMoments::new(&gp, var).unwrap();
        let (m1, j1) = one.moments_with_jacobians(&m, &s).unwrap();
        let p1 = one.moments(&m, &s).unwrap();
        for t in [2, 3] {
            let many = GpMoments::new(&gp, var).unwrap().with_threads(t);
            let (mt, jt) = many.moments_with_jacobians(&m, &s).unwrap();
            assert_eq!(m1, mt, "{t} threads: moments");
            assert_eq!(j1, jt, "{t} threads: Jacobians");
            assert_eq!(p1, many.moments(&m, &s).unwrap());
        }
    }
}

#[test]
fn workspaces_of_different_shapes_alternate() {
    // Invariant: a policy-sized and a model-sized GP alternating on one
    // thread (as in every propagation step) each get their own workspace,
    // and results do not depend on what ran before.
    let (big, m, s) = setup(51, 50, 3, 2, 0.5);
    let (small, ms, ss) = setup(52, 7, 3, 3, 0.5);
    let bb = GpMoments::new(&big, OutputVariance::WithModelVariance).unwrap();
    let sb = GpMoments::new(&small, OutputVariance::MeanOnly).unwrap();
    let first = bb.moments_with_jacobians(&m, &s).unwrap();
    let other = sb.moments_with_jacobians(&ms, &ss).unwrap();
    for _ in 0..3 {
        assert_eq!(sb.moments_with_jacobians(&ms, &ss).unwrap(), other);
        assert_eq!(bb.moments_with_jacobians(&m, &s).unwrap(), first);
    }
}

#[test]
fn fast_moments_equal_naive_double_loop() {
    // Reference: naive_moments (MATH.md §2 formulas, explicit inverses, double loop over Q).
    for (seed, n, a, e) in CONFIGS {
        let (gp, m, s) = setup(seed, n, a, e, 0.5);
        for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
            let fast = GpMoments::new(&gp, var).unwrap().moments(&m, &s).unwrap();
            let slow = naive_moments(&gp, var, &m, &s);
            assert!(
                rel(
                    &DMatrix::from_column_slice(e, 1, fast.mean.as_slice()),
                    &DMatrix::from_column_slice(e, 1, slow.mean.as_slice())
                ) < 1e-12
            );
            assert!(
                rel(&fast.cov, &slow.cov) < 1e-11,
                "S {} vs {}",
                fast.cov,
                slow.cov
            );
            assert!(rel(&fast.io, &slow.io) < 1e-11);
            let (jm, _) = GpMoments::new(&gp, var)
                .unwrap()
                .moments_with_jacobians(&m, &s)
                .unwrap();
            assert_eq!(jm.cov, fast.cov, "Jacobian path gives the same moments");
        }
    }
}

#[test]
fn input_jacobians_match_finite_differences() {
    // Reference: central finite differences (testing::check_input_jacobians).
    for (seed, n, a, e) in CONFIGS {
        let (gp, m, s) = setup(seed, n, a, e, 0.5);
        for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
            let block = GpMoments::new(&gp, var).unwrap();
            let worst = check_input_jacobians(&block, &m, &s, 1e-6);
            assert!(worst < 1e-6);
        }
    }
}

#[test]
fn gp_pullback_equals_the_jacobians_transpose() {
    // Reference: InputJacobians::pullback (the transpose of the full
    // Jacobians, themselves checked against finite differences above) at
    // random adjoints; the pullback reorders sums, so agreement is to
    // rounding. Also the moments of both paths are the same bits.
    for (seed, n, a, e) in [(1, 20, 3, 2), (2, 30, 5, 4), (3, 62, 11, 3)] {
        let (gp, m, s) = setup(seed, n, a, e, 0.5);
        let mut r = rng(seed + 100);
        let mbar = random_vector(&mut r, e, 1.0);
        let sbar = DMatrix::from_fn(e, e, |_, _| r.sample::<f64, _>(StandardNormal));
        let cbar = DMatrix::from_fn(a, e, |_, _| r.sample::<f64, _>(StandardNormal));
        for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
            let block = GpMoments::new(&gp, var).unwrap();
            let (mo, j) = block.moments_with_jacobians(&m, &s).unwrap();
            let (mo2, pb) = block.moments_with_gp_pullback(&m, &s).unwrap();
            assert_eq!(mo, mo2);
            let mb = DMatrix::from_column_slice(e, 1, mbar.as_slice());
            let cases = [
                (Some(&mb), Some(&sbar), Some(&cbar)),
                (Some(&mb), None, None),
                (None, Some(&sbar), None),
                (None, None, Some(&cbar)),
            ];
            for (mbo, sbo, cbo) in cases {
                let (gm, gs) = j.pullback(mbo, sbo, cbo);
                let (pm, ps) = pb.apply(mbo.map(|_| &mbar), sbo, cbo);
                let gm = DMatrix::from_column_slice(a, 1, gm.as_slice());
                let pm = DMatrix::from_column_slice(a, 1, pm.as_slice());
                assert!(rel(&gm, &pm) < 1e-12, "{seed} m̄: {gm} vs {pm}");
                assert!(rel(&gs, &ps) < 1e-12, "{seed} s̄: {gs} vs {ps}");
            }
        }
    }
}

#[test]
fn zero_input_variance_gives_deterministic_prediction() {
    // Reference: the GP posterior at z = m (MATH.md §1) and its gradient
    // (C = s⁻¹cov(z, f) → ∇μ(m) as s → 0).
    for (seed, n, a, e) in CONFIGS {
        let (gp, m, _) = setup(seed, n, a, e, 0.5);
        let s = DMatrix::identity(a, a) * 1e-12;
        let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
            .unwrap()
            .moments(&m, &s)
            .unwrap();
        let (mean, var) = predict(&gp, m.as_slice());
        for ia in 0..e {
            assert!((mm.mean[ia] - mean[ia]).abs() < 1e-9);
            assert!(
                (mm.cov[(ia, ia)] - var[ia]).abs() < 1e-9,
                "{} vs {}",
                mm.cov[(ia, ia)],
                var[ia]
            );
            for ib in 0..e {
                if ib != ia {
                    assert!(mm.cov[(ia, ib)].abs() < 1e-9);
                }
            }
            // ∇μ_a(m) = Σ_i β_i k(x_i, m) Λ⁻¹(x_i − m).
            let o = &gp.outputs[ia];
            let il = o.hyper.inv_lengthscales_sq();
            let k = kernel(
                &gp.support,
                &DMatrix::from_row_slice(1, a, m.as_slice()),
                &o.hyper,
            );
            for d in 0..a {
                let g: f64 = (0..n)
                    .map(|i| o.beta[i] * k[(i, 0)] * il[d] * (gp.support[(i, d)] - m[d]))
                    .sum();
                assert!((mm.io[(d, ia)] - g).abs() < 1e-8 * (1.0 + g.abs()));
            }
        }
        let det = GpMoments::new(&gp, OutputVariance::MeanOnly)
            .unwrap()
            .moments(&m, &s)
            .unwrap();
        assert!(
            det.cov.norm() < 1e-9,
            "the mean function alone has no spread at a point"
        );
    }
}

#[test]
fn agrees_with_trained_gp_prediction_at_a_point() {
    // Reference: PredictiveGp::from_hyperparameters + predict (the gp
    // module's deterministic prediction, MATH.md §1) at s → 0.
    let mut r = rng(5);
    let own = random_gp(&mut r, 25, 4, 3);
    let hypers: Vec<_> = own.outputs.iter().map(|o| o.hyper.clone()).collect();
    let targets = DMatrix::from_fn(25, 3, |i, _| (i as f64 * 0.37).sin());
    let (gp, _) = PredictiveGp::from_hyperparameters(&own.support, &targets, &hypers).unwrap();
    let m = random_vector(&mut r, 4, 0.5);
    let s = DMatrix::identity(4, 4) * 1e-12;
    let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
        .unwrap()
        .moments(&m, &s)
        .unwrap();
    let (mean, var) = gp
        .predict(&DMatrix::from_row_slice(1, 4, m.as_slice()))
        .unwrap();
    for a in 0..3 {
        assert!((mm.mean[a] - mean[(0, a)]).abs() < 1e-9);
        assert!((mm.cov[(a, a)] - var[(0, a)]).abs() < 1e-9);
    }
}

#[test]
fn output_covariance_is_symmetric_psd() {
    // Invariant: S is a covariance matrix (symmetric, eigenvalues ≥ 0).
    for (seed, n, a, e) in CONFIGS {
        for scale in [0.01, 0.5, 3.0] {
            let (gp, m, s) = setup(seed + 10, n, a, e, scale);
            for var in [OutputVariance::WithModelVariance, OutputVariance::MeanOnly] {
                let mm = GpMoments::new(&gp, var).unwrap().moments(&m, &s).unwrap();
                assert_eq!(mm.cov, mm.cov.transpose());
                let ev = mm.cov.clone().symmetric_eigen().eigenvalues;
                assert!(ev.min() > -1e-12, "eigenvalues {ev}");
            }
        }
    }
}

#[test]
fn moments_match_monte_carlo() {
    // Reference: 10⁵ samples z ~ N(m, s) pushed through the posterior
    // mean μ(z) with noise-free variance v(z) (independent outputs):
    // E f = E μ, cov f = cov μ + diag E v, cov(z, f) = cov(z, μ).
    // Each estimate is compared with 5 of its own standard errors
    // (estimated from the same samples), entry by entry.
    let samples = 100_000;
    for (seed, n, a, e) in CONFIGS {
        let (gp, m, s) = setup(seed + 20, n, a, e, 0.5);
        let mm = GpMoments::new(&gp, OutputVariance::WithModelVariance)
            .unwrap()
            .moments(&m, &s)
            .unwrap();
        let l = s.clone().cholesky().unwrap().l();
        let mut r = rng(seed + 100);
        let mut zs = Vec::with_capacity(samples);
        let mut fs = Vec::with_capacity(samples);
        let mut vs = Vec::with_capacity(samples);
        for _ in 0..samples {
            let z = &m + &l * random_vector(&mut r, a, 1.0);
            let (f, v) = predict(&gp, z.as_slice());
            zs.push(z);
            fs.push(f);
            vs.push(v);
        }
        let ns = samples as f64;
        let mean_se = |xs: &dyn Fn(usize) -> f64| {
            let mu = (0..samples).map(xs).sum::<f64>() / ns;
            let var = (0..samples).map(|k| (xs(k) - mu).powi(2)).sum::<f64>() / (ns - 1.0);
            (mu, (var / ns).sqrt())
        };
        let fbar: Vec<f64> = (0..e).map(|ia| mean_se(&|k| fs[k][ia]).0).collect();
        for ia in 0..e {
            let (mu, se) = mean_se(&|k| fs[k][ia]);
            assert!(
                (mm.mean[ia] - mu).abs() < 5.0 * se,
                "M_{ia}: {} vs {mu} ± {se}",
                mm.mean[ia]
            );
            for ib in 0..e {
                let ev = if ia == ib {
                    mean_se(&|k| vs[k][ia]).0
                } else {
                    0.0
                };
                let (c, se) = mean_se(&|k| (fs[k][ia] - fbar[ia]) * (fs[k][ib] - fbar[ib]));
                let (_, se_v) = if ia == ib {
                    mean_se(&|k| vs[k][ia])
                } else {
                    (0.0, 0.0)
                };
                let tol = 5.0 * (se + se_v) + 1e-12;
                assert!(
                    (mm.cov[(ia, ib)] - (c + ev)).abs() < tol,
                    "S_{ia}{ib}: {} vs {}",
                    mm.cov[(ia, ib)],
                    c + ev
                );
            }
            // cov(z, f_a) = s C_a.
            let sc = &s * mm.io.column(ia);
            for d in 0..a {
                let (c, se) = mean_se(&|k| (zs[k][d] - m[d]) * (fs[k][ia] - fbar[ia]));
                assert!(
                    (sc[d] - c).abs() < 5.0 * se,
                    "cov(z_{d}, f_{ia}): {} vs {c} ± {se}",
                    sc[d]
                );
            }
        }
    }
}

#[test]
fn rejects_bad_inputs() {
    let (gp, m, s) = setup(3, 10, 3, 2, 0.5);
    let block = GpMoments::new(&gp, OutputVariance::WithModelVariance).unwrap();
    assert!(block.moments(&DVector::zeros(2), &s).is_err());
    let mut bad = s.clone();
    bad[(0, 0)] = f64::NAN;
    assert!(block.moments(&m, &bad).is_err());
    let mut broken = gp.clone();
    broken.outputs[0].beta = DVector::zeros(3);
    assert!(GpMoments::new(&broken, OutputVariance::MeanOnly).is_err());
}
