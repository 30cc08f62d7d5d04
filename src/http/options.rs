//! Options shared by several routes: Σ_κ (`POST /v1/models`,
//! `/v1/experiments`, `/v1/studies`: one shape, checked into the core's
//! [`Kappa`]) and the learning loop's sparse (FITC) settings (the JSON shape
//! of the CLI's `--sparse-threshold --inducing --sparse-subset
//! --no-sparse`, checked into the core's [`SparseOptions`]).

use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::bounds::MAX_INDUCING;
use super::error::{ApiError, ApiResult};
use super::validate;
use crate::core::CoreError;
use crate::core::gp::sparse::SparseOptions;
use crate::core::relations::Kappa;

/// Largest fixed σ_κ² (or σ_κ) or inflation factor accepted.
pub const MAX_SIGMA_KAPPA: f64 = super::bounds::MAX_SIGMA_KAPPA;

/// Σ_κ, the variance of the reconstructed states' relation error κ (paper
/// eq. 9; MATH.md §7), the one shape `POST /v1/models`,
/// `/v1/experiments` and `/v1/studies` take:
///
/// - `"learned"` (the default): learned by the joint likelihood;
/// - `{"variance": v}`: a fixed **variance** σ_κ² ≥ 0 for every
///   reconstructed state (the paper's unicycle: 1e-8); models also take
///   `{"variance": [v…]}`, one per reconstructed state in increasing state
///   index;
/// - `{"factor": f}`: learned, then the variance multiplied by f (the
///   paper's remedy for over-confident reconstructions).
///
/// Deprecated, accepted for one release: a bare number (a variance), the
/// command line's strings (`"1e-8"`, `"x100"`), and the models' former
/// `{"fixed_std": [σ…]}` (standard deviations) / `{"inflate": f}` / `{}`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
#[schema(example = json!({"variance": 1e-8}))]
pub enum SigmaKappaDto {
    /// `"learned"` (deprecated: the command line's `"1e-8"`, `"x100"`).
    #[schema(example = "learned")]
    Text(String),
    /// `{"variance": v}` or, for models, `{"variance": [v…]}`: fixed
    /// σ_κ² ≥ 0 (at most 1e6).
    Variance { variance: OneOrMany },
    /// `{"factor": f}`: the learned σ_κ² times f (0 < f ≤ 1e6).
    Factor {
        #[schema(example = 100)]
        factor: f64,
    },
    /// Deprecated: a fixed variance σ_κ² as a bare number.
    #[schema(example = 1e-8)]
    Number(f64),
    /// Deprecated (models' former shape): `fixed_std`, σ_κ per
    /// reconstructed state or one for all, or `inflate`, a factor on the
    /// learned σ_κ²; at most one of them, `{}` meaning learned.
    Former {
        fixed_std: Option<Vec<f64>>,
        inflate: Option<f64>,
    },
}

/// One number, or one per reconstructed state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum OneOrMany {
    One(f64),
    Many(Vec<f64>),
}

/// The strings [`SigmaKappaDto::check`] takes, as the document's `pattern`
/// of the string form: `learned`, a variance (`1e-8`; 0 ≤ v ≤ 1e6) or
/// `x<factor>` (`x100`; 0 < f ≤ 1e6), with surrounding spaces, tabs or
/// newlines (trimmed). The numbers are written so that every match is in
/// range: at most six integer digits, or one digit with an exponent up to
/// 5 (the factor's negative exponent at most 99, so it stays above 0),
/// or exactly 1e6. [`SigmaKappaDto::check`] takes exactly the strings
/// this pattern matches: a value the core's parser reads and the ranges
/// allow but written otherwise (`-0`, `+1`, `x+5`) is refused, so the
/// document and the server agree in both directions.
pub const SIGMA_KAPPA_TEXT_PATTERN: &str = concat!(
    r"^[ \t\n\r]*(learned",
    r"|0*([0-9]{1,6}(\.[0-9]*)?|\.[0-9]+|1000000(\.0*)?|[0-9](\.[0-9]*)?[eE](-[0-9]+|\+?0*[0-5])|1(\.0*)?[eE]\+?0*6)",
    r"|x0*([1-9][0-9]{0,5}(\.[0-9]*)?|1000000(\.0*)?|\.0{0,300}[1-9][0-9]*|[1-9](\.[0-9]*)?[eE](-[0-9]{1,2}|\+?0*[0-5])|1(\.0*)?[eE]\+?0*6)",
    r")[ \t\n\r]*$"
);

/// [`SIGMA_KAPPA_TEXT_PATTERN`], compiled once.
fn sigma_kappa_text_pattern() -> &'static regex::Regex {
    static PATTERN: std::sync::LazyLock<regex::Regex> = std::sync::LazyLock::new(|| {
        regex::Regex::new(SIGMA_KAPPA_TEXT_PATTERN)
            .expect("SIGMA_KAPPA_TEXT_PATTERN is a valid regex")
    });
    &PATTERN
}

const EXPECTED_SIGMA_KAPPA: &str = "expected \"learned\", {\"variance\": v} or {\"factor\": f}";

#[derive(Deserialize)]
#[serde(remote = "Self", deny_unknown_fields)]
struct FormerFields {
    fixed_std: Option<Vec<f64>>,
    inflate: Option<f64>,
}

impl<'de> Deserialize<'de> for SigmaKappaDto {
    /// By hand, so that a wrong shape says which one was expected (an
    /// untagged derive only says that nothing matched).
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error as _;
        use serde_json::Value;
        match Value::deserialize(d)? {
            Value::String(s) => Ok(Self::Text(s)),
            Value::Number(n) => n
                .as_f64()
                .map(Self::Number)
                .ok_or_else(|| D::Error::custom(EXPECTED_SIGMA_KAPPA)),
            Value::Object(mut o) => {
                if o.len() == 1 && o.contains_key("variance") {
                    let v = o.remove("variance").unwrap_or_default();
                    Ok(Self::Variance {
                        variance: inner::<D, _>("variance", v)?,
                    })
                } else if o.len() == 1 && o.contains_key("factor") {
                    let v = o.remove("factor").unwrap_or_default();
                    Ok(Self::Factor {
                        factor: inner::<D, _>("factor", v)?,
                    })
                } else if o.keys().all(|k| k == "fixed_std" || k == "inflate") {
                    let f: FormerFields = inner::<D, _>("sigma_kappa", Value::Object(o))?;
                    Ok(Self::Former {
                        fixed_std: f.fixed_std,
                        inflate: f.inflate,
                    })
                } else {
                    Err(D::Error::custom(EXPECTED_SIGMA_KAPPA))
                }
            }
            _ => Err(D::Error::custom(EXPECTED_SIGMA_KAPPA)),
        }
    }
}

/// One field of an option, its errors prefixed with the field's name.
fn inner<'de, D: Deserializer<'de>, T: serde::de::DeserializeOwned>(
    name: &str,
    v: serde_json::Value,
) -> Result<T, D::Error> {
    serde_json::from_value(v).map_err(|e| serde::de::Error::custom(format!("{name}: {e}")))
}

/// Checks a fixed variance (`kind`: what it is, for the message).
fn fixed(field: &str, v: f64, kind: &str) -> ApiResult<f64> {
    validate::number(field, v)?;
    if !(0.0..=MAX_SIGMA_KAPPA).contains(&v) {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: {kind} must lie in [0, {MAX_SIGMA_KAPPA:e}], got {v}"),
        ));
    }
    Ok(v)
}

/// Checks an inflation factor.
/// One Σ_κ per reconstructed state from a non-empty list at `path`, each
/// checked by `one` under its own name (`path[i]`).
fn per_state(
    path: &str,
    values: &[f64],
    one: impl Fn(&str, f64) -> ApiResult<Kappa>,
) -> ApiResult<Vec<Kappa>> {
    if values.is_empty() {
        return Err(ApiError::invalid(
            "invalid_shape",
            format!("{path}: must not be empty"),
        ));
    }
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| one(&format!("{path}[{i}]"), v))
        .collect()
}

fn factor(field: &str, f: f64) -> ApiResult<f64> {
    validate::positive(field, f)?;
    if f > MAX_SIGMA_KAPPA {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("{field}: at most {MAX_SIGMA_KAPPA:e}, got {f}"),
        ));
    }
    Ok(f)
}

impl SigmaKappaDto {
    /// Checks the option into the core's Σ_κ per reconstructed state, one
    /// for all, or none for learned everywhere ([`ModelSpec::kappa`]
    /// (crate::core::relations::ModelSpec::kappa)); `field` names it in
    /// messages.
    pub fn check(&self, field: &str) -> ApiResult<Vec<Kappa>> {
        const VARIANCE: &str = "a fixed variance σ_κ²";
        let one = |k: Kappa| if k == Kappa::Learned { vec![] } else { vec![k] };
        Ok(match self {
            Self::Text(s) => {
                let k = s.parse::<Kappa>().map_err(|e| {
                    let e = match e {
                        crate::core::CoreError::InvalidSpec(m) => m,
                        other => other.to_string(),
                    };
                    ApiError::invalid(
                        "invalid_value",
                        format!("{field}: {e} ({EXPECTED_SIGMA_KAPPA})"),
                    )
                })?;
                let k = match k {
                    Kappa::Variance(v) => Kappa::Variance(fixed(field, v, VARIANCE)?),
                    Kappa::Factor(f) => Kappa::Factor(factor(field, f)?),
                    Kappa::Learned => Kappa::Learned,
                };
                // In range, but maybe spelt outside the documented pattern.
                if !sigma_kappa_text_pattern().is_match(s) {
                    return Err(ApiError::invalid(
                        "invalid_value",
                        format!(
                            "{field}: {s:?} is not written as the schema's pattern takes: \"learned\", a decimal variance (\"1e-8\", \"0.01\") or x and a factor (\"x100\"), without a sign"
                        ),
                    ));
                }
                one(k)
            }
            Self::Number(v) => vec![Kappa::Variance(fixed(field, *v, VARIANCE)?)],
            Self::Variance {
                variance: OneOrMany::One(v),
            } => vec![Kappa::Variance(fixed(
                &format!("{field}.variance"),
                *v,
                VARIANCE,
            )?)],
            Self::Variance {
                variance: OneOrMany::Many(vs),
            } => per_state(&format!("{field}.variance"), vs, |path, v| {
                fixed(path, v, VARIANCE).map(Kappa::Variance)
            })?,
            Self::Factor { factor: f } => {
                vec![Kappa::Factor(factor(&format!("{field}.factor"), *f)?)]
            }
            Self::Former {
                fixed_std: Some(_),
                inflate: Some(_),
            } => {
                return Err(ApiError::invalid(
                    "invalid_spec",
                    format!("{field}: give fixed_std or inflate, not both"),
                ));
            }
            Self::Former {
                fixed_std: Some(stds),
                ..
            } => per_state(&format!("{field}.fixed_std"), stds, |path, s| {
                fixed(path, s, "σ_κ").map(|s| Kappa::Variance(s * s))
            })?,
            Self::Former {
                inflate: Some(f), ..
            } => vec![Kappa::Factor(factor(&format!("{field}.inflate"), *f)?)],
            Self::Former { .. } => vec![],
        })
    }

    /// Checks an option that applies to every reconstructed state
    /// (experiments and studies): one value, not one per state.
    pub fn check_one(&self, field: &str) -> ApiResult<Kappa> {
        let ks = self.check(field)?;
        match ks.as_slice() {
            [] => Ok(Kappa::Learned),
            [k] => Ok(*k),
            _ => Err(ApiError::invalid(
                "invalid_shape",
                format!(
                    "{field}: gives {} values; a learning loop takes one Σ_κ for every reconstructed state (one value per state is for POST /v1/models)",
                    ks.len()
                ),
            )),
        }
    }
}

/// When the learning loop's models go sparse (FITC): `false` or `null`:
/// full GPs throughout (`--no-sparse`); `true` or absent: the CLI's
/// defaults; an object: those settings, missing fields at their defaults.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(untagged)]
#[schema(example = json!({"threshold": 400, "inducing": 250, "subset": 400}))]
pub enum SparseOptionDto {
    /// `false`: full GPs; `true`: the defaults.
    Enabled(bool),
    Settings(SparseDto),
}

#[derive(Deserialize)]
#[serde(remote = "Self", deny_unknown_fields)]
struct SparseFields {
    threshold: Option<usize>,
    inducing: Option<usize>,
    subset: Option<usize>,
    #[serde(default, deserialize_with = "crate::http::wire::seed")]
    seed: Option<u64>,
}

impl<'de> Deserialize<'de> for SparseDto {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // A JSON object only (`objects_only!` below), streamed, so an error
        // names its field's path (`sparse.inducing: …`).
        let f = <SparseFields as Deserialize>::deserialize(d)?;
        Ok(Self {
            threshold: f.threshold,
            inducing: f.inducing,
            subset: f.subset,
            seed: f.seed,
        })
    }
}

/// Sparse (FITC) settings, the one shape of `POST /v1/models`,
/// `/v1/experiments` and `/v1/studies` (Snelson & Ghahramani 2006; PILCO's
/// `dynmodel.induce`): above `threshold` transitions every hyperparameter
/// (and σ_κ) is trained on a seeded random subset of `subset` transitions,
/// and the model predicts through `inducing` inducing inputs chosen among
/// all its training inputs (seeded k-means++), so prediction costs what a
/// full GP on M points costs. Each missing field takes its default
/// (`core::gp::sparse::SparseOptions::default`, the only sparse defaults).
#[derive(Debug, Clone, Default, ToSchema)]
pub struct SparseDto {
    /// Go sparse above this many transitions (default 400, or the server's
    /// `max_training_points` if smaller; at most `max_training_points`).
    #[schema(example = 400)]
    pub threshold: Option<usize>,
    /// M, the number of inducing inputs (default 250, or `subset` if
    /// smaller; 1 … 1000 and at most `subset`).
    #[schema(example = 250)]
    pub inducing: Option<usize>,
    /// Transitions the hyperparameters are trained on, a seeded random
    /// subset (default 400, or `max_training_points` if smaller; 2 …
    /// `max_training_points`).
    #[schema(example = 400)]
    pub subset: Option<usize>,
    /// Seeds the subset and the inducing-input choice (default 0); an
    /// experiment's or study's runs add their own seed to it, so the same
    /// request gives the same models.
    pub seed: Option<u64>,
}

/// Sparse settings as stored and shown, every default filled in.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SparseShownDto {
    pub threshold: usize,
    pub inducing: usize,
    pub subset: usize,
    pub seed: u64,
}

impl From<SparseOptions> for SparseShownDto {
    fn from(s: SparseOptions) -> Self {
        Self {
            threshold: s.threshold,
            inducing: s.inducing,
            subset: s.subset,
            seed: s.seed,
        }
    }
}

impl SparseDto {
    /// The one check of sparse settings: fills in the defaults (see the
    /// fields) and refuses what FITC cannot run with
    /// ([`SparseOptions::check`]) or what exceeds the server's limits.
    pub fn options(&self, max_training_points: usize) -> ApiResult<SparseOptions> {
        self.options_over(SparseOptions::default(), max_training_points)
    }

    /// [`Self::options`] with the missing fields from `d` (an experiment's:
    /// the system's scenario over [`SparseOptions::default`]) instead of
    /// the generic defaults, capped as there.
    pub fn options_over(
        &self,
        d: SparseOptions,
        max_training_points: usize,
    ) -> ApiResult<SparseOptions> {
        let subset = self.subset.unwrap_or(d.subset.min(max_training_points));
        let s = SparseOptions {
            threshold: self
                .threshold
                .unwrap_or(d.threshold.min(max_training_points)),
            inducing: self.inducing.unwrap_or(d.inducing.min(subset)),
            subset,
            seed: self.seed.unwrap_or(d.seed),
            ..d
        };
        validate::limit("sparse.inducing", s.inducing, MAX_INDUCING)?;
        validate::limit(
            "sparse.subset (max_training_points)",
            s.subset,
            max_training_points,
        )?;
        validate::limit(
            "sparse.threshold (max_training_points)",
            s.threshold,
            max_training_points,
        )?;
        s.check().map_err(|e| {
            let message = match e {
                CoreError::InvalidSpec(m) => m,
                e => e.to_string(),
            };
            ApiError::invalid("invalid_value", message)
        })?;
        Ok(s)
    }
}

/// For `#[serde(default, deserialize_with = "present")]` on an
/// `Option<Option<T>>` field: absent → `None`, `null` → `Some(None)`.
pub fn present<'de, D, T>(d: D) -> Result<Option<Option<T>>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(d).map(Some)
}

/// Checks the sparse option (absent: `None`; `null`: `Some(None)`) into the
/// loop's settings (`None`: full GPs throughout); absent, `true` and an
/// object's missing fields take `defaults` (capped by
/// `max_training_points`).
pub fn sparse_settings(
    dto: Option<Option<&SparseOptionDto>>,
    defaults: SparseOptions,
    max_training_points: usize,
) -> ApiResult<Option<SparseOptions>> {
    match dto {
        None | Some(Some(SparseOptionDto::Enabled(true))) => SparseDto::default()
            .options_over(defaults, max_training_points)
            .map(Some),
        Some(None) | Some(Some(SparseOptionDto::Enabled(false))) => Ok(None),
        Some(Some(SparseOptionDto::Settings(s))) => {
            s.options_over(defaults, max_training_points).map(Some)
        }
    }
}

/// With full GPs (`sparse: false`), the last iteration's model trains on
/// every earlier rollout: `rollouts` × `horizon` transitions must stay
/// within `max_training_points`.
pub fn check_full_gp_size(
    sparse: Option<SparseOptions>,
    rollouts: usize,
    horizon: usize,
    max_training_points: usize,
) -> ApiResult<()> {
    if sparse.is_some() {
        return Ok(());
    }
    let n = rollouts.saturating_mul(horizon);
    if n > max_training_points {
        return Err(ApiError::invalid(
            "limit_exceeded",
            format!(
                "sparse: false: the last model would train a full GP on up to {n} transitions, above the limit of {max_training_points}; keep sparse models or shorten the run"
            ),
        ));
    }
    Ok(())
}

/// A learning loop's sparse settings, as experiments and studies take
/// them: the option over `defaults` ([`sparse_settings`]) and, with full
/// GPs, the last model's size within `max_training_points`
/// ([`check_full_gp_size`], `rollouts` × `horizon` transitions).
pub fn loop_sparse(
    dto: &Option<Option<SparseOptionDto>>,
    defaults: SparseOptions,
    rollouts: usize,
    horizon: usize,
    max_training_points: usize,
) -> ApiResult<Option<SparseOptions>> {
    let sparse = sparse_settings(
        dto.as_ref().map(Option::as_ref),
        defaults,
        max_training_points,
    )?;
    check_full_gp_size(sparse, rollouts, horizon, max_training_points)?;
    Ok(sparse)
}

/// Most fresh policy starts per iteration (each costs one more policy
/// optimisation).
pub const MAX_FRESH_STARTS: usize = super::bounds::MAX_FRESH_STARTS;

crate::objects_only!(FormerFields, SparseFields);

#[cfg(test)]
mod tests {
    use super::*;

    /// Both directions of [`SIGMA_KAPPA_TEXT_PATTERN`] on samples (their
    /// matching was also checked with Python's `re`, which
    /// scripts/schemathesis.sh's generator uses): every string the pattern
    /// matches is taken, and these non-matching ones are refused, among
    /// them spellings the core's parser reads (`-0`, `+1`, `x+5`).
    #[test]
    fn the_sigma_kappa_pattern_is_what_the_parser_takes() {
        let matching = [
            "learned",
            "1e-8",
            "x100",
            "0",
            "999999",
            "1e6",
            "x1e6",
            "1000000",
            "x0.5",
            "0.05",
            ".5",
            "1.",
            "x1e-99",
            " learned\n",
            "1E+05",
            "x000001",
            "0.0e0",
            "0.5e1",
        ];
        for s in matching {
            let dto = SigmaKappaDto::Text(s.to_string());
            assert!(
                dto.check("sigma_kappa").is_ok(),
                "{s:?} matches but is refused"
            );
        }
        let not_matching = [
            "",
            "x0",
            "1e7",
            "-1",
            "x",
            "1e",
            "x0.0",
            "1000001",
            "learned x",
            "nan",
            "inf",
            "x1e-400",
            "x1e7",
            "2e6",
            "-0",
            "+1",
            "x+5",
            "+x5",
        ];
        for s in matching {
            assert!(sigma_kappa_text_pattern().is_match(s), "{s:?}");
        }
        for s in not_matching {
            assert!(!sigma_kappa_text_pattern().is_match(s), "{s:?}");
            let dto = SigmaKappaDto::Text(s.to_string());
            assert!(dto.check("sigma_kappa").is_err(), "{s:?} is taken");
        }
    }
}
