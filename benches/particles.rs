//! The sampled policy evaluation J_P(ψ) and its gradient
//! (`core::particles`, issue 18) on the unicycle as PILCO's scenario sets
//! it up: 10 states, the linear policy with bias, the scenario's loss,
//! H = 67, a standard model (E = 10 GPs) trained on ≥ `n` transitions of
//! random rollouts, P = 50 particles. Beside it, moment matching's J and
//! J + dJ/dψ on the same model and policy, the figure J_P replaces.
//!
//! CPU time of this thread per call, min / median of 5 calls
//! (`benches/common/limit.rs`), with the load average.
//!
//! `cargo bench --bench particles`

#[path = "common/limit.rs"]
mod limit;
#[path = "common/unicycle.rs"]
mod unicycle;

use pilcod::core::particles::{ParticleEvaluator, ParticleOptions};
use pilcod::core::propagate::Propagator;
use pilcod::core::relations::Method;

use unicycle::UnicycleCase;

fn main() {
    // Without `--bench` (which `cargo bench` passes: `cargo test
    // --all-targets` and CI run the binary without it) a smoke run: the
    // small model, each figure once.
    let smoke = !limit::benchmarking();
    let sizes: &[usize] = if smoke { &[40] } else { &[60, 180] };
    let runs = if smoke { 1 } else { 5 };
    let horizon = unicycle::HORIZON;
    println!(
        "particles: unicycle, H = {horizon}, P = 50; load {}",
        limit::load()
    );
    for &min_n in sizes {
        let case = UnicycleCase::new(min_n);
        let model = case.train(Method::Standard);
        let (cost, policy, x0, data) = (&case.cost, &case.policy, &case.x0, &case.data);
        let options = ParticleOptions {
            particles: 50,
            seed: 7,
            observation_noise: true,
        };
        let eval =
            ParticleEvaluator::new(&model, cost, x0, horizon, &options).expect("an evaluator");
        let prop = Propagator::new(&model, policy, Some(cost)).expect("a propagator");
        let n = data.len();
        type Figure<'a> = (&'static str, Box<dyn Fn() + 'a>);
        let figures: [Figure; 4] = [
            (
                "J_P",
                Box::new(|| {
                    std::hint::black_box(eval.value(policy).unwrap());
                }),
            ),
            (
                "J_P + dJ_P/dψ",
                Box::new(|| {
                    std::hint::black_box(eval.value_and_gradient(policy).unwrap());
                }),
            ),
            (
                "J (moment matching)",
                Box::new(|| {
                    std::hint::black_box(prop.value(x0, horizon).unwrap());
                }),
            ),
            (
                "J + dJ/dψ (moment matching)",
                Box::new(|| {
                    std::hint::black_box(prop.value_and_gradient(x0, horizon).unwrap());
                }),
            ),
        ];
        for (what, f) in &figures {
            let (lo, med) = limit::min_median(runs, f);
            println!(
                "particles: unicycle n = {n}, {what}: {:.1} / {:.1} ms (min / median CPU)",
                lo * 1e3,
                med * 1e3
            );
        }
    }
}
