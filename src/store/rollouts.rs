//! Rollouts: uploaded trajectories (T + 1 states, T actions) or batches of
//! independent transitions, each stored whole in one row.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::{
    Matrix, Page, PageRequest, Store, StoreError, StoreResult, WriteTx, now_text, parse_time,
    time_col, uuid_col,
};
use crate::core::data::Transitions;

/// Validated rollout data, ready to store.
#[derive(Debug, Clone, PartialEq)]
pub enum RolloutData {
    /// States (T + 1) × D and actions T × U of one trajectory.
    Trajectory { states: Matrix, actions: Matrix },
    /// n independent transitions: states n × D, actions n × U, next states n × D.
    Transitions {
        states: Matrix,
        actions: Matrix,
        next_states: Matrix,
    },
}

impl RolloutData {
    pub fn kind(&self) -> &'static str {
        match self {
            RolloutData::Trajectory { .. } => "trajectory",
            RolloutData::Transitions { .. } => "transitions",
        }
    }

    pub fn n_transitions(&self) -> usize {
        match self {
            RolloutData::Trajectory { actions, .. } => actions.rows,
            RolloutData::Transitions { states, .. } => states.rows,
        }
    }

    /// The transitions (x_t, u_t, x_{t+1}) as the core sees them.
    pub fn to_transitions(&self) -> Result<Transitions, crate::core::CoreError> {
        match self {
            RolloutData::Trajectory { states, actions } => {
                let s = states.to_dmatrix();
                let t = actions.rows;
                Transitions::new(
                    s.rows(0, t).into_owned(),
                    actions.to_dmatrix(),
                    s.rows(1, t).into_owned(),
                )
            }
            RolloutData::Transitions {
                states,
                actions,
                next_states,
            } => Transitions::new(
                states.to_dmatrix(),
                actions.to_dmatrix(),
                next_states.to_dmatrix(),
            ),
        }
    }
}

/// A stored rollout's description.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutMeta {
    pub id: Uuid,
    pub dataset_id: Uuid,
    pub kind: String,
    pub n_transitions: usize,
    pub source: Option<String>,
    pub created_at: DateTime<Utc>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    pub meta: RolloutMeta,
    pub data: RolloutData,
}

fn meta_from_row(row: &AnyRow) -> StoreResult<RolloutMeta> {
    Ok(RolloutMeta {
        id: uuid_col(row, "id")?,
        dataset_id: uuid_col(row, "dataset_id")?,
        kind: row.try_get("kind")?,
        n_transitions: row.try_get::<i64, _>("n_transitions")? as usize,
        source: row.try_get("source")?,
        created_at: time_col(row, "created_at")?,
    })
}

fn data_from_row(row: &AnyRow, state_dim: usize, action_dim: usize) -> StoreResult<RolloutData> {
    let kind: String = row.try_get("kind")?;
    let n = row.try_get::<i64, _>("n_transitions")? as usize;
    let states: Vec<u8> = row.try_get("states")?;
    let actions: Vec<u8> = row.try_get("actions")?;
    match kind.as_str() {
        "trajectory" => Ok(RolloutData::Trajectory {
            states: Matrix::from_blob(&states, n + 1, state_dim)?,
            actions: Matrix::from_blob(&actions, n, action_dim)?,
        }),
        "transitions" => {
            let next: Vec<u8> = row
                .try_get::<Option<Vec<u8>>, _>("next_states")?
                .ok_or_else(|| StoreError::Corrupt("transitions without next_states".into()))?;
            Ok(RolloutData::Transitions {
                states: Matrix::from_blob(&states, n, state_dim)?,
                actions: Matrix::from_blob(&actions, n, action_dim)?,
                next_states: Matrix::from_blob(&next, n, state_dim)?,
            })
        }
        other => Err(StoreError::Corrupt(format!("rollout kind {other:?}"))),
    }
}

/// Inserts one rollout inside an open write transaction (the dataset must exist).
pub async fn insert_tx(
    tx: &mut WriteTx,
    dataset_id: Uuid,
    data: &RolloutData,
    source: Option<&str>,
) -> StoreResult<RolloutMeta> {
    let (states, actions, next) = match data {
        RolloutData::Trajectory { states, actions } => (states.to_blob(), actions.to_blob(), None),
        RolloutData::Transitions {
            states,
            actions,
            next_states,
        } => (
            states.to_blob(),
            actions.to_blob(),
            Some(next_states.to_blob()),
        ),
    };
    let blobs = Blobs {
        kind: data.kind(),
        n_transitions: data.n_transitions(),
        states,
        actions,
        next,
    };
    insert_blobs_tx(tx, dataset_id, blobs, source).await
}

/// A rollout as the row stores it.
struct Blobs {
    kind: &'static str,
    n_transitions: usize,
    states: Vec<u8>,
    actions: Vec<u8>,
    next: Option<Vec<u8>>,
}

impl Blobs {
    /// Each matrix's numbers are freed as its blob is made, so the data is
    /// held once, not twice.
    fn of(data: RolloutData) -> Self {
        let kind = data.kind();
        let n_transitions = data.n_transitions();
        match data {
            RolloutData::Trajectory { states, actions } => Blobs {
                kind,
                n_transitions,
                states: states.into_blob(),
                actions: actions.into_blob(),
                next: None,
            },
            RolloutData::Transitions {
                states,
                actions,
                next_states,
            } => Blobs {
                kind,
                n_transitions,
                states: states.into_blob(),
                actions: actions.into_blob(),
                next: Some(next_states.into_blob()),
            },
        }
    }
}

async fn insert_blobs_tx(
    tx: &mut WriteTx,
    dataset_id: Uuid,
    b: Blobs,
    source: Option<&str>,
) -> StoreResult<RolloutMeta> {
    let id = Uuid::now_v7();
    let created = now_text();
    let (kind, n_transitions) = (b.kind, b.n_transitions);
    sqlx::query(
        "INSERT INTO rollouts (id, dataset_id, kind, n_transitions, states, actions, next_states, source, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(id.to_string())
    .bind(dataset_id.to_string())
    .bind(kind)
    .bind(n_transitions as i64)
    .bind(b.states)
    .bind(b.actions)
    .bind(b.next)
    .bind(source)
    .bind(&created)
    .execute(&mut **tx)
    .await?;
    Ok(RolloutMeta {
        id,
        dataset_id,
        kind: kind.to_string(),
        n_transitions,
        source: source.map(str::to_string),
        created_at: parse_time(&created)?,
    })
}

impl Store {
    /// Stores one rollout whole, or nothing.
    /// Takes the data by value: its numbers are turned into the row's
    /// blobs without being held twice (a large upload's memory).
    pub async fn insert_rollout(
        &self,
        dataset_id: Uuid,
        data: RolloutData,
    ) -> StoreResult<RolloutMeta> {
        let blobs = Blobs::of(data);
        let mut tx = self.begin_write().await?;
        let meta = insert_blobs_tx(&mut tx, dataset_id, blobs, None).await?;
        tx.commit().await?;
        Ok(meta)
    }

    pub async fn list_rollouts(&self, dataset_id: Uuid) -> StoreResult<Vec<RolloutMeta>> {
        let rows = sqlx::query(
            "SELECT id, dataset_id, kind, n_transitions, source, created_at FROM rollouts
             WHERE dataset_id = $1 ORDER BY rowid",
        )
        .bind(dataset_id.to_string())
        .fetch_all(self.pool())
        .await?;
        rows.iter().map(meta_from_row).collect()
    }

    /// A dataset's rollouts, newest first.
    pub async fn list_rollouts_page(
        &self,
        dataset_id: Uuid,
        page: &PageRequest,
    ) -> StoreResult<Page<RolloutMeta>> {
        let rows = sqlx::query(
            "SELECT id, dataset_id, kind, n_transitions, source, created_at FROM rollouts
             WHERE dataset_id = $1 AND ($2 IS NULL OR id < $2) ORDER BY id DESC LIMIT $3",
        )
        .bind(dataset_id.to_string())
        .bind(page.before())
        .bind(page.fetch())
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(meta_from_row).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, |r: &RolloutMeta| r.id))
    }

    /// Deletes one rollout; a conflict while a model is trained on it (the
    /// model could no longer be rebuilt: delete the model first).
    pub async fn delete_rollout(&self, dataset_id: Uuid, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let user: Option<String> = sqlx::query_scalar(
            "SELECT id FROM models WHERE dataset_id = $1 AND spec LIKE '%' || $2 || '%' LIMIT 1",
        )
        .bind(dataset_id.to_string())
        .bind(id.to_string())
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(m) = user {
            return Err(StoreError::Conflict(format!(
                "rollout {id} is training data of model {m}; delete the model first"
            )));
        }
        let n = sqlx::query("DELETE FROM rollouts WHERE dataset_id = $1 AND id = $2")
            .bind(dataset_id.to_string())
            .bind(id.to_string())
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if n == 0 {
            return Err(StoreError::not_found("rollout", id));
        }
        tx.commit().await?;
        Ok(())
    }

    pub async fn get_rollout(&self, dataset_id: Uuid, id: Uuid) -> StoreResult<Rollout> {
        let ds = self.get_dataset(dataset_id).await?;
        let row = sqlx::query("SELECT * FROM rollouts WHERE dataset_id = $1 AND id = $2")
            .bind(dataset_id.to_string())
            .bind(id.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or_else(|| StoreError::not_found("rollout", id))?;
        Ok(Rollout {
            meta: meta_from_row(&row)?,
            data: data_from_row(&row, ds.state_dim, ds.action_dim)?,
        })
    }

    /// All transitions of a dataset (or of the chosen rollouts), in upload order.
    /// Unknown rollout ids are an error naming the first one.
    pub async fn load_transitions(
        &self,
        dataset_id: Uuid,
        rollout_ids: Option<&[Uuid]>,
    ) -> StoreResult<Transitions> {
        let ds = self.get_dataset(dataset_id).await?;
        let rows = sqlx::query("SELECT * FROM rollouts WHERE dataset_id = $1 ORDER BY rowid")
            .bind(dataset_id.to_string())
            .fetch_all(self.pool())
            .await?;
        let mut parts = Vec::new();
        let mut seen = Vec::new();
        for row in &rows {
            let meta = meta_from_row(row)?;
            if let Some(ids) = rollout_ids
                && !ids.contains(&meta.id)
            {
                continue;
            }
            seen.push(meta.id);
            let t = data_from_row(row, ds.state_dim, ds.action_dim)?
                .to_transitions()
                .map_err(|e| StoreError::Corrupt(format!("rollout {}: {e}", meta.id)))?;
            parts.push(t);
        }
        if let Some(ids) = rollout_ids
            && let Some(missing) = ids.iter().find(|id| !seen.contains(id))
        {
            return Err(StoreError::not_found("rollout", missing));
        }
        Ok(concat(ds.state_dim, ds.action_dim, &parts))
    }
}

/// Stacks transition sets (same dimensions) with one allocation per matrix.
fn concat(state_dim: usize, action_dim: usize, parts: &[Transitions]) -> Transitions {
    let n: usize = parts.iter().map(Transitions::len).sum();
    let mut out = Transitions {
        states: nalgebra::DMatrix::zeros(n, state_dim),
        actions: nalgebra::DMatrix::zeros(n, action_dim),
        next_states: nalgebra::DMatrix::zeros(n, state_dim),
    };
    let mut at = 0;
    for p in parts {
        let k = p.len();
        out.states.rows_mut(at, k).copy_from(&p.states);
        out.actions.rows_mut(at, k).copy_from(&p.actions);
        out.next_states.rows_mut(at, k).copy_from(&p.next_states);
        at += k;
    }
    out
}
