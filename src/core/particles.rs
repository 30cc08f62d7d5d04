//! Policy evaluation by particles through the GP model, with fixed random
//! numbers (issue 18: a policy evaluation that sees the tail).
//!
//! Moment matching (MATH.md §2–3) carries one Gaussian over the whole
//! horizon. On the unicycle it stays narrow while a few per cent of the
//! trajectories leave the data each step and fall (docs/results.md, "Why
//! the model is confident about a falling unicycle"): a policy that the
//! model's own generative process lets fall 80 % of the time costs 6 of 67.
//! Here the same model is sampled instead, PEGASUS-style (Ng & Jordan,
//! 2000): P particles, each with its own pre-drawn standard normals, so
//! J_P(ψ) is a deterministic, differentiable function of ψ that L-BFGS can
//! minimise; its gradient is exact for J_P (reparameterisation, pushed
//! forward with the particles).
//!
//! One step of particle p (x: D, u: U, z: A, δ: E; the model's structure,
//! [`crate::core::relations::Structure`]):
//!
//! - the policy sees y = x + σ_y ∘ ε_y (σ_y² = half each state's learned
//!   noise of the difference targets, the measurement noise the plant's
//!   policy sees; zero with `observation_noise: false`), u = π(y; ψ);
//! - z = the GP input of (x, u) (states, sin/cos of angles, actions);
//! - each GP output e: δ_e = m_e(z) + √v_e(z) ε_e, with the posterior mean
//!   m_e(z) = k(z)ᵀβ_e and variance v_e(z) = α_e² − k(z)ᵀ K̃_e⁻¹ k(z)
//!   ([`crate::core::gp::PredictiveOutput`]: full or FITC alike);
//! - x' = N_1 [x; u] + N_2 δ + σ_κ ∘ ε_κ (the reconstruction's linear map,
//!   [`crate::core::relations::reconstruct::Reconstruction`]; for the
//!   standard model x' = x + δ);
//! - the cost c(x') at the point (the learning cost block at a zero
//!   covariance), J_P = (1/P) Σ_p Σ_{t=1..H} c(x_t^p).
//!
//! Derivatives: with k_i = α² exp(−½ Σ_a λ_a (z_a − x_ia)²), λ = Λ⁻¹,
//! ∂m/∂z = −λ ∘ (z Σ_i w_i − Xᵀw), w = β ∘ k, and
//! ∂v/∂z = 2 λ ∘ (z Σ_i w'_i − Xᵀw'), w' = (K̃⁻¹k) ∘ k; so
//! ∂δ_e/∂z = ∂m_e/∂z + ε_e/(2√v_e) ∂v_e/∂z. The sensitivities
//! S = ∂x/∂ψ (D × P_ψ) go forward with each particle (cheap for the
//! policies here: D·D·P_ψ per step against the GP's E·N²).
//!
//! Checked against central finite differences of J_P (same random
//! numbers), against the deterministic GP-mean rollout when every variance
//! is zero, and against moment matching's J in the many-particle limit on
//! a problem where the Gaussian approximation holds (`particles_tests`).

use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::CoreError;
use super::augmented::Source;
use super::dynamics::DynamicsModel;
use super::linalg;
use super::moments::{Gaussian, GaussianBlock, ParametricBlock};
use super::propagate::Controller;

/// How many particles and which random numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParticleOptions {
    /// P ≥ 1.
    pub particles: usize,
    /// Seeds every random number (x_0, the observations, the GP draws,
    /// κ): the same seed gives the same J_P(ψ) for every ψ.
    pub seed: u64,
    /// Whether the policy sees the state through the learned measurement
    /// noise (the plant's policy does).
    pub observation_noise: bool,
}

impl Default for ParticleOptions {
    fn default() -> Self {
        Self {
            particles: 100,
            seed: 1,
            observation_noise: true,
        }
    }
}

/// How the learning loop scores a policy while it optimises it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum PolicyEvaluation {
    /// PILCO: J by moment matching (MATH.md §3), its adjoint gradient.
    MomentMatching {
        /// Whether the predicted policy sees y = x + ε, ε with half each
        /// state's learned measurement-noise variance
        /// ([`crate::core::propagate::Propagator::with_policy_input_noise`],
        /// the older PILCO `propagate.m`), as the plant's policy sees its
        /// sensor; `false` (PILCO's current master, the default): the
        /// predicted policy sees x. Absent in older spec files: `false`.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        policy_input_noise: bool,
    },
    /// J_P by particles through the model ([`ParticleEvaluator`]); the
    /// loop draws new random numbers every iteration
    /// ([`Self::for_iteration`]).
    Particles(ParticleOptions),
}

impl Default for PolicyEvaluation {
    /// PILCO's: moment matching, the policy seeing x.
    fn default() -> Self {
        Self::MOMENT_MATCHING
    }
}

impl PolicyEvaluation {
    /// PILCO's (the default): moment matching, the policy seeing x.
    pub const MOMENT_MATCHING: Self = Self::MomentMatching {
        policy_input_noise: false,
    };

    /// The evaluation iteration `it` of a learning loop uses: particles get
    /// a seed of their own per iteration (reproducible, so a resumed run
    /// repeats it), so no iteration's policy is fitted to the same draws.
    pub fn for_iteration(self, it: usize) -> Self {
        match self {
            Self::MomentMatching { .. } => self,
            Self::Particles(o) => Self::Particles(ParticleOptions {
                seed: o.seed.wrapping_mul(1_000_003).wrapping_add(it as u64),
                ..o
            }),
        }
    }

    /// The same evaluation with its particles' random numbers seeded by
    /// `seed` (a study's runs each seed their own from the run's seed);
    /// moment matching has none.
    pub fn with_seed(self, seed: u64) -> Self {
        match self {
            Self::MomentMatching { .. } => self,
            Self::Particles(o) => Self::Particles(ParticleOptions { seed, ..o }),
        }
    }

    /// PILCO's, the default ([`Self::MOMENT_MATCHING`]): what spec files
    /// leave out.
    pub fn is_default(&self) -> bool {
        *self == Self::MOMENT_MATCHING
    }

    /// Whether moment matching's policy sees the learned measurement noise.
    pub fn policy_input_noise(&self) -> bool {
        matches!(
            self,
            Self::MomentMatching {
                policy_input_noise: true
            }
        )
    }
}

/// J_P with its gradient, and how many particles fell by a caller's rule.
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleValue {
    pub value: f64,
    /// dJ_P/dψ (P_ψ); empty when only the value was asked for.
    pub gradient: DVector<f64>,
}

/// The sampled policy evaluation of one model from one x_0 (module doc).
pub struct ParticleEvaluator<'a> {
    model: &'a DynamicsModel,
    cost: &'a dyn GaussianBlock,
    horizon: usize,
    /// x_0 of each particle (P × D).
    starts: DMatrix<f64>,
    /// σ_y per state (D).
    obs_std: DVector<f64>,
    /// σ_κ per state (D; zero outside the reconstructed states).
    kappa_std: DVector<f64>,
    /// Per step: ε_y (P × D), ε_δ (P × E), ε_κ (P × D).
    eps_obs: Vec<DMatrix<f64>>,
    eps_gp: Vec<DMatrix<f64>>,
    eps_kappa: Vec<DMatrix<f64>>,
}

impl<'a> ParticleEvaluator<'a> {
    /// Draws every random number of the evaluation (`options.seed`).
    pub fn new(
        model: &'a DynamicsModel,
        cost: &'a dyn GaussianBlock,
        x0: &Gaussian,
        horizon: usize,
        options: &ParticleOptions,
    ) -> Result<Self, CoreError> {
        let st = model.structure();
        let d = st.state_dim;
        let e = st.n_modelled();
        let p = options.particles;
        if p == 0 {
            return Err(CoreError::InvalidSpec(
                "particles: at least one particle is needed".into(),
            ));
        }
        if x0.mean.len() != d || x0.cov.shape() != (d, d) {
            return Err(CoreError::DimensionMismatch {
                what: "particle evaluation: x0",
                expected: d,
                got: x0.mean.len(),
            });
        }
        if cost.input_dim() != d || cost.output_dim() != 1 {
            return Err(CoreError::DimensionMismatch {
                what: "particle evaluation: cost block (D -> 1)",
                expected: d,
                got: cost.input_dim(),
            });
        }
        let l0 = psd_factor(&x0.cov)?;
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        let normals = |rows: usize, cols: usize, rng: &mut ChaCha8Rng| {
            DMatrix::from_fn(rows, cols, |_, _| StandardNormal.sample(&mut *rng))
        };
        let z0: DMatrix<f64> = normals(p, d, &mut rng);
        let mut starts = DMatrix::zeros(p, d);
        for i in 0..p {
            let x = &x0.mean + &l0 * z0.row(i).transpose();
            starts.row_mut(i).copy_from(&x.transpose());
        }
        let mut eps_obs = Vec::with_capacity(horizon);
        let mut eps_gp = Vec::with_capacity(horizon);
        let mut eps_kappa = Vec::with_capacity(horizon);
        for _ in 0..horizon {
            eps_obs.push(normals(p, d, &mut rng));
            eps_gp.push(normals(p, e, &mut rng));
            eps_kappa.push(normals(p, d, &mut rng));
        }
        let obs_std = if options.observation_noise {
            model.measurement_noise_var().map(|v| (v / 2.0).sqrt())
        } else {
            DVector::zeros(d)
        };
        let mut kappa_std = DVector::zeros(d);
        for (j, &i) in st.reconstructed.iter().enumerate() {
            kappa_std[i] = model.kappa_var()[j].max(0.0).sqrt();
        }
        Ok(Self {
            model,
            cost,
            horizon,
            starts,
            obs_std,
            kappa_std,
            eps_obs,
            eps_gp,
            eps_kappa,
        })
    }

    /// P.
    pub fn particles(&self) -> usize {
        self.starts.nrows()
    }

    /// J_P(ψ) of the policy as it is.
    pub fn value(&self, policy: &Controller) -> Result<f64, CoreError> {
        Ok(self.run(policy, false, &mut |_, _| {})?.value)
    }

    /// J_P(ψ) and dJ_P/dψ.
    pub fn value_and_gradient(&self, policy: &Controller) -> Result<ParticleValue, CoreError> {
        self.run(policy, true, &mut |_, _| {})
    }

    /// J_P(ψ), calling `visit(t, states)` with every step's particle states
    /// (P × D, t = 1 … H): for counting falls or drawing paths.
    pub fn value_visiting(
        &self,
        policy: &Controller,
        visit: &mut dyn FnMut(usize, &DMatrix<f64>),
    ) -> Result<f64, CoreError> {
        Ok(self.run(policy, false, visit)?.value)
    }

    fn run(
        &self,
        policy: &Controller,
        want_gradient: bool,
        visit: &mut dyn FnMut(usize, &DMatrix<f64>),
    ) -> Result<ParticleValue, CoreError> {
        let model = self.model;
        let st = model.structure();
        let gp = model.gp();
        let rec = model.reconstruction();
        let (d, u_dim, e) = (st.state_dim, st.action_dim, st.n_modelled());
        let a_dim = st.gp_input_dim();
        let np = self.particles();
        let npar = if want_gradient { policy.n_params() } else { 0 };
        if policy.input_dim() != d || policy.output_dim() != u_dim {
            return Err(CoreError::DimensionMismatch {
                what: "particle evaluation: policy (D -> U)",
                expected: d,
                got: policy.input_dim(),
            });
        }
        let zero_d = DMatrix::zeros(d, d);
        let one = DMatrix::from_element(1, 1, 1.0);
        let zero_ds = DMatrix::zeros(d * d, npar);
        let n1x = rec.n_xu.columns(0, d).into_owned();
        let n1u = rec.n_xu.columns(d, u_dim).into_owned();
        let support = &gp.support;
        let n_sup = support.nrows();

        let mut x = self.starts.clone();
        let mut sens: Vec<DMatrix<f64>> = vec![DMatrix::zeros(d, npar); np];
        let mut u = DMatrix::zeros(np, u_dim);
        let mut du: Vec<DMatrix<f64>> = vec![DMatrix::zeros(u_dim, npar); np];
        let mut z = DMatrix::zeros(np, a_dim);
        let mut total = 0.0;
        let mut grad = DVector::zeros(npar);
        // Per output, per step: mean, sd and ∂δ/∂z of every particle.
        let mut delta = DMatrix::zeros(np, e);
        let mut ddelta: Vec<DMatrix<f64>> = vec![DMatrix::zeros(e, a_dim); np];
        let mut ks = DMatrix::zeros(np, n_sup);
        let mut kik = DMatrix::zeros(np, n_sup);
        let mut next = DMatrix::zeros(np, d);
        let (mut xw, mut xw2) = (vec![0.0; a_dim], vec![0.0; a_dim]);
        // The sensitivity chain's buffers (A × P_ψ, E × P_ψ, D × P_ψ).
        let mut dz = DMatrix::zeros(a_dim, npar);
        let mut dd = DMatrix::zeros(e, npar);
        let mut sens_next = DMatrix::zeros(d, npar);
        // Λ⁻¹ and α² of each output, once per evaluation.
        let kernels: Vec<(DVector<f64>, f64)> = gp
            .outputs
            .iter()
            .map(|o| (o.hyper.inv_lengthscales_sq(), o.hyper.signal_var()))
            .collect();
        for t in 0..self.horizon {
            // 1. Actions.
            for p in 0..np {
                let y = DVector::from_fn(d, |i, _| {
                    x[(p, i)] + self.obs_std[i] * self.eps_obs[t][(p, i)]
                });
                if want_gradient {
                    // du/dψ = ∂u/∂y S + ∂u/∂ψ as the policy's tangents
                    // along S's P_ψ columns (dy/dψ = S: the noise is
                    // fixed), parameter i moving in column i; the full
                    // (D + D² + P_ψ)-column Jacobians cost 5× more.
                    let (mo, tan) =
                        policy.moments_with_param_tangents(&y, &zero_d, &sens[p], &zero_ds, 0)?;
                    u.row_mut(p).copy_from(&mo.mean.transpose());
                    du[p].copy_from(&tan.dmean);
                } else {
                    let mo = policy.moments(&y, &zero_d)?;
                    u.row_mut(p).copy_from(&mo.mean.transpose());
                }
            }
            // 2. GP inputs.
            for p in 0..np {
                for (c, s) in st.gp_inputs.iter().enumerate() {
                    z[(p, c)] = match *s {
                        Source::State(i) => x[(p, i)],
                        Source::Sin(i) => x[(p, i)].sin(),
                        Source::Cos(i) => x[(p, i)].cos(),
                        Source::Action(j) => u[(p, j)],
                    };
                }
            }
            // 3. The GP at every particle, output by output.
            for (o, (out, (lam, a2))) in gp.outputs.iter().zip(&kernels).enumerate() {
                let a2 = *a2;
                for p in 0..np {
                    for i in 0..n_sup {
                        let mut q = 0.0;
                        for c in 0..a_dim {
                            let r = z[(p, c)] - support[(i, c)];
                            q += lam[c] * r * r;
                        }
                        ks[(p, i)] = a2 * (-0.5 * q).exp();
                    }
                }
                let mean = &ks * &out.beta;
                linalg::gemm(
                    &mut kik,
                    0.0,
                    1.0,
                    linalg::view(&ks),
                    linalg::view(&out.inv_k),
                );
                for p in 0..np {
                    let v = (a2 - ks.row(p).dot(&kik.row(p))).max(0.0);
                    let sd = v.sqrt();
                    let eps = self.eps_gp[t][(p, o)];
                    delta[(p, o)] = mean[p] + sd * eps;
                    if want_gradient {
                        // ∂m/∂z and ∂v/∂z (module doc).
                        let (mut sw, mut sw2) = (0.0, 0.0);
                        xw.fill(0.0);
                        xw2.fill(0.0);
                        for i in 0..n_sup {
                            let w = out.beta[i] * ks[(p, i)];
                            let w2 = kik[(p, i)] * ks[(p, i)];
                            sw += w;
                            sw2 += w2;
                            for c in 0..a_dim {
                                xw[c] += w * support[(i, c)];
                                xw2[c] += w2 * support[(i, c)];
                            }
                        }
                        let scale = if sd > 1e-150 { eps / (2.0 * sd) } else { 0.0 };
                        for c in 0..a_dim {
                            let gm = -lam[c] * (z[(p, c)] * sw - xw[c]);
                            let gv = 2.0 * lam[c] * (z[(p, c)] * sw2 - xw2[c]);
                            ddelta[p][(o, c)] = gm + scale * gv;
                        }
                    }
                }
            }
            // 4. Next states and their sensitivities.
            for p in 0..np {
                let xp = x.row(p).transpose();
                let up = u.row(p).transpose();
                let dp = delta.row(p).transpose();
                let mut xn = &n1x * &xp + &n1u * &up + &rec.n_ds * &dp;
                for i in 0..d {
                    xn[i] += self.kappa_std[i] * self.eps_kappa[t][(p, i)];
                }
                next.row_mut(p).copy_from(&xn.transpose());
                if want_gradient {
                    // dz/dψ = Jz_x S + Jz_u du (A × P_ψ).
                    for (c, s) in st.gp_inputs.iter().enumerate() {
                        match *s {
                            Source::State(i) => dz.row_mut(c).copy_from(&sens[p].row(i)),
                            Source::Sin(i) => {
                                dz.row_mut(c).copy_from(&sens[p].row(i));
                                dz.row_mut(c).scale_mut(x[(p, i)].cos());
                            }
                            Source::Cos(i) => {
                                dz.row_mut(c).copy_from(&sens[p].row(i));
                                dz.row_mut(c).scale_mut(-x[(p, i)].sin());
                            }
                            Source::Action(j) => dz.row_mut(c).copy_from(&du[p].row(j)),
                        }
                    }
                    // S ← N_x S + N_u du + N_Δ (∂Δ/∂z dz), in the buffers.
                    dd.gemm(1.0, &ddelta[p], &dz, 0.0);
                    sens_next.gemm(1.0, &n1x, &sens[p], 0.0);
                    sens_next.gemm(1.0, &n1u, &du[p], 1.0);
                    sens_next.gemm(1.0, &rec.n_ds, &dd, 1.0);
                    std::mem::swap(&mut sens[p], &mut sens_next);
                }
            }
            std::mem::swap(&mut x, &mut next);
            visit(t + 1, &x);
            // 5. The cost.
            for (p, sp) in sens.iter().enumerate() {
                let xp = x.row(p).transpose();
                if want_gradient {
                    // ∂c/∂x through the cost's pullback (its composites pull
                    // back through their parts; the full Jacobians of a
                    // chain cost 60× more here).
                    let (mo, pb) = self.cost.moments_with_pullback(&xp, &zero_d)?;
                    total += mo.mean[0];
                    let (dc_dx, _) = pb.apply(Some(&one), None, None);
                    grad += sp.tr_mul(&dc_dx);
                } else {
                    total += self.cost.moments(&xp, &zero_d)?.mean[0];
                }
            }
            if !total.is_finite() {
                return Err(CoreError::NonFinite {
                    what: "particle evaluation: cost",
                });
            }
        }
        let scale = 1.0 / np as f64;
        Ok(ParticleValue {
            value: total * scale,
            gradient: grad * scale,
        })
    }
}

/// A factor L with L Lᵀ = `cov` for a covariance that may be singular
/// (symmetric eigendecomposition, negative round-off clipped to zero).
fn psd_factor(cov: &DMatrix<f64>) -> Result<DMatrix<f64>, CoreError> {
    if cov.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "particle evaluation: x0 covariance",
        });
    }
    let sym = (cov + cov.transpose()) * 0.5;
    let eig = sym.symmetric_eigen();
    let mut l = eig.eigenvectors.clone();
    for (j, lam) in eig.eigenvalues.iter().enumerate() {
        let s = lam.max(0.0).sqrt();
        l.column_mut(j).scale_mut(s);
    }
    Ok(l)
}

#[cfg(test)]
pub(crate) mod tests;
