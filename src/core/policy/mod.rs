//! Policies: linear and RBF, with sine-saturated bounds.

pub mod linear;
