//! The Gaussians and multi-step predictions that both `/v1/models/{id}/predict`
//! and the policies' predictions answer with (and take), in one file so
//! that models and policies share them without importing each other.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::ApiResult;
use super::validate;
use crate::core::moments::Gaussian;

/// A Gaussian N(mean, cov).
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
pub struct GaussianDto {
    pub mean: Vec<f64>,
    /// Symmetric positive semi-definite, rows of `mean.len()` values.
    pub cov: Vec<Vec<f64>>,
}

/// [`GaussianDto`] as requests take it, for the document only: the same
/// fields, every number within ±1e15 (`validate::MAX_ABS`, which the
/// document states on every request number); the Gaussians of responses
/// (predictions) carry no such bound.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct GaussianInputDto {
    pub mean: Vec<f64>,
    /// Symmetric positive semi-definite, rows of `mean.len()` values.
    pub cov: Vec<Vec<f64>>,
}

impl GaussianDto {
    pub fn from_core(g: &Gaussian) -> Self {
        Self {
            mean: g.mean.iter().copied().collect(),
            cov: rows_of(&g.cov),
        }
    }

    /// Checks dimension, numbers, symmetry and PSD-ness.
    pub fn validate(&self, field: &str, dim: usize, what: &str) -> ApiResult<Gaussian> {
        let mean = validate::vector(&format!("{field}.mean"), &self.mean, dim, what)?;
        let cov = validate::covariance(&format!("{field}.cov"), &self.cov, dim)?;
        Ok(Gaussian { mean, cov })
    }
}

pub(crate) fn rows_of(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| m.row(i).iter().copied().collect())
        .collect()
}

/// H-step prediction: the Gaussians of x_1 … x_H.
#[derive(Debug, Serialize, ToSchema)]
pub struct MultiStepPrediction {
    pub steps: Vec<GaussianDto>,
    /// The actions' Gaussians u_0 … u_{H−1} under the policy (policy only).
    pub actions: Option<Vec<GaussianDto>>,
    /// Expected cost per step under the policy's stored cost (policy only).
    pub cost: Option<Vec<f64>>,
    /// The standard deviation of each step's cost (policy only).
    pub cost_std: Option<Vec<f64>>,
}

crate::objects_only!(serialize: GaussianDto);
