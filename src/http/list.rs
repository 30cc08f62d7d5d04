//! Lists: one envelope for every collection (`items`, newest first, and
//! `next_cursor` while more follow), paged by `limit` and an opaque
//! `cursor`, the same on every list endpoint.

use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

use super::error::{ApiError, ApiResult};
use super::extract::canonical_uuid;
use crate::store::{Page, PageRequest};

/// Items per page unless `limit` says otherwise.
pub const DEFAULT_LIMIT: i64 = 100;
/// Most items per page.
pub const MAX_LIMIT: i64 = super::bounds::MAX_LIST_LIMIT;

/// One page of a list, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct List<T> {
    pub items: Vec<T>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

impl<T> List<T> {
    /// The page with each item turned into its DTO.
    pub fn of<S>(page: Page<S>, mut dto: impl FnMut(S) -> ApiResult<T>) -> ApiResult<Self> {
        Ok(Self {
            items: page
                .items
                .into_iter()
                .map(&mut dto)
                .collect::<ApiResult<_>>()?,
            next_cursor: page.next.map(cursor_of),
        })
    }
}

/// Paging of a list without filters.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PageQuery {
    /// At most this many items (1 to 1000, default 100).
    pub limit: Option<i64>,
    /// `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

impl PageQuery {
    pub fn request(&self) -> ApiResult<PageRequest> {
        page_request(self.limit, self.cursor.as_deref())
    }
}

/// The cursor that continues after item `id` (opaque to clients).
fn cursor_of(id: Uuid) -> String {
    format!("c{}", id.simple())
}

fn parse_cursor(raw: &str) -> Option<Uuid> {
    let hex = raw.strip_prefix('c')?;
    if hex.len() != 32 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    Uuid::try_parse(hex).ok()
}

/// Checks `limit` (1 to [`MAX_LIMIT`]) and `cursor` (one this server gave).
pub fn page_request(limit: Option<i64>, cursor: Option<&str>) -> ApiResult<PageRequest> {
    let limit = limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(ApiError::bad_request(
            "invalid_query",
            format!("limit: must be 1 to {MAX_LIMIT}, got {limit}"),
        ));
    }
    let before = cursor
        .map(|c| {
            parse_cursor(c).ok_or_else(|| {
                ApiError::bad_request(
                    "invalid_query",
                    "cursor: not a cursor this server gave (use next_cursor of a page)",
                )
            })
        })
        .transpose()?;
    Ok(PageRequest { limit, before })
}

/// Checks an id filter (`dataset_id`, `model_id`): canonical form only.
pub fn id_filter(name: &str, raw: Option<&str>) -> ApiResult<Option<Uuid>> {
    raw.map(|r| {
        canonical_uuid(r).ok_or_else(|| {
            ApiError::bad_request(
                "invalid_query",
                format!("{name}: {r:?} is not an id (a UUID in the hyphenated form 8-4-4-4-12)"),
            )
        })
    })
    .transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    // A cursor round-trips, and nothing else is taken for one.
    #[test]
    fn cursors_round_trip_and_nothing_else_parses() {
        let id = Uuid::now_v7();
        assert_eq!(parse_cursor(&cursor_of(id)), Some(id));
        for bad in ["", "c", "x", &id.to_string(), &format!("c{id}"), "czz"] {
            assert_eq!(parse_cursor(bad), None, "{bad}");
        }
        assert!(page_request(Some(0), None).is_err());
        assert!(page_request(Some(MAX_LIMIT + 1), None).is_err());
        assert!(page_request(Some(MAX_LIMIT), None).is_ok());
        assert!(page_request(None, Some("nope")).is_err());
    }
}
