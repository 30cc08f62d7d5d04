//! What a dynamics model is asked to be: the method, the known
//! position–velocity pairs, the angle states, Δt, the general linear relation
//! Δŝ = M ξ + κ and how Σ_κ is chosen (MATH.md §7; the paper, section III-C
//! and eq. 8).
//!
//! [`ModelSpec::validate`] turns a user's specification into a
//! [`Structure`]: which states get a GP (the modelled states s, in
//! increasing index order), which are reconstructed (ŝ), the F × (D + U + E)
//! matrix M over ξ = [x_t; u_t; Δs] (E = D − F), and the layout of the GP
//! input z = [non-angle states; (sin θ, cos θ) per angle; u] (PILCO's
//! dynamics input convention). Every rejection is a
//! [`CoreError::InvalidSpec`] whose message names the offending entry.

use nalgebra::DMatrix;

use super::relation::{PairLaw, Relation};
use crate::core::CoreError;
use crate::core::augmented::{Source, trig_inputs};

/// How the state changes are modelled. Serialised as its [`Method::name`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// One GP per state change (PILCO).
    Standard,
    /// GPs for the velocities' changes; each pair's position change is
    /// reconstructed: Δp = Δt v_t + (Δt/2) Δv + κ (the paper's "position
    /// reconstruction", eq. 8).
    Integral,
    /// GPs for the positions' changes; each pair's velocity change is
    /// reconstructed: Δv = (2/Δt) Δp − 2 v_t + κ (the paper's "velocity
    /// reconstruction", eq. 8).
    Derivative,
    /// A user-supplied relation Δŝ = M ξ + κ (the paper, eq. 7).
    Linear,
}

impl Method {
    /// The lower-case name used at the edges (`standard`, `integral`, …).
    pub fn name(self) -> &'static str {
        match self {
            Method::Standard => "standard",
            Method::Integral => "integral",
            Method::Derivative => "derivative",
            Method::Linear => "linear",
        }
    }

    /// The inverse of [`Self::name`] for the methods chosen by name alone
    /// (`standard`, `integral`, `derivative`); `linear` needs its M, so it
    /// is `None` like any unknown name.
    pub fn from_name(name: &str) -> Option<Method> {
        match name {
            "standard" => Some(Method::Standard),
            "integral" => Some(Method::Integral),
            "derivative" => Some(Method::Derivative),
            _ => None,
        }
    }
}

/// A known pair of state indices with v = dp/dt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PositionVelocityPair {
    /// Index of the position p in x (may be an angle state, e.g. the
    /// pendulum's θ).
    pub position: usize,
    /// Index of the velocity v = dp/dt in x.
    pub velocity: usize,
}

/// How the variance σ_κ² of one reconstructed state's relation error κ is
/// chosen (MATH.md §7, last paragraph): the one type of the option from a
/// request or the command line to the core, and its stored form
/// (`"learned"`, `{"variance": v}`, `{"factor": f}`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kappa {
    /// Learned from the data (the joint likelihood of the paper's eq. 9 for
    /// position–velocity pairs; the mean squared residual of the relation
    /// at the observed Δs for a general linear relation).
    #[default]
    Learned,
    /// Fixed by the user: the variance σ_κ² itself (≥ 0; the paper's
    /// unicycle: 1e-8).
    Variance(f64),
    /// Learned, then the variance multiplied by this factor (> 0): a more
    /// cautious Σ_κ made learning succeed more often in the paper (section
    /// VI-A).
    Factor(f64),
}

impl Kappa {
    /// The label in study file names and summaries: `learned`,
    /// `fixed<v:e>`, `x<f>`.
    pub fn label(&self) -> String {
        match self {
            Self::Learned => "learned".into(),
            Self::Variance(v) => format!("fixed{v:e}"),
            Self::Factor(f) => format!("x{f}"),
        }
    }
}

impl std::fmt::Display for Kappa {
    /// The command line's form, which [`str::parse`] reads back: `learned`,
    /// a variance (`1e-8`), `x<factor>` (`x100`).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Learned => f.write_str("learned"),
            Self::Variance(v) => write!(f, "{v:e}"),
            Self::Factor(x) => write!(f, "x{x}"),
        }
    }
}

impl std::str::FromStr for Kappa {
    type Err = CoreError;
    /// `learned`, a variance (`1e-8`, ≥ 0) or `x<factor>` (`x100`, > 0).
    fn from_str(s: &str) -> Result<Self, CoreError> {
        let s = s.trim();
        if s == "learned" {
            return Ok(Self::Learned);
        }
        if let Some(f) = s.strip_prefix('x') {
            let f: f64 = f
                .parse()
                .map_err(|e| invalid(format!("σ_κ factor {s:?}: {e}")))?;
            if !(f.is_finite() && f > 0.0) {
                return Err(invalid(format!(
                    "σ_κ inflation factor must be positive, got {f}"
                )));
            }
            return Ok(Self::Factor(f));
        }
        let v: f64 = s.parse().map_err(|e| {
            invalid(format!(
                "σ_κ option {s:?}: expected learned, a variance or x<factor>: {e}"
            ))
        })?;
        if !(v.is_finite() && v >= 0.0) {
            return Err(invalid(format!(
                "σ_κ variance must be non-negative, got {v}"
            )));
        }
        Ok(Self::Variance(v))
    }
}

/// A general linear relation Δŝ = M ξ + κ, ξ = [x_t; u_t; Δs] (paper eq. 7).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearRelation {
    /// Indices (into x) of the F reconstructed states, in the order of M's
    /// rows. Every other state is modelled by a GP.
    pub reconstructed: Vec<usize>,
    /// F × (D + U + (D − F)). Columns: x_t (D), u_t (U), then the changes Δs
    /// of the modelled states in increasing state-index order.
    pub m: DMatrix<f64>,
}

/// A user's description of a dynamics model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub method: Method,
    /// D.
    pub state_dim: usize,
    /// U.
    pub action_dim: usize,
    /// Δt in seconds (> 0; used by the integral and derivative relations).
    pub dt: f64,
    /// Angle states: they enter the GP input as (sin θ, cos θ) (MATH.md §3a).
    pub angles: Vec<usize>,
    /// Known position–velocity pairs (required by `Integral`/`Derivative`;
    /// allowed, and unused, for `Standard`).
    pub pairs: Vec<PositionVelocityPair>,
    /// The relation for `Method::Linear` (None otherwise).
    pub relation: Option<LinearRelation>,
    /// The relation of each pair (integral / derivative reconstruction;
    /// [`super::relation`]): one per pair, one for all, or none for
    /// [`Relation::Trapezoid`] (eq. 8) everywhere. Allowed, and unused, for
    /// `Standard`; must be empty for `Linear`.
    pub relations: Vec<Relation>,
    /// Σ_κ, one entry per reconstructed state (in the order of
    /// [`Structure::reconstructed`]), or a single entry applied to all.
    /// Empty means `Learned` for all. Must be empty for `Standard`.
    pub kappa: Vec<Kappa>,
    /// States left out of the GP input z (an angle loses both its sine and
    /// cosine); their changes are still modelled or reconstructed. PILCO's
    /// unicycle (`dyni`) leaves out the yaw, on which its dynamics do not
    /// depend. Empty: every state is an input.
    pub excluded_inputs: Vec<usize>,
}

/// The validated, derived form of a [`ModelSpec`].
#[derive(Debug, Clone, PartialEq)]
pub struct Structure {
    /// D.
    pub state_dim: usize,
    /// U.
    pub action_dim: usize,
    /// Δt (s).
    pub dt: f64,
    /// States with a GP (E = D − F of them), increasing index: the order of
    /// the GP outputs and of Δs in ξ.
    pub modelled: Vec<usize>,
    /// Reconstructed states ŝ (F), in the order of M's rows.
    pub reconstructed: Vec<usize>,
    /// M: F × (D + U + E) over ξ = [x_t; u_t; Δs].
    pub m: DMatrix<f64>,
    /// Σ_κ choice per reconstructed state (F).
    pub kappa: Vec<Kappa>,
    /// For each reconstructed state, the pair it comes from (index into
    /// `ModelSpec::pairs`), if any: such states are trained with the joint
    /// likelihood of [`super::likelihood`].
    pub pair_of_reconstructed: Vec<Option<usize>>,
    /// For each reconstructed state of a pair, its relation (F entries;
    /// `None` for the rows of a general linear relation). A
    /// [`Relation::Learned`] row of M is zero until training fits it
    /// ([`ModelSpec::with_fitted_laws`]).
    pub relations: Vec<Option<Relation>>,
    /// For each reconstructed state of a pair, that pair's (position,
    /// velocity) state indices (F entries; `None` outside pairs).
    pub pair_members: Vec<Option<(usize, usize)>>,
    /// Non-angle states, increasing index: the first entries of z.
    pub non_angle: Vec<usize>,
    /// Angle states, increasing index: z continues with
    /// (sin θ, cos θ) for each, interleaved (PILCO `gTrig.m`), then u.
    pub angles: Vec<usize>,
    /// The GP input z as a selection of the augmented state
    /// w = [x; sin/cos of `angles`; u] ([`crate::core::augmented`]): the
    /// non-angle states, (sin θ, cos θ) of each angle, then the actions
    /// (PILCO's `dyni` followed by the actions). Training inputs and the
    /// propagation's GP input are both read off this one list.
    pub gp_inputs: Vec<Source>,
}

impl Structure {
    /// E = D − F, the number of GP outputs.
    pub fn n_modelled(&self) -> usize {
        self.modelled.len()
    }

    /// F.
    pub fn n_reconstructed(&self) -> usize {
        self.reconstructed.len()
    }

    /// A = dim z, the length of [`Self::gp_inputs`] (by default
    /// (#non-angle states) + 2 (#angles) + U).
    pub fn gp_input_dim(&self) -> usize {
        self.gp_inputs.len()
    }

    /// The deterministic GP input z for a known (x, u) (MATH.md §1: angles
    /// as (sin θ, cos θ)). `x`: D, `u`: U; returns A values.
    pub fn gp_input(&self, x: &[f64], u: &[f64]) -> Vec<f64> {
        self.gp_inputs.iter().map(|s| s.eval(x, u)).collect()
    }

    /// Whether a relation still has to be fitted (a [`Relation::Learned`]
    /// row): such a structure can be trained, not predicted with.
    pub fn has_unfitted_relations(&self) -> bool {
        self.relations
            .iter()
            .any(|r| matches!(r, Some(Relation::Learned(_))))
    }

    /// Position of state `i` among the modelled states, if modelled.
    pub fn modelled_position(&self, i: usize) -> Option<usize> {
        self.modelled.iter().position(|&j| j == i)
    }
}

fn invalid(msg: String) -> CoreError {
    CoreError::InvalidSpec(msg)
}

impl ModelSpec {
    /// The standard model: one GP per state change.
    pub fn standard(state_dim: usize, action_dim: usize, dt: f64, angles: Vec<usize>) -> Self {
        Self {
            method: Method::Standard,
            state_dim,
            action_dim,
            dt,
            angles,
            pairs: Vec::new(),
            relation: None,
            relations: Vec::new(),
            kappa: Vec::new(),
            excluded_inputs: Vec::new(),
        }
    }

    /// Integral or derivative reconstruction over the given pairs, with Σ_κ
    /// learned for every pair.
    pub fn with_pairs(
        method: Method,
        state_dim: usize,
        action_dim: usize,
        dt: f64,
        angles: Vec<usize>,
        pairs: Vec<PositionVelocityPair>,
    ) -> Self {
        Self {
            method,
            state_dim,
            action_dim,
            dt,
            angles,
            pairs,
            relation: None,
            relations: Vec::new(),
            kappa: Vec::new(),
            excluded_inputs: Vec::new(),
        }
    }

    /// The relation of each pair (one per pair), expanding the empty and
    /// the one-for-all forms of [`Self::relations`].
    pub fn pair_relations(&self) -> Result<Vec<Relation>, CoreError> {
        let k = self.pairs.len();
        match self.relations.len() {
            0 => Ok(vec![Relation::Trapezoid; k]),
            1 => Ok(vec![self.relations[0].clone(); k]),
            r if r == k => Ok(self.relations.clone()),
            r => Err(invalid(format!(
                "relations has {r} entries; the model has {k} position-velocity pairs (give one entry, or one per pair)"
            ))),
        }
    }

    /// This specification with each pair's [`Relation::Learned`] replaced
    /// by its fitted law: `laws[k]` for pair k (`None` keeps the pair's
    /// relation). The result describes the trained model exactly like a
    /// fixed relation would.
    pub fn with_fitted_laws(&self, laws: &[Option<PairLaw>]) -> Result<ModelSpec, CoreError> {
        let mut rel = self.pair_relations()?;
        if laws.len() != rel.len() {
            return Err(CoreError::DimensionMismatch {
                what: "fitted laws (one per pair)",
                expected: rel.len(),
                got: laws.len(),
            });
        }
        for (r, l) in rel.iter_mut().zip(laws) {
            if let Some(l) = l {
                if !matches!(r, Relation::Learned(_)) {
                    return Err(invalid(format!(
                        "a fitted law was given for a pair whose relation is {}, not learned",
                        r.name()
                    )));
                }
                *r = Relation::Law(l.clone());
            }
        }
        let mut out = self.clone();
        out.relations = rel;
        Ok(out)
    }

    /// Checks the specification and derives its [`Structure`].
    pub fn validate(&self) -> Result<Structure, CoreError> {
        let d = self.state_dim;
        let u = self.action_dim;
        if d == 0 {
            return Err(invalid("state dimension must be at least 1".into()));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(invalid(format!(
                "dt must be a finite positive number of seconds, got {}",
                self.dt
            )));
        }
        let mut is_angle = vec![false; d];
        for &a in &self.angles {
            if a >= d {
                return Err(invalid(format!(
                    "angle state {a} is out of range for {d} states"
                )));
            }
            if is_angle[a] {
                return Err(invalid(format!("angle state {a} is listed twice")));
            }
            is_angle[a] = true;
        }
        // Pairs: in range, distinct members, each state in at most one pair.
        let mut pair_of_state: Vec<Option<usize>> = vec![None; d];
        for (k, p) in self.pairs.iter().enumerate() {
            for (role, idx) in [("position", p.position), ("velocity", p.velocity)] {
                if idx >= d {
                    return Err(invalid(format!(
                        "pair {k}: {role} index {idx} is out of range for {d} states"
                    )));
                }
            }
            if p.position == p.velocity {
                return Err(invalid(format!(
                    "pair {k}: position and velocity are the same state ({})",
                    p.position
                )));
            }
            if is_angle[p.velocity] {
                return Err(invalid(format!(
                    "pair {k}: velocity state {} is declared an angle; only a pair's position may be an angle",
                    p.velocity
                )));
            }
            for idx in [p.position, p.velocity] {
                if let Some(other) = pair_of_state[idx] {
                    return Err(invalid(format!(
                        "state {idx} appears in pairs {other} and {k}; a state may belong to one pair only"
                    )));
                }
                pair_of_state[idx] = Some(k);
            }
        }

        // Reconstructed states, their pairs, and M.
        let (reconstructed, pair_of_reconstructed): (Vec<usize>, Vec<Option<usize>>) = match self
            .method
        {
            Method::Standard => {
                if self.relation.is_some() {
                    return Err(invalid(
                            "a relation M is only used by the linear method; the standard model has none"
                                .into(),
                        ));
                }
                (Vec::new(), Vec::new())
            }
            Method::Integral | Method::Derivative => {
                if self.relation.is_some() {
                    return Err(invalid(format!(
                        "{} reconstruction builds M from the pairs; give no relation (use the linear method for a general M)",
                        self.method.name()
                    )));
                }
                if self.pairs.is_empty() {
                    return Err(invalid(format!(
                        "{} reconstruction needs at least one position-velocity pair",
                        self.method.name()
                    )));
                }
                let mut rec: Vec<(usize, usize)> = self
                    .pairs
                    .iter()
                    .enumerate()
                    .map(|(k, p)| {
                        if self.method == Method::Integral {
                            (p.position, k)
                        } else {
                            (p.velocity, k)
                        }
                    })
                    .collect();
                rec.sort_unstable();
                rec.into_iter().map(|(i, k)| (i, Some(k))).unzip()
            }
            Method::Linear => {
                if !self.relations.is_empty() {
                    return Err(invalid(
                        "the linear method takes its relation from M; give no pair relations"
                            .into(),
                    ));
                }
                if !self.pairs.is_empty() {
                    return Err(invalid(
                            "the linear method takes its relation from M; give no position-velocity pairs (or use integral/derivative)"
                                .into(),
                        ));
                }
                let rel = self.relation.as_ref().ok_or_else(|| {
                    invalid(
                        "the linear method needs a relation (reconstructed states and M)".into(),
                    )
                })?;
                if rel.reconstructed.is_empty() {
                    return Err(invalid(
                        "the linear relation reconstructs no state; use the standard method".into(),
                    ));
                }
                let mut seen = vec![false; d];
                for &i in &rel.reconstructed {
                    if i >= d {
                        return Err(invalid(format!(
                            "reconstructed state {i} is out of range for {d} states"
                        )));
                    }
                    if seen[i] {
                        return Err(invalid(format!("reconstructed state {i} is listed twice")));
                    }
                    seen[i] = true;
                }
                let n = rel.reconstructed.len();
                (rel.reconstructed.clone(), vec![None; n])
            }
        };
        let f = reconstructed.len();
        if f >= d {
            return Err(invalid(format!(
                "all {d} states would be reconstructed; at least one state must be modelled by a GP"
            )));
        }
        let modelled: Vec<usize> = (0..d).filter(|i| !reconstructed.contains(i)).collect();
        let e = modelled.len();
        let xi_dim = d + u + e;

        let m = match self.method {
            Method::Standard => DMatrix::zeros(0, xi_dim),
            Method::Integral | Method::Derivative => {
                let rels = self.pair_relations()?;
                let mut m = DMatrix::zeros(f, xi_dim);
                for (row, &k) in pair_of_reconstructed.iter().enumerate() {
                    let k = k.expect("pair-built rows have a pair");
                    let row_m = self.pair_row(k, &rels[k], &is_angle, &reconstructed, &modelled)?;
                    m.row_mut(row).copy_from(&row_m.transpose());
                }
                m
            }
            Method::Linear => {
                let rel = self.relation.as_ref().expect("checked above");
                if rel.m.nrows() != f || rel.m.ncols() != xi_dim {
                    return Err(invalid(format!(
                        "M must be F x (D + U + D - F) = {f} x {xi_dim} (xi = [x_t; u_t; delta s]), got {} x {}",
                        rel.m.nrows(),
                        rel.m.ncols()
                    )));
                }
                if let Some(k) = rel.m.iter().position(|v| !v.is_finite()) {
                    return Err(invalid(format!(
                        "M entry ({}, {}) is not finite",
                        k % f,
                        k / f
                    )));
                }
                rel.m.clone()
            }
        };

        let kappa = match (self.method, self.kappa.len()) {
            (Method::Standard, 0) => Vec::new(),
            (Method::Standard, _) => {
                return Err(invalid(
                    "the standard model reconstructs no state; kappa must be empty".into(),
                ));
            }
            (_, 0) => vec![Kappa::Learned; f],
            (_, 1) => vec![self.kappa[0]; f],
            (_, k) if k == f => self.kappa.clone(),
            (_, k) => {
                return Err(invalid(format!(
                    "kappa has {k} entries; the model reconstructs {f} states (give one entry, or one per reconstructed state)"
                )));
            }
        };
        for (j, kp) in kappa.iter().enumerate() {
            match *kp {
                Kappa::Learned => {}
                Kappa::Variance(variance) => {
                    if !(variance.is_finite() && variance >= 0.0) {
                        return Err(invalid(format!(
                            "kappa {j}: fixed variance must be finite and non-negative, got {variance}"
                        )));
                    }
                }
                Kappa::Factor(factor) => {
                    if !(factor.is_finite() && factor > 0.0) {
                        return Err(invalid(format!(
                            "kappa {j}: inflation factor must be finite and positive, got {factor}"
                        )));
                    }
                }
            }
        }

        let relations: Vec<Option<Relation>> = match self.method {
            Method::Integral | Method::Derivative => {
                let rels = self.pair_relations()?;
                pair_of_reconstructed
                    .iter()
                    .map(|k| k.map(|k| rels[k].clone()))
                    .collect()
            }
            _ => vec![None; f],
        };
        let pair_members = pair_of_reconstructed
            .iter()
            .map(|k| k.map(|k| (self.pairs[k].position, self.pairs[k].velocity)))
            .collect();
        let mut angles: Vec<usize> = self.angles.clone();
        angles.sort_unstable();
        let non_angle: Vec<usize> = (0..d).filter(|&i| !is_angle[i]).collect();
        let mut excluded = vec![false; d];
        for &i in &self.excluded_inputs {
            if i >= d {
                return Err(invalid(format!(
                    "excluded input state {i} is out of range for {d} states"
                )));
            }
            if excluded[i] {
                return Err(invalid(format!("excluded input state {i} is listed twice")));
            }
            excluded[i] = true;
        }
        let mut gp_inputs = trig_inputs(d, &angles);
        gp_inputs.retain(|s| match *s {
            Source::State(i) | Source::Sin(i) | Source::Cos(i) => !excluded[i],
            Source::Action(_) => true,
        });
        gp_inputs.extend((0..u).map(Source::Action));
        Ok(Structure {
            state_dim: d,
            action_dim: u,
            dt: self.dt,
            modelled,
            reconstructed,
            m,
            kappa,
            pair_of_reconstructed,
            relations,
            pair_members,
            non_angle,
            angles,
            gp_inputs,
        })
    }
}

impl ModelSpec {
    /// M's row (dim ξ = D + U + E) of pair `k`'s reconstructed member under
    /// `relation` (module docs of [`super::relation`]): the law (L) itself
    /// for integral reconstruction, its inverse for derivative
    /// reconstruction, the given row for [`Relation::Linear`], zeros for an
    /// unfitted [`Relation::Learned`] (its terms are checked here).
    fn pair_row(
        &self,
        k: usize,
        relation: &Relation,
        is_angle: &[bool],
        reconstructed: &[usize],
        modelled: &[usize],
    ) -> Result<nalgebra::DVector<f64>, CoreError> {
        let (d, u) = (self.state_dim, self.action_dim);
        let e = modelled.len();
        let p = self.pairs[k];
        let at = |i: usize| modelled.iter().position(|&j| j == i);
        let mut row = nalgebra::DVector::zeros(d + u + e);
        let check_terms = |states: &mut dyn Iterator<Item = usize>,
                           actions: &mut dyn Iterator<Item = usize>|
         -> Result<(), CoreError> {
            let mut seen = vec![false; d + u];
            for i in states {
                if i >= d {
                    return Err(invalid(format!(
                        "pair {k}: relation term on state {i} is out of range for {d} states"
                    )));
                }
                if is_angle[i] {
                    return Err(invalid(format!(
                        "pair {k}: relation term on state {i}, an angle: its raw value is not a meaningful regressor"
                    )));
                }
                if i == p.velocity {
                    return Err(invalid(format!(
                        "pair {k}: relation term on state {i}, the pair's velocity, which the a term already covers"
                    )));
                }
                if std::mem::replace(&mut seen[i], true) {
                    return Err(invalid(format!(
                        "pair {k}: relation term on state {i} is listed twice"
                    )));
                }
            }
            for j in actions {
                if j >= u {
                    return Err(invalid(format!(
                        "pair {k}: relation term on action {j} is out of range for {u} actions"
                    )));
                }
                if std::mem::replace(&mut seen[d + j], true) {
                    return Err(invalid(format!(
                        "pair {k}: relation term on action {j} is listed twice"
                    )));
                }
            }
            Ok(())
        };
        match relation {
            Relation::Linear(lr) => {
                for (part, v, len) in [
                    ("state", &lr.state, d),
                    ("action", &lr.action, u),
                    ("change", &lr.change, d),
                ] {
                    if v.len() != len {
                        return Err(invalid(format!(
                            "pair {k}: linear relation: {part} has {} coefficients, expected {len}",
                            v.len()
                        )));
                    }
                    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                        return Err(invalid(format!(
                            "pair {k}: linear relation: {part}[{i}] is not finite"
                        )));
                    }
                }
                for &i in reconstructed {
                    if lr.change[i] != 0.0 {
                        return Err(invalid(format!(
                            "pair {k}: linear relation: change[{i}] must be 0: state {i} is reconstructed, so its change is not in xi"
                        )));
                    }
                }
                row.rows_mut(0, d).copy_from_slice(&lr.state);
                row.rows_mut(d, u).copy_from_slice(&lr.action);
                for (j, &i) in modelled.iter().enumerate() {
                    row[d + u + j] = lr.change[i];
                }
            }
            Relation::Learned(t) => {
                check_terms(
                    &mut t.states.iter().copied(),
                    &mut t.actions.iter().copied(),
                )?;
            }
            named => {
                let law = named.law().expect("every other relation is a law");
                check_terms(
                    &mut law.states.iter().map(|s| s.0),
                    &mut law.actions.iter().map(|a| a.0),
                )?;
                let coeffs = [law.a, law.b]
                    .into_iter()
                    .chain(law.states.iter().map(|s| s.1))
                    .chain(law.actions.iter().map(|a| a.1));
                if coeffs.into_iter().any(|c| !c.is_finite()) {
                    return Err(invalid(format!(
                        "pair {k}: relation coefficients must be finite"
                    )));
                }
                let dt = self.dt;
                if self.method == Method::Integral {
                    // Δp = a Δt v_t + b Δt Δv + Σ c_i x_i + Σ d_j u_j.
                    let vj = at(p.velocity).expect("the velocity is modelled");
                    row[p.velocity] += law.a * dt;
                    row[d + u + vj] = law.b * dt;
                    for &(i, c) in &law.states {
                        row[i] += c;
                    }
                    for &(j, c) in &law.actions {
                        row[d + j] += c;
                    }
                } else {
                    // Δv = (Δp − a Δt v_t − Σ c_i x_i − Σ d_j u_j) / (b Δt).
                    if law.b == 0.0 {
                        return Err(invalid(format!(
                            "pair {k}: the {} relation does not involve the velocity's change, so derivative reconstruction cannot invert it",
                            named.name()
                        )));
                    }
                    let pj = at(p.position).expect("the position is modelled");
                    let w = 1.0 / (law.b * dt);
                    row[p.velocity] = -law.a / law.b;
                    row[d + u + pj] = w;
                    for &(i, c) in &law.states {
                        row[i] -= c * w;
                    }
                    for &(j, c) in &law.actions {
                        row[d + j] -= c * w;
                    }
                }
            }
        }
        Ok(row)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::relations::LinearRow;

    fn pend(method: Method) -> ModelSpec {
        // Pendulum: x = [θ̇, θ], θ an angle, (θ, θ̇) a pair.
        ModelSpec::with_pairs(
            method,
            2,
            1,
            0.1,
            vec![1],
            vec![PositionVelocityPair {
                position: 1,
                velocity: 0,
            }],
        )
    }

    fn err_of(spec: &ModelSpec) -> String {
        match spec.validate() {
            Err(CoreError::InvalidSpec(m)) => m,
            other => panic!("expected InvalidSpec, got {other:?}"),
        }
    }

    // Reference: the definition of `excluded_inputs` (PILCO's `dyni`): the
    // excluded states' entries — both features of an angle — leave the GP
    // input, the rest keep their order, the actions follow, and what is
    // modelled does not change; bad indices are named.
    #[test]
    fn excluded_inputs_leave_the_gp_input() {
        let mut spec = ModelSpec::standard(4, 2, 0.1, vec![2]);
        let full = spec.validate().unwrap();
        assert_eq!(full.gp_input_dim(), 3 + 2 + 2);
        spec.excluded_inputs = vec![1, 2];
        let s = spec.validate().unwrap();
        assert_eq!(
            s.gp_inputs,
            vec![
                Source::State(0),
                Source::State(3),
                Source::Action(0),
                Source::Action(1)
            ]
        );
        assert_eq!(s.modelled, full.modelled);
        assert_eq!(
            s.gp_input(&[1.0, 2.0, 3.0, 4.0], &[5.0, 6.0]),
            vec![1.0, 4.0, 5.0, 6.0]
        );
        spec.excluded_inputs = vec![4];
        assert!(err_of(&spec).contains("excluded input state 4 is out of range"));
        spec.excluded_inputs = vec![0, 0];
        assert!(err_of(&spec).contains("listed twice"));
        // With reconstruction: the pair's position can be left out too.
        let mut p = pend(Method::Integral);
        p.excluded_inputs = vec![1];
        let s = p.validate().unwrap();
        assert_eq!(s.gp_inputs, vec![Source::State(0), Source::Action(0)]);
        assert_eq!(s.reconstructed, vec![1]);
    }

    // Reference: the paper's eq. 8 and its M = [0, Δt I, 0, Δt/2 I] (position
    // reconstruction) and [0, −2I, 0, 2/Δt I] (velocity reconstruction).
    #[test]
    fn pendulum_structures_match_eq8() {
        let s = pend(Method::Integral).validate().unwrap();
        assert_eq!(s.modelled, vec![0]);
        assert_eq!(s.reconstructed, vec![1]);
        assert_eq!(s.m, DMatrix::from_row_slice(1, 4, &[0.1, 0.0, 0.0, 0.05]));
        assert_eq!(s.kappa, vec![Kappa::Learned]);
        assert_eq!(s.non_angle, vec![0]);
        assert_eq!(s.gp_input_dim(), 4);
        let z = s.gp_input(&[0.5, 1.0], &[2.0]);
        assert_eq!(z, vec![0.5, 1.0f64.sin(), 1.0f64.cos(), 2.0]);

        let s = pend(Method::Derivative).validate().unwrap();
        assert_eq!(s.modelled, vec![1]);
        assert_eq!(s.reconstructed, vec![0]);
        assert_eq!(s.m, DMatrix::from_row_slice(1, 4, &[-2.0, 0.0, 0.0, 20.0]));

        let s = ModelSpec::standard(2, 1, 0.1, vec![1]).validate().unwrap();
        assert_eq!(s.modelled, vec![0, 1]);
        assert_eq!(s.n_reconstructed(), 0);
        assert_eq!(s.m.shape(), (0, 5));
    }

    #[test]
    fn bad_specifications_are_rejected_with_named_problems() {
        let mut s = pend(Method::Integral);
        s.pairs[0].velocity = 5;
        assert!(err_of(&s).contains("velocity index 5 is out of range"));

        let mut s = pend(Method::Integral);
        s.pairs[0].velocity = 1;
        assert!(err_of(&s).contains("same state"));

        let mut s = ModelSpec::with_pairs(
            Method::Integral,
            4,
            1,
            0.1,
            vec![],
            vec![
                PositionVelocityPair {
                    position: 0,
                    velocity: 1,
                },
                PositionVelocityPair {
                    position: 2,
                    velocity: 1,
                },
            ],
        );
        assert!(err_of(&s).contains("state 1 appears in pairs 0 and 1"));
        s.pairs.clear();
        assert!(err_of(&s).contains("needs at least one position-velocity pair"));

        let mut s = pend(Method::Integral);
        s.angles = vec![0];
        assert!(err_of(&s).contains("velocity state 0 is declared an angle"));
        s.angles = vec![3];
        assert!(err_of(&s).contains("angle state 3 is out of range"));
        s.angles = vec![1, 1];
        assert!(err_of(&s).contains("listed twice"));

        let mut s = pend(Method::Integral);
        s.dt = 0.0;
        assert!(err_of(&s).contains("dt must be"));
        s.dt = f64::NAN;
        assert!(err_of(&s).contains("dt must be"));

        let mut s = pend(Method::Integral);
        s.kappa = vec![Kappa::Learned, Kappa::Learned];
        assert!(err_of(&s).contains("kappa has 2 entries"));
        s.kappa = vec![Kappa::Variance(-1.0)];
        assert!(err_of(&s).contains("fixed variance"));
        s.kappa = vec![Kappa::Factor(0.0)];
        assert!(err_of(&s).contains("inflation factor"));

        let mut s = ModelSpec::standard(2, 1, 0.1, vec![]);
        s.kappa = vec![Kappa::Learned];
        assert!(err_of(&s).contains("kappa must be empty"));

        // General linear relation.
        let mut s = ModelSpec::standard(2, 1, 0.1, vec![1]);
        s.method = Method::Linear;
        assert!(err_of(&s).contains("needs a relation"));
        s.relation = Some(LinearRelation {
            reconstructed: vec![1],
            m: DMatrix::zeros(1, 3),
        });
        let msg = err_of(&s);
        assert!(msg.contains("M must be F x (D + U + D - F) = 1 x 4") && msg.contains("got 1 x 3"));
        s.relation = Some(LinearRelation {
            reconstructed: vec![2],
            m: DMatrix::zeros(1, 4),
        });
        assert!(err_of(&s).contains("reconstructed state 2 is out of range"));
        s.relation = Some(LinearRelation {
            reconstructed: vec![0, 1],
            m: DMatrix::zeros(2, 3),
        });
        assert!(err_of(&s).contains("at least one state must be modelled"));
        let mut m = DMatrix::zeros(1, 4);
        m[(0, 2)] = f64::INFINITY;
        s.relation = Some(LinearRelation {
            reconstructed: vec![1],
            m,
        });
        assert!(err_of(&s).contains("M entry (0, 2) is not finite"));

        let mut s = pend(Method::Integral);
        s.relation = Some(LinearRelation {
            reconstructed: vec![1],
            m: DMatrix::zeros(1, 4),
        });
        assert!(err_of(&s).contains("give no relation"));

        let s = ModelSpec::standard(0, 1, 0.1, vec![]);
        assert!(err_of(&s).contains("state dimension"));
    }

    // A general relation equal to integral reconstruction gives the same
    // structure as the pair-built one (reference: eq. 8 written by hand).
    #[test]
    fn linear_relation_reproduces_integral() {
        let mut s = ModelSpec::standard(2, 1, 0.1, vec![1]);
        s.method = Method::Linear;
        s.relation = Some(LinearRelation {
            reconstructed: vec![1],
            m: DMatrix::from_row_slice(1, 4, &[0.1, 0.0, 0.0, 0.05]),
        });
        s.kappa = vec![Kappa::Variance(1e-6)];
        let a = s.validate().unwrap();
        let b = pend(Method::Integral).validate().unwrap();
        assert_eq!(a.modelled, b.modelled);
        assert_eq!(a.m, b.m);
        assert_eq!(a.pair_of_reconstructed, vec![None]);
    }

    fn pend_with(method: Method, relation: Relation) -> ModelSpec {
        let mut s = pend(method);
        s.relations = vec![relation];
        s
    }

    // Reference: each relation written out by hand over ξ = [θ̇, θ, u, Δs]
    // (Δt = 0.1). Integral rows are the law Δθ = a Δt θ̇ + b Δt Δθ̇ + …;
    // derivative rows its inverse Δθ̇ = (Δθ − a Δt θ̇ − …)/(b Δt).
    #[test]
    fn every_relation_kind_builds_its_row_of_m() {
        let row = |method, rel| pend_with(method, rel).validate().unwrap().m;
        let m1 = |v: [f64; 4]| DMatrix::from_row_slice(1, 4, &v);
        let integral = Method::Integral;
        let derivative = Method::Derivative;
        assert_eq!(
            row(integral, Relation::Trapezoid),
            m1([0.1, 0.0, 0.0, 0.05])
        );
        assert_eq!(
            row(integral, Relation::SemiImplicitEuler),
            m1([0.1, 0.0, 0.0, 0.1])
        );
        assert_eq!(row(integral, Relation::Euler), m1([0.1, 0.0, 0.0, 0.0]));
        assert_eq!(
            row(derivative, Relation::Trapezoid),
            m1([-2.0, 0.0, 0.0, 20.0])
        );
        assert_eq!(
            row(derivative, Relation::SemiImplicitEuler),
            m1([-1.0, 0.0, 0.0, 10.0])
        );
        // A law with an action term: Δθ = 0.9 Δt θ̇ + 0.4 Δt Δθ̇ + 0.02 u.
        let law = Relation::Law(PairLaw {
            a: 0.9,
            b: 0.4,
            states: vec![],
            actions: vec![(0, 0.02)],
        });
        let got = row(integral, law.clone());
        let want = m1([0.09, 0.0, 0.02, 0.04]);
        assert!((got - want).amax() < 1e-15);
        // Its inverse: Δθ̇ = Δθ/(0.04) − (0.9/0.4) θ̇ − 0.02 u/0.04.
        let got = row(derivative, law);
        let want = m1([-2.25, 0.0, -0.5, 25.0]);
        assert!((got - want).amax() < 1e-12);
        // An explicit row: coefficients on x_t, u_t and Δx by state index.
        let lin = Relation::Linear(LinearRow {
            state: vec![0.1, 0.01],
            action: vec![0.003],
            change: vec![0.07, 0.0],
        });
        assert_eq!(row(integral, lin), m1([0.1, 0.01, 0.003, 0.07]));
        // Learned rows are zero until fitted, and the structure says so.
        let st = pend_with(integral, Relation::from_name("learned").unwrap())
            .validate()
            .unwrap();
        assert!(st.has_unfitted_relations());
        assert_eq!(st.m, DMatrix::zeros(1, 4));
        let fitted = pend_with(integral, Relation::from_name("learned").unwrap())
            .with_fitted_laws(&[Some(PairLaw::ab(1.0, 1.0))])
            .unwrap()
            .validate()
            .unwrap();
        assert!(!fitted.has_unfitted_relations());
        assert_eq!(fitted.m, m1([0.1, 0.0, 0.0, 0.1]));
        assert_eq!(st.pair_members, vec![Some((1, 0))]);
    }

    #[test]
    fn bad_relations_are_rejected_with_named_problems() {
        let e = |method, rel| err_of(&pend_with(method, rel));
        assert!(
            e(Method::Derivative, Relation::Euler)
                .contains("euler relation does not involve the velocity's change")
        );
        let lin = |state: Vec<f64>, action: Vec<f64>, change: Vec<f64>| {
            Relation::Linear(LinearRow {
                state,
                action,
                change,
            })
        };
        let msg = e(Method::Integral, lin(vec![0.1], vec![0.0], vec![0.0, 0.0]));
        assert!(
            msg.contains("state has 1 coefficients, expected 2"),
            "{msg}"
        );
        let msg = e(
            Method::Integral,
            lin(vec![0.1, 0.0], vec![], vec![0.0, 0.0]),
        );
        assert!(
            msg.contains("action has 0 coefficients, expected 1"),
            "{msg}"
        );
        let msg = e(Method::Integral, lin(vec![0.1, 0.0], vec![0.0], vec![0.0]));
        assert!(
            msg.contains("change has 1 coefficients, expected 2"),
            "{msg}"
        );
        let msg = e(
            Method::Integral,
            lin(vec![0.1, 0.0], vec![0.0], vec![0.0, 1.0]),
        );
        assert!(msg.contains("change[1] must be 0"), "{msg}");
        let msg = e(
            Method::Integral,
            lin(vec![f64::NAN, 0.0], vec![0.0], vec![0.0, 0.0]),
        );
        assert!(msg.contains("state[0] is not finite"), "{msg}");
        let learned = |states: Vec<usize>, actions: Vec<usize>| {
            Relation::Learned(crate::core::relations::LearnedTerms { states, actions })
        };
        assert!(e(Method::Integral, learned(vec![1], vec![])).contains("an angle"));
        assert!(e(Method::Integral, learned(vec![0], vec![])).contains("the pair's velocity"));
        assert!(e(Method::Integral, learned(vec![5], vec![])).contains("out of range"));
        assert!(e(Method::Integral, learned(vec![], vec![1])).contains("action 1 is out of range"));
        assert!(e(Method::Integral, learned(vec![], vec![0, 0])).contains("listed twice"));
        let law = Relation::Law(PairLaw::ab(f64::INFINITY, 0.5));
        assert!(e(Method::Integral, law).contains("must be finite"));
        let mut s = pend(Method::Integral);
        s.relations = vec![Relation::Trapezoid, Relation::Euler];
        assert!(err_of(&s).contains("relations has 2 entries; the model has 1"));
        let mut s = ModelSpec::standard(2, 1, 0.1, vec![1]);
        s.method = Method::Linear;
        s.relation = Some(LinearRelation {
            reconstructed: vec![1],
            m: DMatrix::zeros(1, 4),
        });
        s.relations = vec![Relation::Euler];
        assert!(err_of(&s).contains("give no pair relations"));
        // The standard model ignores pair relations, as it ignores pairs.
        let mut s = ModelSpec::standard(2, 1, 0.1, vec![1]);
        s.relations = vec![Relation::Euler];
        assert!(s.validate().is_ok());
        // Fitted laws only replace learned relations.
        assert!(
            pend_with(Method::Integral, Relation::Euler)
                .with_fitted_laws(&[Some(PairLaw::ab(1.0, 0.0))])
                .is_err()
        );
    }
}
