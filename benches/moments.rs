//! Cost of exact GP moment matching (MATH.md §2): moments only, and with all
//! six input Jacobians, at n ∈ {100, 300, 1000} support points, A = 5
//! inputs, E ∈ {1, 2, 4} outputs (random data, fixed hyperparameters: the
//! cost does not depend on their values). Targets on one core at n = 300,
//! E = 4: moments under 2 ms, with Jacobians under 10 ms.
//!
//! Times are this thread's CPU time (Linux `/proc/thread-self/schedstat`),
//! so that other processes sharing the cores do not inflate them; where that
//! file is unavailable, wall-clock time.
//!
//! Measured 2026-12-12 (2-core Xeon with AVX-512, shared, load ≈ 6; CPU
//! time, medians): moments n = 300: 0.16 / 0.44 / 1.66 ms for E = 1 / 2 / 4;
//! with Jacobians 0.46 / 1.30 / 5.1 ms; n = 1000, E = 4: 22 ms / 66 ms.
//!
//! Run: `cargo bench --bench moments` (a filter such as `-- n300` narrows it).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::{DMatrix, DVector};
use pilcod::core::gp::{PredictiveGp, SeArdHyper};
use pilcod::core::moments::GaussianBlock;
use pilcod::core::moments::gp::{GpMoments, OutputVariance};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const A: usize = 5;

fn gp(n: usize, e: usize, seed: u64) -> PredictiveGp {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let x = DMatrix::from_fn(n, A, |_, _| r.sample::<f64, _>(StandardNormal));
    let y = DMatrix::from_fn(n, e, |i, j| {
        (x[(i, j % A)] + 0.3 * x[(i, (j + 1) % A)]).sin()
    });
    let hypers: Vec<SeArdHyper> = (0..e)
        .map(|_| SeArdHyper {
            log_lengthscales: DVector::from_fn(A, |_, _| 0.2 * r.sample::<f64, _>(StandardNormal)),
            log_signal_std: 0.0,
            log_noise_std: -2.0,
        })
        .collect();
    PredictiveGp::from_hyperparameters(&x, &y, &hypers)
        .expect("random GP")
        .0
}

/// CPU time consumed by this thread so far, if the kernel reports it.
fn thread_cpu_time() -> Option<Duration> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = text.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// Runs `f` `iters` times and returns the CPU (or else wall-clock) time.
fn timed(iters: u64, mut f: impl FnMut()) -> Duration {
    let (cpu0, wall0) = (thread_cpu_time(), Instant::now());
    for _ in 0..iters {
        f();
    }
    match (cpu0, thread_cpu_time()) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => wall0.elapsed(),
    }
}

fn bench(c: &mut Criterion) {
    let m = DVector::from_fn(A, |i, _| 0.1 * i as f64);
    let b = DMatrix::from_fn(A, A, |i, j| ((i * 7 + j * 3) % 5) as f64 * 0.1);
    let s = &b * b.transpose() + DMatrix::identity(A, A) * 0.1;
    for (label, jac) in [("moments", false), ("jacobians", true)] {
        let mut g = c.benchmark_group(format!("gp_moment_matching/{label}"));
        g.sample_size(10)
            .warm_up_time(Duration::from_millis(300))
            .measurement_time(Duration::from_secs(1));
        for n in [100, 300, 1000] {
            for e in [1, 2, 4] {
                let model = gp(n, e, 1);
                let block =
                    GpMoments::new(&model, OutputVariance::WithModelVariance).expect("valid GP");
                g.bench_with_input(
                    BenchmarkId::new(format!("n{n}"), format!("E{e}")),
                    &(),
                    |bch, _| {
                        bch.iter_custom(|iters| {
                            timed(iters, || {
                                if jac {
                                    black_box(block.moments_with_jacobians(&m, &s).expect("ok"));
                                } else {
                                    black_box(block.moments(&m, &s).expect("ok"));
                                }
                            })
                        });
                    },
                );
            }
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
