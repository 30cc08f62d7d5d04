//! Cost of exact GP moment matching (MATH.md §2): moments only, and with all
//! six input Jacobians, at n ∈ {100, 300, 1000} support points, A = 5
//! inputs, E ∈ {1, 2, 4} outputs (random data, fixed hyperparameters: the
//! cost does not depend on their values), one thread.
//!
//! Each case first prints its own figure (min and median CPU time of 15
//! calls) against the hardware limit of `common/limit.rs` — the case's
//! exponentials at the measured cost of one vectorised exp plus its
//! exponent and Jacobian dot products at the measured GEMM peak — and the
//! ratio; then criterion's statistics. Times are this thread's CPU time
//! (`CLOCK_THREAD_CPUTIME_ID`), so that other processes sharing the cores
//! do not inflate them; where that clock is unavailable, wall-clock time.
//!
//! Targets (issue 13, one core): n = 300, E = 4: moments ≤ 1.2 ms, with
//! Jacobians ≤ 2.5 ms; n = 1000, E = 4: ≤ 15 ms and ≤ 30 ms. The README's
//! performance section lists the measured figures.
//!
//! Run: `cargo bench --bench moments` (a substring filter such as `-- n300`
//! narrows it).

use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::{DMatrix, DVector};
use pilcod::core::gp::{PredictiveGp, SeArdHyper};
use pilcod::core::moments::GaussianBlock;
use pilcod::core::moments::gp::{GpMoments, OutputVariance};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

#[path = "common/limit.rs"]
mod limit;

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

fn bench(c: &mut Criterion) {
    let limits = if limit::benchmarking() {
        limit::Limits::measure()
    } else {
        limit::Limits {
            exp_s: f64::NAN,
            gemm_flops: f64::NAN,
        }
    };
    let m = DVector::from_fn(A, |i, _| 0.1 * i as f64);
    let b = DMatrix::from_fn(A, A, |i, j| ((i * 7 + j * 3) % 5) as f64 * 0.1);
    let s = &b * b.transpose() + DMatrix::identity(A, A) * 0.1;
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    for (label, jac) in [("moments", false), ("jacobians", true)] {
        let mut g = c.benchmark_group(format!("gp_moment_matching/{label}"));
        g.sample_size(10)
            .warm_up_time(Duration::from_millis(300))
            .measurement_time(Duration::from_secs(1));
        for n in [100, 300, 1000] {
            for e in [1, 2, 4] {
                let id = format!("gp_moment_matching/{label}/n{n}/E{e}");
                if !filter.is_empty() && !filter.iter().any(|f| id.contains(f.as_str())) {
                    continue;
                }
                let model = gp(n, e, 1);
                let block =
                    GpMoments::new(&model, OutputVariance::WithModelVariance).expect("valid GP");
                let call = || {
                    if jac {
                        drop(block.moments_with_jacobians(&m, &s).expect("ok"));
                    } else {
                        drop(block.moments(&m, &s).expect("ok"));
                    }
                };
                call();
                let (exps, flops) = limit::moment_matching(n, A, e, jac);
                limit::report(
                    &id,
                    limit::min_median(15, call),
                    limits.seconds(exps, flops),
                );
                g.bench_with_input(
                    BenchmarkId::new(format!("n{n}"), format!("E{e}")),
                    &(),
                    |bch, _| bch.iter_custom(|iters| limit::timed(iters, call)),
                );
            }
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
