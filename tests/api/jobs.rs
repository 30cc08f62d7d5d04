//! The job queue: atomic claims, leases, requeue with bounded attempts,
//! cancellation, listing.

use std::collections::HashSet;
use std::time::Duration;

use pilcod::store::Store;
use pilcod::store::jobs::JobStatus;
use serde_json::json;

use crate::helpers::{spawn_app, spawn_app_with};

async fn temp_store() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("q.db").display());
    let store = Store::connect(&url).await.unwrap();
    (dir, store)
}

/// Many claimers racing: every job is claimed exactly once.
#[tokio::test]
async fn concurrent_claims_are_exclusive() {
    let (_dir, store) = temp_store().await;
    for i in 0..30 {
        store
            .enqueue_job("test", &json!({ "i": i }), 3)
            .await
            .unwrap();
    }
    let mut tasks = Vec::new();
    for w in 0..6 {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some(j) = store
                .claim_next_job(&format!("w{w}"), 60_000)
                .await
                .unwrap()
            {
                got.push(j.id);
            }
            got
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let distinct: HashSet<_> = all.iter().collect();
    assert_eq!(all.len(), 30);
    assert_eq!(distinct.len(), 30);
}

/// Claims are FIFO, and an expired lease is requeued until the attempts
/// run out, then the job fails with the reason.
#[tokio::test]
async fn expired_leases_requeue_then_fail() {
    let (_dir, store) = temp_store().await;
    let first = store.enqueue_job("test", &json!({}), 2).await.unwrap();
    let second = store.enqueue_job("test", &json!({}), 2).await.unwrap();
    let c = store.claim_next_job("ghost", 1).await.unwrap().unwrap();
    assert_eq!(c.id, first);
    assert_eq!(c.attempt, 1);
    tokio::time::sleep(Duration::from_millis(20)).await;
    // A stale worker cannot touch the job once its lease expired and it was requeued.
    let r = store.requeue_expired().await.unwrap();
    assert_eq!(r.requeued, vec![first]);
    assert!(
        !store
            .finish_job(first, "ghost", JobStatus::Succeeded, None)
            .await
            .unwrap()
    );
    assert_eq!(
        store.get_job(first).await.unwrap().status,
        JobStatus::Queued
    );

    let c = store.claim_next_job("ghost", 1).await.unwrap().unwrap();
    assert_eq!((c.id, c.attempt), (first, 2));
    tokio::time::sleep(Duration::from_millis(20)).await;
    let r = store.requeue_expired().await.unwrap();
    assert_eq!(r.failed, vec![first]);
    let j = store.get_job(first).await.unwrap();
    assert_eq!(j.status, JobStatus::Failed);
    assert!(j.error.unwrap().contains("lease expired"));

    // A held lease is not touched.
    let c = store
        .claim_next_job("alive", 60_000)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(c.id, second);
    let r = store.requeue_expired().await.unwrap();
    assert!(r.requeued.is_empty() && r.failed.is_empty());
}

#[tokio::test]
async fn unknown_kind_fails_with_reason() {
    let app = spawn_app().await;
    let id = app
        .store
        .enqueue_job("no_such_kind", &json!({}), 3)
        .await
        .unwrap();
    let job = app
        .wait_job(&id.to_string(), Duration::from_secs(300))
        .await;
    assert_eq!(job["status"], "failed", "{job}");
    assert!(job["error"].as_str().unwrap().contains("no_such_kind"));
    assert_eq!(job["attempts"], 1);
    app.shutdown().await;
}

#[tokio::test]
async fn cancel_and_list_jobs() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let a = app.queued_job().await;
    let b = app.queued_job().await;
    let (s, j) = app.post(&format!("/v1/jobs/{a}/cancel"), &json!({})).await;
    assert_eq!(s, 200, "{j}");
    assert_eq!(j["status"], "cancelled");
    let (s, e) = app.post(&format!("/v1/jobs/{a}/cancel"), &json!({})).await;
    assert_eq!(s, 409, "{e}");
    assert_eq!(e["error"]["code"], "conflict");

    let (s, q) = app.get("/v1/jobs?status=queued").await;
    assert_eq!(s, 200);
    let ids: Vec<_> = q["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(ids, vec![b.to_string()]);
    let (s, all) = app.get("/v1/jobs").await;
    assert_eq!(s, 200);
    assert_eq!(all["items"].as_array().unwrap().len(), 2);
    let (s, e) = app.get("/v1/jobs?status=bogus").await;
    assert_eq!(s, 400, "{e}");
    app.shutdown().await;
}
