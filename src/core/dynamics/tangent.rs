//! Forward-mode tangents of small matrices over the P = A + A² input
//! directions (m, then vec s column-major) of a Gaussian block: the chain
//! rule through a sequence of blocks (MATH.md §3) without writing each
//! composed Jacobian by hand.
//!
//! A [`Tan`] holds a matrix X (r × c) and, for every direction k, vec ∂X/∂k
//! as column k of an (r·c) × P matrix. Stacking those columns is the same
//! memory as the r × (c·P) matrix [∂X/∂1 … ∂X/∂P], so a constant left factor
//! costs one GEMM; right factors loop over the directions.

use nalgebra::{DMatrix, DMatrixView};

/// A matrix and its tangents (`d` is None for a constant).
#[derive(Debug, Clone)]
pub(crate) struct Tan {
    pub v: DMatrix<f64>,
    /// (rows · cols) × P, or None when X does not depend on the input.
    pub d: Option<DMatrix<f64>>,
}

impl Tan {
    pub fn constant(v: DMatrix<f64>) -> Self {
        Self { v, d: None }
    }

    pub fn new(v: DMatrix<f64>, d: DMatrix<f64>) -> Self {
        debug_assert_eq!(d.nrows(), v.len());
        Self { v, d: Some(d) }
    }

    /// X Y with the product rule: d(XY) = dX Y + X dY.
    pub fn mul(&self, other: &Tan) -> Tan {
        let v = &self.v * &other.v;
        let (r, c) = self.v.shape();
        let c2 = other.v.ncols();
        let p = match (&self.d, &other.d) {
            (None, None) => return Tan::constant(v),
            (Some(d), _) | (None, Some(d)) => d.ncols(),
        };
        let mut out = DMatrix::zeros(r * c2, p);
        if let Some(db) = &other.d {
            // X [dY_1 … dY_P]: one GEMM on the reshaped tangents.
            let dbv = DMatrixView::from_slice(db.as_slice(), c, c2 * p);
            let prod = &self.v * dbv;
            out.as_mut_slice().copy_from_slice(prod.as_slice());
        }
        if let Some(da) = &self.d {
            let mut tmp = DMatrix::zeros(r, c2);
            let rows = r * c;
            for k in 0..p {
                let dak = DMatrixView::from_slice(&da.as_slice()[k * rows..(k + 1) * rows], r, c);
                tmp.gemm(1.0, &dak, &other.v, 0.0);
                let col = &mut out.as_mut_slice()[k * r * c2..(k + 1) * r * c2];
                for (o, t) in col.iter_mut().zip(tmp.as_slice()) {
                    *o += t;
                }
            }
        }
        Tan::new(v, out)
    }

    /// Xᵀ.
    pub fn t(&self) -> Tan {
        let (r, c) = self.v.shape();
        let v = self.v.transpose();
        match &self.d {
            None => Tan::constant(v),
            Some(d) => {
                let mut out = DMatrix::zeros(r * c, d.ncols());
                for j in 0..c {
                    for i in 0..r {
                        out.row_mut(j + c * i).copy_from(&d.row(i + r * j));
                    }
                }
                Tan::new(v, out)
            }
        }
    }

    /// X + Y.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn add(&self, other: &Tan) -> Tan {
        let v = &self.v + &other.v;
        let d = match (&self.d, &other.d) {
            (None, None) => None,
            (Some(a), None) => Some(a.clone()),
            (None, Some(b)) => Some(b.clone()),
            (Some(a), Some(b)) => Some(a + b),
        };
        Tan { v, d }
    }

    /// (X + Xᵀ)/2 for square X, value and tangents.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn symmetrised(&self) -> Tan {
        let tt = self.t();
        let v = (&self.v + &tt.v) * 0.5;
        let d = match (&self.d, &tt.d) {
            (Some(a), Some(b)) => Some((a + b) * 0.5),
            _ => None,
        };
        Tan { v, d }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::testing::{random_spd, rng};

    fn vecm(m: &DMatrix<f64>) -> nalgebra::DVector<f64> {
        nalgebra::DVector::from_column_slice(m.as_slice())
    }

    /// Reference: central differences of X(θ)ᵀ Y(θ) X(θ) with X, Y smooth
    /// in a 2-vector θ (tangents written by hand for X and Y).
    #[test]
    fn product_rule_matches_central_differences() {
        let mut r = rng(3);
        let a0 = random_spd(&mut r, 3, 1.0);
        let b0 = DMatrix::from_fn(3, 2, |i, j| (i + 2 * j) as f64 * 0.3 - 0.5);
        let x_of = |t: &[f64]| &a0 * t[0].sin() + DMatrix::identity(3, 3) * t[1];
        let y_of = |t: &[f64]| &b0 * (t[0] * t[1]).exp();
        let th: [f64; 2] = [0.4, -0.7];
        let dx = {
            let mut d = DMatrix::zeros(9, 2);
            d.set_column(0, &vecm(&(&a0 * th[0].cos())));
            d.set_column(1, &vecm(&DMatrix::<f64>::identity(3, 3)));
            d
        };
        let dy = {
            let e = (th[0] * th[1]).exp();
            let mut d = DMatrix::zeros(6, 2);
            d.set_column(0, &vecm(&(&b0 * (e * th[1]))));
            d.set_column(1, &vecm(&(&b0 * (e * th[0]))));
            d
        };
        let x = Tan::new(x_of(&th), dx);
        let y = Tan::new(y_of(&th), dy);
        let f = y
            .t()
            .mul(&x)
            .mul(&y)
            .symmetrised()
            .add(&Tan::constant(DMatrix::identity(2, 2)));
        let h = 1e-6;
        for k in 0..2 {
            let mut p = th;
            let mut m = th;
            p[k] += h;
            m[k] -= h;
            let g = |t: &[f64]| {
                let v = y_of(t).transpose() * x_of(t) * y_of(t);
                (&v + v.transpose()) * 0.5
            };
            let fd = (g(&p) - g(&m)) / (2.0 * h);
            let an = DMatrix::from_iterator(2, 2, f.d.as_ref().unwrap().column(k).iter().copied());
            assert!((&fd - &an).amax() < 1e-7, "{fd} vs {an}");
        }
    }
}
