//! The `experiment` job: the PILCO learning loop
//! ([`crate::core::pilco::run_learning_loop`]) on a built-in simulator, set
//! up by [`crate::experiment::learning_problem`]. When it finishes, every
//! rollout, every iteration's model and policy, the report and the plot are
//! committed with the job's status in one transaction: an experiment is
//! stored whole or (if it fails, is cancelled or its worker dies) not at all.
//!
//! After the random rollouts and after every iteration the loop's
//! checkpoint ([`crate::checkpoint`]) is stored in the experiment's row,
//! only while this worker holds the job, and the numerics wait until it is
//! durable; a requeued experiment (its worker died, or the server was shut
//! down) continues from it and ends with the report an uninterrupted run
//! gives, wall-clock timings aside.

use serde::{Deserialize, Serialize};
use serde_json::json;
use uuid::Uuid;

use super::env::WorkerEnv;
use super::models::{FittedParams, MetricsDoc, ModelRequest};
use super::policies::{CostDoc, PolicyDoc, PolicySummary};
use super::{JobContext, JobError, run_cpu};
use crate::core::CoreError;
use crate::core::dynamics::TrainingMetrics;
use crate::core::moments::Gaussian;
use crate::core::pilco::{Episode, LoopCheckpoint, LoopReport, resume_learning_loop};
use crate::core::relations::{Kappa, Method};
pub use crate::experiment::ExperimentSpec;
use crate::experiment::{
    ExperimentReport, RunIdentity, learning_cost, learning_problem_with_threads, plotted_state,
    write_plot,
};
use crate::sim::{self, Variant};
use crate::store::Matrix;
use crate::store::datasets::{ActionBound, Dataset, DatasetSpec, NewDataset};
use crate::store::jobs::complete_tx;
use crate::store::rollouts::RolloutData;
use crate::store::{StoreError, WriteTx};

/// The dataset an experiment's rollouts go into: its system's description.
pub fn dataset(spec: &ExperimentSpec) -> Result<NewDataset, sim::SimError> {
    let s = sim::by_name(&spec.system, Variant::Paper)?;
    Ok(NewDataset {
        name: format!(
            "experiment: {} / {} / seed {}",
            spec.system,
            spec.method.name(),
            spec.seed
        ),
        state_dim: s.state_dim(),
        action_dim: s.action_dim(),
        dt: s.dt(),
        spec: DatasetSpec {
            state_names: s.state_names().iter().map(|n| n.to_string()).collect(),
            angle_states: s.angle_states(),
            action_bounds: Some(ActionBound::symmetric(s.action_bounds().as_slice())),
            position_velocity_pairs: s.position_velocity_pairs(),
            relations: Vec::new(),
        },
    })
}
/// The job's payload.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExperimentPayload {
    pub experiment_id: Uuid,
}

/// What the stored report adds to [`ExperimentReport`]: where each
/// iteration's rollout, model and policy went.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterationIds {
    pub iteration: usize,
    pub rollout_id: Uuid,
    pub model_id: Uuid,
    pub policy_id: Uuid,
}

/// A rollout as stored: the observed trajectory y_0 … y_T with its actions.
fn episode_data(ep: &Episode) -> RolloutData {
    let t = &ep.transitions;
    let n = t.len();
    if n == 0 {
        return RolloutData::Transitions {
            states: Matrix::from_dmatrix(&t.states),
            actions: Matrix::from_dmatrix(&t.actions),
            next_states: Matrix::from_dmatrix(&t.next_states),
        };
    }
    let d = t.state_dim();
    let mut states = nalgebra::DMatrix::zeros(n + 1, d);
    states.rows_mut(0, n).copy_from(&t.states);
    states.row_mut(n).copy_from(&t.next_states.row(n - 1));
    RolloutData::Trajectory {
        states: Matrix::from_dmatrix(&states),
        actions: Matrix::from_dmatrix(&t.actions),
    }
}

/// An experiment's checkpoint as stored.
type Checkpoint = crate::checkpoint::Loaded<RunIdentity, ()>;

struct Outcome {
    /// The iterations done by the checkpoint it continued from, if any.
    resumed_after: Option<usize>,
    report: LoopReport,
    report_json: serde_json::Value,
    plot_svg: Option<String>,
    cost: CostDoc,
    x0: Gaussian,
    angles: Vec<usize>,
    bounds: Vec<f64>,
}

pub async fn run(
    env: &WorkerEnv,
    worker: &str,
    job: &crate::store::jobs::ClaimedJob,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let payload: ExperimentPayload = super::decode("experiment payload", &job.payload)?;
    let exp = env.store.get_experiment(payload.experiment_id).await?;
    let spec: ExperimentSpec = super::decode("experiment spec", &exp.spec)?;
    let dataset_id = exp.dataset_id.ok_or_else(|| {
        JobError::Internal(anyhow::anyhow!("experiment {} has no dataset", exp.id))
    })?;
    let identity = spec.identity();
    let resume: Option<Checkpoint> = match env.store.get_experiment_checkpoint(exp.id).await? {
        None => None,
        Some(text) => match crate::checkpoint::from_json(&text, &identity) {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!(error = %format!("{e:#}"), "ignoring the experiment's checkpoint");
                None
            }
        },
    };
    if let Some(c) = &resume {
        tracing::info!(
            iterations_done = c.state.iterations_done(),
            "resuming the experiment from its checkpoint"
        );
    }
    let cpu_ctx = ctx.clone();
    let cpu_spec = spec.clone();
    let store = env.store.clone();
    let rt = tokio::runtime::Handle::current();
    let (exp_id, job_id, worker_name) = (exp.id, job.id, worker.to_string());
    let threads = env.config.job_threads();
    let out = run_cpu("experiment", move || {
        let spec = cpu_spec;
        let system = sim::by_name(&spec.system, Variant::Paper)
            .map_err(|e| JobError::Failed(e.to_string()))?;
        let mut problem = learning_problem_with_threads(&spec, threads)?;
        let config = spec.loop_config(threads);
        let resumed_after = resume.as_ref().map(|c| c.state.iterations_done());
        let earlier_s = resume.as_ref().map_or(0.0, |c| c.elapsed_s);
        let started = std::time::Instant::now();
        let lease_ctx = cpu_ctx.clone();
        // Stores each checkpoint before the loop goes on (this thread is
        // not the runtime's, so it may wait on it).
        let mut save = |c: &LoopCheckpoint| -> Result<(), CoreError> {
            let elapsed = earlier_s + started.elapsed().as_secs_f64();
            let text = crate::checkpoint::to_json(&identity, elapsed, &(), c)
                .map_err(|e| CoreError::Checkpoint(format!("{e:#}")))?;
            let held = rt
                .block_on(store.save_experiment_checkpoint(exp_id, job_id, &worker_name, &text))
                .map_err(|e| CoreError::Checkpoint(e.to_string()))?;
            if held {
                Ok(())
            } else {
                lease_ctx.stop(super::Interruption::LeaseLost);
                Err(CoreError::Cancelled)
            }
        };
        let progress_ctx = cpu_ctx.clone();
        let mut progress = move |p: &crate::core::pilco::Progress| {
            let stage = if p.iteration == 0 {
                p.stage.as_str().to_string()
            } else {
                format!(
                    "iteration {}/{}: {}",
                    p.iteration,
                    p.iterations,
                    p.stage.as_str()
                )
            };
            progress_ctx.report(&stage, p.step, Some(p.of), p.value);
        };
        let stop = cpu_ctx.clone();
        let report = resume_learning_loop(
            &mut problem,
            &config,
            resume.map(|c| c.state),
            &mut progress,
            &mut save,
            &move || stop.should_stop(),
        )?;
        let dto = ExperimentReport::new(&spec, system.as_ref(), &report);
        let report_json = serde_json::to_value(&dto).map_err(|e| JobError::Internal(e.into()))?;
        let plot_svg = render_plot(&dto, plotted_state(system.as_ref()));
        let cost = CostDoc::from_spec(learning_cost(system.as_ref())?.spec());
        Ok(Outcome {
            resumed_after,
            report,
            report_json,
            plot_svg,
            cost,
            x0: Gaussian {
                mean: system.initial_mean(),
                cov: system.initial_covariance(),
            },
            angles: system.angle_states(),
            bounds: system.action_bounds().iter().copied().collect(),
        })
    })
    .await?;
    if ctx.should_stop() {
        return Err(JobError::Stopped);
    }

    let ds = env.store.get_dataset(dataset_id).await?;
    let mut tx = env.store.begin_write().await?;
    let ids = store_outcome(&mut tx, &spec, exp.id, &ds, job.id, &out).await?;
    let mut report = out.report_json.clone();
    if let Some(obj) = report.as_object_mut() {
        obj.insert("experiment_id".into(), json!(exp.id));
        obj.insert("dataset_id".into(), json!(dataset_id));
        obj.insert(
            "stored".into(),
            serde_json::to_value(&ids).map_err(|e| JobError::Internal(e.into()))?,
        );
    }
    crate::store::experiments::set_report_tx(&mut tx, exp.id, &report, out.plot_svg.as_deref())
        .await?;
    let summary: Vec<_> = out
        .report
        .iterations
        .iter()
        .map(|it| {
            json!({"iteration": it.iteration, "actual_cost_to_go": it.actual_cost_to_go,
                         "predicted_cost_to_go": it.predicted_cost_to_go})
        })
        .collect();
    complete_tx(
        &mut tx,
        job.id,
        worker,
        &json!({ "experiment_id": exp.id, "dataset_id": dataset_id, "iterations": summary,
                 "resumed_after_iteration": out.resumed_after }),
        ctx.latest().1.as_ref(),
    )
    .await?;
    tx.commit().await.map_err(StoreError::from)?;
    Ok(())
}

/// The plot as SVG text (plotters writes to a file; a temporary one is read back).
fn render_plot(report: &ExperimentReport, state: usize) -> Option<String> {
    let dir = tempfile_dir()?;
    let path = dir.join(format!("plot-{}.svg", Uuid::now_v7()));
    let out = write_plot(&path, report, state)
        .ok()
        .and_then(|_| std::fs::read_to_string(&path).ok());
    let _ = std::fs::remove_file(&path);
    if out.is_none() {
        tracing::warn!("rendering the experiment plot failed");
    }
    out
}

fn tempfile_dir() -> Option<std::path::PathBuf> {
    let d = std::env::temp_dir();
    d.is_dir().then_some(d)
}

/// The request of an iteration's model, as [`crate::experiment::learning_problem`]
/// trained it: the spec's method, Σ_κ and relation (the standard method
/// has no pairs to reconstruct), its training budget and its sparse
/// settings seeded by the run's seed, on `rollout_ids`.
fn model_request(spec: &ExperimentSpec, ds: &Dataset, rollout_ids: Vec<Uuid>) -> ModelRequest {
    let reconstructs = spec.method != Method::Standard;
    let base = ModelRequest::new(spec.method, ds, rollout_ids, &spec.train_budget);
    ModelRequest {
        pairs: if reconstructs {
            base.pairs.clone()
        } else {
            Vec::new()
        },
        kappa: match spec.sigma_kappa {
            Kappa::Learned => Vec::new(),
            k => vec![k],
        },
        sparse: spec.sparse.map(|s| s.seeded_by(spec.seed)),
        relations: if reconstructs {
            vec![spec.relation.clone()]
        } else {
            Vec::new()
        },
        ..base
    }
}

async fn store_outcome(
    tx: &mut WriteTx,
    spec: &ExperimentSpec,
    experiment_id: Uuid,
    ds: &Dataset,
    job_id: Uuid,
    out: &Outcome,
) -> Result<Vec<IterationIds>, JobError> {
    let dataset_id = ds.id;
    let mut rollout_ids = Vec::new();
    for (k, ep) in out.report.initial_rollouts.iter().enumerate() {
        let src = format!("experiment {experiment_id}: random rollout {}", k + 1);
        let meta = crate::store::rollouts::insert_tx(tx, dataset_id, &episode_data(ep), Some(&src))
            .await?;
        rollout_ids.push(meta.id);
    }
    let system =
        sim::by_name(&spec.system, Variant::Paper).map_err(|e| JobError::Failed(e.to_string()))?;
    // The policies' class as `experiment::controller` built them.
    let class = crate::experiment::policy_class(system.as_ref(), spec.centres);
    let mut ids = Vec::new();
    for it in &out.report.iterations {
        // The model of this iteration was trained on every rollout before it.
        let req = model_request(spec, ds, rollout_ids.clone());
        let went_sparse = req
            .sparse
            .is_some_and(|s| it.training_set_size > s.threshold);
        let structure = req.to_spec().and_then(|s| s.validate())?;
        let params = FittedParams {
            modelled: structure.modelled.clone(),
            reconstructed: structure.reconstructed.clone(),
            hyper_log: it.hyperparameters.clone(),
            kappa_var: it.sigma_kappa.clone(),
            reconstructed_noise_var: vec![0.0; structure.n_reconstructed()],
            // Rebuilt by repeating training's seeded inducing-input choice.
            inducing: None,
            fitted_laws: if it.learned.is_empty() {
                Vec::new()
            } else {
                let mut laws = vec![None; req.pairs.len()];
                for (k, fit) in &it.learned {
                    if let Some(l) = laws.get_mut(*k) {
                        *l = Some(fit.law.clone());
                    }
                }
                laws
            },
        };
        let metrics = MetricsDoc {
            training: TrainingMetrics {
                n: it.training_set_size,
                output_nlml: it.nlml.clone(),
                sparse: went_sparse,
                relations: it.relations.clone(),
                learned: it.learned.clone(),
                ..TrainingMetrics::default()
            },
            seconds: it.timings.train_s,
            inducing: req
                .sparse
                .filter(|_| went_sparse)
                .map(|s| s.inducing.min(it.training_set_size)),
        };
        let model_id = crate::store::models::insert_tx(
            tx,
            dataset_id,
            &req.method,
            &to_json(&req)?,
            Some(&to_json(&params)?),
            Some(&to_json(&metrics)?),
            None,
        )
        .await?;
        let policy = PolicyDoc::new(
            class,
            ds.state_dim,
            ds.action_dim,
            &out.angles,
            Some(ActionBound::symmetric(&out.bounds)),
            it.policy_params.iter().copied().collect(),
        );
        let summary = PolicySummary::new(
            out.cost.clone(),
            out.report.horizon,
            out.x0.mean.iter().copied().collect(),
            (0..out.x0.cov.nrows())
                .map(|i| out.x0.cov.row(i).iter().copied().collect())
                .collect(),
            it.predicted.cost_mean.clone(),
            &it.optimisation,
            Some(it.timings.optimise_s),
        );
        let policy_id = crate::store::policies::insert_tx(
            tx,
            Some(model_id),
            policy.kind.as_str(),
            &to_json(&policy)?,
            Some(&to_json(&summary)?),
            Some(job_id),
        )
        .await?;
        let src = format!("experiment {experiment_id}: iteration {}", it.iteration);
        let meta = crate::store::rollouts::insert_tx(
            tx,
            dataset_id,
            &episode_data(&it.actual),
            Some(&src),
        )
        .await?;
        rollout_ids.push(meta.id);
        ids.push(IterationIds {
            iteration: it.iteration,
            rollout_id: meta.id,
            model_id,
            policy_id,
        });
    }
    Ok(ids)
}

fn to_json<T: Serialize>(v: &T) -> Result<serde_json::Value, JobError> {
    serde_json::to_value(v).map_err(|e| JobError::Internal(e.into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::gp::sparse::SparseOptions;
    use crate::core::relations::Relation;

    /// The dataset row `POST /v1/experiments` stores for `spec`.
    fn stored_dataset(spec: &ExperimentSpec) -> Dataset {
        let d = dataset(spec).unwrap();
        Dataset {
            id: Uuid::now_v7(),
            name: d.name,
            state_dim: d.state_dim,
            action_dim: d.action_dim,
            dt: d.dt,
            spec: d.spec,
            created_at: chrono::Utc::now(),
            n_transitions: 0,
            n_rollouts: 0,
        }
    }

    // Reference: the request `store_outcome` wrote by hand before it went
    // through `ModelRequest::new` (commit 9253210): the system's dimensions,
    // Δt, angles and pairs (none for standard), Σ_κ as one option unless
    // learned, the spec's training budget, its sparse settings seeded by the
    // run's seed, its relation (none for standard).
    #[test]
    fn an_iterations_model_request_is_what_the_loop_trained() {
        let system = sim::by_name("cartpole", Variant::Paper).unwrap();
        for (method, kappa) in [
            (Method::Standard, Kappa::Learned),
            (Method::Integral, Kappa::Factor(100.0)),
            (Method::Derivative, Kappa::Learned),
        ] {
            let spec = ExperimentSpec {
                method,
                sigma_kappa: kappa,
                relation: Relation::SemiImplicitEuler,
                seed: 5,
                ..ExperimentSpec::generic("cartpole")
            };
            let ds = stored_dataset(&spec);
            let ids = vec![Uuid::now_v7(), Uuid::now_v7()];
            let standard = method == Method::Standard;
            let want = ModelRequest {
                method: method.name().to_string(),
                state_dim: system.state_dim(),
                action_dim: system.action_dim(),
                dt: system.dt(),
                angles: system.angle_states(),
                pairs: if standard {
                    Vec::new()
                } else {
                    system.position_velocity_pairs()
                },
                kappa: if kappa == Kappa::Learned {
                    Vec::new()
                } else {
                    vec![kappa]
                },
                max_iters: 150,
                max_evaluations: 300,
                restarts: 3,
                rollout_ids: ids.clone(),
                sparse: Some(SparseOptions::default().seeded_by(5)),
                relations: if standard {
                    Vec::new()
                } else {
                    vec![Relation::SemiImplicitEuler]
                },
            };
            assert_eq!(model_request(&spec, &ds, ids), want, "{method:?}");
        }
    }
}
