//! Reverse-mode (adjoint) derivatives of one propagation step (MATH.md §6:
//! "accumulating … backward (adjoint, storing each step's block Jacobians)
//! gives the same numbers; backward costs less per parameter").
//!
//! A [`Tape`] records, while a step is computed forward, every operation
//! that builds the step's joint Gaussian — matrix products, transposes,
//! selections, block assembly, symmetrisation, a constant added to a
//! diagonal — and every block call with
//! what its pullback needs (the block's own Jacobians at its input size,
//! or a [`StateAdjoint`] of the dynamics model). Walking the tape backward
//! from the adjoints of the step's outputs (x̄_{t+1}, Σ̄_{t+1}, and 1 on the
//! step's cost) gives the adjoints of its inputs (μ̄_t, Σ̄_t) and adds the
//! step's ∂J/∂ψ to the gradient. Nothing carries the P parameter directions
//! (or the (D + U)² of a full Jacobian): each operation's pullback is a
//! product with one adjoint matrix the size of its value.
//!
//! The pullbacks are the transposes of the forward rules of [`super::Dv`]
//! (d(AB) = dA B + A dB ⇒ Ā += C̄ Bᵀ, B̄ += Aᵀ C̄; d sym(A) = sym(dA) ⇒
//! Ā += sym(C̄); selections and assembly scatter), and block calls use the
//! same Jacobians the forward path contracts with its directions, so both
//! give dJ/dψ equal to round-off (`adjoint_tests.rs`). Entries of a
//! covariance are independent on the tape, as in the forward layout.

use nalgebra::{DMatrix, DVector};

use crate::core::dynamics::StateAdjoint;
use crate::core::moments::{ParamJacobians, Pullback as BlockPullback};

/// A value recorded on a [`Tape`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Var(usize);

enum Op {
    /// An input (or a constant): its adjoint is read by the caller.
    Leaf,
    Mul(Var, Var),
    Transpose(Var),
    Select {
        src: Var,
        rows: Vec<usize>,
        cols: Vec<usize>,
    },
    /// Rows of blocks (heights agree within a row, widths within a column).
    Grid(Vec<Vec<Var>>),
    Symmetrise(Var),
    /// A + diag(c) for a constant c: the adjoint passes through unchanged.
    AddDiagonal(Var),
    /// A block call; its outputs follow as [`Op::Out`] nodes.
    Call(usize),
    Out {
        call: usize,
        which: usize,
    },
}

/// How a block call maps its outputs' adjoints to its inputs'.
enum Pullback {
    /// A Gaussian block, inputs (m, s), outputs (M, S, C), through its
    /// [`BlockPullback`]; with parameter Jacobians for the policy
    /// (ψ̄ += J_ψᵀ ȳ).
    Block {
        pullback: BlockPullback,
        params: Option<Box<ParamJacobians>>,
    },
    /// The dynamics model: inputs (m_w, S_w), outputs (μ', Σ').
    Dynamics(Box<dyn StateAdjoint>),
}

struct Call {
    inputs: [Var; 2],
    outputs: usize,
    pullback: Pullback,
}

/// The operations of one step, in the order they were computed.
#[derive(Default)]
pub(crate) struct Tape {
    values: Vec<DMatrix<f64>>,
    ops: Vec<Op>,
    calls: Vec<Call>,
}

impl Tape {
    fn push(&mut self, v: DMatrix<f64>, op: Op) -> Var {
        self.values.push(v);
        self.ops.push(op);
        Var(self.values.len() - 1)
    }

    /// The value of `x`.
    pub fn value(&self, x: Var) -> &DMatrix<f64> {
        &self.values[x.0]
    }

    /// The value of an r × 1 `x` as a vector.
    pub fn vector(&self, x: Var) -> DVector<f64> {
        DVector::from_column_slice(self.values[x.0].as_slice())
    }

    /// An input of the step (or a constant).
    pub fn leaf(&mut self, v: DMatrix<f64>) -> Var {
        self.push(v, Op::Leaf)
    }

    /// A B.
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        let v = self.value(a) * self.value(b);
        self.push(v, Op::Mul(a, b))
    }

    /// Aᵀ.
    pub fn transpose(&mut self, a: Var) -> Var {
        let v = self.value(a).transpose();
        self.push(v, Op::Transpose(a))
    }

    /// A at `rows` × `cols`.
    pub fn select(&mut self, a: Var, rows: &[usize], cols: &[usize]) -> Var {
        let src = self.value(a);
        let v = DMatrix::from_fn(rows.len(), cols.len(), |i, j| src[(rows[i], cols[j])]);
        self.push(
            v,
            Op::Select {
                src: a,
                rows: rows.to_vec(),
                cols: cols.to_vec(),
            },
        )
    }

    /// The block matrix of `blocks` (rows of blocks).
    pub fn grid(&mut self, blocks: &[&[Var]]) -> Var {
        let heights: Vec<usize> = blocks.iter().map(|r| self.value(r[0]).nrows()).collect();
        let widths: Vec<usize> = blocks[0].iter().map(|&b| self.value(b).ncols()).collect();
        let mut v = DMatrix::zeros(heights.iter().sum(), widths.iter().sum());
        let mut r0 = 0;
        for (bi, row) in blocks.iter().enumerate() {
            let mut c0 = 0;
            for (bj, &b) in row.iter().enumerate() {
                let x = self.value(b);
                v.view_mut((r0, c0), x.shape()).copy_from(x);
                c0 += widths[bj];
            }
            r0 += heights[bi];
        }
        let ids = blocks.iter().map(|r| r.to_vec()).collect();
        self.push(v, Op::Grid(ids))
    }

    /// (A + Aᵀ)/2.
    pub fn symmetrise(&mut self, a: Var) -> Var {
        let x = self.value(a);
        let v = (x + x.transpose()) * 0.5;
        self.push(v, Op::Symmetrise(a))
    }

    /// A + diag(c) for a constant vector c (A square, c its size).
    pub fn add_diagonal(&mut self, a: Var, c: &DVector<f64>) -> Var {
        let mut v = self.value(a).clone();
        for (i, ci) in c.iter().enumerate() {
            v[(i, i)] += ci;
        }
        self.push(v, Op::AddDiagonal(a))
    }

    fn call(
        &mut self,
        inputs: [Var; 2],
        outputs: Vec<DMatrix<f64>>,
        pullback: Pullback,
    ) -> Vec<Var> {
        let c = self.calls.len();
        self.calls.push(Call {
            inputs,
            outputs: outputs.len(),
            pullback,
        });
        self.push(DMatrix::zeros(0, 0), Op::Call(c));
        outputs
            .into_iter()
            .enumerate()
            .map(|(which, v)| self.push(v, Op::Out { call: c, which }))
            .collect()
    }

    /// A Gaussian block at (m, s): its (M, S, C), its pullback and, for the
    /// policy, its parameter Jacobians (the parameters are the gradient's
    /// entries).
    pub fn block(
        &mut self,
        m: Var,
        s: Var,
        moments: crate::core::moments::Moments,
        pullback: BlockPullback,
        params: Option<ParamJacobians>,
    ) -> (Var, Var, Var) {
        let e = moments.mean.len();
        let mean = DMatrix::from_column_slice(e, 1, moments.mean.as_slice());
        let out = self.call(
            [m, s],
            vec![mean, moments.cov, moments.io],
            Pullback::Block {
                pullback,
                params: params.map(Box::new),
            },
        );
        (out[0], out[1], out[2])
    }

    /// The dynamics model at the joint over w: (μ', Σ').
    pub fn dynamics(
        &mut self,
        m: Var,
        s: Var,
        mean: &DVector<f64>,
        cov: DMatrix<f64>,
        adjoint: Box<dyn StateAdjoint>,
    ) -> (Var, Var) {
        let mean = DMatrix::from_column_slice(mean.len(), 1, mean.as_slice());
        let out = self.call([m, s], vec![mean, cov], Pullback::Dynamics(adjoint));
        (out[0], out[1])
    }

    /// Walks the tape backward from the adjoints `seeds` of some values and
    /// returns every value's adjoint (None where nothing depends on it);
    /// parameter Jacobians add J_ψᵀ ȳ to `grad`.
    pub fn backward(&self, seeds: &[(Var, DMatrix<f64>)], grad: &mut DVector<f64>) -> Adjoints {
        let mut adj: Vec<Option<DMatrix<f64>>> = vec![None; self.values.len()];
        let mut call_adj: Vec<Vec<Option<DMatrix<f64>>>> =
            self.calls.iter().map(|c| vec![None; c.outputs]).collect();
        for (x, g) in seeds {
            add_into(&mut adj[x.0], g);
        }
        for i in (0..self.ops.len()).rev() {
            let op = &self.ops[i];
            if let Op::Call(c) = op {
                let outs = std::mem::take(&mut call_adj[*c]);
                if outs.iter().all(Option::is_none) {
                    continue;
                }
                let call = &self.calls[*c];
                let (gm, gs) = match &call.pullback {
                    Pullback::Block { pullback, params } => {
                        block_pullback(pullback, params.as_deref(), &outs, &self.values, call, grad)
                    }
                    Pullback::Dynamics(a) => {
                        // The outputs (μ', Σ') are the two nodes after the call.
                        let mbar = outs[0].as_ref().map_or_else(
                            || DVector::zeros(self.values[i + 1].nrows()),
                            |g| DVector::from_column_slice(g.as_slice()),
                        );
                        let sbar = outs[1].clone().unwrap_or_else(|| {
                            let n = self.values[i + 2].nrows();
                            DMatrix::zeros(n, n)
                        });
                        let (gm, gs) = a.pullback(&mbar, &sbar);
                        (DMatrix::from_column_slice(gm.len(), 1, gm.as_slice()), gs)
                    }
                };
                add_into(&mut adj[call.inputs[0].0], &gm);
                add_into(&mut adj[call.inputs[1].0], &gs);
                continue;
            }
            let Some(g) = adj[i].take() else { continue };
            match op {
                Op::Leaf => {
                    adj[i] = Some(g);
                }
                Op::Mul(a, b) => {
                    let ga = &g * self.value(*b).transpose();
                    let gb = self.value(*a).transpose() * &g;
                    add_into(&mut adj[a.0], &ga);
                    add_into(&mut adj[b.0], &gb);
                }
                Op::Transpose(a) => add_into(&mut adj[a.0], &g.transpose()),
                Op::Select { src, rows, cols } => {
                    let (r, c) = self.value(*src).shape();
                    let slot = adj[src.0].get_or_insert_with(|| DMatrix::zeros(r, c));
                    for (j, &cj) in cols.iter().enumerate() {
                        for (k, &rk) in rows.iter().enumerate() {
                            slot[(rk, cj)] += g[(k, j)];
                        }
                    }
                }
                Op::Grid(blocks) => {
                    let mut r0 = 0;
                    for row in blocks {
                        let mut c0 = 0;
                        let h = self.value(row[0]).nrows();
                        for &b in row {
                            let shape = self.value(b).shape();
                            add_into(&mut adj[b.0], &g.view((r0, c0), shape).into_owned());
                            c0 += shape.1;
                        }
                        r0 += h;
                    }
                }
                Op::Symmetrise(a) => add_into(&mut adj[a.0], &((&g + g.transpose()) * 0.5)),
                Op::AddDiagonal(a) => add_into(&mut adj[a.0], &g),
                Op::Out { call, which } => {
                    add_into(&mut call_adj[*call][*which], &g);
                }
                Op::Call(_) => unreachable!("handled above"),
            }
        }
        Adjoints(adj)
    }
}

/// The adjoints of a [`Tape::backward`] walk.
pub(crate) struct Adjoints(Vec<Option<DMatrix<f64>>>);

impl Adjoints {
    /// The adjoint of `x` (zeros of `shape` when nothing depended on it).
    pub fn get(&self, x: Var, shape: (usize, usize)) -> DMatrix<f64> {
        self.0[x.0]
            .clone()
            .unwrap_or_else(|| DMatrix::zeros(shape.0, shape.1))
    }
}

fn add_into(slot: &mut Option<DMatrix<f64>>, g: &DMatrix<f64>) {
    match slot {
        Some(s) => *s += g,
        None => *slot = Some(g.clone()),
    }
}

/// Pullback of a block ([`BlockPullback::apply`]), and ψ̄ += J_ψᵀ ȳ with
/// its parameter Jacobians if it has parameters.
fn block_pullback(
    jac: &BlockPullback,
    params: Option<&ParamJacobians>,
    outs: &[Option<DMatrix<f64>>],
    values: &[DMatrix<f64>],
    call: &Call,
    grad: &mut DVector<f64>,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let a = values[call.inputs[0].0].nrows();
    let (mbar, sbar, cbar) = (outs[0].as_ref(), outs[1].as_ref(), outs[2].as_ref());
    let (gm, gs) = jac.apply(mbar, sbar, cbar);
    if let Some(p) = params {
        p.pullback_into(mbar, sbar, cbar, grad);
    }
    (DMatrix::from_column_slice(a, 1, gm.as_slice()), gs)
}
