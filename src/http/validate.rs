//! Validation at the edge: JSON values become checked domain values here,
//! with messages naming the offending field. JSON cannot carry NaN or ±∞,
//! but it can carry numbers so large that the numerics would overflow, so
//! every number must also lie within ±[`MAX_ABS`].

use nalgebra::{DMatrix, DVector};

use super::error::{ApiError, ApiResult};
use crate::store::Matrix;

/// Largest magnitude accepted for any number in states, actions, means and
/// covariances. Larger values square to beyond f64's range in the kernels.
pub const MAX_ABS: f64 = 1e15;

/// Checks one number.
pub fn number(field: &str, v: f64) -> ApiResult<f64> {
    if !v.is_finite() {
        return Err(ApiError::invalid(
            "non_finite",
            format!("{field}: {v} is not a finite number"),
        ));
    }
    if v.abs() > MAX_ABS {
        return Err(ApiError::invalid(
            "out_of_range",
            format!("{field}: {v:e} is out of range (|value| ≤ {MAX_ABS:e})"),
        ));
    }
    Ok(v)
}

/// Checks a number that must be strictly positive.
pub fn positive(field: &str, v: f64) -> ApiResult<f64> {
    number(field, v)?;
    if v <= 0.0 {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: must be > 0, got {v}"),
        ));
    }
    Ok(v)
}

/// Checks a vector's length and entries.
pub fn vector(field: &str, v: &[f64], len: usize, what: &str) -> ApiResult<DVector<f64>> {
    if v.len() != len {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!("{field}: has {} values, {what} expects {len}", v.len()),
        ));
    }
    for (i, x) in v.iter().enumerate() {
        number(&format!("{field}[{i}]"), *x)?;
    }
    Ok(DVector::from_column_slice(v))
}

/// Checks a list of rows: `rows` rows (if given) of `cols` numbers each.
pub fn rows(
    field: &str,
    data: &[Vec<f64>],
    rows: Option<usize>,
    cols: usize,
    what: &str,
) -> ApiResult<Matrix> {
    if let Some(n) = rows
        && data.len() != n
    {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!("{field}: has {} rows, expected {n}", data.len()),
        ));
    }
    for (i, row) in data.iter().enumerate() {
        if row.len() != cols {
            return Err(ApiError::invalid(
                "invalid_shape",
                format!(
                    "{field}[{i}]: has {} values, {what} expects {cols}",
                    row.len()
                ),
            ));
        }
        for (j, x) in row.iter().enumerate() {
            number(&format!("{field}[{i}][{j}]"), *x)?;
        }
    }
    Ok(Matrix::from_rows(data, cols))
}

/// Checks rows parsed flat (an upload): each of `cols` numbers; `field(i)`
/// names row i (e.g. `states[3]` or `transitions[3].state`). The buffer
/// becomes the matrix without a copy.
pub fn flat_rows(
    rows: super::flat::FlatRows,
    cols: usize,
    field: &dyn Fn(usize) -> String,
    what: &str,
) -> ApiResult<Matrix> {
    if let Some((i, len)) = rows.mismatch(cols) {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!("{}: has {len} values, {what} expects {cols}", field(i)),
        ));
    }
    for (k, x) in rows.data.iter().enumerate() {
        if !x.is_finite() || x.abs() > MAX_ABS {
            number(&format!("{}[{}]", field(k / cols), k % cols), *x)?;
        }
    }
    Ok(Matrix {
        rows: rows.rows,
        cols,
        data: rows.data,
    })
}

/// Checks a covariance matrix: `dim` × `dim`, finite, symmetric (to a
/// relative 1e-8) and positive semi-definite (Cholesky of s + εI with
/// ε = 1e-10 · max(1, max diag) must succeed, so singular but PSD
/// covariances, such as a point mass, pass). Returns it symmetrised.
pub fn covariance(field: &str, data: &[Vec<f64>], dim: usize) -> ApiResult<DMatrix<f64>> {
    let m = rows(field, data, Some(dim), dim, "a covariance")?;
    let mut s = m.to_dmatrix();
    let scale = s.iter().fold(1.0f64, |a, v| a.max(v.abs()));
    for i in 0..dim {
        for j in (i + 1)..dim {
            let (a, b) = (s[(i, j)], s[(j, i)]);
            if (a - b).abs() > 1e-8 * scale {
                return Err(ApiError::invalid(
                    "not_symmetric",
                    format!("{field}: not symmetric: [{i}][{j}] = {a} but [{j}][{i}] = {b}"),
                ));
            }
        }
        if s[(i, i)] < 0.0 {
            return Err(ApiError::invalid(
                "not_psd",
                format!(
                    "{field}: not positive semi-definite: diagonal [{i}][{i}] = {} < 0",
                    s[(i, i)]
                ),
            ));
        }
    }
    s = (&s + s.transpose()) * 0.5;
    let max_diag = (0..dim).fold(1.0f64, |a, i| a.max(s[(i, i)]));
    let jittered = &s + DMatrix::identity(dim, dim) * (1e-10 * max_diag);
    if jittered.cholesky().is_none() {
        return Err(ApiError::invalid(
            "not_psd",
            format!("{field}: not positive semi-definite (Cholesky failed)"),
        ));
    }
    Ok(s)
}

pub use super::bounds::MAX_NAME_CHARS;

/// Checks a name: trimmed, 1 to [`MAX_NAME_CHARS`] characters, no NUL.
pub fn name(field: &str, raw: &str) -> ApiResult<String> {
    // The limit counts what was sent (the document's `maxLength`); the
    // name kept is trimmed, and must not be blank.
    let chars = raw.chars().count();
    let name = raw.trim();
    if name.is_empty() || chars > MAX_NAME_CHARS {
        return Err(ApiError::invalid(
            "invalid_value",
            format!(
                "{field}: must have 1 to {MAX_NAME_CHARS} characters, not all whitespace, has {chars}"
            ),
        ));
    }
    if name.contains('\0') {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: must not contain NUL characters"),
        ));
    }
    Ok(name.to_string())
}

/// [`name`] as the document's `pattern`: no NUL, and at least one
/// character that is not whitespace (Rust's `char::is_whitespace`, which
/// `trim` removes, spelled out: regex engines disagree on `\s`).
pub const NAME_PATTERN: &str = concat!(
    r"^[^\u0000]*",
    r"[^\u0000\t\n\u000b\u000c\r \u0085\u00a0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000]",
    r"[^\u0000]*$"
);

/// Checks that `n` does not exceed a configured limit.
pub fn at_least_one(field: &str, n: usize) -> ApiResult<()> {
    if n == 0 {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: must be at least 1"),
        ));
    }
    Ok(())
}

pub fn limit(field: &str, n: usize, max: usize) -> ApiResult<()> {
    if n > max {
        return Err(ApiError::invalid(
            "limit_exceeded",
            format!("{field}: {n} exceeds the limit of {max}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`NAME_PATTERN`] and [`name`] agree on samples (the crate has no
    /// regex engine; the samples' matching was checked with Python's `re`,
    /// which scripts/schemathesis.sh's generator uses).
    #[test]
    fn the_name_pattern_is_what_name_takes() {
        for ok in ["pendulum", " a ", "x\u{1c}", "\u{feff}"] {
            assert!(name("n", ok).is_ok(), "{ok:?} matches but is refused");
        }
        for bad in ["", " ", "\t\n", "\u{a0}\u{3000}", "a\0b", "\u{85}"] {
            assert!(name("n", bad).is_err(), "{bad:?} is taken");
        }
        // The limit counts what was sent, surrounding spaces too.
        assert!(name("n", &"a".repeat(MAX_NAME_CHARS)).is_ok());
        assert!(name("n", &format!(" {}", "a".repeat(MAX_NAME_CHARS))).is_err());
    }
}
