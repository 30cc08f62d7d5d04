//! Policies: a structure and its parameters (JSON whose shape the job layer
//! owns), the model they were optimised on, and the optimiser's summary.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::{
    Page, PageRequest, Store, StoreError, StoreResult, WriteTx, delete_finished_jobs, json_col,
    now_text, opt_uuid_col, refuse_if_in_use, time_col, uuid_col,
};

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

fn from_row(row: &AnyRow) -> StoreResult<Policy> {
    Ok(Policy {
        id: uuid_col(row, "id")?,
        model_id: opt_uuid_col(row, "model_id")?,
        kind: row.try_get("kind")?,
        params: json_col(row, "params")?.unwrap_or(serde_json::Value::Null),
        summary: json_col(row, "summary")?,
        job_id: opt_uuid_col(row, "job_id")?,
        created_at: time_col(row, "created_at")?,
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
         VALUES ($1, $2, $3, $4, $5, $6, $7)",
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
    /// Policies, newest first, optionally of one model and one kind.
    pub async fn list_policies(
        &self,
        model_id: Option<Uuid>,
        kind: Option<&str>,
        page: &PageRequest,
    ) -> StoreResult<Page<Policy>> {
        let rows = sqlx::query(
            "SELECT * FROM policies WHERE ($1 IS NULL OR model_id = $1) AND ($2 IS NULL OR kind = $2)
                AND ($3 IS NULL OR id < $3) ORDER BY id DESC LIMIT $4",
        )
        .bind(model_id.map(|m| m.to_string()))
        .bind(kind)
        .bind(page.before())
        .bind(page.fetch())
        .fetch_all(self.pool())
        .await?;
        let items = rows.iter().map(from_row).collect::<StoreResult<_>>()?;
        Ok(Page::of(items, page, |p: &Policy| p.id))
    }

    /// Deletes a policy and the finished job that optimised it; a conflict
    /// while an unfinished job warm-starts from it.
    pub async fn delete_policy(&self, id: Uuid) -> StoreResult<()> {
        let mut tx = self.begin_write().await?;
        let key = id.to_string();
        let job: Option<Option<String>> =
            sqlx::query_scalar("SELECT job_id FROM policies WHERE id = $1")
                .bind(&key)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(job) = job else {
            return Err(StoreError::not_found("policy", &key));
        };
        refuse_if_in_use(
            &mut tx,
            &format!("policy {id}"),
            "j.payload LIKE '%' || $1 || '%'",
            &key,
        )
        .await?;
        sqlx::query("DELETE FROM policies WHERE id = $1")
            .bind(&key)
            .execute(&mut *tx)
            .await?;
        delete_finished_jobs(&mut tx, &job.into_iter().collect::<Vec<_>>()).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn get_policy(&self, id: Uuid) -> StoreResult<Policy> {
        let row = sqlx::query("SELECT * FROM policies WHERE id = $1")
            .bind(id.to_string())
            .fetch_optional(self.pool())
            .await?
            .ok_or_else(|| StoreError::not_found("policy", id))?;
        from_row(&row)
    }
}
