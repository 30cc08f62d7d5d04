//! Test support shared by every block: seeded random Gaussians and the
//! central-finite-difference check of all Jacobians (PILCO `test/checkgrad.m`
//! practice: covariances are perturbed symmetrically).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock, Pullback};

/// A seeded random vector with N(0, scale²) entries.
pub fn random_vector(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> DVector<f64> {
    DVector::from_fn(n, |_, _| scale * rng.sample::<f64, _>(StandardNormal))
}

/// A seeded random SPD matrix B Bᵀ/n + floor·I, scaled by `scale`.
pub fn random_spd(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> DMatrix<f64> {
    let b = DMatrix::from_fn(n, n, |_, _| rng.sample::<f64, _>(StandardNormal));
    let mut s = (&b * b.transpose()) * (scale / n as f64);
    for i in 0..n {
        s[(i, i)] += 0.05 * scale;
    }
    s
}

/// A deterministic RNG for tests.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Relative error ‖a − b‖ / max(‖a + b‖/2, floor), the measure of
/// PILCO's `checkgrad` (with a floor so exact zeros compare absolutely).
pub fn rel_err(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    let num = (a - b).norm();
    let den = ((a + b).norm() * 0.5).max(1e-8);
    num / den
}

/// Round-off floor of a central difference with h = 1e-5 on O(1) values
/// (ε/h ≈ 1e-11, with margin): entries that differ by less are noise.
pub const FD_NOISE: f64 = 1e-9;

/// The error a Jacobian check asserts on: [`rel_err`], except that a
/// Jacobian whose largest entrywise difference is below [`FD_NOISE`] counts
/// as exact (an all-but-zero Jacobian would otherwise compare round-off with
/// round-off).
pub fn jacobian_err(analytic: &DMatrix<f64>, fd: &DMatrix<f64>) -> f64 {
    let abs = (analytic - fd).amax();
    if abs < FD_NOISE {
        0.0
    } else {
        rel_err(analytic, fd)
    }
}

fn flatten(m: &Moments) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
    (
        m.mean.clone(),
        DVector::from_column_slice(m.cov.as_slice()),
        DVector::from_column_slice(m.io.as_slice()),
    )
}

/// Finite-difference Jacobians of a function of (m, s), with the covariance
/// perturbed symmetrically: column i + A·j holds d/dε f(s + ε(E_ij + E_ji))/2
/// for i ≠ j, so it is comparable with the symmetrised analytic Jacobian
/// (J_ij + J_ji)/2.
pub fn fd_input_jacobians(
    f: &dyn Fn(&DVector<f64>, &DMatrix<f64>) -> Moments,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    h: f64,
) -> InputJacobians {
    let a = m.len();
    let base = f(m, s);
    let e = base.mean.len();
    let mut j = InputJacobians::zeros(a, e);
    for k in 0..a {
        let mut mp = m.clone();
        let mut mm = m.clone();
        mp[k] += h;
        mm[k] -= h;
        let (p0, p1, p2) = flatten(&f(&mp, s));
        let (q0, q1, q2) = flatten(&f(&mm, s));
        j.dmean_dm.set_column(k, &((p0 - q0) / (2.0 * h)));
        j.dcov_dm.set_column(k, &((p1 - q1) / (2.0 * h)));
        j.dio_dm.set_column(k, &((p2 - q2) / (2.0 * h)));
    }
    for c in 0..a {
        for r in 0..a {
            let mut sp = s.clone();
            let mut sm = s.clone();
            sp[(r, c)] += h;
            sm[(r, c)] -= h;
            if r != c {
                sp[(c, r)] += h;
                sm[(c, r)] -= h;
            }
            let (p0, p1, p2) = flatten(&f(m, &sp));
            let (q0, q1, q2) = flatten(&f(m, &sm));
            let scale = if r == c { 2.0 * h } else { 4.0 * h };
            let col = r + a * c;
            j.dmean_ds.set_column(col, &((p0 - q0) / scale));
            j.dcov_ds.set_column(col, &((p1 - q1) / scale));
            j.dio_ds.set_column(col, &((p2 - q2) / scale));
        }
    }
    j
}

/// Symmetrises the s-columns of analytic Jacobians: column (i, j) becomes
/// (J_ij + J_ji)/2 for i ≠ j, to compare with [`fd_input_jacobians`].
pub fn symmetrise_s_columns(j: &DMatrix<f64>, a: usize) -> DMatrix<f64> {
    let mut out = j.clone();
    for c in 0..a {
        for r in 0..a {
            if r != c {
                let avg = (j.column(r + a * c) + j.column(c + a * r)) * 0.5;
                out.set_column(r + a * c, &avg);
            }
        }
    }
    out
}

/// Asserts every input Jacobian of `block` at N(m, s) matches central finite
/// differences with relative error below `tol`; returns the worst error.
pub fn check_input_jacobians(
    block: &dyn GaussianBlock,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    tol: f64,
) -> f64 {
    let (_, an) = block
        .moments_with_jacobians(m, s)
        .expect("analytic moments");
    let f = |m: &DVector<f64>, s: &DMatrix<f64>| block.moments(m, s).expect("moments");
    compare_input_jacobians(&an, &fd_input_jacobians(&f, m, s, 1e-5), m.len(), tol)
}

/// Compares analytic input Jacobians with finite-difference ones; panics with
/// the name of the first that differs by more than `tol`.
pub fn compare_input_jacobians(
    an: &InputJacobians,
    fd: &InputJacobians,
    a: usize,
    tol: f64,
) -> f64 {
    let pairs = [
        ("dM/dm", an.dmean_dm.clone(), &fd.dmean_dm),
        ("dM/ds", symmetrise_s_columns(&an.dmean_ds, a), &fd.dmean_ds),
        ("dS/dm", an.dcov_dm.clone(), &fd.dcov_dm),
        ("dS/ds", symmetrise_s_columns(&an.dcov_ds, a), &fd.dcov_ds),
        ("dC/dm", an.dio_dm.clone(), &fd.dio_dm),
        ("dC/ds", symmetrise_s_columns(&an.dio_ds, a), &fd.dio_ds),
    ];
    let mut worst: f64 = 0.0;
    for (name, an, fd) in pairs {
        let err = jacobian_err(&an, fd);
        assert!(
            err < tol,
            "{name}: relative error {err:e} ≥ {tol:e}\nanalytic {an:.6}\nfinite differences {fd:.6}"
        );
        worst = worst.max(err);
    }
    worst
}

/// Asserts the parameter Jacobians of `block` match central finite
/// differences in ψ with relative error below `tol`; returns the worst error.
pub fn check_param_jacobians<B: ParametricBlock + Clone>(
    block: &B,
    m: &DVector<f64>,
    s: &DMatrix<f64>,
    tol: f64,
) -> f64 {
    let (_, _, an): (_, _, ParamJacobians) =
        block.moments_with_param_jacobians(m, s).expect("analytic");
    let p0 = block.params();
    let np = p0.len();
    let h = 1e-5;
    let base = block.moments(m, s).expect("moments");
    let e = base.mean.len();
    let a = m.len();
    let mut fd = ParamJacobians {
        dmean_dp: DMatrix::zeros(e, np),
        dcov_dp: DMatrix::zeros(e * e, np),
        dio_dp: DMatrix::zeros(a * e, np),
    };
    for k in 0..np {
        let mut bp = block.clone();
        let mut bm = block.clone();
        let mut pp = p0.clone();
        let mut pm = p0.clone();
        pp[k] += h;
        pm[k] -= h;
        bp.set_params(&pp).expect("params");
        bm.set_params(&pm).expect("params");
        let (a0, a1, a2) = flatten(&bp.moments(m, s).expect("moments"));
        let (b0, b1, b2) = flatten(&bm.moments(m, s).expect("moments"));
        fd.dmean_dp.set_column(k, &((a0 - b0) / (2.0 * h)));
        fd.dcov_dp.set_column(k, &((a1 - b1) / (2.0 * h)));
        fd.dio_dp.set_column(k, &((a2 - b2) / (2.0 * h)));
    }
    let mut worst: f64 = 0.0;
    for (name, an, fd) in [
        ("dM/dψ", &an.dmean_dp, &fd.dmean_dp),
        ("dS/dψ", &an.dcov_dp, &fd.dcov_dp),
        ("dC/dψ", &an.dio_dp, &fd.dio_dp),
    ] {
        let err = jacobian_err(an, fd);
        assert!(
            err < tol,
            "{name}: relative error {err:e} ≥ {tol:e}\nanalytic {an:.6}\nfinite differences {fd:.6}"
        );
        worst = worst.max(err);
    }
    worst
}

/// A structured pullback against the dense Jacobians' transpose
/// ([`InputJacobians::pullback`], the reference): each adjoint alone and
/// all three together, equal to 1e-14 relative.
pub fn check_pullback_against_jacobians(
    pb: &Pullback,
    j: &InputJacobians,
    mbar: &DMatrix<f64>,
    sbar: &DMatrix<f64>,
    cbar: &DMatrix<f64>,
) {
    let cases = [
        (Some(mbar), None, None),
        (None, Some(sbar), None),
        (None, None, Some(cbar)),
        (Some(mbar), Some(sbar), Some(cbar)),
    ];
    for (k, (mb, sb, cb)) in cases.into_iter().enumerate() {
        let (gm, gs) = pb.apply(mb, sb, cb);
        let (rm, rs) = j.pullback(mb, sb, cb);
        let scale = rm.amax().max(rs.amax()).max(1.0);
        assert!(
            (&gm - &rm).amax() < 1e-14 * scale && (&gs - &rs).amax() < 1e-14 * scale,
            "case {k}: {gm} vs {rm}, {gs} vs {rs}"
        );
    }
}
