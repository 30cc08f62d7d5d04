//! Datasets: named system descriptions that rollouts and models belong to.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::{
    Page, PageRequest, Store, StoreError, StoreResult, WriteTx, delete_finished_jobs, now_text,
    refuse_if_in_use, time_col, uuid_col,
};

/// The descriptive part of a dataset, stored as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DatasetSpec {
    /// One name per state (D).
    pub state_names: Vec<String>,
    /// Indices of states that are angles (enter models as sin, cos).
    pub angle_states: Vec<usize>,
    /// Per action, its range (U), if bounded: u_max ([−u_max, u_max]) or
    /// [lo, hi].
    pub action_bounds: Option<Vec<ActionBound>>,
    /// Known (position index, velocity index) pairs.
    pub position_velocity_pairs: Vec<(usize, usize)>,
    /// The default relation of each pair (one per pair, in their order;
    /// empty, and rows stored before relations existed: eq. 8's trapezoid).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relations: Vec<crate::core::relations::Relation>,
}

/// One action's bounds, as stored: a number u_max for [−u_max, u_max]
/// (every row stored before asymmetric bounds existed), or [lo, hi].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ActionBound {
    Symmetric(f64),
    Range([f64; 2]),
}

impl ActionBound {
    /// (lo, hi).
    pub fn range(self) -> (f64, f64) {
        match self {
            ActionBound::Symmetric(m) => (-m, m),
            ActionBound::Range([lo, hi]) => (lo, hi),
        }
    }

    /// Symmetric bounds from u_max per action.
    pub fn symmetric(u_max: &[f64]) -> Vec<ActionBound> {
        u_max.iter().map(|&m| ActionBound::Symmetric(m)).collect()
    }
}

/// A validated dataset, ready to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewDataset {
    pub name: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub dt: f64,
    pub spec: DatasetSpec,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub id: Uuid,
    pub name: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub dt: f64,
    pub spec: DatasetSpec,
    pub created_at: DateTime<Utc>,
    /// Number of stored transitions over all rollouts.
    pub n_transitions: usize,
    pub n_rollouts: usize,
}

const SELECT: &str = "SELECT d.id, d.name, d.state_dim, d.action_dim, d.dt, d.spec, d.created_at,
        CAST(COALESCE((SELECT SUM(r.n_transitions) FROM rollouts r WHERE r.dataset_id = d.id), 0) AS BIGINT)
            AS n_transitions,
        (SELECT COUNT(*) FROM rollouts r WHERE r.dataset_id = d.id) AS n_rollouts
    FROM datasets d";

fn from_row(row: &AnyRow) -> StoreResult<Dataset> {
    Ok(Dataset {
        id: uuid_col(row, "id")?,
        name: row.try_get("name")?,
        state_dim: row.try_get::<i64, _>("state_dim")? as usize,
        action_dim: row.try_get::<i64, _>("action_dim")? as usize,
        dt: row.try_get("dt")?,
        spec: serde_json::from_str(row.try_get::<&str, _>("spec")?)?,
        created_at: time_col(row, "created_at")?,
        n_transitions: row.try_get::<i64, _>("n_transitions")? as usize,
        n_rollouts: row.try_get::<i64, _>("n_rollouts")? as usize,
    })
}

/// Inserts a dataset inside an open write transaction.
pub async fn insert_tx(tx: &mut WriteTx, d: &NewDataset) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    sqlx::query(
        "INSERT INTO datasets (id, name, state_dim, action_dim, dt, spec, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7)",
    )
    .bind(id.to_string())
    .bind(&d.name)
    .bind(d.state_dim as i64)
    .bind(d.action_dim as i64)
    .bind(d.dt)
    .bind(serde_json::to_string(&d.spec)?)
    .bind(now_text())
    .execute(&mut **tx)
    .await?;
    Ok(id)
}

impl Store {
    pub async fn insert_dataset(&self, d: &NewDataset) -> StoreResult<Dataset> {
        let mut tx = self.begin_write().await?;
        let id = insert_tx(&mut tx, d).await?;
        tx.commit().await?;
        self.get_dataset(id).await
    }

    pub async fn get_dataset(&self, id: Uuid) -> StoreResult<Dataset> {
        let row = sqlx::query(&format!("{SELECT} WHERE d.id = $1"))
            .bind(id.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or_else(|| StoreError::not_found("dataset", id))?;
        from_row(&row)
    }

    /// Datasets, newest first.
    pub async fn list_datasets(&self, page: &PageRequest) -> StoreResult<Page<Dataset>> {
        let rows = sqlx::query(&format!(
            "{SELECT} WHERE ($1 IS NULL OR d.id < $1) ORDER BY d.id DESC LIMIT $2"
        ))
        .bind(page.before())
        .bind(page.fetch())
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(from_row).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, |d: &Dataset| d.id))
    }

    /// Deletes a dataset with its rollouts, models and their policies (and
    /// the finished jobs that trained or optimised them), in one
    /// transaction. A conflict while an unfinished job uses any of them, or
    /// while an experiment owns the dataset (delete the experiment).
    pub async fn delete_dataset(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        self.get_dataset(id).await?;
        let owner: Option<String> =
            sqlx::query_scalar("SELECT id FROM experiments WHERE dataset_id = $1 LIMIT 1")
                .bind(id.to_string())
                .fetch_optional(&mut *tx)
                .await?;
        if let Some(e) = owner {
            return Err(StoreError::Conflict(format!(
                "dataset {id} belongs to experiment {e}; delete the experiment instead"
            )));
        }
        delete_tx(&mut tx, id).await?;
        tx.commit().await?;
        Ok(())
    }
}

/// Deletes dataset `id` and everything of it (see [`Store::delete_dataset`])
/// inside an open write transaction, after refusing if an unfinished job
/// uses it.
pub(crate) async fn delete_tx(tx: &mut WriteTx, id: Uuid) -> StoreResult<()> {
    let ds = id.to_string();
    refuse_if_in_use(
        tx,
        &format!("dataset {id}"),
        "j.id IN (SELECT job_id FROM models WHERE dataset_id = $1)
         OR j.id IN (SELECT job_id FROM experiments WHERE dataset_id = $1)
         OR EXISTS (SELECT 1 FROM models m WHERE m.dataset_id = $1
                    AND j.payload LIKE '%' || m.id || '%')",
        &ds,
    )
    .await?;
    let jobs: Vec<String> = sqlx::query_scalar(
        "SELECT job_id FROM models WHERE dataset_id = $1 AND job_id IS NOT NULL
         UNION SELECT p.job_id FROM policies p JOIN models m ON m.id = p.model_id
               WHERE m.dataset_id = $1 AND p.job_id IS NOT NULL",
    )
    .bind(&ds)
    .fetch_all(&mut **tx)
    .await?;
    for sql in [
        "DELETE FROM policies WHERE model_id IN (SELECT id FROM models WHERE dataset_id = $1)",
        "DELETE FROM models WHERE dataset_id = $1",
        "DELETE FROM rollouts WHERE dataset_id = $1",
        "DELETE FROM datasets WHERE id = $1",
    ] {
        sqlx::query(sql).bind(&ds).execute(&mut **tx).await?;
    }
    delete_finished_jobs(tx, &jobs).await
}
