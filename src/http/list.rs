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
    #[param(schema_with = cursor_schema)]
    pub cursor: Option<String>,
}

impl PageQuery {
    pub fn request(&self) -> ApiResult<PageRequest> {
        page_request(self.limit, self.cursor.as_deref())
    }
}

/// What a cursor looks like: `c` and an item's id as 32 lowercase hex
/// digits, or empty (the same as none). Every string of this form is a
/// position in a list, the items older than that id (a cursor of a deleted
/// item is still a position; one past the oldest gives an empty page), so
/// the document's pattern and [`parse_cursor`] agree exactly.
pub const CURSOR_PATTERN: &str = "^(c[0-9a-f]{32})?$";
/// The longest cursor (also in the document: a generator honouring `$`
/// loosely could otherwise add a trailing newline).
pub const CURSOR_MAX_LEN: usize = 33;

/// The schema of every `cursor` parameter.
pub fn cursor_schema() -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .pattern(Some(CURSOR_PATTERN))
        .max_length(Some(CURSOR_MAX_LEN))
        .description(Some(
            "`next_cursor` of the previous page (empty: the first page)",
        ))
        .build()
}

/// The cursor that continues after item `id` (opaque to clients).
fn cursor_of(id: Uuid) -> String {
    format!("c{}", id.simple())
}

/// The position a cursor names, `Ok(None)` for the empty cursor; `Err` for
/// a string not of [`CURSOR_PATTERN`]'s form.
fn parse_cursor(raw: &str) -> Result<Option<Uuid>, ()> {
    if raw.is_empty() {
        return Ok(None);
    }
    let hex = raw.strip_prefix('c').ok_or(())?;
    let lower_hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
    if hex.len() != 32 || !hex.bytes().all(lower_hex) {
        return Err(());
    }
    Uuid::try_parse(hex).map(Some).map_err(|_| ())
}

/// Checks `limit` (1 to [`MAX_LIMIT`]) and `cursor` (of [`CURSOR_PATTERN`]'s
/// form; empty is none).
pub fn page_request(limit: Option<i64>, cursor: Option<&str>) -> ApiResult<PageRequest> {
    let limit = limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(ApiError::bad_request(
            "invalid_query",
            format!("limit: must be 1 to {MAX_LIMIT}, got {limit}"),
        ));
    }
    let before = match cursor.map(parse_cursor) {
        None => None,
        Some(Ok(before)) => before,
        Some(Err(())) => {
            return Err(ApiError::bad_request(
                "invalid_query",
                format!(
                    "cursor: not a cursor (use next_cursor of a page; the form is {CURSOR_PATTERN})"
                ),
            ));
        }
    };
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

    // A cursor round-trips, the empty one is none, and nothing outside
    // CURSOR_PATTERN is taken for one (uppercase hex included: the pattern
    // is lowercase).
    #[test]
    fn cursors_round_trip_and_nothing_else_parses() {
        let id = Uuid::now_v7();
        let c = cursor_of(id);
        assert_eq!(parse_cursor(&c), Ok(Some(id)));
        assert!(c.len() <= CURSOR_MAX_LEN);
        assert_eq!(parse_cursor(""), Ok(None));
        let upper = c.to_uppercase().replacen('C', "c", 1);
        let newline = format!("{c}\n");
        for bad in [
            "c",
            "x",
            &id.to_string(),
            &format!("c{id}"),
            "czz",
            &upper,
            &newline,
        ] {
            assert_eq!(parse_cursor(bad), Err(()), "{bad}");
        }
        assert!(page_request(Some(0), None).is_err());
        assert!(page_request(Some(MAX_LIMIT + 1), None).is_err());
        assert!(page_request(Some(MAX_LIMIT), None).is_ok());
        assert!(page_request(None, Some("nope")).is_err());
    }
}
