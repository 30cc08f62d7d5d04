//! Cancel means cancel (issue 14, item 4): a training job reports its
//! optimiser's progress, stops between iterations when cancelled, and a
//! job whose cancellation was answered 200 never ends `succeeded`, wherever
//! in its run the cancel lands (10 %, 50 %, 90 % of its progress).

use std::time::{Duration, Instant};

use serde_json::json;

use crate::helpers::{spawn_app, trajectory};

#[tokio::test]
async fn cancelled_training_never_succeeds() {
    let app = spawn_app().await;
    let ds = app.create_dataset().await;
    for r in 0..4 {
        let (s, b) = app
            .post(
                &format!("/v1/datasets/{ds}/rollouts"),
                &trajectory(300, r + 1),
            )
            .await;
        assert_eq!(s, 201, "{b}");
    }
    let mut stopped_early = 0;
    for fraction in [0.1, 0.5, 0.9] {
        let (s, acc) = app
            .post(
                "/v1/models",
                &json!({"dataset_id": ds, "method": "standard",
                        "training": {"max_iters": 20, "restarts": 0}}),
            )
            .await;
        assert_eq!(s, 202, "{acc}");
        let job_id = acc["job"]["id"].as_str().unwrap().to_string();
        // Wait until the reported progress reaches the fraction.
        let start = Instant::now();
        let cancel = loop {
            let (_, job) = app.get(&format!("/v1/jobs/{job_id}")).await;
            if job["status"] == "succeeded" {
                break None;
            }
            let p = &job["progress"];
            if let (Some(step), Some(of)) = (p["step"].as_u64(), p["of"].as_u64())
                && of > 0
                && step as f64 >= fraction * of as f64
            {
                let r = app
                    .client
                    .post(app.url(&format!("/v1/jobs/{job_id}/cancel")))
                    .send()
                    .await
                    .unwrap();
                break Some((r.status().as_u16(), step, of));
            }
            assert!(start.elapsed() < Duration::from_secs(300), "{job}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        };
        let job = app.wait_job(&job_id, Duration::from_secs(300)).await;
        eprintln!(
            "cancel at {fraction}: {cancel:?} (status, step, of) → {}",
            job["status"]
        );
        match cancel {
            Some((200, step, of)) => {
                assert_eq!(job["status"], "cancelled", "{fraction}: {job}");
                let (_, m) = app
                    .get(&format!(
                        "/v1/models/{}",
                        acc["model"]["id"].as_str().unwrap()
                    ))
                    .await;
                assert_eq!(m["status"], "cancelled", "{m}");
                if step < of {
                    stopped_early += 1;
                }
            }
            Some((409, _, _)) | None => {
                assert_eq!(job["status"], "succeeded", "{fraction}: {job}");
            }
            Some((other, _, _)) => panic!("cancel answered {other}"),
        }
        if fraction == 0.1 {
            assert!(
                matches!(cancel, Some((200, _, _))),
                "a cancel at 10 % is accepted: {cancel:?}"
            );
        }
    }
    assert!(
        stopped_early >= 1,
        "at least the 10 % cancel stops mid-training"
    );
    app.shutdown().await;
}
