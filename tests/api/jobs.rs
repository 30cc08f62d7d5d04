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
    let url = crate::helpers::fresh_database(dir.path(), "q").await;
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

/// Claims raced from several connection pools at once (as separate worker
/// processes would: on PostgreSQL the claim is one `FOR UPDATE SKIP
/// LOCKED` statement without the global write lock), with heartbeats of
/// the claimed jobs and cancellations of every third job in the same
/// race: no job is claimed twice (one attempt each, its lease owner the
/// one claimer that got it), a cancellation never ends a job a worker
/// holds (it stays `running` under that worker, its flag raised), and
/// every job is either claimed or cancelled while queued.
#[tokio::test]
async fn claims_raced_from_many_connections_are_exclusive() {
    let dir = tempfile::tempdir().unwrap();
    let url = crate::helpers::fresh_database(dir.path(), "race").await;
    let n = 150;
    let mut stores = Vec::new();
    for _ in 0..4 {
        stores.push(Store::connect(&url).await.unwrap());
    }
    let mut ids = Vec::new();
    for i in 0..n {
        ids.push(
            stores[0]
                .enqueue_job("test", &json!({ "i": i }), 3)
                .await
                .unwrap(),
        );
    }
    let start = std::sync::Arc::new(tokio::sync::Barrier::new(4 * 3 + 1));
    let mut tasks = Vec::new();
    for (p, store) in stores.iter().enumerate() {
        for w in 0..3 {
            let (store, start) = (store.clone(), start.clone());
            tasks.push(tokio::spawn(async move {
                let worker = format!("p{p}/w{w}");
                start.wait().await;
                let mut got = Vec::new();
                while let Some(j) = store.claim_next_job(&worker, 60_000).await.unwrap() {
                    let beat = store.heartbeat_job(j.id, &worker, 60_000, None).await;
                    assert!(
                        matches!(beat, Ok(pilcod::store::jobs::Heartbeat::Held { .. })),
                        "{worker} lost {} at once: {beat:?}",
                        j.id
                    );
                    got.push((j.id, worker.clone()));
                }
                got
            }));
        }
    }
    let canceller = {
        let (store, start, ids) = (stores[1].clone(), start.clone(), ids.clone());
        tokio::spawn(async move {
            start.wait().await;
            for id in ids.iter().step_by(3) {
                store.cancel_job(*id).await.unwrap();
            }
        })
    };
    let mut claimed = std::collections::HashMap::new();
    for t in tasks {
        for (id, worker) in t.await.unwrap() {
            assert!(
                claimed.insert(id, worker.clone()).is_none(),
                "job {id} claimed twice (again by {worker})"
            );
        }
    }
    canceller.await.unwrap();
    for (i, id) in ids.iter().enumerate() {
        let j = stores[0].get_job(*id).await.unwrap();
        match claimed.get(id) {
            Some(worker) => {
                assert_eq!(j.status, JobStatus::Running, "{j:?}");
                assert_eq!(j.attempts, 1, "{j:?}");
                assert_eq!(j.lease_owner.as_deref(), Some(worker.as_str()), "{j:?}");
                assert_eq!(j.cancel_requested, i % 3 == 0, "{j:?}");
            }
            None => {
                assert_eq!(j.status, JobStatus::Cancelled, "never claimed: {j:?}");
                assert_eq!(j.attempts, 0, "{j:?}");
                assert_eq!(i % 3, 0, "only cancelled jobs go unclaimed: {j:?}");
            }
        }
    }
    for s in &stores {
        s.close().await;
    }
}

/// PostgreSQL only: claims, heartbeats and releases never wait for the
/// global write lock ([`pilcod::store::PG_WRITE_LOCK`]), which the
/// read-check-write transactions (an enqueue, a cancellation) still take:
/// with another connection holding it, the first go through and the
/// second waits.
#[tokio::test]
async fn pg_claims_and_heartbeats_take_no_global_lock() {
    if !crate::helpers::on_postgres() {
        return;
    }
    use sqlx::Connection;
    let (_dir, store) = temp_store().await;
    let id = store.enqueue_job("test", &json!({}), 3).await.unwrap();
    let url = store_url(&store).await;
    let mut holder = sqlx::PgConnection::connect(&url).await.unwrap();
    let mut tx = holder.begin().await.unwrap();
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(pilcod::store::PG_WRITE_LOCK)
        .execute(&mut *tx)
        .await
        .unwrap();
    let quick = Duration::from_secs(5);
    let j = tokio::time::timeout(quick, store.claim_next_job("w", 60_000))
        .await
        .expect("the claim waited for the global lock")
        .unwrap()
        .unwrap();
    assert_eq!(j.id, id);
    let beat = tokio::time::timeout(quick, store.heartbeat_job(id, "w", 60_000, None))
        .await
        .expect("the heartbeat waited for the global lock")
        .unwrap();
    assert!(matches!(beat, pilcod::store::jobs::Heartbeat::Held { .. }));
    assert!(
        tokio::time::timeout(quick, store.release_job(id, "w"))
            .await
            .expect("the release waited for the global lock")
            .unwrap()
    );
    let cancel = tokio::time::timeout(Duration::from_millis(300), store.cancel_job(id)).await;
    assert!(cancel.is_err(), "a cancellation takes the global lock");
    tx.rollback().await.unwrap();
    assert_eq!(
        store.cancel_job(id).await.unwrap().status,
        JobStatus::Cancelled
    );
}

/// The URL of the database `store` is on (PostgreSQL).
async fn store_url(store: &Store) -> String {
    let db: String = sqlx::query_scalar("SELECT current_database()::text")
        .fetch_one(store.pool())
        .await
        .unwrap();
    let base = std::env::var(crate::helpers::PG_ENV).unwrap();
    let (url, _) = base.split_once('?').unwrap_or((&base, ""));
    let authority = url.find("://").map_or(0, |i| i + 3);
    let root = url[authority..]
        .find('/')
        .map_or(url, |i| &url[..authority + i]);
    format!("{root}/{db}")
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

/// Parts (issue 15, item 3; the protocol of a study's runs): a parent that
/// enqueued its children and parked holds no lease, so the reaper leaves it
/// alone however long its children take; the commit of the last child
/// queues it again, without counting a second attempt. Reference: the job
/// state machine in `store::jobs`' module docs.
#[tokio::test]
async fn a_parked_parent_is_woken_by_its_last_child() {
    use pilcod::store::jobs::{
        Progress, children_tx, complete_tx, enqueue_child_tx, wait_for_children_tx, wake_parent_tx,
    };
    let (_dir, store) = temp_store().await;
    let parent = store.enqueue_job("parent", &json!({}), 2).await.unwrap();
    let p = store.claim_next_job("wp", 1).await.unwrap().unwrap();
    assert_eq!((p.id, p.attempt), (parent, 1));
    let progress = |step| Progress {
        stage: "parts finished".into(),
        step,
        of: Some(2),
        value: None,
    };
    let mut tx = store.begin_write().await.unwrap();
    let mut kids = Vec::new();
    for i in 0..2 {
        kids.push(
            enqueue_child_tx(&mut tx, "child", &json!({ "i": i }), 3, Some(parent))
                .await
                .unwrap(),
        );
    }
    wait_for_children_tx(&mut tx, parent, "wp", &progress(0))
        .await
        .unwrap();
    let children = children_tx(&mut tx, parent).await.unwrap();
    assert_eq!(children.iter().map(|c| c.id).collect::<Vec<_>>(), kids);
    assert_eq!(children[1].payload, json!({ "i": 1 }));
    tx.commit().await.unwrap();

    // Parked: running, no lease; its 1 ms lease is long gone, yet the
    // reaper does not requeue (or fail) it.
    tokio::time::sleep(Duration::from_millis(20)).await;
    let r = store.requeue_expired().await.unwrap();
    assert!(r.requeued.is_empty() && r.failed.is_empty(), "{r:?}");
    let j = store.get_job(parent).await.unwrap();
    assert_eq!(j.status, JobStatus::Running);
    assert_eq!(j.lease_owner, None);
    assert_eq!(j.parent_id, None);

    for (k, &kid) in kids.iter().enumerate() {
        let c = store.claim_next_job("wc", 60_000).await.unwrap().unwrap();
        assert_eq!(c.id, kid, "children are claimed in order");
        assert_eq!(store.get_job(kid).await.unwrap().parent_id, Some(parent));
        let mut tx = store.begin_write().await.unwrap();
        complete_tx(&mut tx, kid, "wc", &json!({}), None)
            .await
            .unwrap();
        let last = k == kids.len() - 1;
        assert!(
            wake_parent_tx(&mut tx, parent, &progress(k as u64 + 1), last)
                .await
                .unwrap()
        );
        tx.commit().await.unwrap();
        let j = store.get_job(parent).await.unwrap();
        assert_eq!(j.progress.unwrap().step, k as u64 + 1);
        let want = if last {
            JobStatus::Queued
        } else {
            JobStatus::Running
        };
        assert_eq!(j.status, want);
    }
    // Claimed again for its final step, still on its first attempt.
    let p = store.claim_next_job("wp2", 60_000).await.unwrap().unwrap();
    assert_eq!((p.id, p.attempt), (parent, 1));
}

/// Cancelling a parked parent ends it at once (no worker holds it to see
/// the flag) and cancels its parts: a queued one at once, a running one by
/// its flag; a part that fails fails its parent and cancels the others.
#[tokio::test]
async fn parts_follow_their_parent_and_fail_it() {
    use pilcod::store::jobs::{Progress, enqueue_child_tx, wait_for_children_tx};
    let (_dir, store) = temp_store().await;
    let park = |store: Store, parts: usize| async move {
        let parent = store.enqueue_job("parent", &json!({}), 2).await.unwrap();
        let p = store.claim_next_job("wp", 60_000).await.unwrap().unwrap();
        assert_eq!(p.id, parent);
        let mut tx = store.begin_write().await.unwrap();
        let mut kids = Vec::new();
        for i in 0..parts {
            kids.push(
                enqueue_child_tx(&mut tx, "child", &json!({ "i": i }), 3, Some(parent))
                    .await
                    .unwrap(),
            );
        }
        wait_for_children_tx(&mut tx, parent, "wp", &Progress::default())
            .await
            .unwrap();
        tx.commit().await.unwrap();
        (parent, kids)
    };

    // Cancel: one part running, one queued.
    let (parent, kids) = park(store.clone(), 2).await;
    let c = store.claim_next_job("wc", 60_000).await.unwrap().unwrap();
    assert_eq!(c.id, kids[0]);
    let j = store.cancel_job(parent).await.unwrap();
    assert_eq!(j.status, JobStatus::Cancelled);
    let running = store.get_job(kids[0]).await.unwrap();
    assert_eq!(running.status, JobStatus::Running);
    assert!(running.cancel_requested);
    let queued = store.get_job(kids[1]).await.unwrap();
    assert_eq!(queued.status, JobStatus::Cancelled);
    assert!(
        store
            .finish_job(kids[0], "wc", JobStatus::Cancelled, None)
            .await
            .unwrap()
    );

    // Failure: the first part fails, the parent fails naming it, the other
    // part (queued) is cancelled.
    let (parent, kids) = park(store.clone(), 2).await;
    let c = store.claim_next_job("wc", 60_000).await.unwrap().unwrap();
    assert_eq!(c.id, kids[0]);
    assert!(
        store
            .finish_job(kids[0], "wc", JobStatus::Failed, Some("disk full"))
            .await
            .unwrap()
    );
    let p = store.get_job(parent).await.unwrap();
    assert_eq!(p.status, JobStatus::Failed);
    let err = p.error.unwrap();
    assert!(
        err.contains(&kids[0].to_string()) && err.contains("disk full"),
        "{err}"
    );
    assert_eq!(
        store.get_job(kids[1]).await.unwrap().status,
        JobStatus::Cancelled
    );
    // Nothing is left for a worker.
    assert!(store.claim_next_job("wc", 60_000).await.unwrap().is_none());
}

/// Both backends' unique violations are a `Conflict` of the store (the
/// reference: the primary key of `readiness_probe`, inserted twice).
#[tokio::test]
async fn unique_violations_are_conflicts() {
    let (_dir, store) = temp_store().await;
    let mut tx = store.begin_write().await.unwrap();
    let insert = "INSERT INTO readiness_probe (id, checked_at) VALUES (1, 'now')";
    sqlx::query(insert).execute(&mut *tx).await.unwrap();
    let err = sqlx::query(insert).execute(&mut *tx).await.unwrap_err();
    let err = pilcod::store::StoreError::from(err);
    assert!(
        matches!(err, pilcod::store::StoreError::Conflict(_)),
        "{err:?}"
    );
    drop(tx);
}

/// SQLite keeps today's durability through the `Any` driver: the file is
/// in WAL mode and the pool's connections commit with `synchronous = FULL`
/// (2), foreign keys enforced (reference: SQLite's PRAGMA documentation).
#[tokio::test]
async fn sqlite_connections_keep_wal_full_sync_and_foreign_keys() {
    if crate::helpers::on_postgres() {
        return;
    }
    let (_dir, store) = temp_store().await;
    let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(mode, "wal");
    let sync: i64 = sqlx::query_scalar("PRAGMA synchronous")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(sync, 2, "FULL");
    let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(fk, 1);
}
