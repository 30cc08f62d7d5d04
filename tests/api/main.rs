//! Integration tests against the real server: each test starts pilcod on
//! 127.0.0.1:0 with a fresh temporary SQLite file and talks HTTP to it
//! (zero2prod's `tests/api/helpers.rs` pattern). One test binary, so the
//! suite links once.

mod helpers;

mod agreement;
mod auth;
mod bad_input;
mod cancel;
mod concurrency;
mod conventions;
mod crash;
mod dashboard;
mod datasets;
mod deletion;
mod events;
mod experiments;
mod hostile;
mod jobs;
mod models;
mod openapi;
mod policies;
mod relations;
mod resume;
mod shape;
mod studies;
mod workers;
