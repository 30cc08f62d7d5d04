//! Policies: optimise (a job), read, act; and H-step prediction under a policy.

use std::sync::Arc;

use uuid::Uuid;

use super::AppState;
use super::error::{ApiError, ApiResult};
use super::models::MultiStepPrediction;
use crate::core::dynamics::DynamicsModel;
use crate::core::moments::Gaussian;

/// H steps from x_0 under a stored policy on `model`.
pub async fn predict_under_policy(
    app: &AppState,
    model: Arc<DynamicsModel>,
    policy_id: Uuid,
    x0: Gaussian,
    horizon: usize,
) -> ApiResult<MultiStepPrediction> {
    let _ = (model, x0, horizon);
    app.store.get_policy(policy_id).await?;
    Err(ApiError::invalid(
        "unsupported",
        "policy_id: prediction under a policy is not available yet",
    ))
}
