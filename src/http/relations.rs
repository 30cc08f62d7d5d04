//! A position–velocity pair's relation at the edge (the paper's eq. 7,
//! section III-C; [`crate::core::relations::relation`]): the one DTO the API
//! takes it in, checked into the core's [`Relation`].
//!
//! Accepted shapes (each pair's reconstructed member follows it):
//!
//! - `"trapezoid"`: eq. 8, Δp = (Δt/2)(v_t + v_{t+1}) (the default);
//! - `"semi_implicit_euler"`: Δp = Δt v_{t+1} = Δt v_t + Δt Δv;
//! - `"euler"`: Δp = Δt v_t (not invertible: integral reconstruction only);
//! - `"learned"`: Δp = a Δt v_t + b Δt Δv, (a, b) fitted to the training data
//!   by least squares (reported with standard errors), then used like a
//!   fixed relation;
//! - `{"learned": {"states": [i, …], "actions": [j, …]}}`: the same with
//!   extra terms c_i x_t,i and d_j u_t,j (non-angle states other than the
//!   velocity);
//! - `{"linear": {"state": [D], "action": [U], "change": [D]}}`: M's row of
//!   the reconstructed member directly, Δr = state·x_t + action·u_t +
//!   change·Δx, where `change` holds 0 at every reconstructed state (its
//!   change is not in ξ).

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ApiResult};
use super::validate;
use crate::core::relations::{LearnedTerms, LinearRow, Relation};

/// A pair's relation: `"trapezoid"` (eq. 8, default), `"semi_implicit_euler"`
/// (Δp = Δt v_{t+1}), `"euler"` (Δp = Δt v_t), `"learned"` (Δp = a Δt v_t +
/// b Δt Δv fitted by least squares), `{"learned": {"states": [i…],
/// "actions": [j…]}}` (learned with extra terms on those non-angle states
/// and actions), or `{"linear": {"state": [D numbers], "action": [U],
/// "change": [D]}}` (M's row of the reconstructed member over x_t, u_t and
/// the state changes; `change` is 0 at reconstructed states).
///
/// The schema is written by hand (below) from [`Relation::NAMES`] and the
/// two objects' field structs, so that it is exactly what
/// [`Deserialize`] and [`RelationDto::validate`] take.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum RelationDto {
    /// `trapezoid`, `semi_implicit_euler`, `euler` or `learned`.
    Named(String),
    /// `{"linear": {"state": [D], "action": [U], "change": [D]}}`.
    Linear { linear: LinearRow },
    /// `{"learned": {"states": [i…], "actions": [j…]}}`.
    Learned { learned: LearnedTerms },
}

/// `linear`: M's row of the reconstructed member over x_t (`state`, D
/// numbers), u_t (`action`, U) and the state changes (`change`, D; 0 at
/// reconstructed states).
#[derive(Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
#[schema(example = json!({"state": [0.05, 0.0], "action": [0.0], "change": [0.05, 0.0]}))]
pub struct LinearRowDto {
    state: Vec<f64>,
    action: Vec<f64>,
    change: Vec<f64>,
}

/// `learned`: extra terms on these non-angle states and actions.
#[derive(Deserialize, ToSchema)]
#[serde(remote = "Self", deny_unknown_fields)]
#[schema(example = json!({"states": [], "actions": [0]}))]
pub struct LearnedTermsDto {
    #[serde(default)]
    states: Vec<usize>,
    #[serde(default)]
    actions: Vec<usize>,
}

impl utoipa::PartialSchema for RelationDto {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{AdditionalProperties, ObjectBuilder, OneOfBuilder, Type};
        let wrapper =
            |key: &str, inner: utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>| {
                ObjectBuilder::new()
                    .schema_type(Type::Object)
                    .property(key, inner)
                    .required(key)
                    .additional_properties(Some(AdditionalProperties::FreeForm(false)))
            };
        OneOfBuilder::new()
            .item(
                ObjectBuilder::new()
                    .schema_type(Type::String)
                    .enum_values(Some(Relation::NAMES.iter().copied())),
            )
            .item(wrapper("linear", LinearRowDto::schema()))
            .item(wrapper("learned", LearnedTermsDto::schema()))
            .description(Some(
                "A pair's relation: `\"trapezoid\"` (eq. 8, default), `\"semi_implicit_euler\"` \
                 (Δp = Δt v_{t+1}), `\"euler\"` (Δp = Δt v_t), `\"learned\"` (Δp = a Δt v_t + \
                 b Δt Δv fitted by least squares), `{\"learned\": {\"states\": [i…], \
                 \"actions\": [j…]}}` (learned with extra terms on those non-angle states and \
                 actions), or `{\"linear\": {\"state\": [D numbers], \"action\": [U], \
                 \"change\": [D]}}` (M's row of the reconstructed member over x_t, u_t and the \
                 state changes; `change` is 0 at reconstructed states).",
            ))
            .examples([serde_json::json!("semi_implicit_euler")])
            .into()
    }
}

impl ToSchema for RelationDto {}

const EXPECTED: &str = "expected \"trapezoid\", \"semi_implicit_euler\", \"euler\", \"learned\", {\"learned\": {\"states\": […], \"actions\": […]}} or {\"linear\": {\"state\": […], \"action\": […], \"change\": […]}}";

impl<'de> Deserialize<'de> for RelationDto {
    /// By hand, so that a wrong shape says which one was expected (an
    /// untagged derive only says that nothing matched).
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = serde_json::Value::deserialize(d)?;
        match v {
            serde_json::Value::String(s) => Ok(Self::Named(s)),
            serde_json::Value::Object(mut o) if o.len() == 1 => {
                if let Some(body) = o.remove("linear") {
                    let f: LinearRowDto = serde_json::from_value(body)
                        .map_err(|e| D::Error::custom(format!("linear: {e}")))?;
                    Ok(Self::Linear {
                        linear: LinearRow {
                            state: f.state,
                            action: f.action,
                            change: f.change,
                        },
                    })
                } else if let Some(body) = o.remove("learned") {
                    let f: LearnedTermsDto = serde_json::from_value(body)
                        .map_err(|e| D::Error::custom(format!("learned: {e}")))?;
                    Ok(Self::Learned {
                        learned: LearnedTerms {
                            states: f.states,
                            actions: f.actions,
                        },
                    })
                } else {
                    Err(D::Error::custom(EXPECTED))
                }
            }
            _ => Err(D::Error::custom(EXPECTED)),
        }
    }
}

impl RelationDto {
    /// The DTO of a core relation as asked (a fitted law shows as
    /// `learned`: it is what a `learned` relation becomes).
    pub fn from_core(r: &Relation) -> Self {
        match r {
            Relation::Linear(l) => Self::Linear { linear: l.clone() },
            Relation::Learned(t) if *t == LearnedTerms::default() => Self::Named("learned".into()),
            Relation::Learned(t) => Self::Learned { learned: t.clone() },
            other => Self::Named(other.name().into()),
        }
    }

    /// Checks the shape against D states and U actions (`field` names the
    /// relation in messages, e.g. `relations[0]`). What depends on the
    /// model (reconstructed states, terms on the velocity or an angle) the
    /// core checks when the model is specified.
    pub fn validate(&self, field: &str, d: usize, u: usize) -> ApiResult<Relation> {
        match self {
            Self::Named(name) => Relation::from_name(name).ok_or_else(|| {
                ApiError::invalid(
                    "invalid_value",
                    format!("{field}: unknown relation {name:?}; {EXPECTED}"),
                )
            }),
            Self::Linear { linear } => {
                for (part, v, len, what) in [
                    ("state", &linear.state, d, "state_dim"),
                    ("action", &linear.action, u, "action_dim"),
                    ("change", &linear.change, d, "state_dim"),
                ] {
                    let f = format!("{field}.linear.{part}");
                    validate::vector(&f, v, len, &format!("the dataset ({what})"))?;
                }
                Ok(Relation::Linear(linear.clone()))
            }
            Self::Learned { learned } => {
                for (i, &s) in learned.states.iter().enumerate() {
                    if s >= d {
                        return Err(ApiError::invalid(
                            "invalid_value",
                            format!(
                                "{field}.learned.states[{i}]: state {s} does not exist (state_dim is {d})"
                            ),
                        ));
                    }
                }
                for (i, &a) in learned.actions.iter().enumerate() {
                    if a >= u {
                        return Err(ApiError::invalid(
                            "invalid_value",
                            format!(
                                "{field}.learned.actions[{i}]: action {a} does not exist (action_dim is {u})"
                            ),
                        ));
                    }
                }
                Ok(Relation::Learned(learned.clone()))
            }
        }
    }
}

/// Checks a list of relations for `pairs` position–velocity pairs: one per
/// pair, or a single one for every pair (`field`: the list's name).
pub fn validate_list(
    field: &str,
    list: &[RelationDto],
    pairs: usize,
    d: usize,
    u: usize,
) -> ApiResult<Vec<Relation>> {
    if list.is_empty() || (list.len() != 1 && list.len() != pairs) {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!(
                "{field}: has {} entries; give one per position-velocity pair ({pairs}) or one for all",
                list.len()
            ),
        ));
    }
    list.iter()
        .enumerate()
        .map(|(k, r)| r.validate(&format!("{field}[{k}]"), d, u))
        .collect()
}

crate::objects_only!(LinearRowDto, LearnedTermsDto);

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<RelationDto, serde_json::Error> {
        serde_json::from_str(s)
    }

    #[test]
    fn every_shape_parses_and_checks() {
        for name in Relation::NAMES {
            let r = parse(&format!("\"{name}\"")).unwrap();
            assert_eq!(
                r.validate("r", 2, 1).unwrap(),
                Relation::from_name(name).unwrap()
            );
            assert_eq!(
                RelationDto::from_core(&Relation::from_name(name).unwrap()),
                r
            );
        }
        let lin = parse(r#"{"linear": {"state": [0.05, 0], "action": [0], "change": [0.05, 0]}}"#)
            .unwrap();
        assert!(matches!(
            lin.validate("r", 2, 1).unwrap(),
            Relation::Linear(_)
        ));
        let e = lin.validate("relations[0]", 3, 1).unwrap_err();
        let e = format!("{e:?}");
        assert!(e.contains("relations[0].linear.state"), "{e}");
        let learned = parse(r#"{"learned": {"actions": [0]}}"#).unwrap();
        assert_eq!(
            learned.validate("r", 2, 1).unwrap(),
            Relation::Learned(LearnedTerms {
                states: vec![],
                actions: vec![0]
            })
        );
        let e = learned.validate("relations[1]", 2, 0).unwrap_err();
        let e = format!("{e:?}");
        assert!(e.contains("relations[1].learned.actions[0]"), "{e}");
        let e = parse("\"sideways\"")
            .unwrap()
            .validate("relation", 2, 1)
            .unwrap_err();
        let e = format!("{e:?}");
        assert!(e.contains("relation: unknown relation"), "{e}");
        for bad in [
            "3",
            "[\"trapezoid\"]",
            r#"{"law": {"a": 1}}"#,
            r#"{"linear": {"state": [1], "action": []}}"#,
            r#"{"linear": {"state": [1], "action": [], "change": [0], "x": 1}}"#,
            r#"{"learned": {}, "linear": {}}"#,
        ] {
            assert!(parse(bad).is_err(), "{bad}");
        }
        let e = validate_list("relations", &[lin.clone(), lin.clone()], 3, 2, 1).unwrap_err();
        let e = format!("{e:?}");
        assert!(e.contains("relations: has 2 entries"), "{e}");
    }
}
