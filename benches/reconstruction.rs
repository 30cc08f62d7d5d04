//! Prediction cost of the standard model against integral reconstruction
//! (the paper's claim: O(D n²) → O((D − F) n²); MATH.md §7).
//!
//! Two systems at n = 300 training points (random data and fixed
//! hyperparameters: the cost does not depend on their values):
//! the pendulum (D = 2, U = 1, θ an angle, one pair: F = 1) and a
//! unicycle-shaped 10-state model (U = 2, three angle positions with their
//! rates: F = 3). Timed, standard vs integral:
//!
//! - point: deterministic one-step prediction at a known (x, u) — mean and
//!   variance per GP output, cost ∝ E; ideal ratio D/(D − F);
//! - moments: one-step moment matching with the full covariance, cost ∝ the
//!   E(E + 1)/2 output pairs; ideal ratio (D/(D − F))² (D(D + 1)/((D − F)(D − F + 1))
//!   counting the symmetric pairs once, as the implementation does);
//! - jacobians: the same with all input Jacobians;
//! - H = 100: moments-only open-loop prediction over 100 steps.
//!
//! Then the learned relation (issue 11): training an integral model of the
//! paper's pendulum (n = 200 simulated transitions, the default budget)
//! with the trapezoid relation against `learned` (its least-squares fit of
//! Δp = a Δt v + b Δt Δv comes on top), and the one-step moments of the
//! two trained models (a fitted law is one more linear relation: the same
//! cost).
//!
//! Run: `cargo bench --bench reconstruction` (medians of a few repetitions).

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use pilcod::core::data::Transitions;
use pilcod::core::dynamics::DynamicsModel;
use pilcod::core::dynamics::TrainOptions;
use pilcod::core::gp::SeArdHyper;
use pilcod::core::moments::{Gaussian, GaussianBlock};
use pilcod::core::relations::{Method, ModelSpec, PositionVelocityPair, Relation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

struct System {
    name: &'static str,
    d: usize,
    u: usize,
    angles: Vec<usize>,
    pairs: Vec<PositionVelocityPair>,
}

fn systems() -> Vec<System> {
    let pair = |position, velocity| PositionVelocityPair { position, velocity };
    vec![
        System {
            name: "pendulum (D=2, F=1)",
            d: 2,
            u: 1,
            angles: vec![1],
            pairs: vec![pair(1, 0)],
        },
        System {
            name: "10-state (D=10, F=3)",
            d: 10,
            u: 2,
            angles: vec![2, 3, 4],
            pairs: vec![pair(2, 5), pair(3, 6), pair(4, 7)],
        },
    ]
}

fn data(sys: &System, n: usize, rng: &mut ChaCha8Rng) -> Transitions {
    let mut g = || rng.sample::<f64, _>(StandardNormal);
    let x = DMatrix::from_fn(n, sys.d, |_, _| g());
    let u = DMatrix::from_fn(n, sys.u, |_, _| g());
    let next = DMatrix::from_fn(n, sys.d, |i, j| {
        x[(i, j)] + 0.1 * (x[(i, (j + 1) % sys.d)]).sin() + 0.05 * u[(i, j % sys.u)]
    });
    Transitions::new(x, u, next).expect("finite data")
}

fn model(sys: &System, method: Method, train: &Transitions) -> DynamicsModel {
    let spec = match method {
        Method::Standard => ModelSpec::standard(sys.d, sys.u, 0.1, sys.angles.clone()),
        m => ModelSpec::with_pairs(m, sys.d, sys.u, 0.1, sys.angles.clone(), sys.pairs.clone()),
    };
    let st = spec.validate().expect("valid spec");
    let a = st.gp_input_dim();
    let mut h = vec![0.5; a];
    h.extend([0.0, -2.0]);
    let hypers = vec![SeArdHyper::from_slice(&h); st.n_modelled()];
    let kappa = vec![1e-6; st.n_reconstructed()];
    DynamicsModel::from_hyperparameters(spec, train, &hypers, &kappa).expect("model")
}

/// Median wall time (s) of `reps` runs after one warm-up.
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

fn main() {
    prediction_cost();
    learned_relation();
}

fn prediction_cost() {
    let n = 300;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    println!("n = {n}; times are medians; ratio = standard / integral\n");
    println!(
        "{:<22} {:<10} {:>12} {:>12} {:>8} {:>8}",
        "system", "what", "standard", "integral", "ratio", "ideal"
    );
    for sys in systems() {
        let train = data(&sys, n, &mut rng);
        let std_model = model(&sys, Method::Standard, &train);
        let int_model = model(&sys, Method::Integral, &train);
        let (d, f) = (sys.d as f64, sys.pairs.len() as f64);
        let e_s = sys.d as f64;
        let e_i = e_s - f;
        let a_in = sys.d + sys.u;
        let m = DVector::from_fn(a_in, |i, _| 0.1 * i as f64);
        let mut s = DMatrix::identity(a_in, a_in) * 0.01;
        s[(0, 1)] = 0.002;
        s[(1, 0)] = 0.002;
        let x: Vec<f64> = m.iter().take(sys.d).copied().collect();
        let u: Vec<f64> = m.iter().skip(sys.d).copied().collect();
        let x0 = Gaussian {
            mean: DVector::from_column_slice(&x),
            cov: DMatrix::identity(sys.d, sys.d) * 0.01,
        };
        let actions: Vec<DVector<f64>> = (0..100)
            .map(|t| DVector::from_element(sys.u, (0.1 * t as f64).sin()))
            .collect();
        let big = sys.d > 2;
        let rows: Vec<(&str, f64, f64, f64)> = vec![
            (
                "point",
                time(200, || {
                    black_box(std_model.predict_point(&x, &u).unwrap());
                }),
                time(200, || {
                    black_box(int_model.predict_point(&x, &u).unwrap());
                }),
                d / (d - f),
            ),
            (
                "moments",
                time(if big { 5 } else { 50 }, || {
                    black_box(std_model.moments(&m, &s).unwrap());
                }),
                time(if big { 5 } else { 50 }, || {
                    black_box(int_model.moments(&m, &s).unwrap());
                }),
                (d / (d - f)).powi(2),
            ),
            (
                "jacobians",
                time(if big { 1 } else { 20 }, || {
                    black_box(std_model.moments_with_jacobians(&m, &s).unwrap());
                }),
                time(if big { 1 } else { 20 }, || {
                    black_box(int_model.moments_with_jacobians(&m, &s).unwrap());
                }),
                (d / (d - f)).powi(2),
            ),
            (
                "H=100",
                time(if big { 1 } else { 3 }, || {
                    black_box(std_model.predict_open_loop(&x0, &actions).unwrap());
                }),
                time(if big { 1 } else { 3 }, || {
                    black_box(int_model.predict_open_loop(&x0, &actions).unwrap());
                }),
                (d / (d - f)).powi(2),
            ),
        ];
        for (what, ts, ti, ideal) in rows {
            println!(
                "{:<22} {:<10} {:>10.3}ms {:>10.3}ms {:>8.2} {:>8.2}",
                sys.name,
                what,
                ts * 1e3,
                ti * 1e3,
                ts / ti,
                ideal
            );
        }
        println!(
            "{:<22} {:<10} symmetric output pairs E(E+1)/2: {} vs {} (ratio {:.2})\n",
            "",
            "",
            e_s * (e_s + 1.0) / 2.0,
            e_i * (e_i + 1.0) / 2.0,
            e_s * (e_s + 1.0) / (e_i * (e_i + 1.0))
        );
    }
}

/// Training with `trapezoid` vs `learned`, and prediction with the trained
/// models (module docs).
fn learned_relation() {
    use pilcod::sim::{self, Variant};
    let sys = sim::by_name("pendulum", Variant::Paper).expect("pendulum");
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut train = Transitions::empty(2, 1);
    for _ in 0..2 {
        let ro = sim::random_rollout(sys.as_ref(), 100, &mut rng).expect("rollout");
        train
            .extend(&ro.transitions().expect("transitions"))
            .expect("dims");
    }
    let spec = |relation: Relation| {
        let mut s = ModelSpec::with_pairs(
            Method::Integral,
            2,
            1,
            0.1,
            vec![1],
            vec![PositionVelocityPair {
                position: 1,
                velocity: 0,
            }],
        );
        s.relations = vec![relation];
        s
    };
    let opts = TrainOptions::default();
    // `cargo test --all-targets` runs this once as a smoke test: one
    // repetition then, the median of three under `cargo bench`.
    let reps = if std::env::args().any(|a| a == "--bench") {
        3
    } else {
        1
    };
    let learned = Relation::from_name("learned").expect("learned");
    let train_with =
        |r: &Relation| DynamicsModel::train(spec(r.clone()), &train, &opts).expect("training");
    let (mt, ml) = (train_with(&Relation::Trapezoid), train_with(&learned));
    let tt = time(reps, || {
        black_box(train_with(&Relation::Trapezoid));
    });
    let tl = time(reps, || {
        black_box(train_with(&learned));
    });
    let m = DVector::from_vec(vec![0.5, 2.0, 1.0]);
    let s = DMatrix::identity(3, 3) * 0.01;
    let pt = time(50, || {
        black_box(mt.moments_with_jacobians(&m, &s).unwrap());
    });
    let pl = time(50, || {
        black_box(ml.moments_with_jacobians(&m, &s).unwrap());
    });
    println!("learned relation, paper pendulum, n = {}:", train.len());
    println!(
        "  training   trapezoid {:>9.1}ms  learned {:>9.1}ms  learned/trapezoid {:.3}",
        tt * 1e3,
        tl * 1e3,
        tl / tt
    );
    println!(
        "  jacobians  trapezoid {:>9.3}ms  learned {:>9.3}ms  learned/trapezoid {:.3}",
        pt * 1e3,
        pl * 1e3,
        pl / pt
    );
}
