//! Control policies as Gaussian-input blocks with parameters (MATH.md §4):
//! each maps the Gaussian of its input features to the moments of the
//! (unsquashed) action, with Jacobians in the inputs and in its parameters
//! ([`crate::core::moments::ParametricBlock`]). Linear and RBF policies;
//! squashing to the action bounds is a separate block (`moments::saturate`).

pub mod linear;
pub mod rbf;
