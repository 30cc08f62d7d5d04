//! One policy search, replayed from an experiment checkpoint with other
//! settings: trains the model the next iteration would train (same data,
//! same trainer), optimises the policy from the checkpoint's (the warm
//! start) and from K fresh random policies with the given budget and L-BFGS
//! memory, and reports J before and after, the optimiser's effort, and the
//! true cost-to-go of each result over ROLLOUTS rollouts. This is how
//! docs/results.md separates "the optimiser stops short" from "the model is
//! wrong" on the cart-pole.
//!
//! ```text
//! cargo run --release --example policy_lab -- CHECKPOINT EVALUATIONS LINE_SEARCHES \
//!     [MEMORY=10] [FRESH=0] [ROLLOUTS=100]
//! ```

use anyhow::{Context, bail};
use nalgebra::{DMatrix, DVector};
use pilcod::core::CoreError;
use pilcod::core::moments::{GaussianBlock, ParametricBlock};
use pilcod::core::optimize::Budget;
use pilcod::core::pilco::optimize_policy;
use pilcod::core::pilco::{LoopCheckpoint, Plant};
use pilcod::core::propagate::Controller;
use pilcod::experiment::{ExperimentSpec, SimPlant, learning_problem, parse_method};
use pilcod::sim::{Variant, by_name, initial_gaussian};
use serde_json::Value;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        bail!("usage: policy_lab CHECKPOINT EVALUATIONS LINE_SEARCHES [MEMORY] [FRESH] [ROLLOUTS]");
    }
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&a[1])?)?;
    let arg = |i: usize, default: u64| -> anyhow::Result<u64> {
        a.get(i)
            .map_or(Ok(default), |s| s.parse().context("a number"))
    };
    let budget = Budget {
        max_evaluations: arg(2, 0)?,
        max_line_searches: arg(3, 0)?,
        memory: arg(4, 10)? as usize,
        ..Budget::default()
    };
    let fresh = arg(5, 0)?;
    let n = arg(6, 100)? as usize;
    let id = &v["identity"];
    let args = ExperimentSpec {
        method: parse_method(id["method"].as_str().context("method")?)?,
        seed: id["seed"].as_u64().context("seed")?,
        ..ExperimentSpec::generic(id["system"].as_str().context("system")?)
    };
    let state: LoopCheckpoint = serde_json::from_value(v["state"].clone())?;
    let sys = by_name(&args.system, Variant::Paper)?;
    let (d, u) = (sys.state_dim(), sys.action_dim());
    let mut problem = learning_problem(&args)?;
    let model = problem
        .trainer
        .train(&state.data(d, u)?, &|| false)
        .context("training the model")?;
    let x0 = initial_gaussian(sys.as_ref());
    let h = state.report.horizon;
    let evaluate = |policy: &Controller| -> anyhow::Result<(f64, usize)> {
        let mut plant = SimPlant::new(by_name(&args.system, Variant::Paper)?, 1_000_000);
        let (mut sum, mut solved) = (0.0, 0);
        for _ in 0..n {
            let mut act = |y: &DVector<f64>| -> Result<DVector<f64>, CoreError> {
                Ok(policy.moments(y, &DMatrix::zeros(d, d))?.mean)
            };
            let ep = plant.rollout(&mut act, h)?;
            sum += ep.cost_to_go(h);
            solved += usize::from(ep.solved);
        }
        Ok((sum / n as f64, solved))
    };
    let mut starts = vec![("warm start".to_string(), state.policy_params.clone())];
    if fresh > 0 {
        let draw = problem.fresh_policy.as_ref().context("no fresh policies")?;
        for k in 0..fresh {
            starts.push((format!("fresh {k}"), draw(1000 + k)?));
        }
    }
    println!(
        "after iteration {}: {} transitions; budget {} evaluations, {} line searches, memory {}",
        state.iterations_done(),
        state.data(d, u)?.len(),
        budget.max_evaluations,
        budget.max_line_searches,
        budget.memory
    );
    for (name, psi) in starts {
        problem.policy.set_params(&psi)?;
        let t = std::time::Instant::now();
        let r = optimize_policy(
            model.dynamics.as_ref(),
            &mut problem.policy,
            problem.cost.as_ref(),
            &x0,
            h,
            &budget,
            &mut |_, _| {},
            &|| false,
        )?;
        problem.policy.set_params(&r.params)?;
        let (mean, solved) = evaluate(&problem.policy)?;
        println!(
            "{name}: J {:.2} -> {:.2} ({} evaluations, {} line searches, {}, {:.0} s); \
             true cost-to-go over {n} rollouts {mean:.2}, solved {solved}/{n}",
            r.initial_value,
            r.value,
            r.evaluations,
            r.line_searches,
            r.stop.as_str(),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
