//! GP training cost: one output, A = 5, n ∈ {200, 1000}, a budget of 100
//! L-BFGS iterations, one thread (the target: under 3 s at n = 1000 on one
//! core). Data: a smooth function of all five inputs plus noise, seeded.
//!
//! Run: `cargo bench --bench gp_train -- --sample-size 10 --warm-up-time 1 --measurement-time 5`

use std::hint::black_box;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::DMatrix;
use pilcod::core::gp::train::{TrainingOptions, train_gp};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn data(n: usize, a: usize) -> (DMatrix<f64>, DMatrix<f64>) {
    let mut r = ChaCha8Rng::seed_from_u64(7);
    let x = DMatrix::from_fn(n, a, |_, _| r.sample::<f64, _>(StandardNormal));
    let y = DMatrix::from_fn(n, 1, |i, _| {
        (1.3 * x[(i, 0)]).sin() + 0.5 * (x[(i, 1)] * x[(i, 2)]).cos() + 0.2 * x[(i, 3)]
            - 0.1 * x[(i, 4)].powi(2)
            + 0.05 * r.sample::<f64, _>(StandardNormal)
    });
    (x, y)
}

fn bench_training(c: &mut Criterion) {
    let mut group = c.benchmark_group("gp_train");
    group.measurement_time(Duration::from_secs(5));
    let options = TrainingOptions {
        max_iterations: 100,
        threads: 1,
        ..TrainingOptions::default()
    };
    for n in [200usize, 1000] {
        let (x, y) = data(n, 5);
        // Report what one training run did, so the timing can be read as
        // per-iteration and per-evaluation cost.
        let t = train_gp(&x, &y, &options, None).expect("training");
        let r = &t.reports[0];
        eprintln!(
            "n = {n}: {} iterations, {} evaluations, {} restarts, nlml {:.3} -> {:.3} ({})",
            r.iterations, r.evaluations, r.restarts, r.initial_nlml, r.final_nlml, r.termination
        );
        group.bench_with_input(BenchmarkId::new("A5_iter100", n), &n, |b, _| {
            b.iter(|| black_box(train_gp(&x, &y, &options, None).expect("training")))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_training);
criterion_main!(benches);
