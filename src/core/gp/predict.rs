//! Building a full [`PredictiveGp`] from hyperparameters, and deterministic
//! prediction (MATH.md §1).
//!
//! This is also the import-from-PILCO path: each [`SeArdHyper`] is exactly a
//! column of PILCO's `dynmodel.hyp` (`[log ℓ_1 … log ℓ_A, log α, log σ_ε]`),
//! and the result holds what PILCO's `gp0.m` caches: β = K_y⁻¹ y and
//! `iK` = K_y⁻¹ per output.

use nalgebra::{DMatrix, DVector};

use super::kernel::{se_ard_cross, se_ard_gram};
use super::{PredictiveGp, PredictiveOutput, SeArdHyper};
use crate::core::CoreError;
use crate::core::linalg::{Cholesky, factor_shifted_into};

/// What building one output's predictive form found.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputFit {
    /// Jitter δ added to the diagonal of K_y for its Cholesky factor to exist
    /// (0 when none was needed), MATH.md §1 "say so in the result".
    pub jitter: f64,
    /// Negative log marginal likelihood at these hyperparameters (without
    /// the soft wall), ½ yᵀβ + Σ log L_ii + (n/2) log 2π.
    pub nlml: f64,
}

/// Diagnostics of [`PredictiveGp::from_hyperparameters`], one entry per output.
#[derive(Debug, Clone, PartialEq)]
pub struct FitDiagnostics {
    pub outputs: Vec<OutputFit>,
}

impl FitDiagnostics {
    /// Largest jitter used by any output.
    pub fn max_jitter(&self) -> f64 {
        self.outputs.iter().map(|o| o.jitter).fold(0.0, f64::max)
    }
}

/// Check training data: inputs n × A and targets n × E, n ≥ 1, A ≥ 1,
/// E ≥ 1, all finite.
pub fn validate_data(inputs: &DMatrix<f64>, targets: &DMatrix<f64>) -> Result<(), CoreError> {
    if inputs.nrows() == 0 {
        return Err(CoreError::NotEnoughData {
            reason: "a GP needs at least one training point".into(),
        });
    }
    if inputs.ncols() == 0 {
        return Err(CoreError::InvalidSpec(
            "GP inputs have no dimensions".into(),
        ));
    }
    if targets.ncols() == 0 {
        return Err(CoreError::InvalidSpec("GP targets have no outputs".into()));
    }
    if targets.nrows() != inputs.nrows() {
        return Err(CoreError::DimensionMismatch {
            what: "GP target rows",
            expected: inputs.nrows(),
            got: targets.nrows(),
        });
    }
    if inputs.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite { what: "GP inputs" });
    }
    if targets.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite { what: "GP targets" });
    }
    Ok(())
}

/// Check that hyperparameters have dimension A and give finite, positive
/// ℓ_d, α², σ_ε² (log values within ±300 so squares neither overflow nor
/// underflow).
pub fn validate_hyper(hyper: &SeArdHyper, input_dim: usize) -> Result<(), CoreError> {
    if hyper.input_dim() != input_dim {
        return Err(CoreError::DimensionMismatch {
            what: "GP hyperparameter length-scales",
            expected: input_dim,
            got: hyper.input_dim(),
        });
    }
    let ok = |v: f64| v.is_finite() && v.abs() < 300.0;
    if !(hyper.log_lengthscales.iter().all(|&v| ok(v))
        && ok(hyper.log_signal_std)
        && ok(hyper.log_noise_std))
    {
        return Err(CoreError::NonFinite {
            what: "GP hyperparameters (log values must be finite and within ±300)",
        });
    }
    Ok(())
}

/// What [`validate_hypers`] calls a model's hyperparameter sets.
pub const PER_OUTPUT: &str = "GP hyperparameter sets (one per output)";

/// Check one hyperparameter set per output (`what` names the sets in the
/// error), each by [`validate_hyper`].
pub fn validate_hypers(
    hypers: &[SeArdHyper],
    outputs: usize,
    input_dim: usize,
    what: &'static str,
) -> Result<(), CoreError> {
    if hypers.len() != outputs {
        return Err(CoreError::DimensionMismatch {
            what,
            expected: outputs,
            got: hypers.len(),
        });
    }
    for h in hypers {
        validate_hyper(h, input_dim)?;
    }
    Ok(())
}

/// One output's full-GP predictive form at `hyper`: β = K_y⁻¹ y and
/// `inv_k` = K_y⁻¹ (n × n), K_y = K(X, X) + σ_ε² I, via the Cholesky factor
/// (MATH.md §1). Inputs X (n × A), y (n). Inputs must be validated.
pub fn fit_output(
    inputs: &DMatrix<f64>,
    y: &DVector<f64>,
    hyper: &SeArdHyper,
) -> Result<(PredictiveOutput, OutputFit), CoreError> {
    let n = inputs.nrows();
    let k = se_ard_gram(inputs, hyper);
    let mut l = DMatrix::zeros(n, n);
    let jitter = factor_shifted_into(
        &k,
        hyper.noise_var(),
        &mut l,
        "K_y (kernel matrix plus noise)",
    )?;
    let chol = Cholesky::from_factor(l, jitter);
    let beta = chol.solve_vec(y);
    let inv_k = chol.inverse();
    let nlml = 0.5 * y.dot(&beta)
        + 0.5 * chol.log_det()
        + 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
    if !nlml.is_finite() || beta.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::NonFinite {
            what: "GP weights β",
        });
    }
    Ok((
        PredictiveOutput {
            hyper: hyper.clone(),
            beta,
            inv_k,
        },
        OutputFit { jitter, nlml },
    ))
}

impl PredictiveGp {
    /// The full GP at given hyperparameters (no training): support = the
    /// training inputs, and per output a β = K_y⁻¹ y, `inv_k` = K_y⁻¹.
    ///
    /// Shapes: `inputs` n × A, `targets` n × E, `hypers` E entries of
    /// dimension A (PILCO `hyp` columns). Cost O(E n³) (one Cholesky and one
    /// SPD inverse per output, faer, sequential).
    ///
    /// Errors: `NotEnoughData` (n = 0), `DimensionMismatch`, `NonFinite`
    /// (data or hyperparameters), `NotPositiveDefinite` (even with jitter).
    pub fn from_hyperparameters(
        inputs: &DMatrix<f64>,
        targets: &DMatrix<f64>,
        hypers: &[SeArdHyper],
    ) -> Result<(PredictiveGp, FitDiagnostics), CoreError> {
        validate_data(inputs, targets)?;
        validate_hypers(hypers, targets.ncols(), inputs.ncols(), PER_OUTPUT)?;
        let mut outputs = Vec::with_capacity(hypers.len());
        let mut fits = Vec::with_capacity(hypers.len());
        for (e, h) in hypers.iter().enumerate() {
            let y = targets.column(e).into_owned();
            let (o, f) = fit_output(inputs, &y, h)?;
            outputs.push(o);
            fits.push(f);
        }
        Ok((
            PredictiveGp {
                support: inputs.clone(),
                outputs,
            },
            FitDiagnostics { outputs: fits },
        ))
    }

    /// Deterministic prediction at test inputs `z` (k × A): returns
    /// (mean k × E, variance k × E) with mean_ia = k*ᵀ β_a and latent
    /// variance α_a² − k*ᵀ `inv_k` k* (no observation noise, MATH.md §1),
    /// clamped at ≥ 0. Works for the full GP and FITC forms alike.
    ///
    /// Errors: `DimensionMismatch` if z has the wrong number of columns,
    /// `NonFinite` if z is not finite.
    pub fn predict(&self, z: &DMatrix<f64>) -> Result<(DMatrix<f64>, DMatrix<f64>), CoreError> {
        if z.ncols() != self.input_dim() {
            return Err(CoreError::DimensionMismatch {
                what: "GP test input dimension",
                expected: self.input_dim(),
                got: z.ncols(),
            });
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::NonFinite {
                what: "GP test inputs",
            });
        }
        let k = z.nrows();
        let e = self.output_dim();
        let mut mean = DMatrix::zeros(k, e);
        let mut var = DMatrix::zeros(k, e);
        for (a, out) in self.outputs.iter().enumerate() {
            let ks = se_ard_cross(z, &self.support, &out.hyper); // k × N
            mean.set_column(a, &(&ks * &out.beta));
            let kik = &ks * &out.inv_k; // k × N
            let sv = out.hyper.signal_var();
            for i in 0..k {
                let quad = ks.row(i).dot(&kik.row(i));
                var[(i, a)] = (sv - quad).max(0.0);
            }
        }
        Ok((mean, var))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_vector, rel_err, rng};

    fn data(n: usize, a: usize, seed: u64) -> (DMatrix<f64>, DMatrix<f64>) {
        let mut r = rng(seed);
        let x = DMatrix::from_fn(n, a, |_, _| random_vector(&mut r, 1, 1.0)[0]);
        let y = DMatrix::from_fn(n, 2, |i, e| {
            (x[(i, 0)] * (1.0 + e as f64)).sin() + 0.1 * random_vector(&mut r, 1, 1.0)[0]
        });
        (x, y)
    }

    fn hypers(a: usize) -> Vec<SeArdHyper> {
        vec![
            SeArdHyper::from_slice(&[&vec![0.1; a][..], &[0.0, -2.0]].concat()),
            SeArdHyper::from_slice(&[&vec![-0.3; a][..], &[0.5, -1.5]].concat()),
        ]
    }

    /// Reference: an independent slow implementation with nalgebra (naive
    /// kernel double loop, explicit inverse via `try_inverse`).
    #[test]
    fn prediction_matches_explicit_inverse() {
        let (x, y) = data(25, 3, 11);
        let hs = hypers(3);
        let (gp, diag) = PredictiveGp::from_hyperparameters(&x, &y, &hs).unwrap();
        assert_eq!(diag.max_jitter(), 0.0);
        let mut r = rng(12);
        let z = DMatrix::from_fn(6, 3, |_, _| random_vector(&mut r, 1, 1.2)[0]);
        let (mean, var) = gp.predict(&z).unwrap();
        for (a, h) in hs.iter().enumerate() {
            let il = h.inv_lengthscales_sq();
            let kf = |p: &DMatrix<f64>, i: usize, q: &DMatrix<f64>, j: usize| {
                let mut s = 0.0;
                for d in 0..3 {
                    s += (p[(i, d)] - q[(j, d)]).powi(2) * il[d];
                }
                h.signal_var() * (-0.5 * s).exp()
            };
            let mut ky = DMatrix::from_fn(25, 25, |i, j| kf(&x, i, &x, j));
            for i in 0..25 {
                ky[(i, i)] += h.noise_var();
            }
            let inv = ky.try_inverse().unwrap();
            assert!(rel_err(&gp.outputs[a].inv_k, &inv) < 1e-9);
            let beta = &inv * y.column(a);
            for t in 0..6 {
                let ks = DVector::from_fn(25, |j, _| kf(&z, t, &x, j));
                let m = ks.dot(&beta);
                let v = h.signal_var() - (ks.transpose() * &inv * &ks)[0];
                assert!((mean[(t, a)] - m).abs() < 1e-9, "{} {}", mean[(t, a)], m);
                assert!((var[(t, a)] - v).abs() < 1e-9);
            }
        }
    }

    /// Limit case: at a training input with tiny noise the mean interpolates
    /// the target and the variance is ~0; far away the mean is 0 and the
    /// variance α².
    #[test]
    fn interpolation_and_far_field_limits() {
        let (x, y) = data(10, 2, 13);
        let h = SeArdHyper::from_slice(&[0.0, 0.0, 0.0, -6.0]);
        let (gp, _) =
            PredictiveGp::from_hyperparameters(&x, &y.columns(0, 1).into_owned(), &[h]).unwrap();
        let (m, v) = gp.predict(&x.rows(0, 1).into_owned()).unwrap();
        assert!((m[(0, 0)] - y[(0, 0)]).abs() < 1e-4);
        assert!(v[(0, 0)] < 1e-4);
        let far = DMatrix::from_element(1, 2, 100.0);
        let (m, v) = gp.predict(&far).unwrap();
        assert!(m[(0, 0)].abs() < 1e-12);
        assert!((v[(0, 0)] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (x, y) = data(5, 2, 14);
        let hs = hypers(2);
        let mut bad = x.clone();
        bad[(1, 1)] = f64::NAN;
        assert!(matches!(
            PredictiveGp::from_hyperparameters(&bad, &y, &hs),
            Err(CoreError::NonFinite { .. })
        ));
        assert!(matches!(
            PredictiveGp::from_hyperparameters(&x, &y, &hs[..1]),
            Err(CoreError::DimensionMismatch { .. })
        ));
        assert!(matches!(
            PredictiveGp::from_hyperparameters(&x, &y, &hypers(3)),
            Err(CoreError::DimensionMismatch { .. })
        ));
        let empty = DMatrix::zeros(0, 2);
        assert!(matches!(
            PredictiveGp::from_hyperparameters(&empty, &DMatrix::zeros(0, 2), &hs),
            Err(CoreError::NotEnoughData { .. })
        ));
        let (gp, _) = PredictiveGp::from_hyperparameters(&x, &y, &hs).unwrap();
        assert!(gp.predict(&DMatrix::zeros(1, 3)).is_err());
    }
}
