//! Why does the model predict a cheap cost-to-go for a unicycle that falls?
//! (issue 18, item 2: measured before anything was tuned.) Ignored tests
//! that print tables, run by name in release mode:
//!
//! ```text
//! cargo test --release --lib unicycle_diagnosis -- --ignored --nocapture
//! ```
//!
//! `random_rollout_lengths` compares the first random rollouts at full and
//! at one-fifth torque (PILCO's); `one_factor_at_a_time` runs short
//! learning loops (standard model, the earlier studies' budgets, warm
//! starts only, 10 random rollouts) from the earlier set-up
//! (`unicycle-offset`) changing one of PILCO's facts at a time — the cost,
//! the random torques, the stop rule — and all of them (`unicycle`), and
//! prints per iteration what the model predicted against what happened:
//!
//! - T, the steps the rollout lasted, and n, the transitions trained on;
//! - actual and predicted cost-to-go under the run's own cost, and both
//!   under PILCO's loss (the predicted Gaussians scored by the loss block,
//!   the true states by the loss, each step not taken costing 1);
//! - the predicted roll and pitch at step T (mean ± std) against the true
//!   state there, the predicted probability that |θ| or |ψ| > π/2 at T and
//!   at H (Gaussian marginals), the share of the actual states within two
//!   predicted standard deviations over 1 … T (calibration);
//! - the learned noise of the roll, pitch and rate GPs against the true
//!   measurement noise, and the length-scales at the soft wall
//!   ((log ℓ − log std)/log 100 > 0.9);
//! - the one-step calibration of the model on the rollout it did not yet
//!   see: the model retrained on the same data (training is deterministic),
//!   its observed-next-state prediction at each (y_t, u_t) of the rollout
//!   against y_{t+1}, as the share of |z| ≤ 2 and the largest |z| over θ,
//!   ψ, θ̇, ψ̇ — low shares mean the GPs themselves are over-confident, high
//!   ones put any over-confidence of the trajectory on the propagation;
//! - which inputs of the roll-rate and pitch-rate GPs sit at the wall.

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::core::CoreError;
use crate::core::data::Transitions;
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::{Gaussian, GaussianBlock};
use crate::core::optimize::Budget;
use crate::core::pilco::{LearningProblem, LoopConfig, LoopReport, run_learning_loop};
use crate::core::relations::{Kappa, Method, Relation};
use crate::experiment::{MethodTrainer, SimPlant, controller, learning_cost, model_spec};
use crate::sim::unicycle::{
    PITCH, PITCH_RATE, ROLL, ROLL_RATE, Unicycle, UnicycleCost, UnicycleParams,
};
use crate::sim::{self, System};

/// The configurations compared: the earlier set-up, one PILCO fact at a
/// time, and PILCO's scenario.
fn configurations() -> Vec<(&'static str, UnicycleParams)> {
    let offset = UnicycleParams::offset();
    vec![
        ("earlier set-up (unicycle-offset)", offset.clone()),
        (
            "+ PILCO's loss",
            UnicycleParams {
                cost: UnicycleCost::Pilco,
                ..offset.clone()
            },
        ),
        (
            "+ random torques ±u_max/5",
            UnicycleParams {
                random_torque_fraction: 0.2,
                ..offset.clone()
            },
        ),
        (
            "+ PILCO's stop rule",
            UnicycleParams {
                keep_terminal_step: false,
                ..offset
            },
        ),
        ("PILCO's scenario (unicycle)", UnicycleParams::default()),
    ]
}

/// The earlier studies' GP training budget, full GPs.
fn train_options() -> TrainOptions {
    TrainOptions {
        budget: Budget {
            max_line_searches: 100,
            max_evaluations: 200,
            max_restarts: 3,
            ..Budget::default()
        },
        sparse: None,
        ..TrainOptions::default()
    }
}

fn problem(params: &UnicycleParams, seed: u64) -> Result<LearningProblem, CoreError> {
    let system = Unicycle::new(params.clone())?;
    let spec = model_spec(
        &system,
        Method::Standard,
        Kappa::Learned,
        &Relation::Trapezoid,
    )?;
    let cost = learning_cost(&system)?;
    let policy = controller(&system, None, seed)?;
    Ok(LearningProblem {
        plant: Box::new(SimPlant::new(Box::new(system), seed)),
        trainer: Box::new(MethodTrainer {
            spec,
            options: train_options(),
        }),
        policy,
        cost: Box::new(cost),
        fresh_policy: None,
    })
}

/// P(|x_i| > π/2) under the Gaussian marginal N(m, s²).
fn p_beyond_half_pi(m: f64, s: f64) -> f64 {
    let half = std::f64::consts::FRAC_PI_2;
    if s <= 0.0 {
        return f64::from(m.abs() > half);
    }
    let phi = |z: f64| 0.5 * (1.0 + erf(z / std::f64::consts::SQRT_2));
    1.0 - (phi((half - m) / s) - phi((-half - m) / s))
}

/// erf by Abramowitz–Stegun 7.1.26 (|error| < 1.5e-7): enough for a table.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    if x >= 0.0 { y } else { -y }
}

/// All transitions the run's models saw, in order (random rollouts, then
/// each iteration's rollout).
fn dataset(report: &LoopReport) -> Transitions {
    let first = &report.initial_rollouts[0].transitions;
    let mut data = Transitions::empty(first.state_dim(), first.action_dim());
    for e in &report.initial_rollouts {
        data.extend(&e.transitions).unwrap();
    }
    for it in &report.iterations {
        data.extend(&it.actual.transitions).unwrap();
    }
    data
}

fn column_std(m: &DMatrix<f64>, j: usize) -> f64 {
    let n = m.nrows() as f64;
    let mean = m.column(j).sum() / n;
    (m.column(j).iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

#[test]
#[ignore = "a measurement, not a check: run by name (module docs)"]
fn random_rollout_lengths() {
    for (name, params) in configurations() {
        let system = Unicycle::new(params).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut steps = Vec::new();
        for _ in 0..200 {
            let r = sim::random_rollout(&system, 67, &mut rng).unwrap();
            steps.push(r.steps());
        }
        let mean = steps.iter().sum::<usize>() as f64 / steps.len() as f64;
        let mut sorted = steps.clone();
        sorted.sort_unstable();
        println!(
            "{name:36} random rollouts: mean {mean:.2} recorded steps (median {}, max {}); \
             10 rollouts ≈ {:.0} transitions",
            sorted[sorted.len() / 2],
            sorted[sorted.len() - 1],
            10.0 * mean
        );
    }
}

#[test]
#[ignore = "a measurement, not a check: run by name (module docs)"]
fn one_factor_at_a_time() {
    let seeds: Vec<u64> = std::env::var("DIAG_SEEDS")
        .ok()
        .map(|s| s.split(',').map(|v| v.parse().unwrap()).collect())
        .unwrap_or_else(|| vec![1, 2, 3]);
    let iterations: usize = std::env::var("DIAG_ITERATIONS")
        .ok()
        .map_or(5, |s| s.parse().unwrap());
    let only: Option<usize> = std::env::var("DIAG_CONFIG")
        .ok()
        .map(|s| s.parse().unwrap());
    let pilco_loss = Unicycle::new(UnicycleParams::default()).unwrap();
    let names = pilco_loss.state_names();
    let loss_block = learning_cost(&pilco_loss).unwrap();
    let true_noise = pilco_loss.measurement_noise_variance().map(f64::sqrt);
    for (k, (name, params)) in configurations().into_iter().enumerate() {
        if only.is_some_and(|o| o != k) {
            continue;
        }
        println!("\n## {name}");
        println!(
            "seed it   n  T | actual  pred | PILCO loss: actual  pred | \
             roll@T pred (true)      pitch@T pred (true)     | P(fall)@T @H | in 2σ | \
             σ_ε roll pitch θ̇ ψ̇ (true .003 .003 .01 .01) | wall | one-step |z|≤2, max"
        );
        let spec = model_spec(
            &Unicycle::new(params.clone()).unwrap(),
            Method::Standard,
            Kappa::Learned,
            &Relation::Trapezoid,
        )
        .unwrap();
        for &seed in &seeds {
            let t0 = std::time::Instant::now();
            let mut p = problem(&params, seed).unwrap();
            let config = LoopConfig {
                iterations,
                initial_rollouts: 10,
                horizon: None,
                budget: Budget {
                    max_line_searches: 50,
                    max_evaluations: 100,
                    ..Budget::default()
                },
                fresh_starts: 0,
                ..LoopConfig::default()
            };
            let report = run_learning_loop(&mut p, &config, &mut |_| {}, &|| false).unwrap();
            let h = report.horizon;
            let data = dataset(&report);
            let mut seen = report
                .initial_rollouts
                .iter()
                .map(|e| e.transitions.len())
                .sum::<usize>();
            for it in &report.iterations {
                let pred = &it.predicted;
                let t = it.actual.steps();
                let states = &it.actual.true_states;
                let pilco_actual: f64 = (1..=t)
                    .map(|i| pilco_loss.pilco_loss(&states.row(i).transpose()))
                    .sum::<f64>()
                    + (h - t) as f64;
                let pilco_pred: f64 = pred.states[1..]
                    .iter()
                    .map(|g: &Gaussian| loss_block.moments(&g.mean, &g.cov).unwrap().mean[0])
                    .sum();
                let at = |step: usize, i: usize| {
                    let g = &pred.states[step.min(h)];
                    (g.mean[i], g.cov[(i, i)].max(0.0).sqrt())
                };
                let tt = t.max(1);
                let (rm, rs) = at(tt, ROLL);
                let (pm, ps) = at(tt, PITCH);
                let p_fall = |step: usize| {
                    let (a, b) = (at(step, ROLL), at(step, PITCH));
                    p_beyond_half_pi(a.0, a.1).max(p_beyond_half_pi(b.0, b.1))
                };
                let mut inside = 0;
                for step in 1..=t.min(h) {
                    for i in [ROLL, PITCH] {
                        let (m, s) = at(step, i);
                        inside += usize::from((states[(step, i)] - m).abs() <= 2.0 * s);
                    }
                }
                let share = inside as f64 / (2 * t.clamp(1, h)) as f64;
                let noise = |i: usize| it.hyperparameters[i].last().unwrap().exp();
                // Length-scales at the wall, over the inputs [x; u] of the
                // data this model was trained on.
                let inputs = {
                    let d = data.states.ncols();
                    let u = data.actions.ncols();
                    let mut z = DMatrix::zeros(seen, d + u);
                    z.view_mut((0, 0), (seen, d))
                        .copy_from(&data.states.rows(0, seen));
                    z.view_mut((0, d), (seen, u))
                        .copy_from(&data.actions.rows(0, seen));
                    z
                };
                let mut wall = 0;
                let mut total = 0;
                let mut walled: Vec<String> = Vec::new();
                let input_names: Vec<String> = names
                    .iter()
                    .map(|n| n.to_string())
                    .chain(["u_t".to_string(), "u_w".to_string()])
                    .collect();
                for (e, hyp) in it.hyperparameters.iter().enumerate() {
                    for (j, ll) in hyp.iter().take(inputs.ncols()).enumerate() {
                        let sd = column_std(&inputs, j);
                        total += 1;
                        if (ll - sd.ln()) / 100f64.ln() > 0.9 {
                            wall += 1;
                            if e == ROLL_RATE || e == PITCH_RATE {
                                walled.push(format!("{}:{}", names[e], input_names[j]));
                            }
                        }
                    }
                }
                // One-step calibration on this iteration's (unseen) rollout.
                let before = Transitions::new(
                    data.states.rows(0, seen).into_owned(),
                    data.actions.rows(0, seen).into_owned(),
                    data.next_states.rows(0, seen).into_owned(),
                )
                .unwrap();
                let model = DynamicsModel::train(spec.clone(), &before, &train_options()).unwrap();
                let tr = &it.actual.transitions;
                let (mut within, mut count, mut zmax) = (0, 0, 0.0f64);
                for r in 0..tr.len() {
                    let x: Vec<f64> = tr.states.row(r).iter().copied().collect();
                    let u: Vec<f64> = tr.actions.row(r).iter().copied().collect();
                    let g = model.predict_point_observed(&x, &u).unwrap();
                    for i in [ROLL, PITCH, ROLL_RATE, PITCH_RATE] {
                        let z = (tr.next_states[(r, i)] - g.mean[i]) / g.cov[(i, i)].sqrt();
                        within += usize::from(z.abs() <= 2.0);
                        count += 1;
                        zmax = zmax.max(z.abs());
                    }
                }
                println!(
                    "{seed:4} {:2} {:3} {t:2} | {:6.1} {:5.1} | {:17.1} {:5.1} | \
                     {rm:+5.2}±{rs:4.2} ({:+5.2})  {pm:+5.2}±{ps:4.2} ({:+5.2}) | \
                     {:5.2} {:5.2} | {:5.2} | {:.3} {:.3} {:.3} {:.3} | {wall}/{total} | \
                     {:4.2} {zmax:5.1}",
                    it.iteration,
                    it.training_set_size,
                    it.actual_cost_to_go,
                    it.predicted_cost_to_go,
                    pilco_actual,
                    pilco_pred,
                    states[(t, ROLL)],
                    states[(t, PITCH)],
                    p_fall(tt),
                    p_fall(h),
                    share,
                    noise(ROLL),
                    noise(PITCH),
                    noise(ROLL_RATE),
                    noise(PITCH_RATE),
                    within as f64 / count.max(1) as f64,
                );
                if !walled.is_empty() {
                    println!("          at the wall: {}", walled.join(" "));
                }
                seen += it.actual.transitions.len();
            }
            let fall_targets: Vec<f64> = (0..data.len())
                .map(|i| (data.next_states[(i, PITCH)] - data.states[(i, PITCH)]).abs())
                .collect();
            let max_target = fall_targets.iter().copied().fold(0.0, f64::max);
            let beyond = (0..data.len())
                .filter(|&i| {
                    data.next_states[(i, ROLL)].abs() > std::f64::consts::FRAC_PI_2
                        || data.next_states[(i, PITCH)].abs() > std::f64::consts::FRAC_PI_2
                })
                .count();
            println!(
                "     seed {seed}: {} transitions, {beyond} of them end beyond π/2 \
                 (largest |Δψ| {max_target:.2} rad), true noise std θ {:.3}; {:.0} s",
                data.len(),
                true_noise[ROLL],
                t0.elapsed().as_secs_f64()
            );
        }
    }
}
