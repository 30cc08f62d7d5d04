//! GP training cost: one output, A = 5, n ∈ {200, 1000}, a budget of 100
//! L-BFGS iterations, one thread (the target: under 3 s at n = 1000 on one
//! core). Data: a smooth function of all five inputs plus noise, seeded.
//!
//! Also: FITC inducing-input optimisation (hyperparameters fixed) at
//! n = 1000, A = 5, one output, M ∈ {100, 250}, 20 L-BFGS iterations.
//!
//! Run: `cargo bench --bench gp_train -- --sample-size 10 --warm-up-time 1 --measurement-time 5`

use std::hint::black_box;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::DMatrix;
use pilcod::core::gp::SeArdHyper;
use pilcod::core::gp::sparse::{inducing_scale, optimise_inducing, select_inducing};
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

/// CPU time of the calling thread (Linux `/proc/thread-self/schedstat`, ns
/// on a CPU), so that a run can be reported as single-core CPU seconds even
/// when the machine is loaded and wall time is not; `None` elsewhere.
fn thread_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

/// Wall and CPU seconds of `f()`.
fn timed<T>(f: impl FnOnce() -> T) -> (T, f64, Option<f64>) {
    let c0 = thread_cpu_seconds();
    let t0 = std::time::Instant::now();
    let out = f();
    let wall = t0.elapsed().as_secs_f64();
    let cpu = c0.zip(thread_cpu_seconds()).map(|(a, b)| b - a);
    (out, wall, cpu)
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
        let (t, wall, cpu) = timed(|| train_gp(&x, &y, &options, None).expect("training"));
        let r = &t.reports[0];
        eprintln!(
            "n = {n}: {} iterations, {} evaluations, {} restarts, nlml {:.3} -> {:.3} ({}); \
             one run: wall {wall:.3} s, cpu {cpu:.3?} s",
            r.iterations, r.evaluations, r.restarts, r.initial_nlml, r.final_nlml, r.termination
        );
        group.bench_with_input(BenchmarkId::new("A5_iter100", n), &n, |b, _| {
            b.iter(|| black_box(train_gp(&x, &y, &options, None).expect("training")))
        });
    }
    group.finish();
}

fn bench_inducing(c: &mut Criterion) {
    let mut group = c.benchmark_group("fitc_inducing");
    group.measurement_time(Duration::from_secs(5));
    let (x, y) = data(1000, 5);
    // Hyperparameters near those training finds on this data.
    let hypers = vec![SeArdHyper::from_slice(&[
        0.84, 0.58, 0.59, 3.3, 2.0, 0.95, -2.97,
    ])];
    let scale = inducing_scale(&hypers, 5);
    for m in [100usize, 250] {
        let u0 = select_inducing(&x, m, &scale, 1);
        let ((_, r), wall, cpu) =
            timed(|| optimise_inducing(&x, &y, &hypers, &u0, &scale, 20, 1, None).expect("fitc"));
        eprintln!(
            "M = {m}: {} iterations, {} evaluations, nlml {:.3} -> {:.3} ({}); \
             one run: wall {wall:.3} s, cpu {cpu:.3?} s",
            r.iterations, r.evaluations, r.initial_nlml, r.final_nlml, r.termination
        );
        group.bench_with_input(BenchmarkId::new("n1000_A5_iter20", m), &m, |b, _| {
            b.iter(|| {
                black_box(
                    optimise_inducing(&x, &y, &hypers, &u0, &scale, 20, 1, None).expect("fitc"),
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_training, bench_inducing);
criterion_main!(benches);
