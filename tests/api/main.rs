//! Integration tests against the real server: each test starts pilcod on
//! 127.0.0.1:0 with a fresh temporary SQLite file and talks HTTP to it
//! (zero2prod's `tests/api/helpers.rs` pattern). One test binary, so the
//! suite links once.
//!
//! The same suite runs on PostgreSQL when `PILCOD_TEST_DATABASE_URL`
//! names a cluster (`.ci/run` starts a throwaway one): every test that
//! starts its server with [`helpers::spawn_app_with`] (or takes its URL
//! from [`helpers::fresh_database`]) then gets a database of its own on
//! that cluster instead of a file. Tests about SQLite itself (a read-only
//! file, file descriptors, the crash tests that SIGKILL a server on one
//! file) keep their file.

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
