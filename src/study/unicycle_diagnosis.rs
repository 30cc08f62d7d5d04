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
//!
//! `from_a_checkpoint` asks the same question of a finished (or paused)
//! long run, from its checkpoint file (`pilcod experiment unicycle
//! --checkpoint FILE`): for each chosen iteration it retrains the model on
//! the data that iteration had (and checks the hyperparameters equal the
//! run's, so it is the run's model), takes that iteration's policy, and
//! compares four answers to "how often does this policy let it fall?":
//!
//! - moment matching (what the learner optimised): J and the largest
//!   Gaussian-marginal P(|θ| or |ψ| > π/2) over the horizon;
//! - particles through the same GPs, each step's next state drawn from
//!   the GP's point prediction, the policy seeing it through the learned
//!   measurement noise (PILCO's generative model without the Gaussian
//!   approximation of the whole state distribution); the same particles
//!   with the policy seeing the latent state itself ("sees x": moment
//!   matching's assumption, as in PILCO's master `propagate.m`, whose
//!   noise term is commented out); and, as a pessimistic bound, with the
//!   learned noise added to the state at every step;
//! - particles through the GP means only (only x_0's spread and no model
//!   uncertainty: whether the model's mean dynamics under the policy are
//!   stable);
//! - the plant, over many rollouts from x_0 ~ N(μ_0, Σ_0);
//!
//! and, along the iteration's own rollout, the one-step z-scores of every
//! state under the model (the model's calibration where the plant went,
//! split into the steps before the last three and the last three).
//! `DIAG_ONE_STEP=N` adds a Monte Carlo check of moment matching itself
//! along its own trajectory: N draws from N(m_t, S_t) pushed one step
//! through the GPs' latent posterior (the policy seeing x_t), their std of
//! x_{t+1} beside S_{t+1}'s, at t = 0, 2, 5, 10, 20, 40.
//!
//! ```text
//! DIAG_CHECKPOINT=run.ck DIAG_ITERATIONS=10,20,34 DIAG_PARTICLES=200 DIAG_ROLLOUTS=200 \
//!     cargo test --release --lib from_a_checkpoint -- --ignored --nocapture
//! ```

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
    PITCH, PITCH_RATE, ROLL, ROLL_RATE, TURNTABLE_RATE, Unicycle, UnicycleCost, UnicycleParams,
    YAW, YAW_RATE,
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

/// How a particle goes through the model (see [`particle`]).
enum Draw<'a> {
    /// u = π(x), x' = the GP mean: no noise, no model uncertainty.
    Means,
    /// PILCO's generative model: x is the latent state, the policy sees
    /// y = x + ε with ε ~ N(0, σ_ε²/2) (σ_ε² the learned noise of the
    /// difference targets, half of it the measurement's, as PILCO's
    /// propagate.m), and x' ~ N(GP mean, GP latent variance).
    Latent(&'a [f64], &'a mut ChaCha8Rng),
    /// As if the learned noise were process noise: x' ~ N(mean, latent
    /// variance + σ_ε²), the policy on x' (a pessimistic bound).
    Observed(&'a mut ChaCha8Rng),
}

/// A lower factor L of a covariance (L Lᵀ = cov + 1e-12 I, negative
/// diagonal rounding clipped; the standard model's point predictions are
/// diagonal), its diagonal's square root if even that is not positive.
fn jittered_factor(cov: &DMatrix<f64>) -> DMatrix<f64> {
    let mut c = cov.clone();
    for i in 0..c.nrows() {
        c[(i, i)] = c[(i, i)].max(0.0) + 1e-12;
    }
    c.clone()
        .cholesky()
        .map(|f| f.l())
        .unwrap_or_else(|| DMatrix::from_diagonal(&c.diagonal().map(f64::sqrt)))
}

/// One draw mean + L z, z ~ N(0, I).
fn draw_gaussian(
    mean: &nalgebra::DVector<f64>,
    l: &DMatrix<f64>,
    rng: &mut ChaCha8Rng,
) -> nalgebra::DVector<f64> {
    use rand_distr::{Distribution, StandardNormal};
    let z = nalgebra::DVector::from_fn(mean.len(), |_, _| StandardNormal.sample(&mut *rng));
    mean + l * z
}

/// One particle through the model from `x`: the step at which |θ| or |ψ|
/// passed π/2 (`None`: it stayed up over `h` steps), its cost-to-go (each
/// step not taken costing 1, as [`crate::core::pilco::Episode::cost_to_go`])
/// and its states x_1 … up to the fall.
fn particle(
    model: &DynamicsModel,
    policy: &crate::core::propagate::Controller,
    cost: &dyn GaussianBlock,
    mut x: nalgebra::DVector<f64>,
    h: usize,
    mut draw: Draw<'_>,
) -> (Option<usize>, f64, Vec<nalgebra::DVector<f64>>) {
    use rand_distr::{Distribution, StandardNormal};
    let d = x.len();
    let mut total = 0.0;
    let mut path = Vec::with_capacity(h);
    for t in 1..=h {
        let seen = match &mut draw {
            Draw::Latent(noise, rng) => nalgebra::DVector::from_fn(d, |i, _| {
                let z: f64 = StandardNormal.sample(&mut **rng);
                x[i] + z * noise[i] * std::f64::consts::FRAC_1_SQRT_2
            }),
            _ => x.clone(),
        };
        let u = policy.moments(&seen, &DMatrix::zeros(d, d)).unwrap().mean;
        let g = match draw {
            Draw::Observed(_) => model.predict_point_observed(x.as_slice(), u.as_slice()),
            _ => model.predict_point(x.as_slice(), u.as_slice()),
        }
        .unwrap();
        x = g.mean.clone();
        let rng = match &mut draw {
            Draw::Means => None,
            Draw::Latent(_, rng) | Draw::Observed(rng) => Some(rng),
        };
        if let Some(r) = rng {
            x = draw_gaussian(&g.mean, &jittered_factor(&g.cov), r);
        }
        let half = std::f64::consts::FRAC_PI_2;
        if x[ROLL].abs() > half || x[PITCH].abs() > half {
            return (Some(t), total + (h - t + 1) as f64, path);
        }
        total += cost.moments(&x, &DMatrix::zeros(d, d)).unwrap().mean[0];
        path.push(x.clone());
    }
    (None, total, path)
}

fn env_list(name: &str) -> Option<Vec<usize>> {
    std::env::var(name)
        .ok()
        .map(|s| s.split(',').map(|v| v.trim().parse().unwrap()).collect())
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .map_or(default, |s| s.parse().unwrap())
}

/// A long unicycle run's checkpoint and what its iterations were computed
/// with: the scenario's model spec, training options, learning cost, policy
/// class and x_0 (`DIAG_CHECKPOINT=FILE`; the run must have used the
/// scenario's defaults, which its identity is checked against).
struct LoadedRun {
    path: String,
    loaded: crate::checkpoint::Loaded<crate::experiment::RunIdentity, serde_json::Value>,
    args: crate::experiment::ExperimentArgs,
    h: usize,
    system: Unicycle,
    spec: crate::core::relations::ModelSpec,
    options: TrainOptions,
    cost: crate::core::cost::Cost,
    x0: Gaussian,
}

impl LoadedRun {
    fn from_env() -> Self {
        use crate::experiment::{ExperimentArgs, RunIdentity};
        let path = std::env::var("DIAG_CHECKPOINT").expect("DIAG_CHECKPOINT=FILE (module docs)");
        let text = std::fs::read_to_string(&path).unwrap();
        let loaded: crate::checkpoint::Loaded<RunIdentity, serde_json::Value> =
            serde_json::from_str(&text).unwrap();
        let id = &loaded.identity;
        assert_eq!(id.system, "unicycle", "a unicycle run's checkpoint");
        // The run's settings as `pilcod experiment` gave them (checked against
        // the checkpoint's identity, so a run with other options is refused).
        let seed = id.seed.to_string();
        let mut cli = vec!["unicycle", "--method", id.method.as_str(), "--seed", &seed];
        if id.evaluation.policy_input_noise() {
            cli.push("--policy-input-noise");
        }
        let args = ExperimentArgs::parse_cli(&cli).unwrap();
        assert_eq!(
            &args.spec.identity(),
            id,
            "this run used the scenario's defaults (with or without --policy-input-noise)"
        );
        let h = loaded.state.report.horizon;
        let system = Unicycle::new(UnicycleParams::default()).unwrap();
        let spec = model_spec(
            &system,
            args.spec.method,
            args.spec.sigma_kappa,
            &args.spec.relation,
        )
        .unwrap();
        // As `experiment::learning_problem_with_threads` trains (asserted
        // through the hyperparameters by the tests that retrain).
        let options = TrainOptions {
            budget: args.spec.train_budget.clone(),
            sparse: args.spec.sparse.map(|s| s.seeded_by(args.spec.seed)),
            threads: crate::core::dynamics::training::available_cores(),
        };
        let cost = learning_cost(&system).unwrap();
        let x0 = crate::core::pilco::Plant::initial_state(&SimPlant::new(
            Box::new(Unicycle::new(UnicycleParams::default()).unwrap()),
            0,
        ));
        Self {
            path,
            loaded,
            args,
            h,
            system,
            spec,
            options,
            cost,
            x0,
        }
    }

    /// The run's policy class (its parameters are set per iteration).
    fn policy(&self) -> crate::core::propagate::Controller {
        controller(&self.system, self.args.spec.centres, self.args.spec.seed).unwrap()
    }

    /// The model iteration `k` (1-based) trained on, retrained on the same
    /// transitions; asserts it is the run's (same hyperparameters).
    fn model(&self, k: usize) -> DynamicsModel {
        let report = &self.loaded.state.report;
        let data = dataset(report);
        let it = &report.iterations[k - 1];
        let n = it.training_set_size;
        let before = Transitions::new(
            data.states.rows(0, n).into_owned(),
            data.actions.rows(0, n).into_owned(),
            data.next_states.rows(0, n).into_owned(),
        )
        .unwrap();
        let model = DynamicsModel::train(self.spec.clone(), &before, &self.options).unwrap();
        let hyp: Vec<Vec<f64>> = model
            .gp()
            .outputs
            .iter()
            .map(|o| o.hyper.to_vec().iter().copied().collect())
            .collect();
        assert_eq!(hyp, it.hyperparameters, "iteration {k}: the run's model");
        model
    }
}

#[test]
#[ignore = "a measurement, not a check: run by name with DIAG_CHECKPOINT (module docs)"]
fn from_a_checkpoint() {
    use crate::core::moments::ParametricBlock;
    use crate::core::propagate::Propagator;

    let run = LoadedRun::from_env();
    let (report, h, system, cost, x0) = (
        &run.loaded.state.report,
        run.h,
        &run.system,
        &run.cost,
        &run.x0,
    );
    let path = &run.path;
    let mut policy = run.policy();
    let l0 = x0.cov.clone().cholesky().unwrap().l();
    let d = x0.mean.len();
    let particles = env_usize("DIAG_PARTICLES", 200);
    let rollouts = env_usize("DIAG_ROLLOUTS", 200);
    let chosen =
        env_list("DIAG_ITERATIONS").unwrap_or_else(|| (1..=report.iterations.len()).collect());
    let names = system.state_names();
    let mut steps_table = Vec::new();
    println!(
        "{path}: {} iterations, H = {h}; {particles} particles, {rollouts} plant rollouts",
        report.iterations.len()
    );
    println!(
        "  it    n   T | J run  J mm  J mm+ε | max P(fall) mm  mm+ε | fell: GP latent  sees x  GP noisy  GP means  plant \
         | J: GP latent  plant | one-step |z|≤2 before, max |z| last 3 (state)"
    );
    for k in chosen {
        let t0 = std::time::Instant::now();
        let it = &report.iterations[k - 1];
        let n = it.training_set_size;
        let model = run.model(k);
        policy.set_params(&it.policy_params).unwrap();
        let pred = Propagator::new(&model, &policy, Some(cost))
            .unwrap()
            .trajectory(x0, h)
            .unwrap();
        // Moment matching with the policy seeing y = x + ε, ε ~ N(0, σ_ε²/2)
        // (`--policy-input-noise`), the particles' "GP latent" model.
        let pred_noisy = Propagator::new(&model, &policy, Some(cost))
            .unwrap()
            .with_policy_input_noise(model.measurement_noise_var() / 2.0)
            .unwrap()
            .trajectory(x0, h)
            .unwrap();
        let j_and_fall = |pred: &crate::core::propagate::Trajectory| {
            let j: f64 = pred.states[1..]
                .iter()
                .map(|g| cost.moments(&g.mean, &g.cov).unwrap().mean[0])
                .sum();
            let p = pred
                .states
                .iter()
                .map(|g| {
                    let m = |i: usize| (g.mean[i], g.cov[(i, i)].max(0.0).sqrt());
                    let (a, b) = (m(ROLL), m(PITCH));
                    p_beyond_half_pi(a.0, a.1).max(p_beyond_half_pi(b.0, b.1))
                })
                .fold(0.0, f64::max);
            (j, p)
        };
        let (j_mm, p_fall) = j_and_fall(&pred);
        let (j_mm_noisy, p_fall_noisy) = j_and_fall(&pred_noisy);
        let mut rng = ChaCha8Rng::seed_from_u64(1_000 + k as u64);
        // The learned noise std of each state's GP (the standard model: one
        // GP per state, [log ℓ; log α; log σ_ε]).
        let noise: Vec<f64> = it
            .hyperparameters
            .iter()
            .map(|hyp| hyp.last().unwrap().exp())
            .collect();
        assert_eq!(noise.len(), d, "one GP per state (the standard model)");
        let (mut fell_gp, mut fell_obs, mut fell_mean, mut j_gp) = (0, 0, 0, 0.0);
        // The same particles with the policy seeing the latent state itself
        // (no measurement noise on its input), as moment matching assumes.
        let exact = vec![0.0; d];
        let mut fell_exact = 0;
        let mut paths = Vec::with_capacity(particles);
        for _ in 0..particles {
            let x = draw_gaussian(&x0.mean, &l0, &mut rng);
            let latent = Draw::Latent(&noise, &mut rng);
            let (f, j, path) = particle(&model, &policy, cost, x.clone(), h, latent);
            fell_gp += usize::from(f.is_some());
            j_gp += j;
            paths.push(path);
            let (f, _, _) = particle(
                &model,
                &policy,
                cost,
                x.clone(),
                h,
                Draw::Latent(&exact, &mut rng),
            );
            fell_exact += usize::from(f.is_some());
            let observed = Draw::Observed(&mut rng);
            let (f, _, _) = particle(&model, &policy, cost, x.clone(), h, observed);
            fell_obs += usize::from(f.is_some());
            let (f, _, _) = particle(&model, &policy, cost, x, h, Draw::Means);
            fell_mean += usize::from(f.is_some());
        }
        // Moment matching checked one step at a time along its own
        // trajectory: x_t ~ N(m_t, S_t) sampled, pushed one step through
        // the GP's latent posterior with the policy seeing x_t (what moment
        // matching computes exactly), the sample std of x_{t+1} against
        // S_{t+1}'s (Monte Carlo reference; ±std/sqrt(2N) sampling error).
        let mc = env_usize("DIAG_ONE_STEP", 0);
        if mc > 0 {
            let mut rng1 = ChaCha8Rng::seed_from_u64(3_000 + k as u64);
            let shown = [ROLL, PITCH, ROLL_RATE, PITCH_RATE, YAW_RATE, TURNTABLE_RATE];
            println!(
                "iteration {k}: one step from moment matching's N(m_t, S_t), {mc} samples: std of x_(t+1), mm | mc"
            );
            for t in [0usize, 2, 5, 10, 20, 40].into_iter().filter(|&t| t < h) {
                let g = &pred.states[t];
                let l = jittered_factor(&g.cov);
                let next: Vec<nalgebra::DVector<f64>> = (0..mc)
                    .map(|_| {
                        // One latent step without the fall rule (a draw
                        // may already lie beyond π/2).
                        let x = draw_gaussian(&g.mean, &l, &mut rng1);
                        let u = policy.moments(&x, &DMatrix::zeros(d, d)).unwrap().mean;
                        let p = model.predict_point(x.as_slice(), u.as_slice()).unwrap();
                        draw_gaussian(&p.mean, &jittered_factor(&p.cov), &mut rng1)
                    })
                    .collect();
                let mut line = format!("  t = {t:2}:");
                for &i in &shown {
                    let n = next.len() as f64;
                    let m = next.iter().map(|x| x[i]).sum::<f64>() / n;
                    let sd =
                        (next.iter().map(|x| (x[i] - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
                    let gm = &pred.states[t + 1];
                    line += &format!(
                        "  {} {:.3} | {:.3}",
                        names[i],
                        gm.cov[(i, i)].max(0.0).sqrt(),
                        sd
                    );
                }
                println!("{line}");
            }
        }
        steps_table.push((k, pred.states.clone(), paths));
        let mut plant = SimPlant::new(
            Box::new(Unicycle::new(UnicycleParams::default()).unwrap()),
            2_000_000 + k as u64,
        );
        let (mut fell_plant, mut j_plant) = (0, 0.0);
        for _ in 0..rollouts {
            let mut act = |y: &nalgebra::DVector<f64>| -> Result<_, CoreError> {
                Ok(policy.moments(y, &DMatrix::zeros(d, d))?.mean)
            };
            let ep = crate::core::pilco::Plant::rollout(&mut plant, &mut act, h).unwrap();
            fell_plant += usize::from(ep.steps() < h);
            j_plant += ep.cost_to_go(h);
        }
        // One-step calibration along this iteration's rollout.
        let tr = &it.actual.transitions;
        let (mut within, mut count) = (0, 0);
        let (mut zlast, mut zname) = (0.0f64, "");
        for r in 0..tr.len() {
            let x: Vec<f64> = tr.states.row(r).iter().copied().collect();
            let u: Vec<f64> = tr.actions.row(r).iter().copied().collect();
            let g = model.predict_point_observed(&x, &u).unwrap();
            for (i, name) in names.iter().enumerate().take(d) {
                let z = (tr.next_states[(r, i)] - g.mean[i]) / g.cov[(i, i)].sqrt();
                if r + 3 >= tr.len() {
                    if z.abs() > zlast {
                        (zlast, zname) = (z.abs(), *name);
                    }
                } else {
                    within += usize::from(z.abs() <= 2.0);
                    count += 1;
                }
            }
        }
        let share = |a: usize, b: usize| a as f64 / b.max(1) as f64;
        println!(
            "  {k:2} {n:4} {:3} | {:5.1} {:5.1} {j_mm_noisy:7.1} | {p_fall:14.2} {p_fall_noisy:5.2} | {:15.2} {:7.2} {:9.2} {:9.2} {:6.2} \
             | {:12.1} {:6.1} | {:.2}, {zlast:.1} ({zname}); {:.0} s",
            it.actual.steps(),
            it.predicted_cost_to_go,
            j_mm,
            share(fell_gp, particles),
            share(fell_exact, particles),
            share(fell_obs, particles),
            share(fell_mean, particles),
            share(fell_plant, rollouts),
            j_gp / particles as f64,
            j_plant / rollouts as f64,
            share(within, count),
            t0.elapsed().as_secs_f64()
        );
    }
    // Step by step: moment matching's Gaussian against the GP particles
    // (PILCO's generative model) still up at that step: where they part.
    let shown = [ROLL, PITCH, YAW, YAW_RATE, TURNTABLE_RATE];
    for (k, states, paths) in steps_table {
        println!(
            "\niteration {k}: moment matching mean ± std | particles still up: mean ± std (share up)"
        );
        println!(
            "   t  {}",
            shown
                .iter()
                .map(|&i| format!("{:>31}", names[i]))
                .collect::<String>()
        );
        for t in [1, 2, 3, 5, 8, 10, 15, 20, 25, 30, 40, 50, h] {
            if t > h {
                continue;
            }
            let up: Vec<&nalgebra::DVector<f64>> =
                paths.iter().filter_map(|p| p.get(t - 1)).collect();
            let mut line = format!("  {t:2}  ");
            for &i in &shown {
                let g = &states[t];
                let n = up.len().max(1) as f64;
                let m = up.iter().map(|x| x[i]).sum::<f64>() / n;
                let sd = (up.iter().map(|x| (x[i] - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0))
                    .sqrt();
                line += &format!(
                    "  {:+6.2}±{:5.2} | {:+6.2}±{:5.2}",
                    g.mean[i],
                    g.cov[(i, i)].max(0.0).sqrt(),
                    m,
                    sd
                );
            }
            println!(
                "{line}  ({:.2} up)",
                up.len() as f64 / paths.len().max(1) as f64
            );
        }
    }
}

/// Issue 18's lever, measured from a long run's checkpoint: for each chosen
/// iteration, the policy that iteration optimised under moment matching
/// against the same model's policy optimised under the particle evaluation
/// ([`crate::core::particles`]: J_P with fixed random numbers), warm-started
/// from it with the run's policy budget (and, with `DIAG_FRESH=k`, from k
/// fresh random policies as well, the lowest J_P winning). Both are scored
/// by moment matching,
/// by J_P on particles the search never saw (another seed), and by plant
/// rollouts from x_0 ~ N(μ_0, Σ_0): the share that fell and the mean
/// cost-to-go. A better evaluation gives policies that fall less often on
/// the plant.
///
/// ```text
/// DIAG_CHECKPOINT=run.ck DIAG_ITERATIONS=9,20,34 DIAG_PARTICLES=50 DIAG_ROLLOUTS=100 \
///     cargo test --release --lib particle_search_from_a_checkpoint -- --ignored --nocapture
/// ```
#[test]
#[ignore = "a measurement, not a check: run by name with DIAG_CHECKPOINT (module docs)"]
fn particle_search_from_a_checkpoint() {
    use crate::core::moments::ParametricBlock;
    use crate::core::optimize::{Options, minimize};
    use crate::core::particles::{ParticleEvaluator, ParticleOptions};
    use crate::core::propagate::{Controller, Propagator};

    let run = LoadedRun::from_env();
    let report = &run.loaded.state.report;
    let h = run.h;
    let d = run.x0.mean.len();
    let particles = env_usize("DIAG_PARTICLES", 50);
    let fresh = env_usize("DIAG_FRESH", 0);
    let rollouts = env_usize("DIAG_ROLLOUTS", 100);
    let chosen =
        env_list("DIAG_ITERATIONS").unwrap_or_else(|| (1..=report.iterations.len()).collect());
    let budget = run.args.spec.policy_budget.clone();
    println!(
        "{}: H = {h}; search on {particles} particles, scored on 200 others and {rollouts} plant rollouts; policy budget {budget:?}",
        run.path
    );
    println!(
        "  it    n | policy     | J mm   J_P(held out) | plant: fell  J     | search: evaluations  s"
    );
    let score = |model: &DynamicsModel, policy: &Controller, k: usize| {
        let j_mm = Propagator::new(model, policy, Some(&run.cost))
            .and_then(|p| p.value(&run.x0, h))
            .unwrap_or(f64::NAN);
        let held_out = ParticleOptions {
            particles: 200,
            seed: 90_000 + k as u64,
            observation_noise: true,
        };
        let j_p = ParticleEvaluator::new(model, &run.cost, &run.x0, h, &held_out)
            .unwrap()
            .value(policy)
            .unwrap();
        let mut plant = SimPlant::new(
            Box::new(Unicycle::new(UnicycleParams::default()).unwrap()),
            2_000_000 + k as u64,
        );
        let (mut fell, mut j_plant) = (0, 0.0);
        for _ in 0..rollouts {
            let mut act = |y: &nalgebra::DVector<f64>| -> Result<_, CoreError> {
                Ok(policy.moments(y, &DMatrix::zeros(d, d))?.mean)
            };
            let ep = crate::core::pilco::Plant::rollout(&mut plant, &mut act, h).unwrap();
            fell += usize::from(ep.steps() < h);
            j_plant += ep.cost_to_go(h);
        }
        (
            j_mm,
            j_p,
            fell as f64 / rollouts as f64,
            j_plant / rollouts as f64,
        )
    };
    for k in chosen {
        let it = &report.iterations[k - 1];
        let model = run.model(k);
        let mut policy = run.policy();
        policy.set_params(&it.policy_params).unwrap();
        let (a, b, c, e) = score(&model, &policy, k);
        println!(
            "  {k:2} {:4} | moment m.  | {a:5.1}  {b:5.1}          | {c:10.2}  {e:5.1} |",
            it.training_set_size
        );
        let t0 = std::time::Instant::now();
        let search = ParticleOptions {
            particles,
            seed: 10_000 + k as u64,
            observation_noise: true,
        };
        let ev = ParticleEvaluator::new(&model, &run.cost, &run.x0, h, &search).unwrap();
        // The warm start (the iteration's own policy) and `fresh` policies
        // drawn as the run's fresh starts are (seeds of their own); the
        // lowest J_P on the search particles wins.
        let mut starts = vec![policy.params()];
        for f in 0..fresh {
            starts.push(
                controller(
                    &run.system,
                    run.args.spec.centres,
                    50_000 + 100 * k as u64 + f as u64,
                )
                .unwrap()
                .params(),
            );
        }
        let mut result: Option<crate::core::optimize::OptimReport> = None;
        for (i, start) in starts.iter().enumerate() {
            let policy = &mut policy;
            let mut objective = |p: &nalgebra::DVector<f64>| -> Result<_, CoreError> {
                policy.set_params(p)?;
                let vg = ev.value_and_gradient(policy)?;
                Ok((vg.value, vg.gradient))
            };
            let r = minimize(
                &mut objective,
                start,
                &Options::safe_first_step(&budget),
                &mut |_| {},
                &|| false,
            )
            .unwrap();
            if starts.len() > 1 {
                println!(
                    "       start {i} ({}): J_P {:.2} -> {:.2} ({} evaluations)",
                    if i == 0 { "warm" } else { "fresh" },
                    r.initial_value,
                    r.value,
                    r.evaluations
                );
            }
            if result.as_ref().is_none_or(|b| r.value < b.value) {
                result = Some(r);
            }
        }
        let result = result.unwrap();
        policy.set_params(&result.params).unwrap();
        let (a, b, c, e) = score(&model, &policy, k);
        println!(
            "  {k:2} {:4} | particles  | {a:5.1}  {b:5.1}          | {c:10.2}  {e:5.1} | {:6} {:6.0} (J_P search {:.2} -> {:.2})",
            it.training_set_size,
            result.evaluations,
            t0.elapsed().as_secs_f64(),
            result.initial_value,
            result.value
        );
    }
}
