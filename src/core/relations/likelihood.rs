//! The joint marginal likelihood that trains one position–velocity pair
//! (MATH.md §7; the paper, eq. 9 and section IV-B).
//!
//! Write the pair's two observed targets as y_m (the modelled change: Δv for
//! integral, Δp for derivative reconstruction) and y_r (the reconstructed
//! target with the known part removed: Δp − Δt v_t, or Δv + 2 v_t), and c for
//! the coupling (Δt/2, or 2/Δt). With f ~ GP(0, k_θ) the modelled GP,
//!
//!     y_m = f + e_m,  y_r = c f + κ + e_r,
//!     [y_r; y_m] ~ N(0, [[c² K + (σ_r² + σ_κ²) I, c K], [c K, K + σ_m² I]]),
//!
//! which is eq. 9 for integral reconstruction (σ_r = σ_p, σ_m = σ_v) and its
//! role-swapped twin for derivative reconstruction (σ_r = σ_v, σ_m = σ_p).
//! σ_r and σ_κ enter this only as a sum, so an ordinary GP on the raw change
//! of the reconstructed state, y_aux (Δp, or Δv), with its own kernel and
//! noise σ_r, is fitted at the same time. The objective is
//!
//!     nlml_joint(θ_m, σ_m, σ_r, σ_κ) + nlml_aux(θ_aux, σ_r) + soft wall.
//!
//! Evaluation without the 2n × 2n matrix. With w = y_r − c y_m = κ + e_r − c e_m
//! (a unit-determinant change of variables), w ~ N(0, s_w I) with
//! s_w = σ_r² + σ_κ² + c² σ_m², and y_m | w ~ N(g w, K + τ² I) with
//! g = −c σ_m²/s_w, τ² = σ_m² (σ_r² + σ_κ²)/s_w. So
//!
//!     nlml_joint = [½ Σ w_i²/s_w + (n/2) log s_w + (n/2) log 2π]
//!                + nlml_GP(y_m + (c σ_m²/s_w) w; K + τ² I),
//!
//! one n × n Cholesky instead of a 2n × 2n one (8× less work). The tests
//! check it against the dense 2n × 2n form of eq. 9 and its gradient against
//! central differences.
//!
//! Parameters, in log space, as one flat vector θ of length 2A + 5:
//! `[log ℓ_m (A), log α_m, log σ_m, log σ_κ, log ℓ_aux (A), log α_aux, log σ_r]`.

use nalgebra::{DMatrix, DVector};

use crate::core::CoreError;
use crate::core::gp::SeArdHyper;
use crate::core::linalg::{Cholesky, factor_shifted_into};

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// Training data of one pair (n transitions, GP input dimension A).
#[derive(Debug, Clone, PartialEq)]
pub struct PairData {
    /// GP inputs z (n × A).
    pub z: DMatrix<f64>,
    /// y_m (n): Δv (integral) or Δp (derivative).
    pub y_modelled: DVector<f64>,
    /// y_r (n): Δp − Δt v_t (integral) or Δv + 2 v_t (derivative).
    pub y_reconstructed: DVector<f64>,
    /// y_aux (n): the raw change of the reconstructed state, Δp or Δv.
    pub y_aux: DVector<f64>,
    /// c: Δt/2 (integral) or 2/Δt (derivative).
    pub coupling: f64,
}

impl PairData {
    /// Integral reconstruction of p from v (eq. 8, left): y_m = Δv,
    /// y_r = Δp − Δt v_t, y_aux = Δp, c = Δt/2. Vectors have length n.
    pub fn integral(
        z: DMatrix<f64>,
        v_t: &DVector<f64>,
        dp: &DVector<f64>,
        dv: &DVector<f64>,
        dt: f64,
    ) -> Self {
        Self {
            z,
            y_modelled: dv.clone(),
            y_reconstructed: dp - v_t * dt,
            y_aux: dp.clone(),
            coupling: 0.5 * dt,
        }
    }

    /// Derivative reconstruction of v from p (eq. 8, right): y_m = Δp,
    /// y_r = Δv + 2 v_t, y_aux = Δv, c = 2/Δt.
    pub fn derivative(
        z: DMatrix<f64>,
        v_t: &DVector<f64>,
        dp: &DVector<f64>,
        dv: &DVector<f64>,
        dt: f64,
    ) -> Self {
        Self {
            z,
            y_modelled: dp.clone(),
            y_reconstructed: dv + v_t * 2.0,
            y_aux: dv.clone(),
            coupling: 2.0 / dt,
        }
    }

    /// Any pair relation (paper eq. 7; [`super::relation`]): `row` is M's
    /// row of the reconstructed state r (dim ξ = D + U + E) and its only
    /// non-zero coefficient on Δs is the partner's (modelled position
    /// `partner` among the E outputs), so Δr = row_xu·[x_t; u_t] + c Δm + κ
    /// with c = row[D + U + partner]: y_m = Δm, y_r = Δr − row_xu·[x_t; u_t],
    /// y_aux = Δr. This is [`Self::integral`] / [`Self::derivative`] for
    /// eq. 8's rows. `states` n × D, `actions` n × U, `deltas` n × D.
    #[allow(clippy::too_many_arguments)]
    pub fn from_row(
        z: DMatrix<f64>,
        states: &DMatrix<f64>,
        actions: &DMatrix<f64>,
        deltas: &DMatrix<f64>,
        row: &[f64],
        reconstructed: usize,
        partner_state: usize,
        partner: usize,
    ) -> Self {
        let (n, d) = states.shape();
        let u = actions.ncols();
        let known = DVector::from_fn(n, |t, _| {
            (0..d).map(|c| row[c] * states[(t, c)]).sum::<f64>()
                + (0..u).map(|c| row[d + c] * actions[(t, c)]).sum::<f64>()
        });
        let dr = deltas.column(reconstructed).into_owned();
        Self {
            z,
            y_modelled: deltas.column(partner_state).into_owned(),
            y_reconstructed: &dr - known,
            y_aux: dr,
            coupling: row[d + u + partner],
        }
    }

    pub fn len(&self) -> usize {
        self.z.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The joint hyperparameters of one pair, unpacked from θ.
#[derive(Debug, Clone, PartialEq)]
pub struct JointHyper {
    /// Modelled GP: length-scales, signal std α_m, noise σ_m.
    pub modelled: SeArdHyper,
    /// Auxiliary GP on the reconstructed state's raw change: its own
    /// length-scales and α_aux; its noise is σ_r.
    pub aux: SeArdHyper,
    /// log σ_κ.
    pub log_kappa_std: f64,
}

impl JointHyper {
    /// σ_r: the reconstructed state's observation noise (σ_p for integral,
    /// σ_v for derivative reconstruction).
    pub fn reconstructed_noise_std(&self) -> f64 {
        self.aux.log_noise_std.exp()
    }

    /// σ_m: the modelled state's observation noise.
    pub fn modelled_noise_std(&self) -> f64 {
        self.modelled.log_noise_std.exp()
    }

    /// σ_κ.
    pub fn kappa_std(&self) -> f64 {
        self.log_kappa_std.exp()
    }

    /// Unpacks θ (2A + 5, layout in the module doc).
    pub fn from_slice(theta: &[f64]) -> Result<Self, CoreError> {
        if theta.len() < 7 || !(theta.len() - 5).is_multiple_of(2) {
            return Err(CoreError::DimensionMismatch {
                what: "joint hyperparameter vector (2A + 5)",
                expected: 7,
                got: theta.len(),
            });
        }
        let a = (theta.len() - 5) / 2;
        Ok(Self {
            modelled: SeArdHyper::from_slice(&theta[..a + 2]),
            log_kappa_std: theta[a + 2],
            aux: SeArdHyper::from_slice(&theta[a + 3..]),
        })
    }

    /// Packs into θ (2A + 5).
    pub fn to_vec(&self) -> DVector<f64> {
        let a = self.modelled.input_dim();
        let mut v = DVector::zeros(2 * a + 5);
        v.rows_mut(0, a + 2).copy_from(&self.modelled.to_vec());
        v[a + 2] = self.log_kappa_std;
        v.rows_mut(a + 3, a + 2).copy_from(&self.aux.to_vec());
        v
    }
}

/// The two halves of the objective at one θ (without the soft wall).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointNlml {
    /// −log p([y_r; y_m] | Z, θ_m, σ_m, σ_r, σ_κ), eq. 9.
    pub joint: f64,
    /// −log p(y_aux | Z, θ_aux, σ_r).
    pub aux: f64,
}

impl JointNlml {
    pub fn total(&self) -> f64 {
        self.joint + self.aux
    }
}

/// The training objective of one pair: value and analytic gradient in θ.
#[derive(Debug, Clone)]
pub struct JointObjective {
    data: PairData,
    /// log of each input's spread (A): the length-scale wall centres.
    log_input_std: DVector<f64>,
    /// log std(y_aux): the σ_κ wall centre.
    log_aux_std: f64,
    log_modelled_std: f64,
    log_reconstructed_std: f64,
    /// σ_κ² held fixed (the user's value): θ's log σ_κ entry is then
    /// ignored, its gradient is zero and it has no wall.
    fixed_kappa_var: Option<f64>,
}

fn log_std(x: impl Iterator<Item = f64> + Clone) -> f64 {
    let n = x.clone().count().max(1) as f64;
    let mean = x.clone().sum::<f64>() / n;
    let var = x.map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    // Constant columns would put the wall at −∞: floor the spread.
    0.5 * var.max(1e-12).ln()
}

impl JointObjective {
    /// Checks shapes and finiteness (n ≥ 2).
    pub fn new(data: PairData) -> Result<Self, CoreError> {
        let n = data.len();
        if n < 2 {
            return Err(CoreError::NotEnoughData {
                reason: format!("a pair needs at least 2 transitions, got {n}"),
            });
        }
        for (what, len) in [
            ("y_modelled", data.y_modelled.len()),
            ("y_reconstructed", data.y_reconstructed.len()),
            ("y_aux", data.y_aux.len()),
        ] {
            if len != n {
                return Err(CoreError::DimensionMismatch {
                    what,
                    expected: n,
                    got: len,
                });
            }
        }
        if data
            .z
            .iter()
            .chain(data.y_modelled.iter())
            .chain(data.y_reconstructed.iter())
            .chain(data.y_aux.iter())
            .chain(std::iter::once(&data.coupling))
            .any(|v| !v.is_finite())
        {
            return Err(CoreError::NonFinite {
                what: "pair training data",
            });
        }
        let log_input_std = DVector::from_fn(data.z.ncols(), |d, _| {
            log_std(data.z.column(d).iter().copied())
        });
        let log_aux_std = log_std(data.y_aux.iter().copied());
        let log_modelled_std = log_std(data.y_modelled.iter().copied());
        let w = &data.y_reconstructed - &data.y_modelled * data.coupling;
        let log_reconstructed_std = log_std(w.iter().copied());
        Ok(Self {
            data,
            log_input_std,
            log_aux_std,
            log_modelled_std,
            log_reconstructed_std,
            fixed_kappa_var: None,
        })
    }

    /// Holds σ_κ² at `var` (finite, ≥ 0) instead of learning it.
    pub fn with_fixed_kappa(mut self, var: f64) -> Result<Self, CoreError> {
        if !(var.is_finite() && var >= 0.0) {
            return Err(CoreError::InvalidSpec(format!(
                "fixed kappa variance must be finite and non-negative, got {var}"
            )));
        }
        self.fixed_kappa_var = Some(var);
        Ok(self)
    }

    /// The fixed σ_κ², if any.
    pub fn fixed_kappa_var(&self) -> Option<f64> {
        self.fixed_kappa_var
    }

    pub fn data(&self) -> &PairData {
        &self.data
    }

    /// A = dim z.
    pub fn input_dim(&self) -> usize {
        self.data.z.ncols()
    }

    /// 2A + 5.
    pub fn n_params(&self) -> usize {
        2 * self.input_dim() + 5
    }

    /// The starting point (MATH.md §1 practice): ℓ_d = std_d, α = std(y),
    /// σ = α/10 for both GPs; σ_κ = std(y_r − c y_m)/2, the relation's
    /// residual spread.
    pub fn initial(&self) -> DVector<f64> {
        let a = self.input_dim();
        let mut th = DVector::zeros(2 * a + 5);
        th.rows_mut(0, a).copy_from(&self.log_input_std);
        th[a] = self.log_modelled_std;
        th[a + 1] = self.log_modelled_std - 10f64.ln();
        th[a + 2] = self.log_reconstructed_std - 2f64.ln();
        th.rows_mut(a + 3, a).copy_from(&self.log_input_std);
        th[2 * a + 3] = self.log_aux_std;
        th[2 * a + 4] = self.log_aux_std - 10f64.ln();
        th
    }

    /// The two negative log marginal likelihoods and their gradient in θ
    /// (2A + 5), without the soft wall.
    pub fn nlml_with_gradient(
        &self,
        theta: &[f64],
    ) -> Result<(JointNlml, DVector<f64>), CoreError> {
        let a = self.input_dim();
        if theta.len() != 2 * a + 5 {
            return Err(CoreError::DimensionMismatch {
                what: "joint hyperparameter vector (2A + 5)",
                expected: 2 * a + 5,
                got: theta.len(),
            });
        }
        if theta.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "joint hyperparameters",
            });
        }
        let h = JointHyper::from_slice(theta)?;
        let n = self.data.len() as f64;
        let c = self.data.coupling;
        let sm2 = h.modelled.noise_var();
        let sr2 = h.aux.noise_var();
        let sk2 = self
            .fixed_kappa_var
            .unwrap_or_else(|| (2.0 * h.log_kappa_std).exp());
        let (am, b) = (sm2, sr2 + sk2);
        let sw = b + c * c * am;
        let tau2 = am * b / sw;
        let g = c * am / sw;

        // Marginal of w = y_r − c y_m.
        let w = &self.data.y_reconstructed - &self.data.y_modelled * c;
        let ww = w.norm_squared();
        let fw = 0.5 * ww / sw + 0.5 * n * sw.ln() + 0.5 * n * LN_2PI;
        let dfw_dsw = -0.5 * ww / (sw * sw) + 0.5 * n / sw;

        // Conditional of y_m given w.
        let y_tilde = &self.data.y_modelled + &w * g;
        let cond = gp_nlml(
            &self.data.z,
            h.modelled.log_lengthscales.as_slice(),
            h.modelled.log_signal_std,
            tau2,
            &y_tilde,
        )?;
        let beta_w = cond.beta.dot(&w);

        let mut grad = DVector::zeros(2 * a + 5);
        grad.rows_mut(0, a).copy_from(&cond.d_log_ell);
        grad[a] = cond.d_log_alpha;
        // d(·)/dφ for φ moving (σ_m², σ_r² + σ_κ²) by (da, db).
        let noise_grad = |da: f64, db: f64| {
            let dsw = db + c * c * da;
            let dtau2 = ((da * b + am * db) * sw - am * b * dsw) / (sw * sw);
            let dg = c * (da * sw - am * dsw) / (sw * sw);
            dfw_dsw * dsw + cond.d_noise_var * dtau2 + beta_w * dg
        };
        grad[a + 1] = noise_grad(2.0 * sm2, 0.0);
        grad[a + 2] = if self.fixed_kappa_var.is_some() {
            0.0
        } else {
            noise_grad(0.0, 2.0 * sk2)
        };
        let d_log_sr_joint = noise_grad(0.0, 2.0 * sr2);

        // The auxiliary ordinary GP on y_aux with noise σ_r.
        let aux = gp_nlml(
            &self.data.z,
            h.aux.log_lengthscales.as_slice(),
            h.aux.log_signal_std,
            sr2,
            &self.data.y_aux,
        )?;
        grad.rows_mut(a + 3, a).copy_from(&aux.d_log_ell);
        grad[2 * a + 3] = aux.d_log_alpha;
        grad[2 * a + 4] = d_log_sr_joint + aux.d_noise_var * 2.0 * sr2;

        Ok((
            JointNlml {
                joint: fw + cond.value,
                aux: aux.value,
            },
            grad,
        ))
    }

    /// The soft wall (MATH.md §1, PILCO practice) and its gradient:
    /// Σ_d ((log ℓ_d − log std_d)/log 100)^30 + ((log α − log σ)/log 1000)^30
    /// for both GPs, plus ((log σ_κ − log std(y_aux))/log 10⁶)^30, which keeps
    /// σ_κ within 10⁶ of the reconstructed change's spread either way (σ_κ
    /// is not bounded below by the data when the relation is exact).
    pub fn wall_with_gradient(&self, theta: &[f64]) -> (f64, DVector<f64>) {
        let a = self.input_dim();
        let mut g = DVector::zeros(theta.len());
        let mut v = 0.0;
        let mut term = |x: f64, scale: f64| -> (f64, f64) {
            let r = x / scale;
            let r29 = r.powi(29);
            v += r29 * r;
            (r29 * r, 30.0 * r29 / scale)
        };
        let ln100 = 100f64.ln();
        let ln1000 = 1000f64.ln();
        for (off, noise) in [(0usize, a + 1), (a + 3, 2 * a + 4)] {
            for d in 0..a {
                let (_, dg) = term(theta[off + d] - self.log_input_std[d], ln100);
                g[off + d] += dg;
            }
            let (_, dg) = term(theta[off + a] - theta[noise], ln1000);
            g[off + a] += dg;
            g[noise] -= dg;
        }
        if self.fixed_kappa_var.is_none() {
            let (_, dg) = term(theta[a + 2] - self.log_aux_std, 1e6f64.ln());
            g[a + 2] += dg;
        }
        (v, g)
    }

    /// The minimised objective: nlml_joint + nlml_aux + wall, with gradient.
    pub fn objective(&self, theta: &[f64]) -> Result<(f64, DVector<f64>), CoreError> {
        let (nl, g) = self.nlml_with_gradient(theta)?;
        let (w, gw) = self.wall_with_gradient(theta);
        let v = nl.total() + w;
        if !v.is_finite() || g.iter().any(|x| !x.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "joint objective",
            });
        }
        Ok((v, g + gw))
    }
}

/// nlml of y under N(0, K + τ² I) and its partial derivatives.
pub(crate) struct GpNlml {
    pub value: f64,
    /// ∂/∂log ℓ_d (A).
    pub d_log_ell: DVector<f64>,
    /// ∂/∂log α.
    pub d_log_alpha: f64,
    /// ∂/∂τ².
    pub d_noise_var: f64,
    /// β = (K + τ² I)⁻¹ y = ∂nlml/∂y.
    pub beta: DVector<f64>,
}

/// SE-ARD kernel matrix (MATH.md §1) of the rows of z (n × A).
pub(crate) fn se_ard_matrix(z: &DMatrix<f64>, log_ell: &[f64], log_alpha: f64) -> DMatrix<f64> {
    let n = z.nrows();
    let inv_l2: Vec<f64> = log_ell.iter().map(|l| (-2.0 * l).exp()).collect();
    let a2 = (2.0 * log_alpha).exp();
    let mut k = DMatrix::zeros(n, n);
    for j in 0..n {
        k[(j, j)] = a2;
        for i in (j + 1)..n {
            let mut q = 0.0;
            for (d, il) in inv_l2.iter().enumerate() {
                let diff = z[(i, d)] - z[(j, d)];
                q += diff * diff * il;
            }
            let v = a2 * (-0.5 * q).exp();
            k[(i, j)] = v;
            k[(j, i)] = v;
        }
    }
    k
}

/// MATH.md §1: nlml = ½ yᵀβ + Σ log L_ii + (n/2) log 2π, and
/// ∂/∂θ_j = ½ tr((K_y⁻¹ − ββᵀ) ∂K_y/∂θ_j).
pub(crate) fn gp_nlml(
    z: &DMatrix<f64>,
    log_ell: &[f64],
    log_alpha: f64,
    noise_var: f64,
    y: &DVector<f64>,
) -> Result<GpNlml, CoreError> {
    let n = z.nrows();
    let a = z.ncols();
    let k = se_ard_matrix(z, log_ell, log_alpha);
    let mut l = DMatrix::zeros(n, n);
    // Jitter only when the factorisation fails (linalg's escalation); it
    // then acts as extra noise, which the optimiser sees as a small kink.
    let jitter = factor_shifted_into(&k, noise_var, &mut l, "pair kernel matrix K + tau^2 I")?;
    let chol = Cholesky::from_factor(l, jitter);
    let beta = chol.solve_vec(y);
    let value = 0.5 * y.dot(&beta) + 0.5 * chol.log_det() + 0.5 * n as f64 * LN_2PI;
    let mut wmat = chol.inverse();
    wmat.ger(-1.0, &beta, &beta, 1.0);
    let d_noise_var = 0.5 * wmat.trace();
    let inv_l2: Vec<f64> = log_ell.iter().map(|l| (-2.0 * l).exp()).collect();
    let mut d_log_ell = DVector::zeros(a);
    let mut d_log_alpha = 0.0;
    for j in 0..n {
        d_log_alpha += wmat[(j, j)] * k[(j, j)];
        for i in (j + 1)..n {
            let wk = wmat[(i, j)] * k[(i, j)];
            // Both (i, j) and (j, i): the ½ cancels against the pair.
            d_log_alpha += 2.0 * wk;
            for d in 0..a {
                let diff = z[(i, d)] - z[(j, d)];
                d_log_ell[d] += wk * diff * diff * inv_l2[d];
            }
        }
    }
    Ok(GpNlml {
        value,
        d_log_ell,
        d_log_alpha,
        d_noise_var,
        beta,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_vector, rng};
    use rand::Rng;

    fn toy_data(seed: u64, n: usize, coupling: f64) -> PairData {
        let mut r = rng(seed);
        let z = DMatrix::from_fn(n, 3, |_, _| r.random_range(-2.0f64..2.0));
        let ym = DVector::from_fn(n, |i, _| z[(i, 0)].sin() + 0.3 * z[(i, 2)]);
        let noise = random_vector(&mut r, n, 0.05);
        let yr = &ym * coupling + noise;
        let yaux = DVector::from_fn(n, |i, _| yr[i] + 0.1 * z[(i, 1)]);
        PairData {
            z,
            y_modelled: ym + random_vector(&mut r, n, 0.02),
            y_reconstructed: yr,
            y_aux: yaux,
            coupling,
        }
    }

    fn some_theta(obj: &JointObjective, seed: u64) -> DVector<f64> {
        let mut r = rng(seed);
        obj.initial() + random_vector(&mut r, obj.n_params(), 0.3)
    }

    /// Independent reference: eq. 9 as the dense 2n × 2n Gaussian, nlml by
    /// nalgebra's Cholesky, the ordinary nlml of y_aux the same way.
    fn dense_reference(data: &PairData, theta: &[f64]) -> JointNlml {
        let h = JointHyper::from_slice(theta).unwrap();
        let n = data.len();
        let c = data.coupling;
        let k = se_ard_matrix(
            &data.z,
            h.modelled.log_lengthscales.as_slice(),
            h.modelled.log_signal_std,
        );
        let mut s = DMatrix::zeros(2 * n, 2 * n);
        let rnoise = h.aux.noise_var() + h.kappa_std().powi(2);
        for i in 0..n {
            for j in 0..n {
                s[(i, j)] = c * c * k[(i, j)];
                s[(i, n + j)] = c * k[(i, j)];
                s[(n + i, j)] = c * k[(i, j)];
                s[(n + i, n + j)] = k[(i, j)];
            }
            s[(i, i)] += rnoise;
            s[(n + i, n + i)] += h.modelled.noise_var();
        }
        let mut y = DVector::zeros(2 * n);
        y.rows_mut(0, n).copy_from(&data.y_reconstructed);
        y.rows_mut(n, n).copy_from(&data.y_modelled);
        let joint = dense_nlml(&s, &y);
        let mut ka = se_ard_matrix(
            &data.z,
            h.aux.log_lengthscales.as_slice(),
            h.aux.log_signal_std,
        );
        for i in 0..n {
            ka[(i, i)] += h.aux.noise_var();
        }
        JointNlml {
            joint,
            aux: dense_nlml(&ka, &data.y_aux),
        }
    }

    fn dense_nlml(s: &DMatrix<f64>, y: &DVector<f64>) -> f64 {
        let ch = s.clone().cholesky().unwrap();
        let logdet: f64 = ch.l().diagonal().iter().map(|v| 2.0 * v.ln()).sum();
        0.5 * y.dot(&ch.solve(y)) + 0.5 * logdet + 0.5 * y.len() as f64 * LN_2PI
    }

    // Reference: the dense 2n × 2n form of eq. 9 (integral and derivative
    // couplings, c = Δt/2 and 2/Δt).
    #[test]
    fn factorised_joint_nlml_equals_dense_eq9() {
        for (seed, c) in [(1, 0.05), (2, 20.0), (3, 1.3)] {
            let obj = JointObjective::new(toy_data(seed, 25, c)).unwrap();
            for t in 0..3 {
                let th = some_theta(&obj, 10 * seed + t);
                let (fast, _) = obj.nlml_with_gradient(th.as_slice()).unwrap();
                let dense = dense_reference(obj.data(), th.as_slice());
                let scale = dense.joint.abs().max(1.0);
                assert!(
                    (fast.joint - dense.joint).abs() < 1e-9 * scale,
                    "joint: {} vs dense {}",
                    fast.joint,
                    dense.joint
                );
                assert!((fast.aux - dense.aux).abs() < 1e-9 * dense.aux.abs().max(1.0));
            }
        }
    }

    // Reference: central differences of the objective (with and without the
    // soft wall), relative error < 1e-6.
    #[test]
    fn joint_gradient_matches_central_differences() {
        for (seed, c) in [(4, 0.05), (5, 20.0)] {
            let obj = JointObjective::new(toy_data(seed, 20, c)).unwrap();
            let mut th = some_theta(&obj, seed);
            // Push σ_κ and one length-scale near the walls so the wall
            // gradient is exercised too.
            th[obj.input_dim() + 2] = obj.log_aux_std - 1e6f64.ln() * 0.97;
            th[0] = obj.log_input_std[0] + 100f64.ln() * 0.95;
            let (_, an) = obj.objective(th.as_slice()).unwrap();
            let h = 1e-6;
            let mut fd = DVector::zeros(th.len());
            for k in 0..th.len() {
                let mut p = th.clone();
                let mut m = th.clone();
                p[k] += h;
                m[k] -= h;
                fd[k] = (obj.objective(p.as_slice()).unwrap().0
                    - obj.objective(m.as_slice()).unwrap().0)
                    / (2.0 * h);
            }
            let err = (&an - &fd).norm() / ((&an + &fd).norm() * 0.5).max(1e-8);
            assert!(err < 1e-6, "rel err {err:e}\nan {an}\nfd {fd}");
            // The wall terms must actually contribute here.
            let (wv, _) = obj.wall_with_gradient(th.as_slice());
            assert!(wv > 1e-3, "wall not exercised: {wv}");
        }
    }

    // Limit case: with the Δt cross terms zero (c = 0) the structured
    // covariance is block diagonal, and the joint nlml reduces to the
    // ordinary nlml of y_m (reference: dense Cholesky of K + σ_m² I) plus the
    // i.i.d. Gaussian nlml of y_r with variance σ_r² + σ_κ².
    #[test]
    fn zero_coupling_reduces_to_ordinary_nlml() {
        let obj = JointObjective::new(toy_data(6, 30, 0.0)).unwrap();
        let th = some_theta(&obj, 6);
        let h = JointHyper::from_slice(th.as_slice()).unwrap();
        let (fast, _) = obj.nlml_with_gradient(th.as_slice()).unwrap();
        let d = obj.data();
        let mut ky = se_ard_matrix(
            &d.z,
            h.modelled.log_lengthscales.as_slice(),
            h.modelled.log_signal_std,
        );
        for i in 0..d.len() {
            ky[(i, i)] += h.modelled.noise_var();
        }
        let ordinary = dense_nlml(&ky, &d.y_modelled);
        let v = h.aux.noise_var() + h.kappa_std().powi(2);
        let n = d.len() as f64;
        let iid = 0.5 * d.y_reconstructed.norm_squared() / v + 0.5 * n * (v.ln() + LN_2PI);
        assert!((fast.joint - (ordinary + iid)).abs() < 1e-9 * fast.joint.abs().max(1.0));
    }

    // Fixed σ_κ: the objective equals the learned one evaluated at that σ_κ
    // and its gradient in the (ignored) log σ_κ slot is zero.
    #[test]
    fn fixed_kappa_is_held() {
        let obj = JointObjective::new(toy_data(8, 15, 0.05)).unwrap();
        let a = obj.input_dim();
        let mut th = some_theta(&obj, 8);
        let fixed = obj.clone().with_fixed_kappa(0.02f64.powi(2)).unwrap();
        let (vf, gf) = fixed.nlml_with_gradient(th.as_slice()).unwrap();
        assert_eq!(gf[a + 2], 0.0);
        th[a + 2] = 0.02f64.ln();
        let (vl, gl) = obj.nlml_with_gradient(th.as_slice()).unwrap();
        assert!((vf.total() - vl.total()).abs() < 1e-10);
        assert!((gf.rows(0, a + 2) - gl.rows(0, a + 2)).amax() < 1e-10);
        let zero = obj.clone().with_fixed_kappa(0.0).unwrap();
        assert!(zero.objective(th.as_slice()).is_ok());
        assert!(obj.with_fixed_kappa(-1.0).is_err());
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let mut d = toy_data(7, 10, 0.05);
        d.y_aux = DVector::zeros(9);
        assert!(matches!(
            JointObjective::new(d),
            Err(CoreError::DimensionMismatch { .. })
        ));
        let mut d = toy_data(7, 10, 0.05);
        d.y_modelled[3] = f64::NAN;
        assert!(matches!(
            JointObjective::new(d),
            Err(CoreError::NonFinite { .. })
        ));
        let obj = JointObjective::new(toy_data(7, 10, 0.05)).unwrap();
        assert!(obj.objective(&[0.0; 3]).is_err());
        let mut th = obj.initial();
        th[0] = f64::NAN;
        assert!(obj.objective(th.as_slice()).is_err());
    }
}
