//! How a JSON body is read, so that what the server takes is what the
//! OpenAPI document says (JSON Schema's data model, not serde's):
//!
//! - **objects are objects**: serde's derived structs (and internally
//!   tagged enums) also deserialize from a JSON array of their field values
//!   in order (`"train_budget": [null, null]`), which the document's
//!   `"type": "object"` rejects. Every request DTO is derived with
//!   `#[serde(remote = "Self")]` (its derive becomes an inherent
//!   `deserialize`) and [`objects_only!`] gives it the `Deserialize` that
//!   reads a JSON object only (an array is a 422 naming the field);
//! - **an integer is a number without a fractional part**: JSON Schema's
//!   `"type": "integer"` takes `422.0` and `4.22e2`, serde's integers only
//!   `422`. [`integral_numbers`] rewrites every integral number literal of
//!   a body as an integer literal before it is parsed, so every integer
//!   field takes it (the same value; a float field reads the integer as the
//!   same float). `422.5` stays a float and is a 422 where an integer is
//!   expected.

use std::marker::PhantomData;

use serde::Deserializer;
use serde::de::value::MapAccessDeserializer;
use serde::de::{MapAccess, Visitor};

/// A type whose serde derive is `#[serde(remote = "Self")]`: its derived
/// deserializer, which [`object`] calls on a JSON object only.
pub trait Derived<'de>: Sized {
    fn derived<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error>;
}

/// Deserializes `T` from a map (a JSON object) only, with `T`'s derived
/// deserializer.
pub fn object<'de, D: Deserializer<'de>, T: Derived<'de>>(d: D) -> Result<T, D::Error> {
    struct ObjectVisitor<T>(PhantomData<T>);
    impl<'de, T: Derived<'de>> Visitor<'de> for ObjectVisitor<T> {
        type Value = T;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an object")
        }
        fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
            T::derived(MapAccessDeserializer::new(map))
        }
    }
    d.deserialize_map(ObjectVisitor(PhantomData))
}

/// `Deserialize` from a JSON object only for each listed type, derived with
/// `#[serde(remote = "Self")]` (see the module doc). `serialize: T` also
/// restores `Serialize` (which `remote` turns into an inherent function
/// too) for a type that is both read and written.
#[macro_export]
macro_rules! objects_only {
    () => {};
    (serialize: $ty:ty $(, $($rest:tt)*)?) => {
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                <$ty>::serialize(self, s)
            }
        }
        $crate::objects_only!($ty $(, $($rest)*)?);
    };
    ($ty:ty $(, $($rest:tt)*)?) => {
        impl<'de> $crate::http::wire::Derived<'de> for $ty {
            fn derived<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                <$ty>::deserialize(d)
            }
        }
        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                $crate::http::wire::object(d)
            }
        }
        $crate::objects_only!($($($rest)*)?);
    };
}

/// The largest seed: seeds are `u64` in Rust, which the document states as
/// `format: int64` (utoipa's form for `u64`), i.e. at most 2^63 − 1.
pub const MAX_SEED: u64 = i64::MAX as u64;

/// `deserialize_with` for an optional seed (with `#[serde(default)]`): at
/// most [`MAX_SEED`], as the document's `int64` says.
pub fn seed<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
    use serde::Deserialize;
    use serde::de::Error;
    match Option::<u64>::deserialize(d)? {
        Some(s) if s > MAX_SEED => Err(D::Error::custom(format!(
            "{s} is above {MAX_SEED} (2^63 − 1: a seed is an int64)"
        ))),
        s => Ok(s),
    }
}

/// Rewrites every number literal of `body` that has a fraction or an
/// exponent and an integral value within the 64-bit integers (`422.0`,
/// `4.22e2`, `1e3`) as that integer (`422`), outside strings. In place
/// (padded with spaces, so error positions do not move) when the integer is
/// no longer than the literal, as it is for `N.0…`; a literal that grows
/// (`1e3`) rebuilds the body once. `-0.0` stays (its sign would be lost);
/// anything that is not valid JSON is left for the parser to report.
pub fn integral_numbers(body: &mut Vec<u8>) {
    let mut grows = false;
    let mut at = 0;
    while let Some((start, end)) = next_number(body, at) {
        if let Some(int) = integral(&body[start..end]) {
            if int.len() <= end - start {
                body[start..start + int.len()].copy_from_slice(int.as_bytes());
                body[start + int.len()..end].fill(b' ');
            } else {
                grows = true;
            }
        }
        at = end;
    }
    if !grows {
        return;
    }
    let mut out = Vec::with_capacity(body.len() + body.len() / 8);
    let mut at = 0;
    while let Some((start, end)) = next_number(body, at) {
        out.extend_from_slice(&body[at..start]);
        match integral(&body[start..end]) {
            Some(int) => out.extend_from_slice(int.as_bytes()),
            None => out.extend_from_slice(&body[start..end]),
        }
        at = end;
    }
    out.extend_from_slice(&body[at..]);
    *body = out;
}

/// The next number literal at or after `from` (a position outside strings)
/// that has a fraction or an exponent: its byte range. Strings are skipped
/// (with their escapes); other number literals too.
fn next_number(b: &[u8], from: usize) -> Option<(usize, usize)> {
    let mut i = from;
    while i < b.len() {
        match b[i] {
            b'"' => {
                i += 1;
                while i < b.len() && b[i] != b'"' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                i += 1;
            }
            b'-' | b'0'..=b'9' => {
                let start = i;
                while i < b.len() && matches!(b[i], b'-' | b'+' | b'.' | b'e' | b'E' | b'0'..=b'9')
                {
                    i += 1;
                }
                if b[start..i].iter().any(|c| matches!(c, b'.' | b'e' | b'E')) {
                    return Some((start, i));
                }
            }
            _ => i += 1,
        }
    }
    None
}

/// The integer literal of a JSON number literal with an integral value in
/// the 64-bit integers, or `None` (not a JSON number, not integral, out of
/// range, or −0).
fn integral(lit: &[u8]) -> Option<String> {
    if !is_json_number(lit) {
        return None;
    }
    let x: f64 = std::str::from_utf8(lit).ok()?.parse().ok()?;
    if !x.is_finite() || x.fract() != 0.0 || (x == 0.0 && x.is_sign_negative()) {
        return None;
    }
    // 2^64 and −2^63 are exact in f64; every integral f64 between them is
    // exactly one u64 or i64.
    if (0.0..18_446_744_073_709_551_616.0).contains(&x) {
        Some((x as u64).to_string())
    } else if (-9_223_372_036_854_775_808.0..0.0).contains(&x) {
        Some((x as i64).to_string())
    } else {
        None
    }
}

/// JSON's number grammar: `-? (0 | [1-9][0-9]*) (. [0-9]+)? ([eE] [+-]? [0-9]+)?`.
fn is_json_number(lit: &[u8]) -> bool {
    let mut i = 0;
    let digits = |i: &mut usize| {
        let s = *i;
        while *i < lit.len() && lit[*i].is_ascii_digit() {
            *i += 1;
        }
        *i > s
    };
    if lit.first() == Some(&b'-') {
        i += 1;
    }
    if lit.get(i) == Some(&b'0') {
        i += 1;
    } else if !digits(&mut i) {
        return false;
    }
    if lit.get(i) == Some(&b'.') {
        i += 1;
        if !digits(&mut i) {
            return false;
        }
    }
    if matches!(lit.get(i), Some(b'e' | b'E')) {
        i += 1;
        if matches!(lit.get(i), Some(b'+' | b'-')) {
            i += 1;
        }
        if !digits(&mut i) {
            return false;
        }
    }
    i == lit.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rewrite(s: &str) -> String {
        let mut b = s.as_bytes().to_vec();
        integral_numbers(&mut b);
        String::from_utf8(b).unwrap()
    }

    // JSON Schema's integers (zero fractional part, draft 2020-12 §6.1.1)
    // become integer literals; everything else is left as it was.
    #[test]
    fn integral_literals_become_integers() {
        assert_eq!(rewrite(r#"{"h": 422.0}"#), r#"{"h": 422  }"#);
        assert_eq!(rewrite(r#"{"h": 4.22e2}"#), r#"{"h": 422   }"#);
        assert_eq!(rewrite(r#"[1e3,-2.0,0.0]"#), r#"[1000,-2  ,0  ]"#);
        assert_eq!(
            rewrite(r#"[1.5, -0.0, 1e400, 1e20, 0.5e1]"#),
            r#"[1.5, -0.0, 1e400, 1e20, 5    ]"#
        );
        assert_eq!(
            rewrite(r#"{"s": "1.0 \" 2.0", "t": 3.0}"#),
            r#"{"s": "1.0 \" 2.0", "t": 3  }"#
        );
        assert_eq!(
            rewrite(r#"[01.0, 1., 2.0.0, -]"#),
            r#"[01.0, 1., 2.0.0, -]"#
        );
        assert_eq!(
            rewrite("[18446744073709549568.0]"),
            "[18446744073709549568  ]"
        );
        assert_eq!(
            rewrite("[-9.223372036854775808e18]"),
            "[-9223372036854775808    ]"
        );
        let n: Vec<usize> = serde_json::from_str(&rewrite("[422.0, 1e3]")).unwrap();
        assert_eq!(n, [422, 1000]);
        let x: Vec<f64> = serde_json::from_str(&rewrite("[0.1, 2.0, 1e300]")).unwrap();
        assert_eq!(x, [0.1, 2.0, 1e300]);
    }

    #[derive(Debug, PartialEq, serde::Deserialize)]
    #[serde(remote = "Self", deny_unknown_fields)]
    struct Pair {
        a: Option<u32>,
        b: Option<u32>,
    }
    crate::objects_only!(Pair);

    // A derived struct reads an object and no longer an array of its fields.
    #[test]
    fn objects_only_reject_arrays() {
        let p: Pair = serde_json::from_str(r#"{"a": 1}"#).unwrap();
        assert_eq!(
            p,
            Pair {
                a: Some(1),
                b: None
            }
        );
        let e = serde_json::from_str::<Pair>("[1, 2]").unwrap_err();
        assert!(e.to_string().contains("expected an object"), "{e}");
        assert!(serde_json::from_str::<Pair>(r#"{"c": 1}"#).is_err());
    }
}
