//! Evaluates every iteration's policy of a run over many rollouts: the
//! distribution of the true cost-to-go from x_0 ~ N(μ_0, Σ_0) and the
//! fraction of rollouts that solve the task, beside the run's one rollout and
//! its predicted J. This separates a policy that fails for some initial
//! states from one whose single recorded rollout was unlucky (and a model
//! error from a local minimum: a policy that is predicted well and still
//! fails everywhere is in a local minimum; one predicted well that fails in
//! reality is a model error).
//!
//! ```text
//! cargo run --release --example eval_policy -- FILE [ROLLOUTS] [SEED]
//! ```
//!
//! FILE is a study run file (`DIR/runs/<run>.json`) or an experiment
//! checkpoint (`pilcod experiment --checkpoint FILE`); ROLLOUTS defaults to
//! 100; SEED (default 1 000 000) seeds the test rollouts' own noise and
//! initial states, independent of the run's. Prints one line per iteration
//! and, last, a JSON line with the same numbers.

use anyhow::{Context, bail};
use nalgebra::{DMatrix, DVector};
use pilcod::core::CoreError;
use pilcod::core::moments::{GaussianBlock, ParametricBlock};
use pilcod::core::pilco::Plant;
use pilcod::experiment::{SimPlant, controller};
use pilcod::sim::{Variant, by_name};
use serde_json::{Value, json};

/// (system, seed, horizon or None for the system's, per iteration: (iteration, predicted J, actual cost-to-go, ψ)).
type Run = (String, u64, Option<usize>, Vec<(u64, f64, f64, Vec<f64>)>);

fn read_run(v: &Value) -> anyhow::Result<Run> {
    let num = |v: &Value| v.as_f64().context("a number");
    if v["state"].is_object() {
        // An experiment checkpoint.
        let id = &v["identity"];
        let its = v["state"]["report"]["iterations"]
            .as_array()
            .context("iterations")?;
        let its = its
            .iter()
            .map(|it| {
                let psi = it["policy_params"].as_array().context("policy_params")?;
                // nalgebra's DVector serialises as [data, rows, cols].
                let data = psi.first().and_then(Value::as_array).context("ψ data")?;
                Ok((
                    it["iteration"].as_u64().context("iteration")?,
                    num(&it["predicted_cost_to_go"])?,
                    num(&it["actual_cost_to_go"])?,
                    data.iter().map(num).collect::<anyhow::Result<Vec<f64>>>()?,
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok((
            id["system"].as_str().context("system")?.into(),
            id["seed"].as_u64().context("seed")?,
            id["horizon"].as_u64().map(|h| h as usize),
            its,
        ))
    } else {
        // A study run file.
        let its = v["iterations"].as_array().context("iterations")?;
        let its = its
            .iter()
            .map(|it| {
                let psi = it["policy_params"].as_array().context("policy_params")?;
                Ok((
                    it["iteration"].as_u64().context("iteration")?,
                    num(&it["predicted_cost_to_go"])?,
                    num(&it["actual_cost_to_go"])?,
                    psi.iter().map(num).collect::<anyhow::Result<Vec<f64>>>()?,
                ))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok((
            v["settings"]["system"].as_str().context("system")?.into(),
            v["seed"].as_u64().context("seed")?,
            v["settings"]["horizon"].as_u64().map(|h| h as usize),
            its,
        ))
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(file) = args.get(1) else {
        bail!("usage: eval_policy FILE [ROLLOUTS] [SEED]");
    };
    let n: usize = args.get(2).map_or(Ok(100), |s| s.parse())?;
    let test_seed: u64 = args.get(3).map_or(Ok(1_000_000), |s| s.parse())?;
    let v: Value = serde_json::from_str(&std::fs::read_to_string(file)?)?;
    let (system, seed, horizon, its) = read_run(&v)?;
    let sys = by_name(&system, Variant::Paper)?;
    let h = horizon.unwrap_or(sys.default_horizon());
    let d = sys.state_dim();
    // The run's own controller (its layout; the parameters are replaced).
    let mut policy = controller(sys.as_ref(), None, seed)?;
    let mut out = Vec::new();
    for (iteration, predicted, actual, psi) in its {
        if psi.is_empty() {
            bail!("{file}: iteration {iteration} has no policy parameters (an older run file)");
        }
        policy.set_params(&DVector::from_vec(psi))?;
        let mut plant = SimPlant::new(by_name(&system, Variant::Paper)?, test_seed);
        let mut costs = Vec::with_capacity(n);
        let mut solved = 0;
        for _ in 0..n {
            let mut act = |y: &DVector<f64>| -> Result<DVector<f64>, CoreError> {
                Ok(policy.moments(y, &DMatrix::zeros(d, d))?.mean)
            };
            let ep = plant.rollout(&mut act, h)?;
            costs.push(ep.cost_to_go(h));
            solved += usize::from(ep.solved);
        }
        costs.sort_by(f64::total_cmp);
        let mean = costs.iter().sum::<f64>() / n as f64;
        let (median, q90) = (costs[n / 2], costs[(n * 9) / 10]);
        println!(
            "iteration {iteration:2}: predicted {predicted:6.2}, its rollout {actual:6.2}; \
             over {n} rollouts mean {mean:6.2}, median {median:6.2}, 90 % {q90:6.2}, solved {solved}/{n}"
        );
        out.push(json!({"iteration": iteration, "predicted": predicted, "actual": actual,
                        "mean": mean, "median": median, "q90": q90, "solved": solved, "rollouts": n}));
    }
    println!(
        "{}",
        json!({"file": file, "system": system, "seed": seed, "iterations": out})
    );
    Ok(())
}
