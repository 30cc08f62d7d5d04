//! Control policies as Gaussian-input blocks with parameters (MATH.md §4):
//! each maps the Gaussian of its input features to the moments of the
//! (unsquashed) action, with Jacobians in the inputs and in its parameters
//! ([`crate::core::moments::ParametricBlock`]). Linear and RBF policies;
//! squashing to the action bounds is a separate block (`moments::saturate`).

pub mod linear;
pub mod rbf;

/// A policy's family, the one form from a request to the stored policy
/// (`policies.kind` and `policies.params.kind` hold its [`PolicyKind::as_str`]:
/// `rbf`, `linear`, the strings rows have always held).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// PILCO's RBF network ([`rbf::RbfPolicy`]).
    Rbf,
    /// u = W z + b ([`linear::LinearPolicy`]).
    Linear,
}

impl PolicyKind {
    /// The stored name: `rbf` or `linear`.
    pub fn as_str(self) -> &'static str {
        match self {
            PolicyKind::Rbf => "rbf",
            PolicyKind::Linear => "linear",
        }
    }
}
