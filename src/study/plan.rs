//! A study's plan: the settings every run shares ([`RunSettings`]), the
//! runs ([`RunSpec`], one per method, Σ_κ option, relation and seed) and
//! the checkpoint identity of a run ([`RunIdentity`]).

use std::path::PathBuf;

use anyhow::bail;
use serde::{Deserialize, Serialize};

use super::args::{StudyArgs, parse_method};
use super::spec::StudySpec;
use crate::core::gp::sparse::SparseOptions;
use crate::core::optimize::{Budget, BudgetLimits};
use crate::core::particles::PolicyEvaluation;
use crate::core::pilco::LoopConfig;
use crate::core::relations::{Kappa, Method, Relation};

/// What every run of a study shares; a run file is reused only if its
/// settings equal the study's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    pub system: String,
    pub iterations: usize,
    /// `None`: the system's default.
    pub horizon: Option<usize>,
    pub initial_rollouts: usize,
    pub policy_budget: BudgetLimits,
    pub train_budget: BudgetLimits,
    /// `None`: full GPs throughout.
    pub sparse: Option<SparseOptions>,
    /// Fresh policy starts per iteration (absent in older run files: 0).
    #[serde(default)]
    pub fresh_starts: usize,
    /// How each run scores its policies, its particles' seed 0 here (each
    /// run seeds its own, [`RunSpec::evaluation`]); absent (so run files
    /// from before this option stay equal): moment matching.
    #[serde(default, skip_serializing_if = "PolicyEvaluation::is_default")]
    pub evaluation: PolicyEvaluation,
}

/// One run of a study.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    pub settings: RunSettings,
    pub method: Method,
    /// Ignored for the standard method.
    pub sigma_kappa: Kappa,
    /// The pairs' relation; ignored for the standard method.
    pub relation: Relation,
    pub seed: u64,
}

/// (method, Σ_κ label): one column of the figures.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct GroupKey {
    pub method: String,
    /// `none` for the standard method.
    pub sigma_kappa: String,
}

impl GroupKey {
    pub fn label(&self) -> String {
        if self.sigma_kappa == "none" {
            self.method.clone()
        } else {
            format!("{} (Σκ {})", self.method, self.sigma_kappa)
        }
    }
}

impl RunSpec {
    /// The method's label `<method>` (trapezoid relation, as before
    /// relations existed, and standard), else `<method>+<relation>`.
    pub fn group(&self) -> GroupKey {
        GroupKey {
            method: if self.method == Method::Standard || self.relation == Relation::Trapezoid {
                self.method.name().to_string()
            } else {
                format!("{}+{}", self.method.name(), self.relation.name())
            },
            sigma_kappa: if self.method == Method::Standard {
                "none".into()
            } else {
                self.sigma_kappa.label()
            },
        }
    }

    /// `<method>-<sigma>-seed<k>.json`.
    pub fn file_name(&self) -> String {
        let g = self.group();
        format!("{}-{}-seed{}.json", g.method, g.sigma_kappa, self.seed)
    }

    /// The run's evaluation: the study's, its particles seeded by the
    /// run's seed (as `pilcod experiment --seed S --evaluation particles`).
    pub fn evaluation(&self) -> PolicyEvaluation {
        self.settings.evaluation.with_seed(self.seed)
    }

    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            iterations: self.settings.iterations,
            initial_rollouts: self.settings.initial_rollouts,
            horizon: self.settings.horizon,
            budget: self.settings.policy_budget.budget(),
            fresh_starts: self.settings.fresh_starts,
            evaluation: self.evaluation(),
            ..LoopConfig::default()
        }
    }
}

/// A validated study.
#[derive(Debug, Clone)]
pub struct StudyPlan {
    pub settings: RunSettings,
    pub runs: Vec<RunSpec>,
    pub out: PathBuf,
    pub threads: usize,
    /// The command line, recorded in the summary.
    pub command: String,
    /// Only summarise what is finished (`--summary-only`).
    pub summary_only: bool,
}

impl StudyPlan {
    /// Validates a study's settings into its list of runs, writing into
    /// `out`; the plan's command is this process's command line.
    pub fn new(spec: &StudySpec, out: PathBuf) -> anyhow::Result<Self> {
        if spec.seeds == 0 || spec.iterations == 0 {
            bail!("--seeds and --iterations must be at least 1");
        }
        if spec.methods.is_empty() {
            bail!("--methods must name at least one method");
        }
        let methods = spec
            .methods
            .iter()
            .map(|m| parse_method(m))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let sigmas = &spec.sigma_kappa;
        if sigmas.is_empty() {
            bail!("--sigma-kappa must give at least one option");
        }
        if spec.relations.is_empty() {
            bail!("--relation must give at least one relation");
        }
        let mut names = std::collections::HashSet::new();
        if let Some(dup) = spec.relations.iter().find(|r| !names.insert(r.name())) {
            bail!("--relation: {} is given twice", dup.name());
        }
        let settings = RunSettings {
            system: spec.system.clone(),
            iterations: spec.iterations,
            horizon: spec.horizon,
            initial_rollouts: spec.initial_rollouts,
            policy_budget: BudgetLimits {
                max_line_searches: spec.policy_line_searches,
                max_evaluations: spec.policy_evaluations,
                max_restarts: Budget::default().max_restarts,
            },
            train_budget: BudgetLimits {
                max_line_searches: spec.train_line_searches,
                max_evaluations: spec.train_evaluations,
                max_restarts: 3,
            },
            sparse: spec.sparse,
            fresh_starts: spec.fresh_starts,
            evaluation: spec.evaluation.with_seed(0),
        };
        let mut runs = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for seed in spec.first_seed..spec.first_seed + spec.seeds {
            for &method in &methods {
                let (options, relations): (&[Kappa], &[Relation]) = if method == Method::Standard {
                    (&[Kappa::Learned], &[Relation::Trapezoid])
                } else {
                    (sigmas, &spec.relations)
                };
                for relation in relations {
                    for &sigma_kappa in options {
                        let spec = RunSpec {
                            settings: settings.clone(),
                            method,
                            sigma_kappa,
                            relation: relation.clone(),
                            seed,
                        };
                        if seen.insert(spec.file_name()) {
                            runs.push(spec);
                        }
                    }
                }
            }
        }
        Ok(Self {
            settings,
            runs,
            out,
            threads: spec.threads.max(1),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            summary_only: false,
        })
    }

    /// `pilcod study`'s plan: [`StudySpec::from_args`], then [`StudyPlan::new`].
    pub fn from_args(args: &StudyArgs) -> anyhow::Result<Self> {
        let mut plan = Self::new(&StudySpec::from_args(args)?, args.out.clone())?;
        plan.summary_only = args.summary_only;
        Ok(plan)
    }

    pub(super) fn runs_dir(&self) -> PathBuf {
        self.out.join("runs")
    }

    pub(super) fn checkpoints_dir(&self) -> PathBuf {
        self.out.join("checkpoints")
    }
}

/// What a run's checkpoint is tied to: the study's settings and the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub settings: RunSettings,
    pub method: String,
    pub sigma_kappa: String,
    pub seed: u64,
}

impl RunSpec {
    pub fn identity(&self) -> RunIdentity {
        let g = self.group();
        RunIdentity {
            settings: self.settings.clone(),
            method: g.method,
            sigma_kappa: g.sigma_kappa,
            seed: self.seed,
        }
    }
}
