//! J(ψ) and dJ/dψ for H = 100 on the pendulum (MATH.md §6): a standard GP
//! model trained on n = 300 transitions (three random rollouts of 100 steps),
//! the 20-centre RBF policy with sine saturation, the paper's cost. Also one
//! whole policy optimisation (25 line searches). Short criterion runs.
//!
//! The unicycle group (paper VI-B): 10 states, 2 actions, the linear
//! sine-saturated policy on the raw state (P = 22) and the saturating cost on
//! the top's horizontal offset; a standard (E = 10) and an integral (E = 7)
//! model trained on ≥ 60 transitions of random rollouts; J and J + dJ/dψ for
//! H = 67, and one step with all Jacobians; the same J and J + dJ/dψ on
//! ≥ 300 transitions. Each J + dJ/dψ case also prints its ratio to J
//! alone (min / median of interleaved calls).
//!
//! Times are this thread's CPU time (Linux `/proc/thread-self/schedstat`,
//! as in `benches/moments.rs`), so that other processes sharing the cores
//! do not inflate them; where that file is unavailable, wall-clock time.
//!
//! `cargo bench --bench value` (`-- unicycle` or `-- pendulum` narrows it)

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};

#[path = "common/unicycle.rs"]
mod unicycle;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use unicycle::UnicycleCase;

use pilcod::core::data::Transitions;
use pilcod::core::dynamics::{DynamicsModel, TrainOptions};
use pilcod::core::moments::Gaussian;
use pilcod::core::optimize::Budget;
use pilcod::core::pilco::optimize_policy;
use pilcod::core::propagate::Propagator;
use pilcod::core::relations::Relation;
use pilcod::core::relations::{Kappa, Method};
use pilcod::experiment::{controller, learning_cost, model_spec};
use pilcod::sim::{self, Variant};

/// CPU time consumed by this thread so far, if the kernel reports it.
fn thread_cpu_time() -> Option<Duration> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = text.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// Runs `f` `iters` times and returns the CPU (or else wall-clock) time.
fn timed<T>(iters: u64, mut f: impl FnMut() -> T) -> Duration {
    let (cpu0, wall0) = (thread_cpu_time(), Instant::now());
    for _ in 0..iters {
        black_box(f());
    }
    match (cpu0, thread_cpu_time()) {
        (Some(a), Some(b)) => b.saturating_sub(a),
        _ => wall0.elapsed(),
    }
}

fn bench_value(c: &mut Criterion) {
    let system = sim::by_name("pendulum", Variant::Paper).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut data = Transitions::empty(2, 1);
    for _ in 0..3 {
        let r = sim::random_rollout(system.as_ref(), 100, &mut rng).unwrap();
        data.extend(&r.transitions().unwrap()).unwrap();
    }
    let spec = model_spec(
        system.as_ref(),
        Method::Standard,
        Kappa::Learned,
        &Relation::Trapezoid,
    )
    .unwrap();
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: 30,
            max_evaluations: 60,
            ..Budget::default()
        },
        sparse: None,
        threads: 1,
    };
    let model = DynamicsModel::train(spec, &data, &opts).unwrap();
    let cost = learning_cost(system.as_ref()).unwrap();
    let mut policy = controller(system.as_ref(), None, 1).unwrap();
    let x0 = Gaussian {
        mean: system.initial_mean(),
        cov: system.initial_covariance(),
    };
    let mut g = c.benchmark_group("pendulum_n300_h100");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(10));
    {
        let prop = Propagator::new(&model, &policy, Some(&cost)).unwrap();
        g.bench_function("value", |b| {
            b.iter_custom(|iters| timed(iters, || prop.value(&x0, 100).unwrap()))
        });
        g.bench_function("value_and_gradient", |b| {
            b.iter_custom(|iters| timed(iters, || prop.value_and_gradient(&x0, 100).unwrap()))
        });
        print_ratio(
            "pendulum n = 300, H = 100",
            || prop.value(&x0, 100).unwrap(),
            || prop.value_and_gradient(&x0, 100).unwrap(),
        );
    }
    let start = pilcod::core::moments::ParametricBlock::params(&policy);
    let budget = Budget {
        max_line_searches: 25,
        max_evaluations: 60,
        ..Budget::default()
    };
    g.sample_size(10).measurement_time(Duration::from_secs(30));
    g.bench_function("optimise_policy_25_line_searches", |b| {
        b.iter_custom(|iters| {
            timed(iters, || {
                pilcod::core::moments::ParametricBlock::set_params(&mut policy, &start).unwrap();
                optimize_policy(
                    &model,
                    &mut policy,
                    &cost,
                    &x0,
                    100,
                    &budget,
                    &mut |_, _| {},
                    &|| false,
                )
                .unwrap()
            })
        })
    });
    g.finish();
}

fn bench_unicycle(c: &mut Criterion) {
    unicycle_group(c, 60, true);
    unicycle_group(c, 300, false);
}

/// The unicycle group on at least `min_n` transitions (random rollouts of
/// 20 steps; the unicycle falls within a few); with `steps`, also one step
/// with and without Jacobians.
fn unicycle_group(c: &mut Criterion, min_n: usize, steps: bool) {
    let case = UnicycleCase::new(min_n);
    let (data, cost, policy, x0, horizon) =
        (&case.data, &case.cost, &case.policy, &case.x0, case.horizon);
    let mut g = c.benchmark_group(format!("unicycle_n{}_h{horizon}", data.len()));
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    for method in [Method::Standard, Method::Integral] {
        let name = method.name();
        let model = case.train(method);
        let prop = Propagator::new(&model, policy, Some(cost)).unwrap();
        g.bench_function(format!("{name}/value"), |b| {
            b.iter_custom(|iters| timed(iters, || prop.value(x0, horizon).unwrap()))
        });
        g.bench_function(format!("{name}/value_and_gradient"), |b| {
            b.iter_custom(|iters| timed(iters, || prop.value_and_gradient(x0, horizon).unwrap()))
        });
        print_ratio(
            &format!("unicycle n = {}, {name}", data.len()),
            || prop.value(x0, horizon).unwrap(),
            || prop.value_and_gradient(x0, horizon).unwrap(),
        );
        if !steps {
            continue;
        }
        // A state a few steps in (correlated covariance), for one step.
        let x5 = prop.trajectory(x0, 5).unwrap().states[5].clone();
        g.bench_function(format!("{name}/step_moments"), |b| {
            b.iter_custom(|iters| timed(iters, || prop.step(&x5).unwrap()))
        });
        g.bench_function(format!("{name}/step_with_jacobians"), |b| {
            b.iter_custom(|iters| timed(iters, || prop.step_with_jacobians(&x5).unwrap()))
        });
    }
    g.finish();
}

/// Prints min and median CPU time of J alone and of J + dJ/dψ over 7 calls
/// each (interleaved) and their ratio: the constant of issue 13's "J +
/// dJ/dψ costs a small constant times J". Skipped in smoke-test mode
/// (`cargo bench -- --test`).
fn print_ratio<A, B>(what: &str, mut value: impl FnMut() -> A, mut both: impl FnMut() -> B) {
    if std::env::args().any(|a| a == "--test") {
        return;
    }
    let (mut tj, mut tg) = (Vec::new(), Vec::new());
    for _ in 0..7 {
        tj.push(timed(1, &mut value).as_secs_f64());
        tg.push(timed(1, &mut both).as_secs_f64());
    }
    tj.sort_by(f64::total_cmp);
    tg.sort_by(f64::total_cmp);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "{what}: J {:.1} / {:.1} ms, J + dJ/dψ {:.1} / {:.1} ms (min / median CPU), \
         ratio {:.2} (medians); load {}",
        tj[0] * 1e3,
        tj[3] * 1e3,
        tg[0] * 1e3,
        tg[3] * 1e3,
        tg[3] / tj[3],
        load.split_whitespace().next().unwrap_or("?")
    );
}

criterion_group!(benches, bench_unicycle, bench_value);
criterion_main!(benches);
