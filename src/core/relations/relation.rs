//! The relation of one position–velocity pair: how the reconstructed
//! member's change follows from ξ = [x_t; u_t; Δs] (the paper's eq. 7,
//! section III-C; MATH.md §7).
//!
//! Every named relation, and the learned one, is a law in the position's
//! change,
//!
//!     Δp = a Δt v_t + b Δt Δv + Σ_i c_i x_t,i + Σ_j d_j u_t,j + κ      (L)
//!
//! - trapezoid (eq. 8, constant acceleration): (a, b) = (1, ½);
//! - semi-implicit Euler (v first, then p with the new v):
//!   Δp = Δt v_{t+1} = Δt v_t + Δt Δv, (a, b) = (1, 1);
//! - explicit Euler: Δp = Δt v_t, (a, b) = (1, 0);
//! - learned: (a, b) and any extra terms c_i, d_j estimated from the
//!   training data by least squares ([`fit_learned`]), with standard errors.
//!
//! Integral reconstruction uses (L) as M's row of p; derivative
//! reconstruction its inverse, Δv = (Δp − a Δt v_t − Σ c_i x_i − Σ d_j u_j)
//! / (b Δt), which needs b ≠ 0 (so explicit Euler cannot be inverted: it
//! says nothing about Δv). Trapezoid's inverse is eq. 8's right half,
//! Δv = (2/Δt) Δp − 2 v_t. κ is additive noise in the reconstructed state's
//! own units either way.
//!
//! A [`LinearRow`] gives M's row of the reconstructed member directly
//! (any coefficients over ξ), for plants none of the laws describe.

use nalgebra::{DMatrix, DVector};

use crate::core::CoreError;

/// The relation of one pair. Serialised externally tagged in snake case:
/// `"trapezoid"`, `{"law": {…}}`, `{"linear": {…}}`, `{"learned": {…}}`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// Δp = (Δt/2)(v_t + v_{t+1}) (eq. 8): the default.
    Trapezoid,
    /// Δp = Δt v_{t+1} = Δt v_t + Δt Δv.
    SemiImplicitEuler,
    /// Δp = Δt v_t.
    Euler,
    /// A law (L) with given coefficients (what a learned relation becomes
    /// once fitted).
    Law(PairLaw),
    /// M's row of the reconstructed member, explicitly.
    Linear(LinearRow),
    /// (L) with (a, b) and the extra terms estimated from the training data.
    Learned(LearnedTerms),
}

impl Relation {
    /// The name used at the edges (`trapezoid`, `semi_implicit_euler`,
    /// `euler`, `law`, `linear`, `learned`).
    pub fn name(&self) -> &'static str {
        match self {
            Relation::Trapezoid => "trapezoid",
            Relation::SemiImplicitEuler => "semi_implicit_euler",
            Relation::Euler => "euler",
            Relation::Law(_) => "law",
            Relation::Linear(_) => "linear",
            Relation::Learned(_) => "learned",
        }
    }

    /// The inverse of [`Self::name`] for the relations named alone
    /// (`trapezoid`, `semi_implicit_euler`, `euler`, `learned` with no
    /// extra terms).
    pub fn from_name(name: &str) -> Option<Relation> {
        match name {
            "trapezoid" => Some(Relation::Trapezoid),
            "semi_implicit_euler" => Some(Relation::SemiImplicitEuler),
            "euler" => Some(Relation::Euler),
            "learned" => Some(Relation::Learned(LearnedTerms::default())),
            _ => None,
        }
    }

    /// The names [`Self::from_name`] knows.
    pub const NAMES: &'static [&'static str] =
        &["trapezoid", "semi_implicit_euler", "euler", "learned"];

    /// The law (L) of a named or given law; `None` for linear rows and
    /// unfitted learned relations.
    pub fn law(&self) -> Option<PairLaw> {
        match self {
            Relation::Trapezoid => Some(PairLaw::ab(1.0, 0.5)),
            Relation::SemiImplicitEuler => Some(PairLaw::ab(1.0, 1.0)),
            Relation::Euler => Some(PairLaw::ab(1.0, 0.0)),
            Relation::Law(l) => Some(l.clone()),
            Relation::Linear(_) | Relation::Learned(_) => None,
        }
    }
}

/// The coefficients of (L) (module docs).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairLaw {
    /// a: on Δt v_t.
    pub a: f64,
    /// b: on Δt Δv.
    pub b: f64,
    /// (state index, c_i): extra terms on x_t,i.
    pub states: Vec<(usize, f64)>,
    /// (action index, d_j): extra terms on u_t,j.
    pub actions: Vec<(usize, f64)>,
}

impl PairLaw {
    /// Δp = a Δt v_t + b Δt Δv.
    pub fn ab(a: f64, b: f64) -> Self {
        Self {
            a,
            b,
            states: Vec::new(),
            actions: Vec::new(),
        }
    }
}

/// M's row of a pair's reconstructed member (the paper's eq. 7), by the
/// parts of ξ = [x_t; u_t; Δs].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LinearRow {
    /// Coefficients on x_t (D).
    pub state: Vec<f64>,
    /// Coefficients on u_t (U).
    pub action: Vec<f64>,
    /// Coefficients on the state changes (D, by state index); the entries
    /// of reconstructed states must be 0 (ξ holds only the modelled Δs).
    pub change: Vec<f64>,
}

/// The extra terms of a learned law (L) beyond a and b.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LearnedTerms {
    /// Non-angle states other than the pair's velocity whose x_t gets a
    /// coefficient c_i.
    pub states: Vec<usize>,
    /// Actions whose u_t gets a coefficient d_j.
    pub actions: Vec<usize>,
}

/// A learned law (L) and what the fit says about it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LearnedFit {
    /// The fitted law.
    pub law: PairLaw,
    /// Term names in coefficient order: `a`, `b`, then `x{i}`, `u{j}`.
    pub terms: Vec<String>,
    /// The coefficients, in `terms` order.
    pub coefficients: Vec<f64>,
    /// Their standard errors: σ̂ √diag((XᵀX)⁻¹), σ̂² = RSS/(n − k) (ordinary
    /// least squares; the transitions are treated as independent).
    pub std_errors: Vec<f64>,
    /// RMS residual of Δp under the fitted law, √(RSS/n).
    pub residual_std: f64,
    /// Transitions fitted.
    pub n: usize,
}

/// An ordinary least-squares fit y ≈ X β.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LeastSquares {
    pub coef: DVector<f64>,
    /// Σ (y − Xβ)².
    pub rss: f64,
    /// (XᵀX)⁻¹ when X has full column rank.
    pub cov_unscaled: Option<DMatrix<f64>>,
}

/// Least squares by the SVD of X (n × k), with columns scaled to unit RMS
/// first so that the rank decision (singular values below 1e-10 of the
/// largest are dropped) does not depend on units.
pub(crate) fn least_squares(x: &DMatrix<f64>, y: &DVector<f64>) -> LeastSquares {
    let (n, k) = x.shape();
    let scale: Vec<f64> = (0..k)
        .map(|j| {
            let s = (x.column(j).norm_squared() / n.max(1) as f64).sqrt();
            if s > 0.0 && s.is_finite() { s } else { 1.0 }
        })
        .collect();
    let xs = DMatrix::from_fn(n, k, |i, j| x[(i, j)] / scale[j]);
    let svd = xs.clone().svd(true, true);
    let smax = svd.singular_values.max();
    let tol = 1e-10 * smax.max(f64::MIN_POSITIVE);
    let full_rank = k <= n && svd.singular_values.iter().all(|&s| s > tol);
    let coef_s = svd
        .solve(y, tol)
        .unwrap_or_else(|_| DVector::zeros(k))
        .column(0)
        .into_owned();
    let coef = DVector::from_fn(k, |j, _| coef_s[j] / scale[j]);
    let r = y - &xs * &coef_s;
    let cov_unscaled = if full_rank {
        // (XᵀX)⁻¹ = S⁻¹ V Σ⁻² Vᵀ S⁻¹.
        let v = svd.v_t.as_ref().map(|vt| vt.transpose());
        v.map(|v| {
            let inv_s2 = svd.singular_values.map(|s| 1.0 / (s * s));
            let core = &v * DMatrix::from_diagonal(&inv_s2) * v.transpose();
            DMatrix::from_fn(k, k, |i, j| core[(i, j)] / (scale[i] * scale[j]))
        })
    } else {
        None
    };
    LeastSquares {
        coef,
        rss: r.norm_squared(),
        cov_unscaled,
    }
}

/// The training quantities a pair's law is fitted on (n transitions).
#[derive(Debug, Clone, Copy)]
pub struct PairColumns<'a> {
    /// x_t (n × D).
    pub states: &'a DMatrix<f64>,
    /// u_t (n × U).
    pub actions: &'a DMatrix<f64>,
    /// Δx (n × D), angle changes wrapped.
    pub deltas: &'a DMatrix<f64>,
    /// Δt.
    pub dt: f64,
    /// Index of p.
    pub position: usize,
    /// Index of v.
    pub velocity: usize,
}

/// Fits a learned law (L) by least squares of Δp on
/// [Δt v_t, Δt Δv, x_t,i (extra), u_t,j (extra)] (module docs). Errors when
/// there are fewer transitions than twice the terms, or the terms are
/// collinear on the data (e.g. Δv constant).
pub fn fit_learned(cols: PairColumns<'_>, terms: &LearnedTerms) -> Result<LearnedFit, CoreError> {
    let n = cols.states.nrows();
    let k = 2 + terms.states.len() + terms.actions.len();
    if n < 2 * k {
        return Err(CoreError::NotEnoughData {
            reason: format!(
                "a learned relation with {k} coefficients needs at least {} transitions, got {n}",
                2 * k
            ),
        });
    }
    let mut x = DMatrix::zeros(n, k);
    for t in 0..n {
        x[(t, 0)] = cols.dt * cols.states[(t, cols.velocity)];
        x[(t, 1)] = cols.dt * cols.deltas[(t, cols.velocity)];
        for (c, &i) in terms.states.iter().enumerate() {
            x[(t, 2 + c)] = cols.states[(t, i)];
        }
        for (c, &j) in terms.actions.iter().enumerate() {
            x[(t, 2 + terms.states.len() + c)] = cols.actions[(t, j)];
        }
    }
    let y = cols.deltas.column(cols.position).into_owned();
    let ls = least_squares(&x, &y);
    let cov = ls.cov_unscaled.as_ref().ok_or_else(|| {
        CoreError::NotEnoughData {
            reason: "a learned relation's terms are collinear on the training data (does the velocity change at all?)".into(),
        }
    })?;
    let sigma2 = ls.rss / (n - k) as f64;
    let std_errors: Vec<f64> = (0..k).map(|j| (sigma2 * cov[(j, j)]).sqrt()).collect();
    let c = ls.coef.as_slice();
    let mut names = vec!["a".to_string(), "b".to_string()];
    names.extend(terms.states.iter().map(|i| format!("x{i}")));
    names.extend(terms.actions.iter().map(|j| format!("u{j}")));
    let ns = terms.states.len();
    let law = PairLaw {
        a: c[0],
        b: c[1],
        states: terms
            .states
            .iter()
            .enumerate()
            .map(|(q, &i)| (i, c[2 + q]))
            .collect(),
        actions: terms
            .actions
            .iter()
            .enumerate()
            .map(|(q, &j)| (j, c[2 + ns + q]))
            .collect(),
    };
    Ok(LearnedFit {
        law,
        terms: names,
        coefficients: c.to_vec(),
        std_errors,
        residual_std: (ls.rss / n as f64).sqrt(),
        n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::rng;
    use rand::Rng;
    use rand_distr::StandardNormal;

    // Reference: data generated from a known law plus white noise of known
    // std; the fitted coefficients must lie within 4 standard errors of the
    // truth, and the standard errors must match the spread of the estimates
    // over 200 independent data sets (Monte Carlo) within 20 %.
    #[test]
    fn least_squares_recovers_a_known_law_with_honest_standard_errors() {
        let (n, dt, noise) = (80, 0.05, 0.01);
        let truth = [1.0, 0.7, 0.03];
        let make = |seed: u64| {
            let mut r = rng(seed);
            let states = DMatrix::from_fn(n, 3, |_, _| r.random_range(-3.0f64..3.0));
            let actions = DMatrix::from_fn(n, 1, |_, _| r.random_range(-2.0f64..2.0));
            let mut deltas = DMatrix::zeros(n, 3);
            for t in 0..n {
                let dv = 0.2 * states[(t, 2)].sin() + 0.1 * actions[(t, 0)];
                deltas[(t, 0)] = dv;
                deltas[(t, 1)] = truth[0] * dt * states[(t, 0)]
                    + truth[1] * dt * dv
                    + truth[2] * actions[(t, 0)]
                    + noise * r.sample::<f64, _>(StandardNormal);
            }
            (states, actions, deltas)
        };
        let terms = LearnedTerms {
            states: vec![],
            actions: vec![0],
        };
        let mut est = Vec::new();
        let mut ses = Vec::new();
        for seed in 0..200 {
            let (s, a, d) = make(seed);
            let fit = fit_learned(
                PairColumns {
                    states: &s,
                    actions: &a,
                    deltas: &d,
                    dt,
                    position: 1,
                    velocity: 0,
                },
                &terms,
            )
            .unwrap();
            assert_eq!(fit.terms, vec!["a", "b", "u0"]);
            if seed == 0 {
                for (j, t) in truth.iter().enumerate() {
                    assert!(
                        (fit.coefficients[j] - t).abs() < 4.0 * fit.std_errors[j],
                        "{j}: {} ± {}",
                        fit.coefficients[j],
                        fit.std_errors[j]
                    );
                }
                assert!((fit.residual_std - noise).abs() < 0.3 * noise);
            }
            est.push(fit.coefficients.clone());
            ses.push(fit.std_errors.clone());
        }
        for j in 0..3 {
            let m = est.iter().map(|e| e[j]).sum::<f64>() / 200.0;
            let sd = (est.iter().map(|e| (e[j] - m).powi(2)).sum::<f64>() / 199.0).sqrt();
            let se = ses.iter().map(|s| s[j]).sum::<f64>() / 200.0;
            assert!(
                (se / sd - 1.0).abs() < 0.2,
                "term {j}: se {se} vs MC sd {sd}"
            );
            assert!((m - truth[j]).abs() < 4.0 * sd / (200f64).sqrt() + 1e-12);
        }
    }

    #[test]
    fn collinear_or_scarce_data_is_an_error() {
        let s = DMatrix::from_fn(10, 2, |i, _| i as f64);
        let a = DMatrix::zeros(10, 1);
        let mut d = DMatrix::zeros(10, 2);
        for t in 0..10 {
            d[(t, 1)] = 0.1 * s[(t, 0)];
        }
        let cols = PairColumns {
            states: &s,
            actions: &a,
            deltas: &d,
            dt: 0.1,
            position: 1,
            velocity: 0,
        };
        // Δv ≡ 0: b is not identifiable.
        assert!(matches!(
            fit_learned(cols, &LearnedTerms::default()),
            Err(CoreError::NotEnoughData { .. })
        ));
        let few = DMatrix::zeros(3, 2);
        let cols = PairColumns {
            states: &few,
            actions: &DMatrix::zeros(3, 1),
            deltas: &few,
            ..cols
        };
        assert!(fit_learned(cols, &LearnedTerms::default()).is_err());
    }

    #[test]
    fn names_round_trip() {
        for name in Relation::NAMES {
            assert_eq!(Relation::from_name(name).unwrap().name(), *name);
        }
        assert!(Relation::from_name("sideways").is_none());
        assert_eq!(Relation::Trapezoid.law(), Some(PairLaw::ab(1.0, 0.5)));
        assert_eq!(
            Relation::SemiImplicitEuler.law(),
            Some(PairLaw::ab(1.0, 1.0))
        );
        assert_eq!(Relation::Euler.law(), Some(PairLaw::ab(1.0, 0.0)));
    }
}
