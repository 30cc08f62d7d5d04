//! Learning-loop options shared by `POST /v1/experiments` and
//! `POST /v1/studies`: the Σ_κ option and the sparse (FITC) settings, in the
//! JSON shapes of the CLI's `--sigma-kappa` and `--sparse-threshold
//! --inducing --sparse-subset --no-sparse`, checked into the domain values
//! [`SigmaKappaOption`] and [`SparseSettings`].

use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ApiResult};
use super::models::MAX_INDUCING;
use super::validate;
use crate::experiment::{SigmaKappaOption, SparseSettings};

/// Largest fixed σ_κ² or inflation factor accepted (σ_κ up to 1e3: far
/// beyond any physical state's scale; larger values only overflow kernels).
const MAX_SIGMA_KAPPA: f64 = 1e6;

/// How Σ_κ of the reconstructed states is chosen (paper eq. 9; MATH.md §7),
/// as `pilcod experiment/study --sigma-kappa` takes it:
///
/// - `"learned"`: learned by the joint likelihood;
/// - a number, e.g. `1e-8`: a fixed **variance** σ_κ² (the paper's unicycle);
/// - `{"factor": 100}`: learned, then the variance multiplied by the factor
///   (the paper's remedy for over-confident reconstructions).
///
/// The CLI's strings are accepted too: `"1e-8"`, `"x100"`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(untagged)]
#[schema(example = json!({"factor": 100}))]
pub enum SigmaKappaOptionDto {
    /// A fixed variance σ_κ² ≥ 0 (at most 1e6).
    #[schema(example = 1e-8)]
    Variance(f64),
    /// `learned`, or the CLI's `<variance>` / `x<factor>`.
    #[schema(example = "learned")]
    Text(String),
    /// Learned, inflated by a factor.
    Inflated(SigmaKappaFactorDto),
}

/// `{"factor": f}`: the learned σ_κ² times f (0 < f ≤ 1e6).
#[derive(Debug, Clone, ToSchema)]
pub struct SigmaKappaFactorDto {
    #[schema(example = 100)]
    pub factor: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FactorFields {
    factor: f64,
}

impl<'de> Deserialize<'de> for SigmaKappaFactorDto {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let f: FactorFields = object_only(d)?;
        Ok(Self { factor: f.factor })
    }
}

/// Deserialises `T` from a JSON object only. Serde's derived structs also
/// take a JSON array of the field values in order (`[100]` would be
/// `{"factor": 100}`), which inside an untagged enum would let a misplaced
/// list pass as an option.
fn object_only<'de, D: Deserializer<'de>, T: serde::de::DeserializeOwned>(
    d: D,
) -> Result<T, D::Error> {
    let object = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
    serde_json::from_value(serde_json::Value::Object(object)).map_err(serde::de::Error::custom)
}

/// Checks one Σ_κ option; `field` names it in messages.
pub fn sigma_kappa_option(field: &str, dto: &SigmaKappaOptionDto) -> ApiResult<SigmaKappaOption> {
    let option = match dto {
        SigmaKappaOptionDto::Variance(v) => SigmaKappaOption::Fixed(*v),
        SigmaKappaOptionDto::Inflated(f) => SigmaKappaOption::Inflated(f.factor),
        SigmaKappaOptionDto::Text(s) => s.parse::<SigmaKappaOption>().map_err(|e| {
            ApiError::invalid(
                "invalid_value",
                format!(
                    "{field}: {e:#} (expected \"learned\", a variance such as 1e-8, or {{\"factor\": 100}})"
                ),
            )
        })?,
    };
    match option {
        SigmaKappaOption::Learned => {}
        SigmaKappaOption::Fixed(v) => {
            validate::number(field, v)?;
            if !(0.0..=MAX_SIGMA_KAPPA).contains(&v) {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!(
                        "{field}: a fixed variance σ_κ² must lie in [0, {MAX_SIGMA_KAPPA:e}], got {v}"
                    ),
                ));
            }
        }
        SigmaKappaOption::Inflated(f) => {
            validate::positive(&format!("{field}.factor"), f)?;
            if f > MAX_SIGMA_KAPPA {
                return Err(ApiError::invalid(
                    "invalid_value",
                    format!("{field}.factor: at most {MAX_SIGMA_KAPPA:e}, got {f}"),
                ));
            }
        }
    }
    Ok(option)
}

/// The CLI's form of a Σ_κ option (`learned`, `1e-8`, `x100`): what the
/// API shows, and a valid input again.
pub fn sigma_kappa_text(o: SigmaKappaOption) -> String {
    match o {
        SigmaKappaOption::Learned => "learned".into(),
        SigmaKappaOption::Fixed(v) => format!("{v:e}"),
        SigmaKappaOption::Inflated(f) => format!("x{f}"),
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
    Settings(SparseSettingsDto),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SparseFields {
    threshold: Option<usize>,
    inducing: Option<usize>,
    subset: Option<usize>,
}

impl<'de> Deserialize<'de> for SparseSettingsDto {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let f: SparseFields = object_only(d)?;
        Ok(Self {
            threshold: f.threshold,
            inducing: f.inducing,
            subset: f.subset,
        })
    }
}

/// Sparse settings; each missing field takes the CLI's default.
#[derive(Debug, Clone, Default, ToSchema)]
pub struct SparseSettingsDto {
    /// Go sparse above this many transitions (default 400; at most the
    /// server's `max_training_points`, below which full GPs are trained).
    #[schema(example = 400)]
    pub threshold: Option<usize>,
    /// Inducing inputs M (default 250; 1 … 1000, at most `subset`).
    #[schema(example = 250)]
    pub inducing: Option<usize>,
    /// Transitions the hyperparameters are trained on, a seeded random
    /// subset (default 400; 2 … `max_training_points`).
    #[schema(example = 400)]
    pub subset: Option<usize>,
}

/// Sparse settings as shown (`null` in place of them: full GPs throughout).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SparseShownDto {
    pub threshold: usize,
    pub inducing: usize,
    pub subset: usize,
}

impl From<SparseSettings> for SparseShownDto {
    fn from(s: SparseSettings) -> Self {
        Self {
            threshold: s.threshold,
            inducing: s.inducing,
            subset: s.subset,
        }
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
/// loop's settings (`None`: full GPs throughout).
pub fn sparse_settings(
    dto: Option<Option<&SparseOptionDto>>,
    max_training_points: usize,
) -> ApiResult<Option<SparseSettings>> {
    let d = SparseSettings::default();
    let given = match dto {
        None | Some(Some(SparseOptionDto::Enabled(true))) => SparseSettingsDto::default(),
        Some(None) | Some(Some(SparseOptionDto::Enabled(false))) => return Ok(None),
        Some(Some(SparseOptionDto::Settings(s))) => s.clone(),
    };
    let s = SparseSettings {
        threshold: given.threshold.unwrap_or(d.threshold),
        inducing: given.inducing.unwrap_or(d.inducing),
        subset: given.subset.unwrap_or(d.subset),
    };
    if s.inducing == 0 {
        return Err(ApiError::invalid(
            "invalid_value",
            "sparse.inducing: must be at least 1",
        ));
    }
    validate::limit("sparse.inducing", s.inducing, MAX_INDUCING)?;
    if s.subset < super::bounds::MIN_SPARSE_SUBSET {
        return Err(ApiError::invalid(
            "invalid_value",
            format!("sparse.subset: must be at least 2, got {}", s.subset),
        ));
    }
    validate::limit(
        "sparse.subset (max_training_points)",
        s.subset,
        max_training_points,
    )?;
    if s.inducing > s.subset {
        return Err(ApiError::invalid(
            "invalid_value",
            format!(
                "sparse.inducing: {} inducing inputs exceed the {} transitions of sparse.subset the hyperparameters are trained on",
                s.inducing, s.subset
            ),
        ));
    }
    validate::limit(
        "sparse.threshold (max_training_points)",
        s.threshold,
        max_training_points,
    )?;
    Ok(Some(s))
}

/// With full GPs (`sparse: false`), the last iteration's model trains on
/// every earlier rollout: `rollouts` × `horizon` transitions must stay
/// within `max_training_points`.
pub fn check_full_gp_size(
    sparse: Option<SparseSettings>,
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

/// Most fresh policy starts per iteration (each costs one more policy
/// optimisation).
pub const MAX_FRESH_STARTS: usize = super::bounds::MAX_FRESH_STARTS;

/// Checks an experiment's `fresh_starts` (absent: `pilcod experiment`'s
/// default).
pub fn fresh_starts(n: Option<usize>) -> ApiResult<usize> {
    let n = n.unwrap_or(crate::experiment::ExperimentArgs::default().fresh_starts);
    validate::limit("fresh_starts", n, MAX_FRESH_STARTS)?;
    Ok(n)
}
