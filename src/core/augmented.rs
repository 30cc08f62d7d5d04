//! The state augmented by its angle features, w = [x; t; u] (MATH.md §3;
//! PILCO `base/propagate.m`).
//!
//! One propagation step builds a single joint Gaussian over
//!
//! ```text
//! w = [x (D); sin θ_1, cos θ_1, …, sin θ_K, cos θ_K (2K); u (U)]
//! ```
//!
//! block by block: the features t of the angle states once (§3a), the
//! action from a selection of [x; t] (§3b), the GP input z as a selection of
//! w (§3c). Every later variable's cross-covariance with the earlier ones is
//! then cov(y, out) = cov(y, in) C, so cov(u, sin θ) is the policy's, not
//! the one a Gaussian (x, u) would imply. A block input that is a selection
//! of w is described by a list of [`Source`]s; an [`AugmentedLayout`] turns
//! it into indices of w. Which states and features enter the GP input is
//! therefore one list ([`crate::core::relations::Structure::gp_inputs`]),
//! PILCO's `dyni` (plus the actions).

use nalgebra::{DMatrix, DVector};

use super::CoreError;
use super::moments::trig::TrigFeatures;
use super::moments::{Gaussian, check_input};

/// One entry of a block input that is a selection of the augmented state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// State x_i.
    State(usize),
    /// sin x_i of an angle state i.
    Sin(usize),
    /// cos x_i of an angle state i.
    Cos(usize),
    /// Action u_j.
    Action(usize),
}

impl Source {
    /// Its value at a known state `x` (D) and action `u` (U). Indices must
    /// be in range (they are checked when a layout resolves them).
    pub fn eval(self, x: &[f64], u: &[f64]) -> f64 {
        match self {
            Source::State(i) => x[i],
            Source::Sin(i) => x[i].sin(),
            Source::Cos(i) => x[i].cos(),
            Source::Action(j) => u[j],
        }
    }

    /// The angle state whose feature this is, if it is one.
    pub fn angle(self) -> Option<usize> {
        match self {
            Source::Sin(i) | Source::Cos(i) => Some(i),
            _ => None,
        }
    }
}

/// PILCO's input convention: the states that are not angles, in increasing
/// order, then (sin θ, cos θ) of each angle in the order given
/// (`gTrig.m`'s interleaving).
pub fn trig_inputs(state_dim: usize, angles: &[usize]) -> Vec<Source> {
    let mut v: Vec<Source> = (0..state_dim)
        .filter(|i| !angles.contains(i))
        .map(Source::State)
        .collect();
    for &a in angles {
        v.push(Source::Sin(a));
        v.push(Source::Cos(a));
    }
    v
}

/// The layout of w = [x (D); sin/cos of `angles` (2K); u (U)].
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedLayout {
    state_dim: usize,
    action_dim: usize,
    angles: Vec<usize>,
}

impl AugmentedLayout {
    /// `angles`: distinct indices below `state_dim`, in feature order.
    pub fn new(state_dim: usize, action_dim: usize, angles: &[usize]) -> Result<Self, CoreError> {
        for (k, &i) in angles.iter().enumerate() {
            if i >= state_dim || angles[..k].contains(&i) {
                return Err(CoreError::InvalidSpec(format!(
                    "angle index {i} repeated or out of range for {state_dim} states"
                )));
            }
        }
        Ok(Self {
            state_dim,
            action_dim,
            angles: angles.to_vec(),
        })
    }

    /// The layout whose features cover the angles of `first` (in their
    /// order) and then those of `then` not already among them.
    pub fn covering(
        state_dim: usize,
        action_dim: usize,
        first: &[usize],
        then: &[usize],
    ) -> Result<Self, CoreError> {
        let mut angles = first.to_vec();
        for &a in then {
            if !angles.contains(&a) {
                angles.push(a);
            }
        }
        Self::new(state_dim, action_dim, &angles)
    }

    /// D.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// U.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The angle states, in feature order.
    pub fn angles(&self) -> &[usize] {
        &self.angles
    }

    /// D + 2K, the length of [x; t].
    pub fn state_features_dim(&self) -> usize {
        self.state_dim + 2 * self.angles.len()
    }

    /// D + 2K + U.
    pub fn dim(&self) -> usize {
        self.state_features_dim() + self.action_dim
    }

    /// The feature block t = (sin θ, cos θ) of the angles over x (D), or
    /// None without angles.
    pub fn trig(&self) -> Result<Option<TrigFeatures>, CoreError> {
        if self.angles.is_empty() {
            return Ok(None);
        }
        TrigFeatures::new(self.state_dim, &self.angles).map(Some)
    }

    /// The index of `s` in w.
    pub fn index(&self, s: Source) -> Result<usize, CoreError> {
        let feature = |i: usize, off: usize| {
            self.angles
                .iter()
                .position(|&a| a == i)
                .map(|k| self.state_dim + 2 * k + off)
                .ok_or_else(|| {
                    CoreError::InvalidSpec(format!(
                        "state {i} is read through sin/cos but is not among the angle states {:?}",
                        self.angles
                    ))
                })
        };
        match s {
            Source::State(i) if i < self.state_dim => Ok(i),
            Source::Action(j) if j < self.action_dim => Ok(self.state_features_dim() + j),
            Source::Sin(i) => feature(i, 0),
            Source::Cos(i) => feature(i, 1),
            Source::State(i) => Err(CoreError::InvalidSpec(format!(
                "state index {i} out of range for {} states",
                self.state_dim
            ))),
            Source::Action(j) => Err(CoreError::InvalidSpec(format!(
                "action index {j} out of range for {} actions",
                self.action_dim
            ))),
        }
    }

    /// The indices in w of a list of sources (a block's input selection).
    pub fn indices(&self, sources: &[Source]) -> Result<Vec<usize>, CoreError> {
        sources.iter().map(|&s| self.index(s)).collect()
    }

    /// The indices of [x; u] in w (D + U).
    pub fn state_action_indices(&self) -> Vec<usize> {
        let off = self.state_features_dim();
        (0..self.state_dim)
            .chain((0..self.action_dim).map(|j| off + j))
            .collect()
    }
}

/// The moment-matched Gaussian of a selection `sources` (states and
/// sin/cos of states, no actions) of [x; t] at x ~ N(m, s) (D): the joint
/// of [`TrigFeatures::augment`] (MATH.md §3a) at the sources' indices.
pub fn selection_moments(
    sources: &[Source],
    m: &DVector<f64>,
    s: &DMatrix<f64>,
) -> Result<Gaussian, CoreError> {
    let mut angles = Vec::new();
    for a in sources.iter().filter_map(|s| s.angle()) {
        if !angles.contains(&a) {
            angles.push(a);
        }
    }
    let layout = AugmentedLayout::new(m.len(), 0, &angles)?;
    let idx = layout.indices(sources)?;
    let joint = match layout.trig()? {
        Some(t) => t.augment(m, s)?,
        None => {
            check_input(m.len(), m, s)?;
            Gaussian {
                mean: m.clone(),
                cov: s.clone(),
            }
        }
    };
    Ok(Gaussian {
        mean: DVector::from_fn(idx.len(), |i, _| joint.mean[idx[i]]),
        cov: DMatrix::from_fn(idx.len(), idx.len(), |i, j| joint.cov[(idx[i], idx[j])]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_resolves_sources() {
        let l = AugmentedLayout::covering(4, 2, &[3], &[1, 3]).unwrap();
        assert_eq!(l.angles(), &[3, 1]);
        assert_eq!(l.dim(), 10);
        let idx = l
            .indices(&[
                Source::State(2),
                Source::Sin(3),
                Source::Cos(3),
                Source::Sin(1),
                Source::Cos(1),
                Source::Action(1),
            ])
            .unwrap();
        assert_eq!(idx, vec![2, 4, 5, 6, 7, 9]);
        assert_eq!(l.state_action_indices(), vec![0, 1, 2, 3, 8, 9]);
        assert!(l.index(Source::Sin(0)).is_err());
        assert!(l.index(Source::State(4)).is_err());
        assert!(l.index(Source::Action(2)).is_err());
        assert!(AugmentedLayout::new(2, 1, &[1, 1]).is_err());
        assert!(AugmentedLayout::new(2, 1, &[2]).is_err());
    }

    #[test]
    fn trig_inputs_follow_pilco_order() {
        let v = trig_inputs(4, &[3, 1]);
        assert_eq!(
            v,
            vec![
                Source::State(0),
                Source::State(2),
                Source::Sin(3),
                Source::Cos(3),
                Source::Sin(1),
                Source::Cos(1)
            ]
        );
        let x = [0.1, 0.2, 0.3, 0.4];
        assert_eq!(Source::Cos(3).eval(&x, &[]), 0.4f64.cos());
        assert_eq!(Source::Action(0).eval(&x, &[7.0]), 7.0);
    }
}
