//! Does a reconstructed state's relation fit the plant? (MATH.md §7.)
//!
//! For each reconstructed row of M, on the training transitions (observed
//! ξ = [x_t; u_t; Δs], angle changes wrapped):
//!
//! - the residual e_t = Δr_t − M_r ξ_t, in the reconstructed state's units:
//!   mean and standard deviation, beside the spread of Δr itself;
//! - how much of it the GP inputs explain: the share of Σ e² removed by a
//!   least-squares regression of e on [1, z] (z the GP input; an uncentred
//!   R², so a constant bias counts as explained), and the same adjusted
//!   for the regressors, 1 − (RSS/(n − k)) / (Σe²/n);
//! - σ_κ relative to the spread of Δr;
//! - for a pair whose relation is a law Δp = a Δt v_t + b Δt Δv + …
//!   ([`super::relation`]; trapezoid, Euler, semi-implicit Euler, learned),
//!   the law's residual in position units, e_p = Δp − law (= e for
//!   integral reconstruction, −b Δt e for derivative reconstruction), and
//!   what a law of the same terms refitted by least squares would leave:
//!   the share q = 1 − RSS_refit/RSS of Σ e_p² that refitting removes.
//!
//! The warning. A relation is systematically violated when a learned
//! linear one explains Δp clearly better: q ≥ [`IMPROVEMENT`] (the part a
//! refit removes has at least a third of the std of what remains) and the
//! improvement is significant, F = ((RSS − RSS_refit)/k)/(RSS_refit/(n − k))
//! ≥ [`MIN_F`] (far beyond chance: for k = 2, P(F ≥ 20) < 1e-8 under an
//! exact relation), on at least [`MIN_POINTS_PER_TERM`] transitions per term.
//! eq. 8 on a semi-implicit Euler plant leaves e_p = (Δt/2) Δv, which the
//! refit (b = 1) removes: q ≈ 0.2–0.35 under measurement noise 0.01 once
//! the data swings. On the paper's pendulum eq. 8 is already the best law
//! of its form (its O(Δt³) error, (Δt³/12) θ⃛, is not linear in v_t, Δv):
//! q ≤ 0.02. A learned relation is its own refit (q = 0), so it never
//! warns. The share explained by the GP inputs is reported, not judged: a
//! relation that is as good as a linear law gets can still leave an
//! input-dependent error of the size of the noise (the paper's pendulum
//! swinging fast does), and only the standard method removes that.
//! Rows outside pairs (the general linear method), and a pair's explicit
//! linear row under derivative reconstruction (no position-form law), get
//! the numbers without the law comparison.

use nalgebra::{DMatrix, DVector};

use super::relation::least_squares;
use super::spec::Structure;

/// Warn when a refitted law removes at least this share of Σ e_p².
pub const IMPROVEMENT: f64 = 0.1;
/// … and the improvement's F statistic reaches this.
pub const MIN_F: f64 = 20.0;
/// Judge only with at least this many transitions per law term.
pub const MIN_POINTS_PER_TERM: usize = 10;

/// What the training data says about one reconstructed state's relation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RelationDiagnostics {
    /// The reconstructed state.
    pub state: usize,
    /// Its pair (index into `ModelSpec::pairs`), if any.
    pub pair: Option<usize>,
    /// The relation's name as asked (`trapezoid`, `learned`, …; `linear`
    /// for the general linear method's rows).
    pub relation: String,
    /// Transitions judged.
    pub n: usize,
    /// Mean of e = Δr − M_r ξ.
    pub residual_mean: f64,
    /// Standard deviation of e.
    pub residual_std: f64,
    /// Standard deviation of Δr itself.
    pub change_std: f64,
    /// Share of Σe² explained by [1, z] (uncentred R², in [0, 1]).
    pub explained: f64,
    /// The same adjusted for the number of regressors (may be < 0).
    pub explained_adjusted: f64,
    /// σ_κ the model uses.
    pub sigma_kappa: f64,
    /// σ_κ / std(Δr).
    pub sigma_kappa_relative: f64,
    /// RMS of the pair's law residual e_p = Δp − law (position units);
    /// `None` without a law comparison (module docs).
    pub law_residual_rms: Option<f64>,
    /// RMS of e_p after refitting the law's terms by least squares.
    pub learned_residual_rms: Option<f64>,
    /// q: the share of Σ e_p² the refit removes.
    pub learned_improvement: Option<f64>,
    /// Set when the relation is systematically violated.
    pub warnings: Vec<RelationWarning>,
}

/// A relation that does not fit the plant.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum RelationWarning {
    /// A learned linear law explains the position's change clearly
    /// better than the relation.
    WorseThanLearned {
        /// The reconstructed state.
        state: usize,
        /// The pair's position.
        position: usize,
        relation: String,
        /// RMS of e_p under the relation and under the refitted law.
        residual_rms: f64,
        learned_rms: f64,
        /// q.
        improvement: f64,
    },
}

impl RelationWarning {
    /// The message, naming states by `name(i)`.
    pub fn message(&self, name: &dyn Fn(usize) -> String) -> String {
        match self {
            RelationWarning::WorseThanLearned {
                position,
                relation,
                residual_rms,
                learned_rms,
                improvement,
                ..
            } => format!(
                "the {relation} relation explains Δ{} worse than a learned linear one (RMS residual {residual_rms:.2e} vs {learned_rms:.2e}: {:.0} % of its residual is systematic, which Σ_κ treats as white noise): try relation `learned`, the plant's own discretisation, or the standard method",
                name(*position),
                100.0 * improvement
            ),
        }
    }
}

/// The diagnostics of every reconstructed row of `structure` (F entries,
/// its order). `states` n × D, `actions` n × U, `deltas` n × D (wrapped),
/// `z` the GP inputs n × A, `kappa_var` F, `relation_names` F.
pub fn diagnose(
    structure: &Structure,
    states: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    deltas: &DMatrix<f64>,
    z: &DMatrix<f64>,
    kappa_var: &[f64],
    relation_names: &[String],
) -> Vec<RelationDiagnostics> {
    let dt = structure.dt;
    let n = states.nrows();
    let nf = n.max(1) as f64;
    let (d, u) = (structure.state_dim, structure.action_dim);
    let a = z.ncols();
    // Regressors [1, z] (n × (1 + A)).
    let k = 1 + a;
    let reg = DMatrix::from_fn(n, k, |t, c| if c == 0 { 1.0 } else { z[(t, c - 1)] });
    let mut out = Vec::with_capacity(structure.n_reconstructed());
    for (row, &r) in structure.reconstructed.iter().enumerate() {
        let m = structure.m.row(row);
        let resid = DVector::from_fn(n, |t, _| {
            let mut pred = 0.0;
            for c in 0..d {
                pred += m[c] * states[(t, c)];
            }
            for c in 0..u {
                pred += m[d + c] * actions[(t, c)];
            }
            for (j, &i) in structure.modelled.iter().enumerate() {
                pred += m[d + u + j] * deltas[(t, i)];
            }
            deltas[(t, r)] - pred
        });
        let mean = resid.sum() / nf;
        let ss = resid.norm_squared();
        let std = (resid.map(|v| (v - mean).powi(2)).sum() / nf).sqrt();
        let dr = deltas.column(r);
        let dr_mean = dr.sum() / nf;
        let change_std = (dr.map(|v| (v - dr_mean).powi(2)).sum() / nf).sqrt();
        let (explained, explained_adjusted) = if n > k && ss > 0.0 {
            let fit = least_squares(&reg, &resid);
            let ex = (1.0 - fit.rss / ss).clamp(0.0, 1.0);
            let adj = 1.0 - (fit.rss / (n - k) as f64) / (ss / nf);
            (ex, adj)
        } else {
            (0.0, 0.0)
        };
        let relation = relation_names
            .get(row)
            .cloned()
            .unwrap_or_else(|| "linear".into());
        let law_check = law_comparison(structure, row, &resid, states, actions, deltas, dt);
        let mut warnings = Vec::new();
        if let Some(c) = &law_check
            && c.improvement >= IMPROVEMENT
            && c.f >= MIN_F
            && n >= MIN_POINTS_PER_TERM * c.terms
        {
            warnings.push(RelationWarning::WorseThanLearned {
                state: r,
                position: c.position,
                relation: relation.clone(),
                residual_rms: c.rms,
                learned_rms: c.refit_rms,
                improvement: c.improvement,
            });
        }
        let kv = kappa_var.get(row).copied().unwrap_or(0.0).max(0.0);
        out.push(RelationDiagnostics {
            state: r,
            pair: structure.pair_of_reconstructed[row],
            relation,
            n,
            residual_mean: mean,
            residual_std: std,
            change_std,
            explained,
            explained_adjusted,
            sigma_kappa: kv.sqrt(),
            sigma_kappa_relative: if change_std > 0.0 {
                kv.sqrt() / change_std
            } else {
                0.0
            },
            law_residual_rms: law_check.as_ref().map(|c| c.rms),
            learned_residual_rms: law_check.as_ref().map(|c| c.refit_rms),
            learned_improvement: law_check.as_ref().map(|c| c.improvement),
            warnings,
        });
    }
    out
}

/// The law comparison of one pair row (module docs).
struct LawCheck {
    position: usize,
    terms: usize,
    rms: f64,
    refit_rms: f64,
    improvement: f64,
    f: f64,
}

fn law_comparison(
    structure: &Structure,
    row: usize,
    resid: &DVector<f64>,
    states: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    deltas: &DMatrix<f64>,
    dt: f64,
) -> Option<LawCheck> {
    let (p, v) = structure.pair_members[row]?;
    let r = structure.reconstructed[row];
    let relation = structure.relations[row].as_ref()?;
    let law = relation.law();
    // e_p in position units: e itself when p is reconstructed, −b Δt e
    // when v is (derivative reconstruction of a law).
    let e_p = if r == p {
        resid.clone()
    } else {
        let law = law.as_ref()?;
        resid * (-law.b * dt)
    };
    let (states_t, actions_t): (Vec<usize>, Vec<usize>) = match &law {
        Some(l) => (
            l.states.iter().map(|s| s.0).collect(),
            l.actions.iter().map(|s| s.0).collect(),
        ),
        None => (Vec::new(), Vec::new()),
    };
    let n = states.nrows();
    let k = 2 + states_t.len() + actions_t.len();
    if n <= k {
        return None;
    }
    let x = DMatrix::from_fn(n, k, |t, c| match c {
        0 => dt * states[(t, v)],
        1 => dt * deltas[(t, v)],
        c if c < 2 + states_t.len() => states[(t, states_t[c - 2])],
        c => actions[(t, actions_t[c - 2 - states_t.len()])],
    });
    let rss = e_p.norm_squared();
    if rss <= 0.0 {
        return None;
    }
    let refit = least_squares(&x, &e_p).rss;
    let improvement = (1.0 - refit / rss).clamp(0.0, 1.0);
    let f = if refit > 0.0 {
        ((rss - refit) / k as f64) / (refit / (n - k) as f64)
    } else {
        f64::INFINITY
    };
    let nf = n as f64;
    Some(LawCheck {
        position: p,
        terms: k,
        rms: (rss / nf).sqrt(),
        refit_rms: (refit / nf).sqrt(),
        improvement,
        f,
    })
}
