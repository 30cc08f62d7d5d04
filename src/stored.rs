//! Reading the Σ_κ option of specs stored before it had one shape.
//!
//! Since issue 12 every stored spec holds the core's [`Kappa`] as serde
//! writes it (`"learned"`, `{"variance": v}`, `{"factor": f}`). Rows
//! written earlier keep decoding, to exactly the values they ran with:
//!
//! - `models.spec.kappa`: `"learned"`, `{"fixed_std": [σ…]}` (standard
//!   deviations, squared here as training squared them) or
//!   `{"inflate": f}`;
//! - `experiments.spec.sigma_kappa`: `"learned"`, `{"fixed_variance": v}`
//!   or `{"inflate": f}`;
//! - `studies.spec.sigma_kappa`: the command line's strings (`"learned"`,
//!   `"1e-8"`, `"x10"`).

use serde::{Deserialize, Deserializer};

use crate::core::relations::Kappa;

/// An experiment's option written before the one shape.
#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum ExperimentKappaV1 {
    FixedVariance(f64),
    Inflate(f64),
}

/// A model's option written before the one shape.
#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum ModelKappaV1 {
    Learned,
    FixedStd(Vec<f64>),
    Inflate(f64),
}

#[derive(Deserialize)]
#[serde(untagged)]
enum AnyKappa {
    Now(Kappa),
    Experiment(ExperimentKappaV1),
    Text(String),
}

impl AnyKappa {
    fn kappa<E: serde::de::Error>(self) -> Result<Kappa, E> {
        Ok(match self {
            AnyKappa::Now(k) => k,
            AnyKappa::Experiment(ExperimentKappaV1::FixedVariance(v)) => Kappa::Variance(v),
            AnyKappa::Experiment(ExperimentKappaV1::Inflate(f)) => Kappa::Factor(f),
            AnyKappa::Text(s) => s.parse().map_err(E::custom)?,
        })
    }
}

/// `experiments.spec.sigma_kappa`: one option, in any stored form.
pub fn kappa<'de, D: Deserializer<'de>>(d: D) -> Result<Kappa, D::Error> {
    AnyKappa::deserialize(d)?.kappa()
}

/// `studies.spec.sigma_kappa`: a list of options, in any stored form.
pub fn kappa_list<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Kappa>, D::Error> {
    Vec::<AnyKappa>::deserialize(d)?
        .into_iter()
        .map(AnyKappa::kappa)
        .collect()
}

/// `models.spec.kappa`: per reconstructed state (or one for all; empty:
/// learned), or a model's option from before the one shape.
pub fn model_kappa<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Kappa>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Stored {
        Now(Vec<Kappa>),
        Before(ModelKappaV1),
    }
    Ok(match Stored::deserialize(d)? {
        Stored::Now(ks) => ks,
        Stored::Before(ModelKappaV1::Learned) => Vec::new(),
        Stored::Before(ModelKappaV1::FixedStd(stds)) => {
            stds.iter().map(|s| Kappa::Variance(s * s)).collect()
        }
        Stored::Before(ModelKappaV1::Inflate(f)) => vec![Kappa::Factor(f)],
    })
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    #[derive(Deserialize)]
    struct M {
        #[serde(deserialize_with = "model_kappa")]
        k: Vec<Kappa>,
    }
    #[derive(Deserialize)]
    struct E {
        #[serde(deserialize_with = "kappa")]
        k: Kappa,
    }
    #[derive(Deserialize)]
    struct S {
        #[serde(deserialize_with = "kappa_list")]
        k: Vec<Kappa>,
    }

    fn m(v: serde_json::Value) -> Vec<Kappa> {
        serde_json::from_value::<M>(json!({ "k": v })).unwrap().k
    }
    fn e(v: serde_json::Value) -> Kappa {
        serde_json::from_value::<E>(json!({ "k": v })).unwrap().k
    }

    /// Reference: the stored forms of the code before issue 12
    /// (`KappaChoice`, `SigmaKappaSpec`, the study's strings) and what that
    /// code trained with (σ² for `fixed_std`).
    #[test]
    fn rows_of_every_version_decode_to_what_they_ran_with() {
        assert_eq!(m(json!("learned")), vec![]);
        assert_eq!(
            m(json!({"fixed_std": [0.001, 3.0]})),
            vec![Kappa::Variance(0.001 * 0.001), Kappa::Variance(9.0)]
        );
        assert_eq!(m(json!({"inflate": 2.5})), vec![Kappa::Factor(2.5)]);
        assert_eq!(m(json!([])), vec![]);
        assert_eq!(
            m(json!([{"variance": 1e-6}, "learned", {"factor": 3.0}])),
            vec![Kappa::Variance(1e-6), Kappa::Learned, Kappa::Factor(3.0)]
        );

        assert_eq!(e(json!("learned")), Kappa::Learned);
        assert_eq!(e(json!({"fixed_variance": 1e-8})), Kappa::Variance(1e-8));
        assert_eq!(e(json!({"inflate": 100.0})), Kappa::Factor(100.0));
        assert_eq!(e(json!({"variance": 1e-8})), Kappa::Variance(1e-8));
        assert_eq!(e(json!({"factor": 100.0})), Kappa::Factor(100.0));

        let s: S =
            serde_json::from_value(json!({"k": ["learned", "1e-8", "x10", {"factor": 2.0}]}))
                .unwrap();
        assert_eq!(
            s.k,
            vec![
                Kappa::Learned,
                Kappa::Variance(1e-8),
                Kappa::Factor(10.0),
                Kappa::Factor(2.0)
            ]
        );
        assert!(serde_json::from_value::<S>(json!({"k": ["often"]})).is_err());
    }

    /// What is written now reads back as itself.
    #[test]
    fn the_stored_form_round_trips() {
        for k in [Kappa::Learned, Kappa::Variance(1e-8), Kappa::Factor(100.0)] {
            let v = serde_json::to_value(k).unwrap();
            assert_eq!(e(v.clone()), k);
            assert_eq!(m(json!([v])), vec![k]);
        }
        assert_eq!(
            serde_json::to_value(Kappa::Variance(0.5)).unwrap(),
            json!({"variance": 0.5})
        );
    }
}
