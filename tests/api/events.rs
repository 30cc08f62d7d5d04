//! Live progress (issue 16, item 1): the Server-Sent Events stream of a
//! real experiment job read over a real socket until the server closes it,
//! the stream behind bearer tokens with the dashboard's cookie (what a
//! browser's EventSource can send), `ETag`/`If-None-Match` on a job, and
//! `updated_since` on the job list. Reference: the SSE format of the HTML
//! Living Standard §9.2 (events separated by a blank line, `event:`,
//! `data:`, `id:` fields, `:` comments) and RFC 9110 §13.1.2 / §15.4.5.

use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::helpers::{TestApp, spawn_app, spawn_app_with};

/// One event of the stream: its name and its data parsed as JSON.
#[derive(Debug)]
struct Sse {
    event: String,
    data: Value,
    id: Option<String>,
}

/// Parses complete events out of `buf` (leaving a partial one), per the
/// HTML standard's event-stream interpretation (comments skipped).
fn take_events(buf: &mut String, out: &mut Vec<Sse>, comments: &mut usize) {
    while let Some(end) = buf.find("\n\n") {
        let block: String = buf.drain(..end + 2).collect();
        let (mut event, mut data, mut id) = ("message".to_string(), String::new(), None);
        let mut any = false;
        for line in block.lines() {
            if line.starts_with(':') {
                *comments += 1;
                continue;
            }
            let (field, value) = line.split_once(':').unwrap_or((line, ""));
            let value = value.strip_prefix(' ').unwrap_or(value);
            any = true;
            match field {
                "event" => event = value.to_string(),
                "data" => {
                    if !data.is_empty() {
                        data.push('\n');
                    }
                    data.push_str(value)
                }
                "id" => id = Some(value.to_string()),
                _ => {}
            }
        }
        if any {
            let data = serde_json::from_str(&data).unwrap_or(Value::String(data));
            out.push(Sse { event, data, id });
        }
    }
}

/// Reads the whole stream (until the server closes it) within `limit`.
async fn read_stream(r: reqwest::Response, limit: Duration) -> (Vec<Sse>, usize) {
    let mut r = r;
    let start = Instant::now();
    let (mut buf, mut events, mut comments) = (String::new(), Vec::new(), 0);
    loop {
        let left = limit.saturating_sub(start.elapsed());
        let chunk = tokio::time::timeout(left, r.chunk())
            .await
            .expect("the stream did not close in time")
            .expect("read");
        let Some(chunk) = chunk else { break };
        buf.push_str(std::str::from_utf8(&chunk).expect("utf-8"));
        take_events(&mut buf, &mut events, &mut comments);
    }
    assert!(buf.trim().is_empty(), "a partial event at the end: {buf:?}");
    (events, comments)
}

/// `GET /v1/jobs/{job}/events`, its answer as it starts.
async fn open_events(app: &TestApp, job: &dyn std::fmt::Display) -> reqwest::Response {
    app.client
        .get(app.url(&format!("/v1/jobs/{job}/events")))
        .send()
        .await
        .unwrap()
}

async fn small_experiment(app: &TestApp) -> String {
    let (s, acc) = app
        .post(
            "/v1/experiments",
            // Long enough (about a second or more) for progress to move
            // between reads at the 50 ms progress interval.
            &json!({"system": "pendulum", "method": "integral", "iterations": 4, "seed": 3,
                    "horizon": 30, "centres": 10,
                    "policy_budget": {"line_searches": 30, "evaluations": 80},
                    "train_budget": {"line_searches": 60}}),
        )
        .await;
    assert_eq!(s, 202, "{acc}");
    acc["job"]["id"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn the_event_stream_follows_a_job_to_its_end_and_closes() {
    let app = spawn_app().await;
    let job = small_experiment(&app).await;
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{job}/events")))
        .header("accept", "text/event-stream")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    assert!(
        r.headers()["cache-control"]
            .to_str()
            .unwrap()
            .contains("no-cache")
    );
    let (events, _) = read_stream(r, Duration::from_secs(300)).await;
    let names: Vec<&str> = events.iter().map(|e| e.event.as_str()).collect();
    eprintln!("{} events: {:?}", events.len(), names);

    // First the job as it was, last its end; nothing after the end.
    assert_eq!(names[0], "status", "{names:?}");
    assert_eq!(events[0].data["id"], job.as_str());
    assert_eq!(*names.last().unwrap(), "end", "{names:?}");
    assert_eq!(names.iter().filter(|n| **n == "end").count(), 1);
    let end = &events.last().unwrap().data;
    assert_eq!(end["status"], "succeeded", "{end}");
    assert!(end["result"]["experiment_id"].is_string(), "{end}");
    // The end is what GET says.
    let (_, got) = app.get(&format!("/v1/jobs/{job}")).await;
    assert_eq!(got["status"], end["status"]);
    assert_eq!(got["result"], end["result"]);
    // Status changes were seen (queued or running first, then the end), and
    // progress moved while it ran: several distinct progress events, each
    // with step ≤ of.
    let statuses: Vec<&str> = events
        .iter()
        .filter(|e| e.event == "status")
        .map(|e| e.data["status"].as_str().unwrap())
        .collect();
    assert!(statuses.contains(&"running"), "{statuses:?}");
    let progress: Vec<&Value> = events
        .iter()
        .filter(|e| e.event == "progress")
        .map(|e| &e.data)
        .collect();
    assert!(progress.len() >= 2, "{progress:?}");
    for w in progress.windows(2) {
        assert_ne!(w[0], w[1], "a progress event repeated the last one");
    }
    for p in &progress {
        assert!(p["stage"].is_string(), "{p}");
        if let Some(of) = p["of"].as_u64() {
            assert!(p["step"].as_u64().unwrap() <= of, "{p}");
        }
    }
    // Ids increase from 0.
    let ids: Vec<u64> = events
        .iter()
        .map(|e| e.id.as_deref().unwrap().parse().unwrap())
        .collect();
    assert_eq!(ids, (0..events.len() as u64).collect::<Vec<_>>());

    // A finished job: its status, its last progress and its end at once,
    // then the close.
    let r = open_events(&app, &job).await;
    let (again, _) = read_stream(r, Duration::from_secs(10)).await;
    let names: Vec<&str> = again.iter().map(|e| e.event.as_str()).collect();
    assert_eq!(names, ["status", "progress", "end"]);

    // Unknown and malformed ids are 404 in the error shape.
    let (s, e) = app
        .get(&format!("/v1/jobs/{}/events", uuid::Uuid::now_v7()))
        .await;
    assert_eq!(s, 404, "{e}");
    assert_eq!(e["error"]["code"], "not_found");
    let (s, _) = app.get("/v1/jobs/nope/events").await;
    assert_eq!(s, 404);
    app.shutdown().await;
}

#[tokio::test]
async fn a_cancelled_job_ends_the_stream_with_its_status() {
    // No workers: the job stays queued until cancelled.
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let job = app.queued_job().await;
    let r = open_events(&app, &job).await;
    assert_eq!(r.status(), 200);
    let reader = tokio::spawn(read_stream(r, Duration::from_secs(30)));
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (s, j) = app
        .post(&format!("/v1/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200, "{j}");
    let (events, _) = reader.await.unwrap();
    let names: Vec<&str> = events.iter().map(|e| e.event.as_str()).collect();
    assert_eq!(names, ["status", "status", "end"], "{events:?}");
    assert_eq!(events[0].data["status"], "queued");
    assert_eq!(events[2].data["status"], "cancelled");
    app.shutdown().await;
}

#[tokio::test]
async fn streams_beyond_the_cap_get_503_until_one_closes() {
    // One stream allowed, no workers: the jobs stay queued until cancelled.
    let app = spawn_app_with(|c| {
        c.workers = Some(0);
        c.max_event_streams = 1;
    })
    .await;
    let first = app.queued_job().await;
    let second = app.queued_job().await;
    let open = |job: uuid::Uuid| {
        app.client
            .get(app.url(&format!("/v1/jobs/{job}/events")))
            .send()
    };
    let r = open(first).await.unwrap();
    assert_eq!(r.status(), 200);
    let reader = tokio::spawn(read_stream(r, Duration::from_secs(30)));

    // The cap is on open streams, whichever job they watch.
    let full = open(second).await.unwrap();
    assert_eq!(full.status(), 503);
    assert_eq!(full.headers()["retry-after"], "1");
    let body: Value = full.json().await.unwrap();
    assert_eq!(body["error"]["code"], "busy", "{body}");

    // Cancelling the first job ends its stream, which frees the slot.
    let (s, j) = app
        .post(&format!("/v1/jobs/{first}/cancel"), &json!({}))
        .await;
    assert_eq!(s, 200, "{j}");
    let (events, _) = reader.await.unwrap();
    assert_eq!(events.last().unwrap().event, "end", "{events:?}");
    let start = Instant::now();
    loop {
        let r = open(second).await.unwrap();
        if r.status() == 200 {
            break;
        }
        assert_eq!(r.status(), 503);
        assert!(start.elapsed() < Duration::from_secs(5), "slot never freed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.shutdown().await;
}

#[tokio::test]
async fn the_stream_closes_when_the_server_shuts_down() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let job = app.queued_job().await;
    let r = open_events(&app, &job).await;
    let reader = tokio::spawn(read_stream(r, Duration::from_secs(30)));
    tokio::time::sleep(Duration::from_millis(200)).await;
    let start = Instant::now();
    app.shutdown().await;
    // Well within the 5 s grace: the open stream did not hold shutdown up.
    assert!(
        start.elapsed() < Duration::from_secs(3),
        "{:?}",
        start.elapsed()
    );
    let (events, _) = reader.await.unwrap();
    assert_eq!(events.len(), 1, "{events:?}");
}

#[tokio::test]
async fn an_unchanged_job_is_304_and_the_list_polls_by_update_time() {
    let app = spawn_app_with(|c| c.workers = Some(0)).await;
    let a = app.queued_job().await;
    let url = app.url(&format!("/v1/jobs/{a}"));
    let r = app.client.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    assert!(etag.starts_with('"') && etag.ends_with('"'), "{etag}");
    let before: Value = r.json().await.unwrap();

    let r = app
        .client
        .get(&url)
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 304);
    assert_eq!(r.headers()["etag"].to_str().unwrap(), etag);
    assert!(r.bytes().await.unwrap().is_empty());
    // A list of tags, a weak one, `*`: all match (RFC 9110 weak comparison).
    for inm in [format!("\"x\", {etag}"), format!("W/{etag}"), "*".into()] {
        let r = app
            .client
            .get(&url)
            .header("if-none-match", inm.as_str())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 304, "{inm}");
    }
    let r = app
        .client
        .get(&url)
        .header("if-none-match", "\"other\"")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);

    // A change (cancel) changes the tag: the old one is 200 again.
    tokio::time::sleep(Duration::from_millis(5)).await;
    let (s, _) = app.post(&format!("/v1/jobs/{a}/cancel"), &json!({})).await;
    assert_eq!(s, 200);
    let r = app
        .client
        .get(&url)
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_ne!(r.headers()["etag"].to_str().unwrap(), etag);
    let after: Value = r.json().await.unwrap();
    assert_eq!(after["status"], "cancelled");

    // updated_since: at `a`'s last update it comes again; after it, only
    // what changed since (a new job `b`).
    tokio::time::sleep(Duration::from_millis(5)).await;
    let b = app.queued_job().await;
    let ids = |v: &Value| -> Vec<String> {
        v["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|j| j["id"].as_str().unwrap().to_string())
            .collect()
    };
    let since = |t: &str| format!("/v1/jobs?updated_since={}", urlencode(t));
    let t_a = after["updated_at"].as_str().unwrap();
    let (s, l) = app.get(&since(t_a)).await;
    assert_eq!(s, 200, "{l}");
    assert_eq!(ids(&l), [b.to_string(), a.to_string()]);
    let (_, jb) = app.get(&format!("/v1/jobs/{b}")).await;
    let (s, l) = app.get(&since(jb["updated_at"].as_str().unwrap())).await;
    assert_eq!(s, 200);
    assert_eq!(ids(&l), [b.to_string()]);
    // Other offsets denote the same instant.
    let (_, l) = app
        .get(&since(before["created_at"].as_str().unwrap()))
        .await;
    assert_eq!(ids(&l).len(), 2);
    let (_, l) = app.get(&since("2999-01-01T01:00:00+01:00")).await;
    assert!(ids(&l).is_empty());
    let (_, l) = app
        .get(&format!("{}&status=queued", since("2000-01-01T00:00:00Z")))
        .await;
    assert_eq!(ids(&l), [b.to_string()]);
    for bad in ["yesterday", "2026-13-01T00:00:00Z", ""] {
        let (s, e) = app.get(&since(bad)).await;
        assert_eq!(s, 400, "{bad}: {e}");
        assert!(
            e["error"]["message"]
                .as_str()
                .unwrap()
                .contains("updated_since"),
            "{e}"
        );
    }
    app.shutdown().await;
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

#[tokio::test]
async fn with_tokens_the_stream_takes_the_login_cookie() {
    const TOKEN: &str = "dash-token-1";
    let app = spawn_app_with(|c| {
        c.workers = Some(0);
        c.api_token = vec![TOKEN.into()];
    })
    .await;
    let job = app.queued_job().await;
    let events = app.url(&format!("/v1/jobs/{job}/events"));
    // No token: 401; a wrong cookie: 401.
    let r = app.client.get(&events).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let r = app
        .client
        .get(&events)
        .header("cookie", "pilcod_token=wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);

    // The login form: a wrong token is 401 with the form again, the right
    // one sets the cookie and sends the browser on (303, local paths only).
    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let login = app.url("/ui/login");
    let r = no_redirect
        .post(&login)
        .form(&[("token", "wrong"), ("next", "/")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert!(r.headers().get("set-cookie").is_none());
    let r = no_redirect
        .post(&login)
        .form(&[("token", TOKEN), ("next", "//evil.example/")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    assert_eq!(r.headers()["location"], "/");
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(
        cookie.starts_with(&format!("pilcod_token={TOKEN};")),
        "{cookie}"
    );
    for attr in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(cookie.contains(attr), "{cookie}");
    }
    let pair = cookie.split(';').next().unwrap().to_string();

    // The cookie opens the stream (and the rest of /v1 for reading).
    let r = app
        .client
        .get(&events)
        .header("cookie", format!("other=1; {pair}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    drop(r);
    // A write with the cookie: only from this server's own pages.
    let cancel = app.url(&format!("/v1/jobs/{job}/cancel"));
    let r = app
        .client
        .post(&cancel)
        .header("cookie", &pair)
        .header("origin", "http://evil.example")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let r = app
        .client
        .post(&cancel)
        .header("cookie", &pair)
        .header("origin", format!("http://{}", app.addr))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // The header still works, and wins over a bad cookie.
    let r = app
        .client
        .get(&events)
        .bearer_auth(TOKEN)
        .header("cookie", "pilcod_token=wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let (evs, _) = read_stream(r, Duration::from_secs(10)).await;
    assert_eq!(evs.last().unwrap().data["status"], "cancelled");
    app.shutdown().await;
}
