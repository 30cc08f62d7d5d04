//! The committed OpenAPI document must match the code. To regenerate:
//! `cargo run -- openapi > api/openapi.json` (or run this test with
//! `PILCOD_UPDATE_OPENAPI=1`).

#[test]
fn committed_openapi_is_current() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/api/openapi.json");
    let current = pilcod::http::openapi::openapi_json();
    if std::env::var_os("PILCOD_UPDATE_OPENAPI").is_some() {
        std::fs::write(path, &current).expect("write api/openapi.json");
        return;
    }
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        committed == current,
        "api/openapi.json is stale: regenerate with `cargo run -- openapi > api/openapi.json` \
         or `PILCOD_UPDATE_OPENAPI=1 cargo test --test api openapi`"
    );
}
