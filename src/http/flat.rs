//! Rollout uploads parsed straight into flat row-major buffers: a list of
//! number lists (`[[1, 2], [3, 4]]`) or a list of transitions becomes one
//! `Vec<f64>` per field, 8 bytes a number and no allocation per row, so an
//! upload's parsed form is smaller than its JSON text (a `Vec<Vec<f64>>`
//! costs 24 bytes of header and an allocation per row besides). Row
//! lengths are only recorded here; [`crate::http::validate::flat_rows`]
//! checks them against the dataset.

use std::fmt;

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};

/// Rows of numbers, row after row in `data`.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct FlatRows {
    pub data: Vec<f64>,
    pub rows: usize,
    /// The first row's length.
    first_len: usize,
    /// The first row whose length differs from the first row's: (index, length).
    ragged: Option<(usize, usize)>,
}

impl FlatRows {
    /// The first row that does not have `cols` numbers: (index, its length).
    pub fn mismatch(&self, cols: usize) -> Option<(usize, usize)> {
        if self.rows == 0 {
            None
        } else if self.first_len != cols {
            Some((0, self.first_len))
        } else {
            self.ragged
        }
    }

    fn push_row<'de, A: SeqAccess<'de>>(&mut self, mut seq: A) -> Result<(), A::Error> {
        let start = self.data.len();
        while let Some(v) = seq.next_element::<f64>()? {
            self.data.push(v);
        }
        let len = self.data.len() - start;
        if self.rows == 0 {
            self.first_len = len;
        } else if len != self.first_len && self.ragged.is_none() {
            self.ragged = Some((self.rows, len));
        }
        self.rows += 1;
        Ok(())
    }
}

impl<'de> Deserialize<'de> for FlatRows {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Rows;
        impl<'de> Visitor<'de> for Rows {
            type Value = FlatRows;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a list of lists of numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<FlatRows, A::Error> {
                let mut out = FlatRows::default();
                while seq.next_element_seed(Row(&mut out))?.is_some() {}
                Ok(out)
            }
        }
        d.deserialize_seq(Rows)
    }
}

/// One row appended to a [`FlatRows`].
struct Row<'a>(&'a mut FlatRows);

impl<'de> DeserializeSeed<'de> for Row<'_> {
    type Value = ();
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Row<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a list of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<(), A::Error> {
        self.0.push_row(seq)
    }
}

/// A list of transitions `{"state", "action", "next_state"}` (every field
/// required, no others), as three [`FlatRows`] with one row per transition.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct TransitionRows {
    pub states: FlatRows,
    pub actions: FlatRows,
    pub next_states: FlatRows,
}

impl TransitionRows {
    pub fn len(&self) -> usize {
        self.states.rows
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

const FIELDS: &[&str] = &["state", "action", "next_state"];

impl<'de> Deserialize<'de> for TransitionRows {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct List;
        impl<'de> Visitor<'de> for List {
            type Value = TransitionRows;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a list of transitions")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<TransitionRows, A::Error> {
                let mut out = TransitionRows::default();
                while seq.next_element_seed(Transition(&mut out))?.is_some() {}
                Ok(out)
            }
        }
        d.deserialize_seq(List)
    }
}

/// One transition appended to a [`TransitionRows`].
struct Transition<'a>(&'a mut TransitionRows);

impl<'de> DeserializeSeed<'de> for Transition<'_> {
    type Value = ();
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_struct("TransitionDto", FIELDS, self)
    }
}

impl<'de> Visitor<'de> for Transition<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a transition {state, action, next_state}")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let mut seen = [false; 3];
        while let Some(Field(i)) = map.next_key::<Field>()? {
            let rows = match i {
                0 => &mut self.0.states,
                1 => &mut self.0.actions,
                _ => &mut self.0.next_states,
            };
            if seen[i] {
                return Err(de::Error::duplicate_field(FIELDS[i]));
            }
            seen[i] = true;
            map.next_value_seed(Row(rows))?;
        }
        if let Some(i) = seen.iter().position(|s| !s) {
            return Err(de::Error::missing_field(FIELDS[i]));
        }
        Ok(())
    }
}

/// A transition's field name, as its index in [`FIELDS`] (no allocation).
struct Field(usize);

impl<'de> Deserialize<'de> for Field {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Name;
        impl Visitor<'_> for Name {
            type Value = Field;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("`state`, `action` or `next_state`")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Field, E> {
                FIELDS
                    .iter()
                    .position(|f| *f == v)
                    .map(Field)
                    .ok_or_else(|| E::unknown_field(v, FIELDS))
            }
        }
        d.deserialize_identifier(Name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_parse_flat_and_record_the_first_ragged_row() {
        let r: FlatRows = serde_json::from_str("[[1, 2], [3, 4.5], [5]]").unwrap();
        assert_eq!(r.data, vec![1.0, 2.0, 3.0, 4.5, 5.0]);
        assert_eq!(r.rows, 3);
        assert_eq!(r.mismatch(2), Some((2, 1)));
        assert_eq!(r.mismatch(3), Some((0, 2)));
        let ok: FlatRows = serde_json::from_str("[[1], [2]]").unwrap();
        assert_eq!(ok.mismatch(1), None);
        let empty: FlatRows = serde_json::from_str("[]").unwrap();
        assert_eq!((empty.rows, empty.mismatch(4)), (0, None));
        assert!(serde_json::from_str::<FlatRows>("[[1, \"a\"]]").is_err());
        assert!(serde_json::from_str::<FlatRows>("[1, 2]").is_err());
    }

    #[test]
    fn transitions_need_exactly_their_three_fields() {
        let t: TransitionRows = serde_json::from_str(
            r#"[{"state": [1, 2], "action": [3], "next_state": [4, 5]},
                {"next_state": [9, 10], "action": [8], "state": [6, 7]}]"#,
        )
        .unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.states.data, vec![1.0, 2.0, 6.0, 7.0]);
        assert_eq!(t.actions.data, vec![3.0, 8.0]);
        assert_eq!(t.next_states.data, vec![4.0, 5.0, 9.0, 10.0]);
        for bad in [
            r#"[{"state": [1], "action": [1]}]"#,
            r#"[{"state": [1], "action": [1], "next_state": [1], "x": 1}]"#,
            r#"[{"state": [1], "state": [1], "action": [1], "next_state": [1]}]"#,
        ] {
            let e = serde_json::from_str::<TransitionRows>(bad).unwrap_err();
            assert!(e.is_data(), "{bad}: {e}");
        }
    }
}
