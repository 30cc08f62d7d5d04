//! Small analytic blocks for testing the chain rule of the propagation
//! independently of the GP and policy blocks: each has closed-form moments
//! and Jacobians, themselves checked against finite differences in
//! `tests.rs`.

use nalgebra::{DMatrix, DVector};

use super::{Controller, Dv, WithPassthrough, through};
use crate::core::CoreError;
use crate::core::augmented::Source;
use crate::core::dynamics::Dynamics;
use crate::core::moments::{
    Gaussian, GaussianBlock, InputJacobians, Moments, ParamJacobians, ParametricBlock, check_input,
};

/// f(z) = c0 + w sin(aᵀz + b) for z ~ N(m, s): with μ = aᵀm + b, v = aᵀsa,
/// E f = c0 + w e^{−v/2} sin μ, Var f = w² (½(1 − e^{−2v} cos 2μ) − e^{−v} sin² μ),
/// cov(z, f) = s a w e^{−v/2} cos μ (MATH.md §3a identities in one dimension).
/// With b = π/2, w = ½, c0 = ½ it is the pendulum cost (1 + cos θ)/2; with
/// a = 1, b = 0 a one-term sine saturation.
#[derive(Debug, Clone)]
pub struct SinBlock {
    pub a: DVector<f64>,
    pub b: f64,
    pub w: f64,
    pub c0: f64,
}

struct Parts {
    e1: f64,
    sn: f64,
    g: f64,
    g_mu: f64,
    g_v: f64,
    h: f64,
    h_mu: f64,
    h_v: f64,
    m_mu: f64,
    m_v: f64,
}

impl SinBlock {
    fn parts(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> (Parts, f64) {
        let mu = self.a.dot(m) + self.b;
        let v = (s * &self.a).dot(&self.a);
        let e1 = (-v / 2.0).exp();
        let (sn, cs) = mu.sin_cos();
        let e2 = (-2.0 * v).exp();
        let ev = (-v).exp();
        let parts = Parts {
            e1,
            sn,
            g: 0.5 * (1.0 - e2 * (2.0 * mu).cos()) - ev * sn * sn,
            g_mu: (e2 - ev) * (2.0 * mu).sin(),
            g_v: e2 * (2.0 * mu).cos() + ev * sn * sn,
            h: e1 * cs,
            h_mu: -e1 * sn,
            h_v: -0.5 * e1 * cs,
            m_mu: self.w * e1 * cs,
            m_v: -0.5 * self.w * e1 * sn,
        };
        (parts, mu)
    }

    fn moments_of(&self, p: &Parts) -> Moments {
        Moments {
            mean: DVector::from_element(1, self.c0 + self.w * p.e1 * p.sn),
            cov: DMatrix::from_element(1, 1, self.w * self.w * p.g),
            io: DMatrix::from_column_slice(self.a.len(), 1, (&self.a * (self.w * p.h)).as_slice()),
        }
    }
}

impl GaussianBlock for SinBlock {
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }
    fn input_dim(&self) -> usize {
        self.a.len()
    }
    fn output_dim(&self) -> usize {
        1
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        check_input(self.input_dim(), m, s)?;
        Ok(self.moments_of(&self.parts(m, s).0))
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        check_input(self.input_dim(), m, s)?;
        let a = self.input_dim();
        let (p, _) = self.parts(m, s);
        let w = self.w;
        let mut j = InputJacobians::zeros(a, 1);
        for k in 0..a {
            j.dmean_dm[(0, k)] = p.m_mu * self.a[k];
            j.dcov_dm[(0, k)] = w * w * p.g_mu * self.a[k];
            for i in 0..a {
                j.dio_dm[(i, k)] = w * self.a[i] * p.h_mu * self.a[k];
            }
            for l in 0..a {
                let aa = self.a[k] * self.a[l];
                j.dmean_ds[(0, k + a * l)] = p.m_v * aa;
                j.dcov_ds[(0, k + a * l)] = w * w * p.g_v * aa;
                for i in 0..a {
                    j.dio_ds[(i, k + a * l)] = w * self.a[i] * p.h_v * aa;
                }
            }
        }
        Ok((self.moments_of(&p), j))
    }
}

/// A [`SinBlock`] policy with parameters ψ = [a (A); b; w].
#[derive(Debug, Clone)]
pub struct SinPolicy(pub SinBlock);

impl GaussianBlock for SinPolicy {
    fn boxed_copy(&self) -> Option<Box<dyn GaussianBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }
    fn input_dim(&self) -> usize {
        self.0.input_dim()
    }
    fn output_dim(&self) -> usize {
        1
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        self.0.moments(m, s)
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        self.0.moments_with_jacobians(m, s)
    }
}

impl ParametricBlock for SinPolicy {
    fn boxed_param_copy(&self) -> Option<Box<dyn ParametricBlock + Send + Sync>> {
        Some(Box::new(self.clone()))
    }
    fn n_params(&self) -> usize {
        self.0.a.len() + 2
    }
    fn params(&self) -> DVector<f64> {
        let a = self.0.a.len();
        let mut p = DVector::zeros(a + 2);
        p.rows_mut(0, a).copy_from(&self.0.a);
        p[a] = self.0.b;
        p[a + 1] = self.0.w;
        p
    }
    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        let a = self.0.a.len();
        if p.len() != a + 2 {
            return Err(CoreError::DimensionMismatch {
                what: "sin policy params",
                expected: a + 2,
                got: p.len(),
            });
        }
        self.0.a = p.rows(0, a).into_owned();
        self.0.b = p[a];
        self.0.w = p[a + 1];
        Ok(())
    }
    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let (mo, j) = self.0.moments_with_jacobians(m, s)?;
        let blk = &self.0;
        let a = blk.a.len();
        let np = a + 2;
        let (p, _) = blk.parts(m, s);
        let w = blk.w;
        let q = (s + s.transpose()) * &blk.a; // dv/da
        let mut pj = ParamJacobians {
            dmean_dp: DMatrix::zeros(1, np),
            dcov_dp: DMatrix::zeros(1, np),
            dio_dp: DMatrix::zeros(a, np),
        };
        for k in 0..a {
            pj.dmean_dp[(0, k)] = p.m_mu * m[k] + p.m_v * q[k];
            pj.dcov_dp[(0, k)] = w * w * (p.g_mu * m[k] + p.g_v * q[k]);
            let dh = p.h_mu * m[k] + p.h_v * q[k];
            for i in 0..a {
                pj.dio_dp[(i, k)] = w * blk.a[i] * dh + if i == k { w * p.h } else { 0.0 };
            }
        }
        pj.dmean_dp[(0, a)] = p.m_mu;
        pj.dcov_dp[(0, a)] = w * w * p.g_mu;
        pj.dmean_dp[(0, a + 1)] = p.e1 * p.sn;
        pj.dcov_dp[(0, a + 1)] = 2.0 * w * p.g;
        for i in 0..a {
            pj.dio_dp[(i, a)] = w * blk.a[i] * p.h_mu;
            pj.dio_dp[(i, a + 1)] = blk.a[i] * p.h;
        }
        Ok((mo, j, pj))
    }
}

/// Linear policy u = W z + b (MATH.md §4): mean Wm + b, covariance WsWᵀ,
/// C = Wᵀ; ψ = [vec W (column-major); b].
#[derive(Debug, Clone)]
pub struct LinPolicy {
    pub w: DMatrix<f64>,
    pub b: DVector<f64>,
}

impl GaussianBlock for LinPolicy {
    fn input_dim(&self) -> usize {
        self.w.ncols()
    }
    fn output_dim(&self) -> usize {
        self.w.nrows()
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        check_input(self.input_dim(), m, s)?;
        Ok(Moments {
            mean: &self.w * m + &self.b,
            cov: &self.w * s * self.w.transpose(),
            io: self.w.transpose(),
        })
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let mo = self.moments(m, s)?;
        let (u, a) = self.w.shape();
        let mut j = InputJacobians::zeros(a, u);
        j.dmean_dm.copy_from(&self.w);
        j.dcov_ds.copy_from(&self.w.kronecker(&self.w));
        Ok((mo, j))
    }
}

impl ParametricBlock for LinPolicy {
    fn n_params(&self) -> usize {
        self.w.len() + self.b.len()
    }
    fn params(&self) -> DVector<f64> {
        let mut p = DVector::zeros(self.n_params());
        p.rows_mut(0, self.w.len())
            .copy_from_slice(self.w.as_slice());
        p.rows_mut(self.w.len(), self.b.len()).copy_from(&self.b);
        p
    }
    fn set_params(&mut self, p: &DVector<f64>) -> Result<(), CoreError> {
        let nw = self.w.len();
        if p.len() != self.n_params() {
            return Err(CoreError::DimensionMismatch {
                what: "linear policy params",
                expected: self.n_params(),
                got: p.len(),
            });
        }
        self.w.as_mut_slice().copy_from_slice(&p.as_slice()[..nw]);
        self.b.copy_from(&p.rows(nw, self.b.len()));
        Ok(())
    }
    fn moments_with_param_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians, ParamJacobians), CoreError> {
        let (mo, j) = self.moments_with_jacobians(m, s)?;
        let (u, a) = self.w.shape();
        let np = self.n_params();
        let mut pj = ParamJacobians {
            dmean_dp: DMatrix::zeros(u, np),
            dcov_dp: DMatrix::zeros(u * u, np),
            dio_dp: DMatrix::zeros(a * u, np),
        };
        let sw = s * self.w.transpose(); // a × u
        for jj in 0..a {
            for i in 0..u {
                let col = i + u * jj;
                pj.dmean_dp[(i, col)] = m[jj];
                // d(W s Wᵀ) = E_ij s Wᵀ + W s E_ji
                for r in 0..u {
                    pj.dcov_dp[(i + u * r, col)] += sw[(jj, r)];
                    pj.dcov_dp[(r + u * i, col)] += sw[(jj, r)];
                }
                // C = Wᵀ: entry (jj, i) of an a × u matrix.
                pj.dio_dp[(jj + a * i, col)] = 1.0;
            }
        }
        for i in 0..u {
            pj.dmean_dp[(i, u * a + i)] = 1.0;
        }
        Ok((mo, j, pj))
    }
}

/// Test dynamics x_{t+1} = G z + e f(z), z = [x; u], f a [`SinBlock`]:
/// mean G m + e M_f, covariance G s Gᵀ + G s C_f eᵀ + e C_fᵀ s Gᵀ + S_f e eᵀ,
/// C = Gᵀ + C_f eᵀ. With e = 0 it is linear-Gaussian (moments exact).
#[derive(Debug, Clone)]
pub struct TestDynamics {
    pub d: usize,
    pub u: usize,
    pub g: DMatrix<f64>,
    pub e: DVector<f64>,
    pub f: SinBlock,
}

impl TestDynamics {
    fn chain(&self, m: &Dv, s: &Dv) -> Result<(Dv, Dv, Dv), CoreError> {
        let n = m.n();
        let (mf, sf, cf) = through(&self.f, m, s, true)?;
        let g = Dv::constant(self.g.clone(), n);
        let gt = Dv::constant(self.g.transpose(), n);
        let e = Dv::constant(DMatrix::from_column_slice(self.d, 1, self.e.as_slice()), n);
        let et = e.transpose();
        let mean = g.mul(m).add(&e.mul(&mf));
        let cross = g.mul(&s.mul(&cf)).mul(&et);
        let cov = g
            .mul(s)
            .mul(&gt)
            .add(&cross)
            .add(&cross.transpose())
            .add(&e.mul(&sf).mul(&et));
        let io = gt.add(&cf.mul(&et));
        Ok((mean, cov, io))
    }
}

impl GaussianBlock for TestDynamics {
    fn input_dim(&self) -> usize {
        self.d + self.u
    }
    fn output_dim(&self) -> usize {
        self.d
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        check_input(self.input_dim(), m, s)?;
        let (a, b, c) = self.chain(
            &Dv::column(m, DMatrix::zeros(m.len(), 0)),
            &Dv::constant(s.clone(), 0),
        )?;
        Ok(Moments {
            mean: a.vector(),
            cov: b.v,
            io: c.v,
        })
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let a = self.input_dim();
        check_input(a, m, s)?;
        let (dm, ds) = Dv::seed_input(m, s, a + a * a);
        let (mean, cov, io) = self.chain(&dm, &ds)?;
        let j = super::input_jacobians(&mean, &cov, &io, a);
        Ok((super::to_moments(mean, cov, io), j))
    }
}

impl Dynamics for TestDynamics {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn action_dim(&self) -> usize {
        self.u
    }
}

// Fixtures shared by the propagation, optimiser and loop tests.

pub(crate) fn sin(a: &[f64], b: f64, w: f64, c0: f64) -> SinBlock {
    SinBlock {
        a: DVector::from_column_slice(a),
        b,
        w,
        c0,
    }
}

/// Pendulum-like test dynamics over x = [θ̇, θ], u: nonlinear through sin.
pub(crate) fn test_dynamics() -> TestDynamics {
    TestDynamics {
        d: 2,
        u: 1,
        g: DMatrix::from_row_slice(2, 3, &[0.98, 0.0, 0.1, 0.1, 1.0, 0.0]),
        e: DVector::from_column_slice(&[-0.3, 0.02]),
        f: sin(&[0.1, 1.0, 0.2], 0.0, 1.0, 0.0),
    }
}

/// Policy input [θ̇, sin θ] → sine policy → sine saturation to ±2.
pub(crate) fn test_controller(params: Option<&DVector<f64>>) -> Controller {
    let mut policy = SinPolicy(sin(&[0.8, -0.5], 0.3, 1.5, 0.0));
    if let Some(p) = params {
        policy.set_params(p).unwrap();
    }
    Controller::new(
        2,
        vec![Source::State(0), Source::Sin(1)],
        Box::new(policy),
        Some(Box::new(sin(&[1.0], 0.0, 2.0, 0.0))),
    )
    .unwrap()
}

/// The linear-Gaussian loop of the exactness tests: [`test_dynamics`] with
/// its nonlinear term off (x' = G_x x + G_u u) and u = W x + b on both
/// states, W = [−0.4, −0.9], b = 0.2. Returns (dynamics, controller, W, b).
pub(crate) fn linear_feedback() -> (TestDynamics, Controller, DMatrix<f64>, DVector<f64>) {
    let mut dynamics = test_dynamics();
    dynamics.e.fill(0.0);
    let w = DMatrix::from_row_slice(1, 2, &[-0.4, -0.9]);
    let b = DVector::from_column_slice(&[0.2]);
    let policy = LinPolicy {
        w: w.clone(),
        b: b.clone(),
    };
    let ctrl = Controller::new(
        2,
        vec![Source::State(0), Source::State(1)],
        Box::new(policy),
        None,
    )
    .unwrap();
    (dynamics, ctrl, w, b)
}

/// The pendulum cost (1 + cos θ)/2 on x = [θ̇, θ].
pub(crate) fn test_cost() -> SinBlock {
    sin(&[0.0, 1.0], std::f64::consts::FRAC_PI_2, 0.5, 0.5)
}

pub(crate) fn test_x0() -> Gaussian {
    Gaussian {
        mean: DVector::from_column_slice(&[0.1, 0.2]),
        cov: DMatrix::from_row_slice(2, 2, &[0.02, 0.004, 0.004, 0.01]),
    }
}

/// A standard GP dynamics model for tests (until the model crate's own
/// lands): z = [x; u] → features g = [z_keep; sin/cos of z's angles] →
/// Δ = GP(g) (moment matched, with model variance) → x_{t+1} = x + Δ, with
/// cov(x, Δ) = (s C_g C_gp)_{x·} and C = [I; 0] + C_g C_gp (MATH.md §3c, e).
pub struct GpDeltaDynamics {
    pub d: usize,
    pub u: usize,
    pub features: WithPassthrough,
    pub gp: crate::core::moments::gp::GpMoments,
}

impl GpDeltaDynamics {
    fn chain(&self, m: &Dv, s: &Dv) -> Result<(Dv, Dv, Dv), CoreError> {
        let n = m.n();
        let d = self.d;
        let a = d + self.u;
        let (mg, mut sg, cg) = through(&self.features, m, s, true)?;
        sg.symmetrise();
        let (md, mut sd, cd) = through(&self.gp, &mg, &sg, true)?;
        sd.symmetrise();
        let c = cg.mul(&cd);
        let xs: Vec<usize> = (0..d).collect();
        let cov_xd = s.mul(&c).select(&xs, &xs);
        let mean = m.select(&xs, &[0]).add(&md);
        let cov = s
            .select(&xs, &xs)
            .add(&sd)
            .add(&cov_xd)
            .add(&cov_xd.transpose());
        let mut ex = DMatrix::zeros(a, d);
        for i in 0..d {
            ex[(i, i)] = 1.0;
        }
        let io = Dv::constant(ex, n).add(&c);
        Ok((mean, cov, io))
    }
}

impl GaussianBlock for GpDeltaDynamics {
    fn input_dim(&self) -> usize {
        self.d + self.u
    }
    fn output_dim(&self) -> usize {
        self.d
    }
    fn moments(&self, m: &DVector<f64>, s: &DMatrix<f64>) -> Result<Moments, CoreError> {
        check_input(self.input_dim(), m, s)?;
        let (a, b, c) = self.chain(
            &Dv::column(m, DMatrix::zeros(m.len(), 0)),
            &Dv::constant(s.clone(), 0),
        )?;
        Ok(super::to_moments(a, b, c))
    }
    fn moments_with_jacobians(
        &self,
        m: &DVector<f64>,
        s: &DMatrix<f64>,
    ) -> Result<(Moments, InputJacobians), CoreError> {
        let a = self.input_dim();
        check_input(a, m, s)?;
        let (dm, ds) = Dv::seed_input(m, s, a + a * a);
        let (mean, cov, io) = self.chain(&dm, &ds)?;
        let j = super::input_jacobians(&mean, &cov, &io, a);
        Ok((super::to_moments(mean, cov, io), j))
    }
}

impl Dynamics for GpDeltaDynamics {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn action_dim(&self) -> usize {
        self.u
    }
}

/// Pendulum-like GP dynamics over x = [θ̇, θ], u, trained (at fixed
/// hyperparameters) on `n` seeded transitions of
/// Δθ̇ = 0.1 (u − 4.9 sin θ − 0.1 θ̇), Δθ = 0.1 θ̇ + 0.005 (u − 4.9 sin θ);
/// GP inputs [θ̇, u, sin θ, cos θ].
pub(crate) fn gp_pendulum_dynamics(n: usize, seed: u64) -> GpDeltaDynamics {
    use crate::core::gp::{PredictiveGp, SeArdHyper};
    use crate::core::moments::gp::{GpMoments, OutputVariance};
    use crate::core::moments::testing::{random_vector, rng};
    use crate::core::moments::trig::TrigFeatures;
    let mut r = rng(seed);
    let mut inputs = DMatrix::zeros(n, 4);
    let mut targets = DMatrix::zeros(n, 2);
    for i in 0..n {
        let z = random_vector(&mut r, 3, 1.0);
        let (w, th, u) = (2.0 * z[0], 1.5 * z[1], 2.0 * z[2].tanh());
        let acc = u - 4.9 * th.sin() - 0.1 * w;
        inputs
            .row_mut(i)
            .copy_from_slice(&[w, u, th.sin(), th.cos()]);
        targets[(i, 0)] = 0.1 * acc;
        targets[(i, 1)] = 0.1 * w + 0.005 * acc;
    }
    let hyper = |l: [f64; 4], sf: f64| SeArdHyper {
        log_lengthscales: DVector::from_column_slice(&l.map(f64::ln)),
        log_signal_std: sf.ln(),
        log_noise_std: (0.01f64).ln(),
    };
    let hypers = [
        hyper([3.0, 4.0, 1.5, 2.0], 0.5),
        hyper([2.0, 6.0, 2.0, 2.5], 0.3),
    ];
    let (gp, _) = PredictiveGp::from_hyperparameters(&inputs, &targets, &hypers).unwrap();
    let trig = TrigFeatures::new(3, &[1]).unwrap();
    GpDeltaDynamics {
        d: 2,
        u: 1,
        features: WithPassthrough::new(vec![0, 2], Box::new(trig)).unwrap(),
        gp: GpMoments::new(gp, OutputVariance::WithModelVariance).unwrap(),
    }
}

/// Policy input [θ̇, sin θ, cos θ] (the library's angle features) → sine
/// policy → the library's sine saturation to ±2.
pub(crate) fn trig_controller(params: Option<&DVector<f64>>) -> Controller {
    use crate::core::moments::saturate::SineSaturation;
    let mut policy = SinPolicy(sin(&[0.5, -0.8, 0.4], 0.3, 1.2, 0.0));
    if let Some(p) = params {
        policy.set_params(p).unwrap();
    }
    Controller::with_angle_features(
        2,
        &[1],
        Box::new(policy),
        Some(Box::new(SineSaturation::new(&[2.0]).unwrap())),
    )
    .unwrap()
}
