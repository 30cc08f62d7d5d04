//! Policies: a structure and its parameters (JSON whose shape the job layer
//! owns), the model they were optimised on, and the optimiser's summary.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::sqlite::SqliteRow;
use uuid::Uuid;

use super::models::json_col;
use super::{Store, StoreError, StoreResult, WriteTx, now_text, parse_time, parse_uuid};

#[derive(Debug, Clone, PartialEq)]
pub struct Policy {
    pub id: Uuid,
    pub model_id: Option<Uuid>,
    pub kind: String,
    pub params: serde_json::Value,
    pub summary: Option<serde_json::Value>,
    pub job_id: Option<Uuid>,
    pub created_at: DateTime<Utc>,
}

fn opt_uuid(row: &SqliteRow, col: &str) -> StoreResult<Option<Uuid>> {
    row.try_get::<Option<String>, _>(col)?
        .as_deref()
        .map(parse_uuid)
        .transpose()
}

fn from_row(row: &SqliteRow) -> StoreResult<Policy> {
    Ok(Policy {
        id: parse_uuid(row.try_get::<&str, _>("id")?)?,
        model_id: opt_uuid(row, "model_id")?,
        kind: row.try_get("kind")?,
        params: json_col(row, "params")?.unwrap_or(serde_json::Value::Null),
        summary: json_col(row, "summary")?,
        job_id: opt_uuid(row, "job_id")?,
        created_at: parse_time(row.try_get::<&str, _>("created_at")?)?,
    })
}

/// Inserts a policy inside an open write transaction.
pub async fn insert_tx(
    tx: &mut WriteTx,
    model_id: Option<Uuid>,
    kind: &str,
    params: &serde_json::Value,
    summary: Option<&serde_json::Value>,
    job_id: Option<Uuid>,
) -> StoreResult<Uuid> {
    let id = Uuid::now_v7();
    sqlx::query(
        "INSERT INTO policies (id, model_id, kind, params, summary, job_id, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(id.to_string())
    .bind(model_id.map(|m| m.to_string()))
    .bind(kind)
    .bind(serde_json::to_string(params)?)
    .bind(summary.map(serde_json::to_string).transpose()?)
    .bind(job_id.map(|j| j.to_string()))
    .bind(now_text())
    .execute(&mut **tx)
    .await?;
    Ok(id)
}

impl Store {
    pub async fn get_policy(&self, id: Uuid) -> StoreResult<Policy> {
        let row = sqlx::query("SELECT * FROM policies WHERE id = ?")
            .bind(id.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or_else(|| StoreError::NotFound {
                what: "policy",
                id: id.to_string(),
            })?;
        from_row(&row)
    }
}
