//! A profiling driver for J and dJ/dψ (the cases of `benches/value.rs`):
//! builds the model once and calls the value (and gradient) `reps` times,
//! so that `valgrind --tool=callgrind --collect-atstart=no
//! --toggle-collect='*Propagator*value*'` counts only the calls.
//!
//! `cargo run --profile bench --example profile_value -- CASE WHAT REPS`
//! with CASE one of `pendulum`, `unicycle-standard`, `unicycle-integral`
//! (n ≥ 60) or `unicycle-standard-300`, `unicycle-integral-300` (n ≥ 300),
//! WHAT `value` or `gradient`; prints the sum of the results and the CPU
//! time per call (min / median over the REPS calls) with the load average.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use pilcod::core::data::Transitions;
use pilcod::core::dynamics::{DynamicsModel, TrainOptions};
use pilcod::core::moments::Gaussian;
use pilcod::core::optimize::Budget;
use pilcod::core::propagate::Propagator;
use pilcod::core::relations::{Kappa, Method, Relation};
use pilcod::experiment::{controller, learning_cost, model_spec};
use pilcod::sim::{self, Variant};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let case = args.get(1).map_or("unicycle-standard", String::as_str);
    let what = args.get(2).map_or("gradient", String::as_str);
    let reps: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1);
    let (name, method, min_n, steps, horizon, line_searches) = match case {
        "pendulum" => ("pendulum", Method::Standard, 300, 100, 100, 30),
        "unicycle-standard" => ("unicycle", Method::Standard, 60, 20, 67, 20),
        "unicycle-integral" => ("unicycle", Method::Integral, 60, 20, 67, 20),
        "unicycle-standard-300" => ("unicycle", Method::Standard, 300, 20, 67, 20),
        "unicycle-integral-300" => ("unicycle", Method::Integral, 300, 20, 67, 20),
        other => panic!("unknown case {other}"),
    };
    let system = sim::by_name(name, Variant::Paper).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(if name == "pendulum" { 1 } else { 2 });
    let (d, u) = (system.state_dim(), system.action_dim());
    let mut data = Transitions::empty(d, u);
    while data.len() < min_n {
        let r = sim::random_rollout(system.as_ref(), steps, &mut rng).unwrap();
        data.extend(&r.transitions().unwrap()).unwrap();
    }
    let spec = model_spec(
        system.as_ref(),
        method,
        Kappa::Learned,
        &Relation::Trapezoid,
    )
    .unwrap();
    let opts = TrainOptions {
        budget: Budget {
            max_line_searches: line_searches,
            max_evaluations: 2 * line_searches,
            ..Budget::default()
        },
        sparse: None,
        threads: 1,
    };
    let model = DynamicsModel::train(spec, &data, &opts).unwrap();
    let cost = learning_cost(system.as_ref()).unwrap();
    let policy = controller(system.as_ref(), None, 1).unwrap();
    // PROFILE_PERTURB=ε moves the initial state by a rounding-sized
    // amount (mean + ε, covariance × (1 + ε)): how much J moves for such a
    // change of its input (its sensitivity to rounding).
    let eps: f64 = std::env::var("PROFILE_PERTURB")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let x0 = Gaussian {
        mean: system.initial_mean().add_scalar(eps),
        cov: system.initial_covariance() * (1.0 + eps),
    };
    let prop = Propagator::new(&model, &policy, Some(&cost)).unwrap();
    let mut acc = 0.0;
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = thread_cpu_seconds();
        acc += match what {
            "value" => prop.value(&x0, horizon).unwrap(),
            _ => {
                let g = prop.value_and_gradient(&x0, horizon).unwrap();
                g.value + g.gradient.iter().sum::<f64>()
            }
        };
        times.push(thread_cpu_seconds() - t0);
    }
    times.sort_by(f64::total_cmp);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "{case} {what} n = {}: {acc:.17e}; CPU per call min / median {:.1} / {:.1} ms \
         ({reps} calls, load {})",
        data.len(),
        times.first().copied().unwrap_or(0.0) * 1e3,
        times.get(reps / 2).copied().unwrap_or(0.0) * 1e3,
        load.split_whitespace().next().unwrap_or("?"),
    );
}

/// CPU time of this thread in seconds (Linux `/proc/thread-self/schedstat`;
/// 0 where unavailable).
fn thread_cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0.0, |ns| ns as f64 * 1e-9)
}
