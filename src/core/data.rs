//! Transition data as the numerics see it.

use nalgebra::DMatrix;

use super::CoreError;

/// A set of transitions (x_t, u_t, x_{t+1}), one per row.
///
/// Shapes: `states` n × D, `actions` n × U, `next_states` n × D.
/// (Deserialised values are unchecked: pass them through [`Transitions::new`].)
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Transitions {
    pub states: DMatrix<f64>,
    pub actions: DMatrix<f64>,
    pub next_states: DMatrix<f64>,
}

impl Transitions {
    /// Checks shapes and finiteness.
    pub fn new(
        states: DMatrix<f64>,
        actions: DMatrix<f64>,
        next_states: DMatrix<f64>,
    ) -> Result<Self, CoreError> {
        let n = states.nrows();
        if actions.nrows() != n {
            return Err(CoreError::DimensionMismatch {
                what: "actions rows",
                expected: n,
                got: actions.nrows(),
            });
        }
        if next_states.nrows() != n {
            return Err(CoreError::DimensionMismatch {
                what: "next_states rows",
                expected: n,
                got: next_states.nrows(),
            });
        }
        if next_states.ncols() != states.ncols() {
            return Err(CoreError::DimensionMismatch {
                what: "next_states columns",
                expected: states.ncols(),
                got: next_states.ncols(),
            });
        }
        for (what, m) in [
            ("states", &states),
            ("actions", &actions),
            ("next_states", &next_states),
        ] {
            if m.iter().any(|v| !v.is_finite()) {
                return Err(CoreError::NonFinite { what });
            }
        }
        Ok(Self {
            states,
            actions,
            next_states,
        })
    }

    /// An empty set for D states and U actions.
    pub fn empty(state_dim: usize, action_dim: usize) -> Self {
        Self {
            states: DMatrix::zeros(0, state_dim),
            actions: DMatrix::zeros(0, action_dim),
            next_states: DMatrix::zeros(0, state_dim),
        }
    }

    pub fn len(&self) -> usize {
        self.states.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn state_dim(&self) -> usize {
        self.states.ncols()
    }

    pub fn action_dim(&self) -> usize {
        self.actions.ncols()
    }

    /// Appends another set with the same dimensions.
    pub fn extend(&mut self, other: &Transitions) -> Result<(), CoreError> {
        if other.state_dim() != self.state_dim() || other.action_dim() != self.action_dim() {
            return Err(CoreError::DimensionMismatch {
                what: "transition dimensions",
                expected: self.state_dim(),
                got: other.state_dim(),
            });
        }
        let stack = |a: &DMatrix<f64>, b: &DMatrix<f64>| {
            let mut m = DMatrix::zeros(a.nrows() + b.nrows(), a.ncols());
            m.rows_mut(0, a.nrows()).copy_from(a);
            m.rows_mut(a.nrows(), b.nrows()).copy_from(b);
            m
        };
        self.states = stack(&self.states, &other.states);
        self.actions = stack(&self.actions, &other.actions);
        self.next_states = stack(&self.next_states, &other.next_states);
        Ok(())
    }

    /// The transitions at the given row indices, in that order.
    pub fn select(&self, rows: &[usize]) -> Transitions {
        let pick =
            |m: &DMatrix<f64>| DMatrix::from_fn(rows.len(), m.ncols(), |r, c| m[(rows[r], c)]);
        Transitions {
            states: pick(&self.states),
            actions: pick(&self.actions),
            next_states: pick(&self.next_states),
        }
    }

    /// Targets Δx = x_{t+1} − x_t (n × D), plain differences.
    pub fn deltas(&self) -> DMatrix<f64> {
        &self.next_states - &self.states
    }

    /// Δx with the changes of the `angles` wrapped to (−π, π]: an angle
    /// going 3.1 → −3.1 moved by +0.083, not −6.2 (the angle convention of
    /// training targets and relations; a step is assumed to turn by less
    /// than half a revolution).
    pub fn deltas_wrapped(&self, angles: &[usize]) -> DMatrix<f64> {
        let mut dx = self.deltas();
        for &i in angles {
            if i < dx.ncols() {
                dx.column_mut(i).apply(|v| *v = wrap_angle(*v));
            }
        }
        dx
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::PI;
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI { w + 2.0 * PI } else { w }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Reference: the angle convention by hand — 3.1 → −3.1 is a turn of
    // 2π − 6.2 ≈ +0.0832 rad; a non-angle state keeps its plain difference.
    #[test]
    fn angle_changes_are_wrapped() {
        let t = Transitions::new(
            DMatrix::from_row_slice(2, 2, &[1.0, 3.1, 0.0, -3.0]),
            DMatrix::zeros(2, 1),
            DMatrix::from_row_slice(2, 2, &[-1.0, -3.1, 0.5, 3.0]),
        )
        .unwrap();
        let d = t.deltas_wrapped(&[1]);
        assert!((d[(0, 1)] - (2.0 * std::f64::consts::PI - 6.2)).abs() < 1e-12);
        assert!((d[(0, 1)] - 0.0832).abs() < 1e-4);
        assert!((d[(1, 1)] - (6.0 - 2.0 * std::f64::consts::PI)).abs() < 1e-12);
        assert_eq!(d[(0, 0)], -2.0);
        assert_eq!(t.deltas()[(0, 1)], -6.2);
    }
}
